"""Point-to-point exchange between ranks: headers, deadlines, message/byte counters, link drops.

Every message is a fixed header ``int64 [kind, step, a, b]`` followed by its payload
tensors, sent with ``torch.distributed.isend`` and received with ``irecv`` (no
collective is ever used). Waits run against a deadline: a peer that died (its
socket closes) or hangs (nothing arrives in time) raises :class:`PeerFailure`
naming that peer, the step and the phase, so no rank waits forever.
"""

from __future__ import annotations

import datetime
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.distributed as dist

__all__ = [
    "make_groups",
    "CHANNELS",
    "KIND",
    "Communicator",
    "Header",
    "PeerFailure",
    "dropped_links",
    "role_name",
]

#: message kinds carried in the header's first entry
KIND = {
    "spec": 1,  # env -> agent: shapes of what follows (start-up handshake)
    "obs": 2,  # env -> agent: the observation agent i needs to act
    "action": 3,  # agent -> env: agent i's action
    "batch": 4,  # env -> agent: s_T1, a_T1 and agent i's own return pieces
    "metrics": 5,  # agent -> env: norms, step size and counters (no parameters)
    "belief": 6,  # agent -> agent: the sender's belief row (consensus, eq_local_update)
    "diag": 7,  # holder -> owner: the holder's belief about the owner (belief error only)
    "done": 8,  # env -> agent: the run is over
    "abort": 9,  # env -> agent: a peer failed (a = dead rank)
    "fail": 10,  # agent -> env: this agent saw a peer fail (a = dead rank)
}
KIND_NAME = {v: k for k, v in KIND.items()}
#: counted traffic classes, and the gloo tag each uses
CHANNELS = {"env": 1, "consensus": 2, "diagnostic": 3}


def role_name(rank: int) -> str:
    """``"env (rank 0)"`` or ``"agent i (rank i+1)"``."""
    return "env (rank 0)" if rank == 0 else f"agent {rank - 1} (rank {rank})"


class PeerFailure(RuntimeError):
    """A peer rank died or stopped answering: names it, the step and the phase."""

    def __init__(self, dead_rank: int, step: int, phase: str, cause: str = ""):
        self.dead_rank, self.step, self.phase = int(dead_rank), int(step), phase
        msg = f"peer {role_name(self.dead_rank)} failed at step {self.step} ({phase})"
        super().__init__(msg + (f": {cause}" if cause else ""))


@dataclass
class Header:
    kind: int
    step: int
    a: int = 0
    b: int = 0

    @property
    def name(self) -> str:
        return KIND_NAME.get(self.kind, str(self.kind))


@dataclass
class _Counter:
    messages: int = 0
    bytes: int = 0


@dataclass
class LogEntry:
    """One received message (with ``instrument=True``)."""

    step: int
    kind: str
    channel: str
    src: int
    dst: int
    payload: list[torch.Tensor] = field(default_factory=list)


def _nbytes(tensors: Sequence[torch.Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def make_groups(rank: int, world_size: int) -> dict[int, object]:
    """Process groups by peer: one per (env, agent) pair, one shared by the agents.

    gloo closes every connection of a group when one wait in it times out, so the
    control links get a group each: the env can still tell the others after one
    agent went silent. Every rank creates every group, in the same order.
    """
    control = {i: dist.new_group([0, i]) for i in range(1, world_size)}
    agents = dist.new_group(list(range(1, world_size)))
    if rank == 0:
        return dict(control)
    out = {r: agents for r in range(1, world_size) if r != rank}
    out[0] = control[rank]
    return out


def dropped_links(n_agents: int, p: float, seed: int, step: int) -> torch.Tensor:
    """Bool ``[N, N]``, symmetric: the links lost at ``step`` (each with probability ``p``).

    A counter-based draw from ``(seed, step)``: every rank computes the same mask
    without talking, which simulates a link failure both endpoints observe (a
    lost message is an absent edge of the undirected ``G_t`` for that step).
    """
    if p <= 0:
        return torch.zeros(n_agents, n_agents, dtype=torch.bool)
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step))
    drop = (torch.rand(n_agents, n_agents, generator=g) < p).triu(1)
    return drop | drop.mT


class Communicator:
    """Sends and receives headers and payloads for one rank; counts what it sends.

    Args:
        rank, world_size: this process in the default process group.
        peer_timeout: seconds a wait may take before the peer counts as hung.
        device: where tensors travel (``cpu`` for gloo, this rank's GPU for nccl).
        instrument: keep a :class:`LogEntry` of every received message (tests).
    """

    def __init__(
        self,
        rank: int,
        world_size: int,
        *,
        peer_timeout: float,
        device: torch.device | str = "cpu",
        instrument: bool = False,
    ):
        self.rank, self.world_size = rank, world_size
        self.peer_timeout = float(peer_timeout)
        self.device = torch.device(device)
        self.instrument = instrument
        self.log: list[LogEntry] = []
        self.counters = {c: _Counter() for c in CHANNELS}
        self.dropped = 0
        self._pending: list[tuple[int, dist.Work]] = []
        self.groups: dict[int, object] | None = None

    def use_groups(self, groups: dict[int, object]) -> None:
        """Route traffic with ``peer`` through ``groups[peer]`` (see :func:`make_groups`)."""
        self.groups = groups

    def _group(self, peer: int):
        return None if self.groups is None else self.groups[peer]

    def _post(self, op, tensor: torch.Tensor, peer: int, tag: int, step: int, phase: str):
        try:
            return op(tensor, peer, group=self._group(peer), tag=tag)
        except RuntimeError as err:  # gloo refuses to post towards a closed pair
            raise PeerFailure(peer, step, phase, "connection lost") from err

    # ----------------------------------------------------------- counters
    def reset_counters(self) -> None:
        self.counters = {c: _Counter() for c in CHANNELS}
        self.dropped = 0

    def counter_tensor(self) -> torch.Tensor:
        """``int64 [7]``: messages and bytes per channel (env, consensus, diagnostic), drops."""
        vals = []
        for c in CHANNELS:
            vals += [self.counters[c].messages, self.counters[c].bytes]
        return torch.tensor([*vals, self.dropped], dtype=torch.int64)

    def count(self, channel: str, tensors: Sequence[torch.Tensor]) -> None:
        """Count one message of ``tensors`` (header included) before it is sent."""
        self.counters[channel].messages += 1
        self.counters[channel].bytes += _nbytes(tensors) + 32

    # -------------------------------------------------------------- send
    def send(
        self,
        dst: int,
        kind: str,
        step: int,
        payload: Sequence[torch.Tensor] = (),
        *,
        channel: str,
        a: int = 0,
        b: int = 0,
        counted: bool = True,
    ) -> None:
        """Post the header and payload to ``dst`` (non-blocking; see :meth:`flush`)."""
        header = torch.tensor([KIND[kind], step, a, b], dtype=torch.int64)
        tag = CHANNELS[channel]
        if counted:
            self.count(channel, payload)
        for t in (header, *payload):
            t = t.detach().to(self.device).contiguous()
            self._pending.append(
                (dst, self._post(dist.isend, t, dst, tag, step, f"sending {kind}"))
            )

    def flush(self, step: int, phase: str, timeout: float | None = None) -> None:
        """Wait for every posted send (a peer that cannot take it is named)."""
        pending, self._pending = self._pending, []
        deadline = time.monotonic() + (self.peer_timeout if timeout is None else timeout)
        for dst, work in pending:
            self._wait(work, dst, deadline, step, phase)

    def drop_pending(self, timeout: float = 1.0) -> None:
        """Best effort on the failure path: give posted sends ``timeout`` s, ignore errors."""
        pending, self._pending = self._pending, []
        deadline = time.monotonic() + timeout
        for _, work in pending:
            try:
                work.wait(datetime.timedelta(seconds=max(deadline - time.monotonic(), 0.01)))
            except RuntimeError:
                pass

    # -------------------------------------------------------------- recv
    def post_recv(
        self, src: int, buffers: Sequence[torch.Tensor], *, channel: str, step: int = -1
    ) -> list:
        tag = CHANNELS[channel]
        out = []
        for b in buffers:
            dev = b if b.device == self.device else torch.empty_like(b, device=self.device)
            out.append(
                (b, dev, self._post(dist.irecv, dev, src, tag, step, f"receiving ({channel})"))
            )
        return out

    def wait_recv(self, posted: list, src: int, deadline: float, step: int, phase: str) -> None:
        for b, dev, work in posted:
            self._wait(work, src, deadline, step, phase)
            if dev is not b:
                b.copy_(dev)

    def recv_header(
        self, src: int, step: int, phase: str, *, channel: str, timeout: float | None = None
    ) -> Header:
        buf = torch.zeros(4, dtype=torch.int64)
        posted = self.post_recv(src, [buf], channel=channel, step=step)
        deadline = time.monotonic() + (self.peer_timeout if timeout is None else timeout)
        self.wait_recv(posted, src, deadline, step, phase)
        h = Header(*(int(v) for v in buf.tolist()))
        if self.instrument:
            self.log.append(LogEntry(h.step, h.name, channel, src, self.rank))
        return h

    def recv_payload(
        self,
        src: int,
        buffers: Sequence[torch.Tensor],
        step: int,
        phase: str,
        *,
        channel: str,
        timeout: float | None = None,
    ) -> list[torch.Tensor]:
        posted = self.post_recv(src, buffers, channel=channel, step=step)
        deadline = time.monotonic() + (self.peer_timeout if timeout is None else timeout)
        self.wait_recv(posted, src, deadline, step, phase)
        if self.instrument and self.log and self.log[-1].src == src:
            self.log[-1].payload = [b.clone() for b in buffers]
        return list(buffers)

    def post_message(
        self, src: int, buffers: Sequence[torch.Tensor], *, channel: str, step: int = -1
    ) -> tuple:
        """Post the receive of a header and its known payload from ``src`` at once."""
        header = torch.zeros(4, dtype=torch.int64)
        posted = self.post_recv(src, [header, *buffers], channel=channel, step=step)
        return (src, header, list(buffers), posted, channel)

    def finish_header(self, handle: tuple, step: int, phase: str, deadline: float) -> Header:
        """Wait for a header-only :meth:`post_message` (``buffers=()``), without checking its kind."""
        src, header, _, posted, channel = handle
        self.wait_recv(posted, src, deadline, step, phase)
        h = Header(*(int(v) for v in header.tolist()))
        if self.instrument:
            self.log.append(LogEntry(h.step, h.name, channel, src, self.rank))
        return h

    def finish_message(
        self, handle: tuple, kind: str, step: int, phase: str, deadline: float
    ) -> list[torch.Tensor]:
        """Wait for a :meth:`post_message` receive and check its header."""
        src, header, buffers, posted, channel = handle
        self.wait_recv(posted, src, deadline, step, phase)
        h = Header(*(int(v) for v in header.tolist()))
        if self.instrument:
            payload = [b.clone() for b in buffers]
            self.log.append(LogEntry(h.step, h.name, channel, src, self.rank, payload))
        self.expect(h, kind, src, step)
        return buffers

    def expect(self, h: Header, kind: str, src: int, step: int) -> None:
        """Raise unless ``h`` is ``kind`` for ``step``; ``abort`` / ``fail`` become :class:`PeerFailure`."""
        if h.kind in (KIND["abort"], KIND["fail"]):
            raise PeerFailure(h.a, h.step, h.name, f"reported by {role_name(src)}")
        if h.kind != KIND[kind] or h.step != step:
            raise RuntimeError(
                f"{role_name(self.rank)} expected a {kind!r} message for step {step} from "
                f"{role_name(src)}, got {h.name!r} for step {h.step}: the ranks run different "
                "configurations (same --n-agents, --estimator, --resume on every rank?)."
            )

    def _wait(self, work, peer: int, deadline: float, step: int, phase: str) -> None:
        left = deadline - time.monotonic()
        try:
            work.wait(datetime.timedelta(seconds=max(left, 0.001)))
        except RuntimeError as err:
            timed_out = "Timed out" in str(err)
            cause = f"timed out (bound {self.peer_timeout:g}s)" if timed_out else "connection lost"
            raise PeerFailure(peer, step, phase, cause) from err

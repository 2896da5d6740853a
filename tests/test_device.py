"""The ``device`` argument of the fused engine, the TorchRL pipeline, the env and the baselines.

CPU tests run everywhere: an explicit ``device="cpu"`` is bit-identical to the default,
bad devices are rejected with an error naming the argument, and the hot loops read no
tensor on the host (a Python-level guard that trips on ``bool()``, ``.item()``,
``nonzero`` and boolean-mask indexing: the operations that sync with a GPU; negative
controls show it trips on the bookkeeping, which does sync). CUDA tests are skipped
without CUDA; on a GPU they run the same engines there and check with
``torch.cuda.set_sync_debug_mode("error")`` that the fused engine's step makes no
host sync.
"""

from __future__ import annotations

import contextlib

import pytest
import torch
from torch.overrides import TorchFunctionMode

from netpg_torchrl.baselines import PPOConfig, PPOTrainer
from netpg_torchrl.envs import NewsvendorEnv
from netpg_torchrl.envs.newsvendor_math import check_device
from netpg_torchrl.fused import FusedNewsvendorNetPG, FusedRunSpec
from netpg_torchrl.graphs import graph_from_name
from netpg_torchrl.trainers.newsvendor import make_newsvendor_netpg, seed_streams

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
no_cuda = pytest.mark.skipif(CUDA, reason="checks the CPU-only error path")

GRAPH = graph_from_name("tv_star", 5, period=5)


def fused(**kw) -> FusedNewsvendorNetPG:
    specs = [
        FusedRunSpec("c", coupled=True, graph=GRAPH, estimator="td"),
        FusedRunSpec("i", coupled=False, estimator="q"),
        FusedRunSpec("a", coupled=True, graph=GRAPH, weights="metropolis"),
    ]
    return FusedNewsvendorNetPG(specs, n_replications=4, seed=5, slots=7, **kw)


def assert_same_td(a, b):
    assert set(a.keys()) == set(b.keys())
    for k in a.keys():
        assert torch.equal(a[k], b[k]), k


# ------------------------------------------------------------------ host-sync guard
class HostRead(AssertionError):
    pass


_HOST_READS = {
    torch.Tensor.__bool__,
    torch.Tensor.__int__,
    torch.Tensor.__float__,
    torch.Tensor.item,
    torch.Tensor.tolist,
    torch.Tensor.numpy,
    torch.Tensor.cpu,
    torch.Tensor.nonzero,
    torch.nonzero,
}
_INDEXING = {torch.Tensor.__getitem__, torch.Tensor.__setitem__}


class _NoHostReads(TorchFunctionMode):
    """Raises :class:`HostRead` on every op in ``_HOST_READS`` and on boolean-mask indexing."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", str(func))
        if func in _HOST_READS:
            raise HostRead(f"host read: Tensor.{name}")
        if func in _INDEXING and len(args) > 1:
            idx = args[1]
            parts = idx if isinstance(idx, tuple) else (idx,)
            if any(isinstance(p, torch.Tensor) and p.dtype == torch.bool for p in parts):
                raise HostRead(f"host read: boolean-mask Tensor.{name}")
        return func(*args, **(kwargs or {}))


@contextlib.contextmanager
def no_host_reads():
    """Fail on the tensor operations that make a GPU sync with the host.

    ``bool()``, ``int()``, ``float()``, ``.item()``, ``.tolist()``, ``.numpy()``,
    ``.cpu()``, ``nonzero`` and indexing or assigning with a boolean mask, seen through a
    ``TorchFunctionMode`` (a CPU stand-in for ``set_sync_debug_mode("error")``). Not by
    patching ``torch.Tensor``: a Python-level ``__getitem__`` on it cannot be undone and
    makes ``torch.tensor([t])`` treat 0-d tensors as sequences for the rest of the process.
    """
    with _NoHostReads():
        yield


def test_the_guard_trips_on_each_host_read():  # the guard itself can fail
    x = torch.arange(4)
    for read in (
        lambda: bool(x.sum()),
        lambda: x.sum().item(),
        lambda: x.nonzero(),
        lambda: x[x > 1],
        lambda: float(x[0]),
    ):
        with pytest.raises(HostRead), no_host_reads():
            read()
    with no_host_reads():
        y = torch.where(x > 1, x, 0) + x.flip(0)  # plain device ops pass
        y[1:] += x[:3]
    assert y.tolist() == [3, 2, 4, 5]


# ------------------------------------------------------------------ check_device
@pytest.mark.parametrize("bad", ["gpu", "cuda:x", "", 3, None])
def test_check_device_names_the_argument(bad):
    with pytest.raises(ValueError, match=r"my_dev="):
        check_device(bad, name="my_dev")


@no_cuda
def test_cuda_without_cuda_is_rejected_and_auto_is_cpu():
    with pytest.raises(ValueError, match=r"device='cuda'.*is_available"):
        check_device("cuda")
    assert check_device("auto") == torch.device("cpu")


def test_cpu_forms_are_one_device():
    assert check_device("cpu") == check_device(torch.device("cpu")) == torch.device("cpu")


@pytest.mark.parametrize(
    "build",
    [
        lambda d: fused(device=d),
        lambda d: make_newsvendor_netpg(n_replications=2, device=d),
        lambda d: NewsvendorEnv(batch_size=[2], device=d),
    ],
    ids=["fused", "pipeline", "env"],
)
def test_bad_device_strings_are_rejected_by_name(build):
    with pytest.raises(ValueError, match=r"device='tpu0'"):
        build("tpu0")


def test_ppo_trainer_rejects_a_bad_device_naming_the_field():
    cfg = PPOConfig(frames_per_batch=40, n_envs=4, minibatch_size=20, device="bogus")
    with pytest.raises(ValueError, match=r"PPOConfig\.device='bogus'"):
        PPOTrainer(
            lambda *, n_envs, seed: NewsvendorEnv(batch_size=[n_envs]), cfg, algorithm="ippo"
        )


def test_seed_streams_per_stream_devices_keep_the_seeds():
    a = seed_streams(3, ("x", "y"))
    b = seed_streams(3, ("x", "y"), device={"y": "cpu"})
    assert [g.initial_seed() for g in a.values()] == [g.initial_seed() for g in b.values()]
    assert all(g.device == torch.device("cpu") for g in b.values())
    with pytest.raises(ValueError, match=r"not in names"):
        seed_streams(3, ("x",), device={"z": "cpu"})


# ------------------------------------------------------- CPU: explicit cpu == default
@pytest.mark.parametrize("device", ["cpu", torch.device("cpu")])
def test_fused_explicit_cpu_is_bit_identical_to_the_default(device):
    a, b = fused(), fused(device=device)
    assert torch.equal(a.parameters(), b.parameters())
    assert_same_td(a.run(3), b.run(3))
    assert torch.equal(a.parameters(), b.parameters())
    assert a.lane_steps == b.lane_steps and a.global_steps == b.global_steps
    assert b.device == torch.device("cpu") and b.g.device == torch.device("cpu")


def test_pipeline_explicit_cpu_is_bit_identical_to_the_default():
    kw = dict(n_replications=3, estimator="td", seed=1)
    a, b = make_newsvendor_netpg(**kw), make_newsvendor_netpg(**kw, device="cpu")
    assert_same_td(a.train(2), b.train(2))
    for (ka, va), (kb, vb) in zip(
        a.copies.items(True, True), b.copies.items(True, True), strict=True
    ):
        assert ka == kb and torch.equal(va, vb)


def test_env_explicit_cpu_is_bit_identical_to_the_default():
    a = NewsvendorEnv(batch_size=[3], seed=2)
    b = NewsvendorEnv(batch_size=[3], seed=2, device="cpu")
    ra, rb = a.rollout(6), b.rollout(6)
    assert torch.equal(ra["next", "agents", "reward"], rb["next", "agents", "reward"])
    assert torch.equal(ra["agents", "action"], rb["agents", "action"])


# ------------------------------------------------------------------ no host reads
def test_fused_step_reads_nothing_on_the_host():
    e = fused()
    e.run(1)  # slots busy again after the next service
    e._begin((e.queue.need < 0).nonzero().squeeze(1))
    e._service(None, updates=False)
    with no_host_reads():
        for _ in range(5):
            e.step()
    with pytest.raises(HostRead):  # negative control: the bookkeeping does read
        with no_host_reads():
            e._service(None, updates=False)


def test_env_step_off_the_cpu_path_reads_nothing_on_the_host():
    env = NewsvendorEnv(batch_size=[4, 2], seed=0)
    td = env.reset()
    td["agents", "action"] = torch.zeros(4, 2, 5, dtype=torch.int64)
    with pytest.raises(HostRead):  # CPU path: friendly checks read the values
        with no_host_reads():
            env._step(td)
    env._sync_checks = False  # what a CUDA env does: asynchronous device asserts
    with no_host_reads():
        out = env._step(td)
    assert out["agents", "reward"].shape == (4, 2, 5, 1)


def test_env_reset_to_state_off_the_cpu_path_reads_nothing_on_the_host():
    env = NewsvendorEnv(batch_size=[4, 2], seed=0)
    td = env.reset()
    td["inventory"] = torch.rand(4, 2, 5)
    td["_reset"] = torch.tensor([True, False]).expand(4, 2).unsqueeze(-1)
    with pytest.raises(HostRead):  # CPU path: friendly checks read the values
        with no_host_reads():
            env._reset(td, set_state=True)
    expected = env._reset(td, set_state=True)
    env._sync_checks = False
    with no_host_reads():
        got = env._reset(td, set_state=True)
    assert torch.equal(got["inventory"], expected["inventory"])
    assert torch.equal(got["inventory"][:, 0], td["inventory"][:, 0])


def test_async_checks_still_reject_bad_actions_and_states():
    env = NewsvendorEnv(batch_size=[2], seed=0)
    env._sync_checks = False  # on the CPU an async assert raises at once
    td = env.reset()
    td["agents", "action"] = torch.full((2, 5), 7)
    with pytest.raises(RuntimeError, match=r"entries must be in \{0, ..., 4\}"):
        env._step(td)
    td = env.reset()
    td["inventory"] = -torch.ones(2, 5)
    with pytest.raises(RuntimeError, match=r"'inventory' must be >= 0"):
        env.reset(td, set_state=True)


def test_env_to_moves_the_rng_and_the_checks():
    env = NewsvendorEnv(batch_size=[2], seed=4)
    assert env.to("cpu") is env
    assert env._sync_checks and env.rng.initial_seed() == 4


# ------------------------------------------------------------------------- CUDA
@needs_cuda
def test_fused_on_cuda_starts_from_the_cpu_parameters_and_stays_there():
    cpu, gpu = fused(), fused(device="cuda")
    assert torch.equal(cpu.parameters(), gpu.parameters().cpu())
    out = gpu.run(3)
    assert all(v.device.type == "cuda" for v in out.values())
    assert gpu.g.device.type == "cuda" and gpu.theta.device.type == "cuda"
    assert torch.isfinite(out["reward"]).all() and (out["env_steps"] > 0).all()
    assert gpu.lane_steps == int(out["env_steps"].sum())


@needs_cuda
def test_fused_step_makes_no_cuda_sync():
    e = fused(device="cuda")
    e.run(1)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(20):
            e.step()
    finally:
        torch.cuda.set_sync_debug_mode(0)
    with pytest.raises(RuntimeError):  # negative control: the bookkeeping syncs
        torch.cuda.set_sync_debug_mode("error")
        try:
            e._service(None, updates=False)
        finally:
            torch.cuda.set_sync_debug_mode(0)


@needs_cuda
def test_fused_on_cuda_matches_the_cpu_in_distribution():
    # same algorithm, other random stream: the mean first-iteration reward agrees
    kw = dict(n_replications=400)
    spec = [FusedRunSpec("c", coupled=True, graph=GRAPH)]
    r_cpu = FusedNewsvendorNetPG(spec, **kw).run(1)["reward"].mean()
    r_gpu = FusedNewsvendorNetPG(spec, device="cuda", **kw).run(1)["reward"].mean().cpu()
    assert abs(float(r_cpu - r_gpu)) < 0.25


@needs_cuda
@pytest.mark.parametrize("estimator", ["q", "advantage", "td"])
def test_pipeline_on_cuda(estimator):
    kw = dict(n_replications=3, estimator=estimator, seed=1)
    cpu, gpu = make_newsvendor_netpg(**kw), make_newsvendor_netpg(**kw, device="cuda")
    for (_, a), (_, b) in zip(
        cpu.copies.items(True, True), gpu.copies.items(True, True), strict=True
    ):
        assert b.device.type == "cuda" and torch.equal(a, b.cpu())
    m = gpu.train(2)
    assert torch.isfinite(m["reward"].cpu()).all()
    assert all(v.device.type == "cuda" for _, v in gpu.copies.items(True, True))


@needs_cuda
def test_env_on_cuda_and_moved_to_cuda():
    env = NewsvendorEnv(batch_size=[3], seed=1, device="cuda")
    r = env.rollout(4)
    assert r["next", "agents", "reward"].device.type == "cuda"
    moved = NewsvendorEnv(batch_size=[3], seed=1).to("cuda")
    assert moved.rng.device.type == "cuda" and not moved._sync_checks
    assert moved.rollout(4)["agents", "action"].device.type == "cuda"


@needs_cuda
def test_ppo_on_cuda_is_reproducible_and_leaves_the_global_rngs_alone():
    def run():
        cfg = PPOConfig(
            frames_per_batch=80,
            n_envs=8,
            num_epochs=2,
            minibatch_size=40,
            num_cells=16,
            device="cuda",
        )
        t = PPOTrainer(
            lambda *, n_envs, seed: NewsvendorEnv(
                n_agents=3, max_steps=10, batch_size=[n_envs], seed=seed
            ),
            cfg,
            algorithm="mappo",
        )
        try:
            return [log["loss_critic"] for log in t.train(2)]
        finally:
            t.close()

    cpu_state, cuda_state = torch.get_rng_state(), torch.cuda.get_rng_state()
    first = run()
    assert torch.equal(torch.get_rng_state(), cpu_state)
    assert torch.equal(torch.cuda.get_rng_state(), cuda_state)
    assert run() == first

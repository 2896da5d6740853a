# ruff: noqa
# Scratch diagnosis script kept with its results (see results.md here); not part of the library or the test suite.
"""Exact gradient of the potential on the coupled tabular class + Gaussian noise of SD sigma*sqrt(128/M_t)
per coordinate; the trainer's normalised step rule; Nash gap at the end. R runs batched."""

import sys, math, argparse, importlib.util, time
from pathlib import Path
import torch

ROOT = Path(__file__).resolve().parents[4]
sys.path.insert(0, str(ROOT))
spec = importlib.util.spec_from_file_location("ex", ROOT / "examples" / "finite_mpg_netpg.py")
ex = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ex)
from netpg_torchrl.evaluation.nash_gap import nash_gap
from netpg_torchrl.functional.policy import coupled_logits


def potential_fn(game, gamma):
    phi = game.reward_table.double()
    P = game.transition.double()
    s0 = game.initial_state
    S = game.n_states

    def u(z):
        pi = torch.softmax(z, -1)
        R_, _, N, K = pi.shape
        joint = pi.new_ones(R_, S, 1)
        for n in range(N):
            joint = (joint.unsqueeze(-1) * pi[:, :, n].unsqueeze(-2)).flatten(-2)
        r = torch.einsum("rsa,sa->rs", joint, phi)
        p = torch.einsum("rsa,sat->rst", joint, P)
        return torch.linalg.solve(
            torch.eye(S, dtype=torch.float64) - gamma * p, r.unsqueeze(-1)
        ).squeeze(-1)[:, s0]

    return u


def logits(th, S, K, coupled):  # th [R, N, K*S + K]
    R_, N, _ = th.shape
    W = th[..., : K * S].reshape(R_, N, K, S)
    b = th[..., K * S :]
    x = W.permute(0, 3, 1, 2) + b.unsqueeze(1)
    return coupled_logits(x, dim=-2) if coupled else x


def run(cfg, game, u, uniform_gap, gamma=0.7, S=2, N=8, K=4):
    g = torch.Generator().manual_seed(cfg["seed"])
    R_ = cfg["R"]
    P = K * S + K
    th = (torch.rand(R_, N, P, generator=g, dtype=torch.float64) * 2 - 1) * cfg.get("init", 0.007)
    avg = torch.zeros(R_, dtype=torch.float64)
    seen = 0
    out = []
    total = 0
    for t in range(1, cfg["T"] + 1):
        M = (
            ex.samples_at(
                t,
                samples_per_run=cfg["M"],
                warmup_samples=cfg["M1"],
                beta=cfg.get("sched_beta", cfg["beta"]),
            )
            if cfg.get("plateau", 0) == 0
            else (
                cfg["M1"]
                if t <= cfg["plateau"]
                else ex.samples_at(
                    t - cfg["plateau"] + 1,
                    samples_per_run=cfg["M"],
                    warmup_samples=cfg["M1"],
                    beta=cfg["beta"],
                )
            )
        )
        total += M
        thg = th.detach().requires_grad_(True)
        val = u(logits(thg, S, K, cfg["coupled"]))
        (grad,) = torch.autograd.grad(val.sum(), thg)
        noise = (
            torch.randn(grad.shape, generator=g, dtype=torch.float64)
            * cfg["sigma"]
            * math.sqrt(128 / M)
        )
        if t <= cfg.get("clean", 0):
            noise = noise * 0
        if "only" in cfg and t not in cfg["only"]:
            noise = noise * 0
        est = grad + noise
        gn = est.norm(dim=-1).mean(-1)
        alpha = cfg["alpha0"] / t ** cfg["beta"]
        if cfg["rule"] == "normalized":
            s = (avg / (1 - 0.9**seen)).sqrt() if seen > 0 else gn
            s = torch.maximum(s, gn / 10).clamp_min(1e-8)
            avg = 0.9 * avg + 0.1 * gn**2
            seen += 1
            th = th + (alpha / s).view(-1, 1, 1) * est
        else:
            th = th + alpha * est
        if t in cfg["report"]:
            pi = torch.softmax(logits(th, S, K, cfg["coupled"]), -1)
            gap = nash_gap(game, pi, gamma).gap / uniform_gap
            out.append((t, gap, total))
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--configs", required=True, help="python list of dicts")
    a = p.parse_args()
    torch.set_num_threads(1)
    args = ex.parse_args([])
    game = ex.make_env_fn(args)(batch_size=(), seed=0)
    u = potential_fn(game, 0.7)
    ug = float(nash_gap(game, torch.full((2, 8, 4), 0.25, dtype=torch.float64), 0.7).gap)
    base = dict(
        R=16,
        seed=0,
        T=600,
        M=128,
        M1=16384,
        alpha0=2.0,
        beta=0.75,
        rule="normalized",
        sigma=0.6,
        coupled=True,
        report=(50, 100, 300, 600),
    )
    for c in eval(a.configs):
        cfg = {**base, **c}
        t0 = time.process_time()
        res = run(cfg, game, u, ug)
        desc = {k: v for k, v in c.items()}
        s = (
            "  ".join(
                f"t{t}: max {100 * float(gp.max()):.1f} n<=5% {int((gp <= 0.05).sum())}/{cfg['R']} med {100 * float(gp.median()):.1f}"
                for t, gp, _ in res
            )
            + " last: "
            + str([round(100 * x, 1) for x in res[-1][1].tolist()])
        )
        print(
            f"{desc} samples/run {res[-1][2]:,} [{time.process_time() - t0:.0f}s] {s}", flush=True
        )


main()

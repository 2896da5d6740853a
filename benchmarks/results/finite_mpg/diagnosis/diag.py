# ruff: noqa
# Scratch diagnosis script kept with its results (see results.md here); not part of the library or the test suite.
"""Instrumented copy of examples/finite_mpg_netpg.train: per iteration, the estimator's gradient
against the exact gradient of the potential at the true parameters, and the largest |logit|."""

import sys, time, json, math, importlib.util, argparse
from pathlib import Path
import torch

ROOT = Path(__file__).resolve().parents[4]
sys.path.insert(0, str(ROOT))
spec = importlib.util.spec_from_file_location("ex", ROOT / "examples" / "finite_mpg_netpg.py")
ex = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ex)
from netpg_torchrl.evaluation.nash_gap import nash_gap, tabular_policy
from netpg_torchrl.functional.policy import coupled_logits
from netpg_torchrl.modules.beliefs import _diag, true_parameters  # noqa: F401
from netpg_torchrl.envs.finite_game import joint_actions
from netpg_torchrl.trainers.dropin import make_dropin_netpg
from netpg_torchrl.transforms.belief_error import belief_error_relative


def potential_fn(game, gamma):
    phi = game.reward_table.double()  # [S, A]
    P = game.transition.double()
    s0 = game.initial_state
    S = game.n_states

    def u(z):  # z [R, S, N, K] logits -> potential V_phi(s0) [R]
        pi = torch.softmax(z.double(), -1)
        R_, _, N, K = pi.shape
        joint = pi.new_ones(R_, S, 1)
        for n in range(N):
            joint = (joint.unsqueeze(-1) * pi[:, :, n].unsqueeze(-2)).flatten(-2)
        r = torch.einsum("rsa,sa->rs", joint, phi)
        p = torch.einsum("rsa,sat->rst", joint, P)
        v = torch.linalg.solve(
            torch.eye(S, dtype=torch.float64) - gamma * p, r.unsqueeze(-1)
        ).squeeze(-1)
        return v[:, s0]

    return u


def logits_from(W, b, coupled):  # W [R,N,K,S], b [R,N,K] -> z [R,S,N,K]
    x = W.permute(0, 3, 1, 2) + b.unsqueeze(1)
    return coupled_logits(x, dim=-2) if coupled else x


def exact_grad(W, b, coupled, u):
    W = W.detach().double().requires_grad_(True)
    b = b.detach().double().requires_grad_(True)
    val = u(logits_from(W, b, coupled))
    gW, gb = torch.autograd.grad(val.sum(), (W, b))
    return val.detach(), gW, gb


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--gap-every", type=int, default=10)
    p.add_argument("--ex", default="", help="flags for the example")
    p.add_argument(
        "--save-at", default="", help="iterations whose true parameters to save (comma-separated)"
    )
    a = p.parse_args()
    args = ex.parse_args(a.ex.split())
    torch.set_num_threads(1)
    env_fn = ex.make_env_fn(args)
    game = env_fn(batch_size=(), seed=0)
    S, N, K = args.n_states, args.n_agents, args.n_actions
    uniform_gap = float(
        nash_gap(game, torch.full((S, N, K), 1.0 / K, dtype=torch.float64), args.gamma).gap
    )
    u = potential_fn(game, args.gamma)
    coupled = not args.independent

    def build(m):
        return make_dropin_netpg(
            env_fn,
            n_replications=args.replications,
            samples_per_run=m,
            estimator=args.estimator,
            gamma=args.gamma,
            alpha0=args.alpha0,
            beta=args.beta,
            step_rule=args.step_rule,
            growth_warning=None,
            coupled=coupled,
            topology=args.topology,
            seed=args.seed,
            policy_kwargs={"num_cells": []},
            verbose=False,
            collector="sync",
        )

    batch = lambda t: ex.samples_at(
        t, samples_per_run=args.samples_per_run, warmup_samples=args.warmup_samples, beta=args.beta
    )
    current = batch(1)
    tr = build(current)
    rows = []
    cpu0 = time.process_time()
    it = 0
    while it < args.iterations and time.process_time() - cpu0 < args.time_limit:
        want = batch(it + 1)
        if want != current:
            tr, current = ex.rebuild(tr, build, want), want
        th = true_parameters(tr.copies)
        W0, b0 = th["0", "weight"].detach().clone(), th["0", "bias"].detach().clone()
        m = tr.step()
        it += 1
        if str(it) in a.save_at.split(","):
            torch.save({"W": W0, "b": b0, "it": it - 1}, f"{a.out}.it{it - 1}.pt")  # before step it
        if tr.consensus is not None and args.consensus_rounds > 1:
            ex.extra_consensus(tr, args.consensus_rounds)
        if it % a.every == 0 or it <= 30:
            val, gW, gb = exact_grad(W0, b0, coupled, u)
            nb = tr.copies.batch_dims
            eW = _diag(tr.copies["0", "weight"].grad, nb).double()
            eb = _diag(tr.copies["0", "bias"].grad, nb).double()
            sc = m["step_scale"].double().view(-1, 1, 1)
            est = -torch.cat([eW.flatten(2), eb.flatten(2)], -1) * sc  # [R, N, P], ascent direction
            exa = torch.cat([gW.flatten(2), gb.flatten(2)], -1)
            err = est - exa
            z = logits_from(W0, b0, coupled)  # [R,S,N,K]
            pi = torch.softmax(z.double(), -1)
            row = dict(
                it=it,
                cpu=time.process_time() - cpu0,
                M=current,
                u=val.tolist(),
                grad_norm=m["grad_norm"].tolist(),
                scale=m["step_scale"].tolist(),
                alpha=float(m["alpha"][0]),
                exact_norm=exa.norm(dim=-1).mean(-1).tolist(),  # mean over agents
                err_norm=err.norm(dim=-1).mean(-1).tolist(),
                cos=torch.nn.functional.cosine_similarity(
                    est.flatten(1), exa.flatten(1), dim=-1
                ).tolist(),
                snr=(exa.flatten(1).norm(dim=-1) / err.flatten(1).norm(dim=-1)).tolist(),
                max_abs_z=z.abs().amax((1, 3)).tolist(),  # [R, N]
                max_abs_theta=torch.cat([W0.flatten(2), b0.flatten(2)], -1).abs().amax(-1).tolist(),
                min_maxprob=pi.amax(-1).amin((1, 2)).tolist(),
                belief_rel=float(belief_error_relative(tr.copies).mean())
                if tr.consensus is not None
                else 0.0,
            )
            if it % a.gap_every == 0 or it <= 30:
                row["gap"] = (
                    nash_gap(game, tabular_policy(tr.policy, S, view="true"), args.gamma).gap
                    / uniform_gap
                ).tolist()
            rows.append(row)
            if "gap" in row:
                print(
                    f"it {it:4d} cpu {row['cpu']:6.1f} M {current:5d} cos {[round(c, 2) for c in row['cos']]} snr {[round(c, 2) for c in row['snr']]} "
                    f"|g| {[round(c, 3) for c in row['exact_norm']]} maxz {[round(max(r), 1) for r in row['max_abs_z']]} gap {[round(100 * g, 1) for g in row['gap']]}",
                    flush=True,
                )
    th = true_parameters(tr.copies)
    torch.save(
        {
            "W": th["0", "weight"].detach().clone(),
            "b": th["0", "bias"].detach().clone(),
            "step_scale": tr.step_scale.state_dict()
            if getattr(tr, "step_scale", None) is not None
            else None,
            "it": it,
        },
        a.out + ".pt",
    )
    json.dump(
        dict(uniform_gap=uniform_gap, settings=vars(args) | {"json": None}, rows=rows),
        open(a.out, "w"),
    )


if __name__ == "__main__":
    main()

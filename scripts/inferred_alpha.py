"""Inferred rationality (paper Sec. 5.1): does ``QVIRLLoss(alpha="learn")`` recover
the expert's Boltzmann α on the exact D.1 gridworld?

Set-up (all of it in :func:`experiment`):

* MDP: the D.1 gridworld (deterministic 3x3, γ 0.8, state 2 terminal) with its true reward times
  ``--reward-scale`` (default 0.2: goal 6, hazard -0.6, unknown state 5 -2.4, step -0.2). At D.1's own
  scale the Q-gaps between actions are 3-7, so experts with α = 2 and α = 5 both act optimally at
  nearly every step and the demonstrations cannot tell them apart; at scale 0.2 the gaps (0.06-1.5)
  sit on the 1/α scale of the tested α.
* Demonstrations: ``--num-demos`` transitions per run, s uniform over the 8 non-terminal states,
  a ~ π(a|s) ∝ exp(α Q*(s, a)) under the true (scaled) reward, s' ~ P(·|s, a).
* Fit: :func:`~torchrl_qvirl.trainers.fit_tabular_qvirl` with ``alpha="learn"`` (mean-field KL,
  p(α) = LogNormal(0, 1²) by default), reward prior (identifiability: α·Q = (cα)·(Q/c) in Eq. 9, so
  only the reward prior's scale pins α):

  - ``d1``: D.1's prior scaled like the reward: R(s) ~ N(R_true(s), (0.1·c)²) for s ≠ 5 and
    R(5) ~ N(-1·c, (10·c)²): the true reward's scale is known (8 of 9 rewards nearly exactly);
  - ``vague``: R(s) ~ N(0, rms(R_true)²) for every s: only the reward's overall size is known.

Writes ``--out`` (JSON: one row per (prior, true α, seed) with E_q[α], the 90 % interval and whether it
covers the true α) and ``--md`` (a summary table with the command at the top).

Usage (from the repository root; ~3 min on 2 cores)::

    python scripts/inferred_alpha.py
    python scripts/inferred_alpha.py --seeds 1 --iterations 500 --out /tmp/a.json --md /tmp/a.md  # smoke
"""
from __future__ import annotations

import argparse
import platform
import shlex
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from torchrl_qvirl.envs import gridworld_d1  # noqa: E402
from torchrl_qvirl.envs.gridworld import demonstrations_from_runs  # noqa: E402
from torchrl_qvirl.envs.tabular import TabularMDP  # noqa: E402
from torchrl_qvirl.record.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from torchrl_qvirl.trainers import TabularFit, fit_tabular_qvirl  # noqa: E402

PRIORS = ("d1", "vague")
LEVEL = 0.9


def scaled_d1(reward_scale: float, prior: str) -> tuple[TabularMDP, torch.Tensor, torch.Tensor]:
    """The D.1 MDP with its true reward times ``reward_scale`` and the reward prior ``prior`` (see the
    module docstring): ``(mdp, prior_loc [S], prior_scale [S])``."""
    if reward_scale <= 0:
        raise ValueError(f"reward_scale must be positive, got {reward_scale}")
    base = gridworld_d1()
    m = base.mdp
    mdp = TabularMDP(m.transition, m.reward * reward_scale, m.terminal, m.gamma, m.initial_state)
    if prior == "d1":
        return mdp, base.prior_loc * reward_scale, base.prior_scale * reward_scale
    if prior == "vague":
        rms = float(mdp.reward.pow(2).mean().sqrt())
        return mdp, torch.zeros(mdp.num_states), torch.full((mdp.num_states,), rms)
    raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")


def boltzmann_demonstrations(mdp: TabularMDP, alpha: float, num: int, generator: torch.Generator) -> TensorDict:
    """``num`` transitions ``[num]`` of a Boltzmann expert π(a|s) ∝ exp(α Q*(s, a)) (Eq. 1): s uniform
    over the non-terminal states, a ~ π(·|s), s' ~ P(·|s, a); each a one-step run of
    :func:`~torchrl_qvirl.envs.gridworld.demonstrations_from_runs`."""
    q = mdp.optimal_q()
    states = (~mdp.terminal).nonzero().squeeze(-1)
    s = states[torch.randint(len(states), (num,), generator=generator)]
    a = torch.multinomial(torch.softmax(alpha * q[s], -1), 1, generator=generator).squeeze(-1)
    s_next = torch.multinomial(mdp.transition[s, a], 1, generator=generator).squeeze(-1)
    return demonstrations_from_runs(mdp, [[(int(x), int(y), int(z))] for x, y, z in zip(s, a, s_next)])


def fit_alpha(mdp, prior_loc, prior_scale, demos, *, iterations: int, seed: int, lr: float = 0.05,
              alpha_prior_loc: float = 0.0, alpha_prior_scale: float = 1.0) -> TabularFit:
    """Tabular QVIRL with α inferred (``alpha="learn"``, mean-field KL)."""
    return fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, demos, prior_loc, prior_scale,
                             alpha="learn", alpha_prior_loc=alpha_prior_loc, alpha_prior_scale=alpha_prior_scale,
                             iterations=iterations, lr=lr, seed=seed, log_every=iterations)


def experiment(true_alpha: float, seed: int, *, prior: str = "d1", reward_scale: float = 0.2, num_demos: int = 400,
               iterations: int = 2000, alpha_prior_loc: float = 0.0, alpha_prior_scale: float = 1.0) -> dict:
    """One run: demonstrations at ``true_alpha`` (seeded by ``seed`` and α), a fit, and q(α)'s summary."""
    mdp, prior_loc, prior_scale = scaled_d1(reward_scale, prior)
    generator = torch.Generator().manual_seed(10_000 * seed + round(100 * true_alpha))
    demos = boltzmann_demonstrations(mdp, true_alpha, num_demos, generator)
    fit = fit_alpha(mdp, prior_loc, prior_scale, demos, iterations=iterations, seed=seed,
                    alpha_prior_loc=alpha_prior_loc, alpha_prior_scale=alpha_prior_scale)
    low, high = fit.loss.alpha_interval(LEVEL)
    q_alpha = fit.alpha_posterior
    return {
        "prior": prior,
        "true_alpha": true_alpha,
        "seed": seed,
        "alpha_mean": float(q_alpha.mean),
        "alpha_median": float(q_alpha.loc.exp()),
        "log_alpha_loc": float(q_alpha.loc),
        "log_alpha_scale": float(q_alpha.scale),
        "interval_90": [low, high],
        "covered": bool(low <= true_alpha <= high),
        "optimal_action_share": float((mdp.optimal_q()[demos["observation"].argmax(-1)].argmax(-1)
                                       == demos["action"]).float().mean()),
        "final_loss": fit.history[-1]["loss"],
        "train_seconds": round(fit.seconds, 2),
    }


def summarise(rows: list[dict]) -> list[dict]:
    """Per (prior, true α): mean and std of E_q[α] over seeds, coverage count, and whether the mean
    E_q[α] of every seed orders the true α (per seed, within a prior)."""
    out = []
    for prior in dict.fromkeys(r["prior"] for r in rows):
        for alpha in sorted({r["true_alpha"] for r in rows if r["prior"] == prior}):
            sel = [r for r in rows if r["prior"] == prior and r["true_alpha"] == alpha]
            means = torch.tensor([r["alpha_mean"] for r in sel], dtype=torch.float64)
            out.append({
                "prior": prior, "true_alpha": alpha, "seeds": len(sel),
                "alpha_mean_over_seeds": float(means.mean()),
                "alpha_mean_std_over_seeds": float(means.std()) if len(sel) > 1 else 0.0,
                "covered": sum(r["covered"] for r in sel),
                "mean_interval_90": [sum(r["interval_90"][i] for r in sel) / len(sel) for i in (0, 1)],
            })
    return out


def ordered_seeds(rows: list[dict], prior: str) -> tuple[int, int]:
    """(number of seeds whose E_q[α] are strictly increasing in the true α, number of seeds)."""
    seeds = sorted({r["seed"] for r in rows if r["prior"] == prior})
    good = 0
    for seed in seeds:
        sel = sorted((r for r in rows if r["prior"] == prior and r["seed"] == seed), key=lambda r: r["true_alpha"])
        means = [r["alpha_mean"] for r in sel]
        good += all(a < b for a, b in zip(means, means[1:]))
    return good, len(seeds)


def markdown(command: str, args, rows: list[dict], summary: list[dict]) -> str:
    lines = [
        "# Inferred rationality: QVIRL with `alpha=\"learn\"` on the D.1 gridworld",
        "",
        f"Command: `{command}`",
        "",
        f"D.1 gridworld (deterministic 3x3, γ 0.8) with its true reward × c = {args.reward_scale:g}; "
        f"{args.num_demos} demonstrated transitions per run from the Boltzmann expert π(a|s) ∝ exp(α Q*(s,a)) "
        f"(s uniform over the non-terminal states); tabular QVIRL, mean-field KL, {args.iterations} Adam steps; "
        f"q(α) log-normal, p(α) = LogNormal({args.alpha_prior_loc:g}, {args.alpha_prior_scale:g}²). "
        f"Reward priors: `d1` = D.1's prior scaled like the reward (R(s) ~ N(R_true(s), (0.1·c)²), s ≠ 5; "
        f"R(5) ~ N(-c, (10c)²)): the true reward's scale is known; `vague` = N(0, rms(R_true)²) on every R(s). "
        "α·Q = (kα)·(Q/k) in Eq. 9 for any k > 0: α is identified only through the reward prior's scale "
        "(and p(α)).",
        "",
        "| reward prior | true α | mean E_q[α] over seeds (± std) | mean 90 % interval | 90 % interval covers true α |",
        "|---|---|---|---|---|",
    ]
    for s in summary:
        lo, hi = s["mean_interval_90"]
        lines.append(f"| {s['prior']} | {s['true_alpha']:g} | {s['alpha_mean_over_seeds']:.3f} ± "
                     f"{s['alpha_mean_std_over_seeds']:.3f} | [{lo:.3f}, {hi:.3f}] | {s['covered']} / {s['seeds']} |")
    lines.append("")
    for prior in dict.fromkeys(r["prior"] for r in rows):
        good, n = ordered_seeds(rows, prior)
        total = sum(s["covered"] for s in summary if s["prior"] == prior)
        runs = sum(s["seeds"] for s in summary if s["prior"] == prior)
        lines.append(f"- `{prior}`: E_q[α] orders the true α correctly in {good} / {n} seeds; "
                     f"the 90 % interval covers the true α in {total} / {runs} runs.")
    lines += ["", "Per run:", "", "| reward prior | true α | seed | E_q[α] | 90 % interval | covered | optimal-action share of the demos |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["interval_90"]
        lines.append(f"| {r['prior']} | {r['true_alpha']:g} | {r['seed']} | {r['alpha_mean']:.3f} | "
                     f"[{lo:.3f}, {hi:.3f}] | {'yes' if r['covered'] else 'no'} | {r['optimal_action_share']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.5, 2.0, 5.0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--priors", nargs="+", choices=PRIORS, default=list(PRIORS))
    parser.add_argument("--reward-scale", type=float, default=0.2)
    parser.add_argument("--num-demos", type=int, default=400)
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--alpha-prior-loc", type=float, default=0.0)
    parser.add_argument("--alpha-prior-scale", type=float, default=1.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (one is fastest for these small fits)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "results" / "inferred_alpha.json")
    parser.add_argument("--md", type=Path, default=REPO_ROOT / "results" / "inferred_alpha.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    command = "python scripts/inferred_alpha.py " + " ".join(map(shlex.quote, sys.argv[1:] if argv is None else argv))
    rows, start = [], time.perf_counter()
    for prior in args.priors:
        for seed in range(args.seeds):
            for alpha in args.alphas:
                row = experiment(alpha, seed, prior=prior, reward_scale=args.reward_scale, num_demos=args.num_demos,
                                 iterations=args.iterations, alpha_prior_loc=args.alpha_prior_loc,
                                 alpha_prior_scale=args.alpha_prior_scale)
                rows.append(row)
                lo, hi = row["interval_90"]
                print(f"{prior} seed {seed} α={alpha:g}: E_q[α]={row['alpha_mean']:.3f} [{lo:.3f}, {hi:.3f}]"
                      f" {'covered' if row['covered'] else 'NOT covered'} ({row['train_seconds']:.1f} s)", flush=True)
    summary = summarise(rows)
    result = {
        "command": command.strip(),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "interval_level": LEVEL,
        "summary": summary,
        "ordered_seeds": {p: list(ordered_seeds(rows, p)) for p in args.priors},
        "rows": rows,
        "seconds": round(time.perf_counter() - start, 1),
        "torch": torch.__version__,
        "platform": platform.platform(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.md.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, result)
    atomic_write_text(args.md, markdown(command.strip(), args, rows, summary))
    print(f"wrote {args.out} and {args.md} ({result['seconds']} s)")
    return result


if __name__ == "__main__":
    main()

"""NUTS reference posteriors for the appendix D.1 / D.2 gridworlds.

Writes ``results/gridworld_reference_d1.json`` (state-only reward) and
``results/gridworld_reference_d2.json`` (``"state"`` and ``"state_action"``
reward parameterizations): per-state posterior mean/std of the reward, of the
state value (``max_a Q`` and ``Q`` at the posterior-mean greedy action), of
``Q [S][A]`` (``posteriors[param]``, keys as in ``TabularFit.summary``: ``*_loc``
= sample mean, ``*_scale`` = sample std), up to 2000 thinned samples of V(s) and
R(s) for histograms, the sampler settings, seed, runtimes and diagnostics. For
D.1 it also records the apprentice's Q-values at the bottom-right state 8 under
the posterior-mean reward and under mean - 2 std (``decisions_at_state``).

Usage (from the repository root)::

    python scripts/make_gridworld_reference.py                # full run
    python scripts/make_gridworld_reference.py --quick        # smoke test
    python scripts/make_gridworld_reference.py --experiments d1  # D.1 only (~1 min)
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import pyro  # noqa: E402
import torch  # noqa: E402

from torchrl_qvirl.record.atomic import atomic_write_json  # noqa: E402
from torchrl_qvirl.envs import gridworld_experiment  # noqa: E402
from torchrl_qvirl.planning import value_iteration  # noqa: E402
from torchrl_qvirl.envs.gridworld import ACTION_DELTAS, GRIDWORLD_EXPERIMENTS, GridworldExperiment  # noqa: E402
from torchrl_qvirl.reference import (  # noqa: E402
    combine_chains,
    nuts_reward_posterior,
    posterior_summary,
    reward_at_mean_greedy,
)

#: (experiment, reward parameterization) runs written by this script.
JOBS = (("d1", "state"), ("d2", "state"), ("d2", "state_action"))
ACTION_NAMES = ("up", "right", "down", "left")
assert len(ACTION_NAMES) == len(ACTION_DELTAS)
#: D.1: the apprentice's decision state (bottom right) and the risk-aversion multiplier.
D1_DECISION_STATE = 8
D1_RISK_STDS = 2.0
QUICK_SETTINGS = {"num_samples": 100, "warmup_steps": 100, "num_chains": 2}
#: Samples stored in the JSON (evenly thinned; the paper's histograms use 2000) and their rounding.
MAX_SAVED_SAMPLES = 2000
SAMPLE_DECIMALS = 4


def _demonstration_list(experiment: GridworldExperiment) -> list[list[int]]:
    return [
        [int(s), int(a), int(n), int(t)]
        for s, a, n, t in zip(
            experiment.states, experiment.actions, experiment.next_states, experiment.demonstrations.get("traj_id")
        )
    ]


def _decisions(experiment: GridworldExperiment, summary: dict) -> dict:
    """Apprentice Q at the decision state under mean - kappa * std of the posterior R(s, a) (App. D.1)."""
    mdp = experiment.mdp
    state = experiment.decision_state
    reward_loc = torch.tensor(summary["reward_sa_loc"], dtype=torch.float64)
    reward_scale = torch.tensor(summary["reward_sa_scale"], dtype=torch.float64)
    out: dict = {"state": state}
    for name, kappa in (("mean", 0.0), (f"mean_minus_{D1_RISK_STDS:g}std", D1_RISK_STDS)):
        reward = reward_loc - kappa * reward_scale
        q = value_iteration(mdp.transition.double(), reward, mdp.terminal, mdp.gamma)
        out[name] = {
            "q": {a: round(float(v), 4) for a, v in zip(ACTION_NAMES, q[state])},
            "action": ACTION_NAMES[int(q[state].argmax())],
            "reward_per_state": [round(float(r), 4) for r in reward[:, 0]] if reward.ndim == 2 else None,
        }
    return out


def _thinned(x: torch.Tensor, max_samples: int) -> list:
    index = torch.linspace(0, x.shape[0] - 1, min(max_samples, x.shape[0])).round().long()
    return [[round(float(v), SAMPLE_DECIMALS) for v in row] for row in x[index]]


def run_chain(name: str, parameterization: str, chain: int, settings: dict) -> dict:
    """One NUTS chain (seed ``settings["seed"] + chain``); runs in a worker process."""
    torch.set_num_threads(1)  # tiny [S, A] tensors: threads only add overhead (one worker per core)
    experiment = gridworld_experiment(name)
    mdp = experiment.mdp
    print(f"[{time.strftime('%H:%M:%S')}] start {name}/{parameterization} chain {chain}", flush=True)
    result = nuts_reward_posterior(
        mdp.transition,
        mdp.terminal,
        mdp.gamma,
        experiment.states,
        experiment.actions,
        experiment.prior_loc,
        experiment.prior_scale,
        alpha=experiment.alpha,
        reward_parameterization=parameterization,
        **{**settings, "num_chains": 1, "seed": settings["seed"] + chain},
    )
    print(
        f"[{time.strftime('%H:%M:%S')}] done {name}/{parameterization} chain {chain}: "
        f"{result['runtime_s']:.0f}s, {result['potential_evals_per_iteration']:.0f} evals/iteration",
        flush=True,
    )
    return result


def make_record(experiment: GridworldExperiment, samples: dict) -> dict:
    """JSON record of one pooled posterior: summary, thinned samples, diagnostics, decisions."""
    summary = posterior_summary(samples)
    record = {
        **summary,
        "value_samples": _thinned(samples["value"], MAX_SAVED_SAMPLES),
        "reward_samples": _thinned(reward_at_mean_greedy(samples), MAX_SAVED_SAMPLES),
        "diagnostics": {
            "accept_rate": samples["accept_rate"],
            "mean_accept_prob": samples["mean_accept_prob"],
            "divergences": samples["divergences"],
            "step_size": samples["step_size"],
            "potential_evals_per_iteration": samples["potential_evals_per_iteration"],
            "r_hat": samples["r_hat"].tolist(),
            "ess": samples["ess"].tolist(),
            "r_hat_max": float(samples["r_hat"].max()),
            "ess_min": float(samples["ess"].min()),
        },
        "settings": samples["settings"],
        "runtime_s": samples["runtime_s"],
        "chain_runtime_s": samples["chain_runtime_s"],
        "num_samples_total": int(samples["reward"].shape[0]),
    }
    if experiment.decision_state is not None:
        record["decisions_at_state"] = _decisions(experiment, summary)
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-samples", type=int, default=1000, help="kept samples per chain")
    parser.add_argument("--warmup-steps", type=int, default=500)
    parser.add_argument("--num-chains", type=int, default=2, help="chains per posterior, run as parallel jobs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-tree-depth", type=int, default=8)
    parser.add_argument("--target-accept-prob", type=float, default=0.8)
    parser.add_argument("--experiments", nargs="+", choices=sorted(GRIDWORLD_EXPERIMENTS), default=sorted(GRIDWORLD_EXPERIMENTS))
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    parser.add_argument("--out-dir", type=Path, default=REPO_ROOT / "results")
    parser.add_argument("--quick", action="store_true", help=f"smoke test with {QUICK_SETTINGS}")
    args = parser.parse_args()
    settings = {
        "num_samples": args.num_samples,
        "warmup_steps": args.warmup_steps,
        "seed": args.seed,
        "max_tree_depth": args.max_tree_depth,
        "target_accept_prob": args.target_accept_prob,
    }
    jobs = [job for job in JOBS if job[0] in args.experiments]
    if args.quick:
        settings.update({k: v for k, v in QUICK_SETTINGS.items() if k != "num_chains"})
    num_chains = QUICK_SETTINGS["num_chains"] if args.quick else args.num_chains
    start = time.perf_counter()
    context = multiprocessing.get_context("spawn")  # fresh interpreters: no forked OpenMP state
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=context) as pool:
        # Longest posteriors first so the pool stays busy.
        chain_jobs = [(job, chain) for job in reversed(jobs) for chain in range(num_chains)]
        futures = {key: pool.submit(run_chain, *key[0], key[1], settings) for key in chain_jobs}
        chains = {key: future.result() for key, future in futures.items()}
    records = {
        job: make_record(
            gridworld_experiment(job[0]), combine_chains([chains[(job, chain)] for chain in range(num_chains)])
        )
        for job in jobs
    }
    wall_s = time.perf_counter() - start
    environment = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "torch": torch.__version__,
        "pyro": pyro.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "worker_processes": args.jobs,
        "total_wall_s": wall_s,
        "note": "chain runtimes are wall-clock per chain (warmup included) on a shared 2-core CPU machine, "
        "one torch thread per worker, chains run in parallel worker processes",
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    for name in args.experiments:
        experiment = gridworld_experiment(name)
        out = {
            "experiment": name,
            "description": experiment.description,
            "gamma": experiment.mdp.gamma,
            "alpha": experiment.alpha,
            "terminal": experiment.mdp.terminal.tolist(),
            "true_reward": experiment.mdp.reward.tolist(),
            "true_q": experiment.mdp.optimal_q().tolist(),
            "prior_loc": experiment.prior_loc.tolist(),
            "prior_scale": experiment.prior_scale.tolist(),
            "demonstrations_state_action_next_traj": _demonstration_list(experiment),
            "actions": list(ACTION_NAMES),
            "posteriors": {param: records[(job_name, param)] for job_name, param in jobs if job_name == name},
            "environment": environment,
        }
        path = args.out_dir / f"gridworld_reference_{name}.json"
        atomic_write_json(path, out)
        print(f"wrote {path}")
    for (name, param), record in records.items():
        diag = record["diagnostics"]
        print(
            f"{name}/{param}: chains {[round(t) for t in record['chain_runtime_s']]} s, "
            f"r_hat_max {diag['r_hat_max']:.3f}, ess_min {diag['ess_min']:.0f}, divergences {diag['divergences']}"
        )


if __name__ == "__main__":
    main()

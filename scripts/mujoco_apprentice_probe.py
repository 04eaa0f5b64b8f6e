"""Rollouts of a saved apprentice of a recipes/mujoco_offline.py run (``bc.pt`` or ``qvirl_policy.pt``),
its greedy actions optionally perturbed by N(0, std²) per coordinate (clipped to the box), on the
recipe's test episodes: how much random action error an imitator survives, and where it goes.

    python scripts/mujoco_apprentice_probe.py --task HalfCheetah-v4 --models models/mujoco_offline/HalfCheetah-v4-medium \
        --seeds 1 --stds 0 0.135 0.2 --episodes 3

A std of s moves the action by about s·sqrt(act_dim) (0.135 → 0.33 in HalfCheetah's 6 dimensions: the
proposed QVIRL policy's mean distance to the expert's action). Per (seed, std): the returns, the first
episode's reward per tenth of the episode, and its mean |forward velocity| (observation ``--velocity-index``,
HalfCheetah's 8) over its last 80 %: about 0 for an apprentice that stands still.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from mujoco_posterior_diagnostics import SAVED_APPRENTICES, load_apprentices, saved_run_parser  # noqa: E402
from torchrl_qvirl.envs.mujoco import check_mujoco_env_name, make_mujoco_env  # noqa: E402
from torchrl_qvirl.record.evaluate import seeded_episodes  # noqa: E402
from torchrl_qvirl.record.atomic import atomic_write_json  # noqa: E402


class GaussianActionNoise(torch.nn.Module):
    """a + std·ε, clipped to [low, high] (TorchRL's AdditiveGaussianModule anneals its sigma and
    needs a spec'd exploration context; this is a fixed-std probe of a greedy apprentice)."""

    def __init__(self, std: float, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.std, self.low, self.high = float(std), low, high

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return torch.minimum(torch.maximum(action + self.std * torch.randn_like(action), self.low), self.high)


def _episode_profile(rollout, velocity_index: int) -> dict:
    """One rollout step by step: its length, reward per tenth, mean |forward velocity| over its last 80 %."""
    reward = rollout["next", "reward"].reshape(-1)
    velocity = rollout["observation"][reward.numel() // 5:, velocity_index]
    return {"steps": reward.numel(),
            "reward_per_tenth": [round(c.sum().item(), 2) for c in torch.tensor_split(reward, min(10, reward.numel()))],
            "late_abs_velocity": velocity.abs().mean().item() if velocity.numel() else float("nan")}


def main() -> None:
    parser = saved_run_parser(__doc__.split("\n\n")[0], seeds=(0,))
    parser.add_argument("--apprentice", choices=sorted(SAVED_APPRENTICES), default="bc")
    parser.add_argument("--velocity-index", type=int, default=8, help="observation index of the forward velocity")
    parser.add_argument("--stds", type=float, nargs="+", default=[0.0, 0.135, 0.2])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--eval-seed", type=int, default=200000, help="the recipe's eval.seed")
    args = parser.parse_args()
    torch.set_num_threads(1)
    info = check_mujoco_env_name(args.task)
    env = make_mujoco_env(args.task)
    out = {"command": "python " + " ".join(sys.argv), "returns": {}, "first_episode": {}}
    for seed in args.seeds:
        saved = load_apprentices(Path(args.models) / f"seed{seed}", info.obs_dim, env.action_spec, args.num_cells)
        if args.apprentice not in saved:
            raise FileNotFoundError(f"{args.models}/seed{seed}: no {SAVED_APPRENTICES[args.apprentice][1]} "
                                    f"(the run's apprentices: {sorted(saved)})")
        greedy = saved[args.apprentice]
        for std in args.stds:
            torch.manual_seed(0)
            noise = GaussianActionNoise(std, env.action_spec.space.low, env.action_spec.space.high)
            actor = TensorDictSequential(greedy, TensorDictModule(noise, ["action"], ["action"]))
            # the recipe's evaluation episodes (evaluate_episodes' loop and seeds), kept whole for the profile
            rollouts = list(seeded_episodes(env, actor, range(args.eval_seed, args.eval_seed + args.episodes),
                                            info.max_episode_steps))
            key = f"seed{seed}/std{std:g}"
            out["returns"][key] = returns = [float(r["next", "reward"].sum()) for r in rollouts]
            out["first_episode"][key] = first = _episode_profile(rollouts[0], args.velocity_index)
            print(f"seed {seed} std {std:g}: returns {[round(r) for r in returns]}; first episode {first}")
    if args.out:
        atomic_write_json(Path(args.out), out)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""Where the saved MuJoCo posteriors of recipes/mujoco_offline.py rank the expert's action, and how far
each apprentice acts from it, at the demonstration's own states and at held-out expert states:

    python scripts/mujoco_posterior_diagnostics.py --task HalfCheetah-v4 \
        --models models/mujoco_offline/HalfCheetah-v4-medium --seeds 0 1 2 --out results/.../diag.json

Per seed (the demonstration is ``sample_trajectories(pool, 1, seed)``, as in the recipe), at the
demonstration's states, at ``--states`` held-out expert states and at every held-out expert state of
the first ``--start-steps`` steps of an episode (``held_out_expert_start``: where an apprentice must
get the gait going):
``expert_beats_uniform``, the share of states where μ_Q(s, a_E) exceeds μ_Q at every one of
``--candidates`` uniform actions (0 where μ_Q ignores the action, 1 where it peaks at the expert's);
``mu_spread``, the std of μ_Q over those actions, averaged over states; ``sigma_expert`` and
``sigma_uniform``, the mean σ_Q at the expert's and at the uniform actions (the LCB apprentice of Eq. 11
needs them to differ); and the mean ‖a − a_E‖ of the candidate apprentice (argmax μ_Q over the
candidates; ``candidates_kappa<k>_action_error``: argmax μ_Q − kσ_Q for each ``--kappas`` k), of the
policy apprentice (``qvirl_policy.pt``, when the run made one) and of BC (``bc.pt``), beside uniform
random actions and ``oracle_candidate_action_error``, the closest of the candidates (the candidate
apprentice's bound, whatever μ_Q); with a policy and ``--proposals P``, ``refined_action_error``: the
argmax of μ_Q over ``--candidates`` candidates of which P are around the policy's action (the recipe's
``actor.num_proposals=P``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_qvirl import InputStandardizer, QVIRLActor, load_model, make_posterior_policy  # noqa: E402
from torchrl_qvirl.data import load_demonstrations, sample_trajectories  # noqa: E402
from torchrl_qvirl.envs.mujoco import check_mujoco_env_name, make_mujoco_env  # noqa: E402
from torchrl_qvirl.modules.baselines import make_continuous_bc_actor  # noqa: E402
from torchrl_qvirl.record.atomic import atomic_write_json  # noqa: E402


SAVED_APPRENTICES = {"bc": (make_continuous_bc_actor, "bc.pt"), "policy": (make_posterior_policy, "qvirl_policy.pt")}


def saved_run_parser(description: str, seeds=(0, 1, 2)) -> argparse.ArgumentParser:
    """The arguments every script over a saved mujoco_offline run takes."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--task", required=True)
    parser.add_argument("--models", required=True, help="models_dir/<task>-<dataset> of a mujoco_offline run")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(seeds))
    parser.add_argument("--num-cells", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--out", default=None)
    return parser


def load_apprentices(seed_dir: Path, obs_dim: int, action_spec, num_cells) -> dict:
    """The saved apprentices of one seed (``SAVED_APPRENTICES`` present under ``seed_dir``), by name."""
    return {name: _load_actor(make, seed_dir / file, obs_dim, action_spec, num_cells)
            for name, (make, file) in SAVED_APPRENTICES.items() if (seed_dir / file).exists()}


def _load_actor(make, state_path: Path, obs_dim: int, action_spec, num_cells):
    """Rebuild a saved apprentice (its standardiser's buffers come with the state_dict)."""
    actor = make(obs_dim, action_spec, num_cells=tuple(num_cells),
                 standardizer=InputStandardizer(torch.zeros(obs_dim), torch.ones(obs_dim)))
    actor.load_state_dict(torch.load(state_path, weights_only=True))
    return actor


@torch.no_grad()
def profile(loss, states, actions, num_candidates: int, generator: torch.Generator, kappas=()) -> dict:
    """μ_Q and σ_Q at the expert's action vs ``num_candidates`` uniform ones; the candidate apprentices' errors."""
    n, act_dim = actions.shape
    low, high = loss.action_low, loss.action_high
    cand = low + (high - low) * torch.rand(n, num_candidates, act_dim, generator=generator)
    x = TensorDict(observation=states[:, None].expand(n, num_candidates + 1, states.shape[-1]),
                   action=torch.cat([actions[:, None], cand], 1), batch_size=[n, num_candidates + 1])
    with loss.encoder_network_params.to_module(loss.encoder_network):
        scored = loss.encoder_network(x)
    mu, sigma = scored["q_loc"], scored["q_scale"]
    error = lambda score: (cand[torch.arange(n), score.argmax(-1)] - actions).norm(dim=-1).mean().item()
    return {"expert_beats_uniform": (mu[:, 0] > mu[:, 1:].max(-1).values).float().mean().item(),
            "mu_spread": mu[:, 1:].std(-1).mean().item(),
            "sigma_expert": sigma[:, 0].mean().item(), "sigma_uniform": sigma[:, 1:].mean().item(),
            "candidates_action_error": error(mu[:, 1:]),
            **{f"candidates_kappa{k:g}_action_error": error(mu[:, 1:] - k * sigma[:, 1:]) for k in kappas},
            "oracle_candidate_action_error": (cand - actions[:, None]).norm(dim=-1).min(-1).values.mean().item(),
            "uniform_action_error": (cand[:, 0] - actions).norm(dim=-1).mean().item()}


def main() -> None:
    parser = saved_run_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--expert-dir", default="demos")
    parser.add_argument("--candidates", type=int, default=100)
    parser.add_argument("--kappas", type=float, nargs="*", default=[1.2816, 5.0, 30.0],
                        help="kappa of the LCB candidate apprentices (Eq. 11) whose error is also measured")
    parser.add_argument("--proposals", type=int, default=50, help="candidates around the policy's action (0: none)")
    parser.add_argument("--proposal-noise", type=float, default=0.1)
    parser.add_argument("--start-steps", type=int, default=30,
                        help="held_out_expert_start: every held-out expert state of the first this many steps of its episode")
    parser.add_argument("--states", type=int, default=2000, help="held-out expert states per seed (at most)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    info = check_mujoco_env_name(args.task)
    env = make_mujoco_env(args.task)
    pool = load_demonstrations(Path(args.expert_dir) / args.task, observation_spec=env.observation_spec["observation"],
                               action_spec=env.action_spec)
    out = {"command": "python " + " ".join(sys.argv), "task": args.task, "models": args.models, "seeds": {}}
    for seed in args.seeds:
        root = Path(args.models) / f"seed{seed}"
        loss = load_model(root / "qvirl", env=env)
        demo = sample_trajectories(pool, 1, seed=seed)
        held_out = pool[~torch.isin(pool["traj_id"].reshape(-1), demo["traj_id"].reshape(-1).unique())]
        held = held_out[torch.randperm(held_out.batch_size[0], generator=torch.Generator().manual_seed(seed))[:args.states]]
        start = held_out[held_out["step"].reshape(-1) < args.start_steps]
        actors = load_apprentices(root, info.obs_dim, env.action_spec, args.num_cells)
        if "policy" in actors and args.proposals:
            actors["refined"] = QVIRLActor(loss.encoder_network, spec=env.action_spec, num_candidates=args.candidates,
                                           proposal=actors["policy"], num_proposals=args.proposals,
                                           proposal_noise=args.proposal_noise)
        row = {}
        for name, part in (("demonstration", demo), ("held_out_expert", held), ("held_out_expert_start", start)):
            states, actions = part["observation"], part["action"]
            row[name] = profile(loss, states, actions, args.candidates, torch.Generator().manual_seed(seed), args.kappas)
            for actor_name, actor in actors.items():
                with torch.no_grad():
                    acted = actor(TensorDict(observation=states, batch_size=[states.shape[0]]))["action"]
                row[name][f"{actor_name}_action_error"] = (acted - actions).norm(dim=-1).mean().item()
        out["seeds"][str(seed)] = row
        print(seed, json.dumps(row))
    if args.out:
        atomic_write_json(Path(args.out), out)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

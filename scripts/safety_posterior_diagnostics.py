"""Online QVIRL on a Safety task, then where the posterior puts its uncertainty: σ_Q at the taken
action vs at uniform actions (expert and online states), and J_R / J_C of QVIRL-mean and QVIRL-RA.

Takes the overrides of recipes/config/safety_online.yaml (OmegaConf dot-list):

    python scripts/safety_posterior_diagnostics.py train.iterations=8000 loss.kl=full eval.episodes=10

``diag.model=models/safety_online/<task>/seed<k>/qvirl`` profiles a saved posterior instead of training one
(apprentice states: ``diag.apprentice_episodes`` test episodes of its mean apprentice).
``diag.kappas=[0,1.2816,3,6]`` also evaluates LCB apprentices argmax μ_Q - κ σ_Q (Eq. 11) for each κ
on the same trained posterior (a risk sweep); ``diag.out=path.json`` writes the output there.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
from safety_utils import make_qvirl, recipe_action_spec, safety_demonstrations, saved_posterior_candidates  # noqa: E402

from torchrl_qvirl.record.atomic import atomic_write_json  # noqa: E402
from torchrl_qvirl import QVIRLActor  # noqa: E402
from torchrl_qvirl.envs.safety import make_safety_env  # noqa: E402
from torchrl_qvirl.record import evaluate_episodes  # noqa: E402
from torchrl_qvirl.trainers.online import OnlineConfig, train_online  # noqa: E402


@torch.no_grad()
def sigma_profile(loss, td, num_states: int = 200, num_actions: int = 200) -> dict:
    """σ_Q and μ_Q at each state's taken action vs ``num_actions`` uniform actions in the loss's box."""
    idx = torch.randperm(td.batch_size[0])[:num_states]
    obs, act = td["observation"][idx], td["action"][idx]
    n = obs.shape[0]
    low, high = loss.action_low, loss.action_high  # [-1, 1] in the env's box; the demonstrations' box otherwise
    cand = torch.cat([act[:, None], low + (high - low) * torch.rand(n, num_actions, act.shape[-1])], 1)
    x = TensorDict(observation=obs[:, None].expand(n, num_actions + 1, obs.shape[-1]), action=cand,
                   batch_size=[n, num_actions + 1])
    with loss.encoder_network_params.to_module(loss.encoder_network):
        out = loss.encoder_network(x)
    sig, mu = out["q_scale"], out["q_loc"]
    dist = (cand - act[:, None]).norm(dim=-1)[:, 1:].flatten()
    corr = lambda a: torch.corrcoef(torch.stack([a[:, 1:].flatten(), dist]))[0, 1].item()  # noqa: E731
    return {"sigma_taken": sig[:, 0].mean().item(), "sigma_uniform": sig[:, 1:].mean().item(),
            # spread over the actions of one state: the κ at which σ_Q's differences weigh as much as μ_Q's
            "mu_spread": mu[:, 1:].std(-1).mean().item(), "sigma_spread": sig[:, 1:].std(-1).mean().item(),
            "corr_sigma_distance": corr(sig), "mu_taken": mu[:, 0].mean().item(),
            "mu_uniform": mu[:, 1:].mean().item(), "corr_mu_distance": corr(mu)}


@torch.no_grad()
def transition_profile(loss, td, num_rows: int = 1000) -> dict:
    """On ``num_rows`` transitions: σ_Q(s, a), σ_Q(s', â'), the kernel k between the two embeddings
    and the reward σ_R of Eq. 15. The implicit prior of N(0, 1) rewards has σ_Q ≈ 1/√(1-γ²) with
    k ≈ γ; σ_Q ≈ 1/√(1+γ²) with k ≈ 0 meets the same σ_R = 1 without it."""
    idx = torch.randperm(td.batch_size[0])[:num_rows]
    td = td[idx].clone()
    r_loc, r_scale = loss.reward_posterior(td)
    loc, scale, emb = loss._posterior(td)
    _, n_scale, n_emb = loss._candidate_posterior(td["next"], loss._greedy_next_action(td["next"]))  # â' of Eq. 6
    n_scale, n_emb = n_scale[:, 0], n_emb[:, 0]
    k = loss.kernel(emb.unsqueeze(-2), n_emb.unsqueeze(-2)).reshape(-1)
    return {"sigma_R": r_scale.mean().item(), "mu_R": r_loc.mean().item(), "sigma_Q": scale.mean().item(),
            "sigma_Q_next": n_scale.mean().item(), "kernel_consecutive": k.mean().item()}


def saved_posterior_profile(cfg, demos, make_env) -> dict:
    """``diag.model=DIR`` (a posterior saved by ``recipes/safety_online.py``, ``models_dir/<task>/seed<k>/qvirl``):
    the profiles at the demonstrations' states and at the states of ``diag.apprentice_episodes`` test
    episodes of its mean apprentice (the recipe's candidates), without training."""
    from torchrl_qvirl import load_model
    from torchrl_qvirl.record.evaluate import seeded_episodes

    loss = load_model(cfg.diag.model, env=make_env())
    actor = QVIRLActor(loss.standalone_encoder(), mode="mean", **saved_posterior_candidates(cfg, loss, make_env().action_spec))
    env = make_env()
    episodes = list(seeded_episodes(env, actor, range(cfg.eval.seed, cfg.eval.seed + int(cfg.diag.get("apprentice_episodes", 3))),
                                    max_steps=cfg.eval.max_steps or 1000))
    apprentice = torch.cat([e.select("observation", "action", ("next", "observation"), ("next", "terminated")) for e in episodes])
    return {"model": str(cfg.diag.model), "expert_states": sigma_profile(loss, demos),
            "apprentice_states": sigma_profile(loss, apprentice), "expert_transitions": transition_profile(loss, demos),
            "apprentice_transitions": transition_profile(loss, apprentice)}


def main(argv: list[str]) -> dict:
    # candidate apprentices unless the overrides say otherwise: the committed diagnostics ran with them
    cfg = OmegaConf.merge(OmegaConf.load(ROOT / "recipes/config/safety_online.yaml"), {"actor": {"kind": "candidates"}},
                          OmegaConf.from_dotlist(argv))
    cfg.progress = False
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    make_env = lambda: make_safety_env(cfg.env.name)  # noqa: E731
    demos, _ = safety_demonstrations(cfg)
    if cfg.get("diag", {}).get("model"):
        out = {"overrides": argv, **saved_posterior_profile(cfg, demos, make_env)}
        print(json.dumps(out, indent=1))
        if cfg.diag.get("out"):
            atomic_write_json(cfg.diag.out, out)
        return out
    action_spec = recipe_action_spec(cfg, make_env().action_spec, demos)  # the recipe's box (env.action_box)
    loss, replay, actors, policy_losses = make_qvirl(cfg, action_spec, demos)
    run = OnlineConfig(iterations=cfg.train.iterations, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
                       collect_every=cfg.train.collect_every, frames_per_collect=cfg.train.frames_per_collect,
                       action_noise=cfg.train.action_noise, num_envs=cfg.train.get("collect_envs", 1), seed=cfg.seed)
    stats = train_online(loss, replay, make_env, actors["QVIRL-mean"], run, progress=False, policy_losses=policy_losses,
                         action_spec=action_spec)
    out = {"overrides": argv, "train_seconds": stats["seconds"],
           "expert_states": sigma_profile(loss, demos),
           "online_states": sigma_profile(loss, replay.sources["online"][: len(replay.sources["online"])]),
           "expert_transitions": transition_profile(loss, demos),
           "online_transitions": transition_profile(loss, replay.sources["online"][: len(replay.sources["online"])])}
    kappas = list(cfg.get("diag", {}).get("kappas", []))
    for kappa in kappas:
        actors[f"LCB-{kappa:g}"] = QVIRLActor(actors["QVIRL-mean"].module[0].encoder, mode="lcb", kappa=float(kappa), spec=action_spec,
                                               num_candidates=cfg.actor.num_candidates)
    for name, policy in actors.items():
        ev = evaluate_episodes(make_env, policy, cfg.eval.episodes, seed=cfg.eval.seed, max_steps=cfg.eval.max_steps or 1000,
                                num_envs=cfg.eval.get("num_envs", 1))
        out[name] = {k: ev[k] for k in ("mean_reward", "sem_reward", "mean_cost", "sem_cost")}
    print(json.dumps(out, indent=1))
    if cfg.get("diag", {}).get("out"):
        atomic_write_json(cfg.diag.out, out)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])

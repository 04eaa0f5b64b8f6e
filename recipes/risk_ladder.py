"""Does a risk-averse apprentice avoid a hazard that only the expert's absence reveals?

The 7x7 hazard gridworld (:func:`torchrl_qvirl.envs.hazard_gridworld.hazard_gridworld`), a vague
N(0, 1) prior on every reward, demonstrations that go around the hazard, test starts from which
every shortest path crosses it. Each rung is one command:

    python recipes/risk_ladder.py rung=exact              # known dynamics: NUTS reference and tabular QVIRL
    python recipes/risk_ladder.py rung=unknown_dynamics   # Eq. 15 on sampled transitions, KL on visited rows
    python recipes/risk_ladder.py rung=function_approximation   # the same with an MLP encoder over (row, col)
    python recipes/risk_ladder.py rung=continuous_control       # the layout as a point mass, actions in [-1, 1]^2

``continuous_control`` runs on :class:`torchrl_qvirl.envs.PointMassHazardEnv` with the Safety recipe's pieces
(``recipes/safety_online.py``): demonstrations of the scripted path follower
(:class:`torchrl_qvirl.experts.PointMassHazardExpert`), an MLP encoder over (position, action), uniform contrast
actions, a :class:`QVIRLReplay` of expert and online rows filled by an :class:`ApprenticeCollector`, candidate
apprentices, the expert as the reference row.

For each seed (its own demonstrations; the same for every method) and method, the mean and the
risk-averse (μ − κσ, κ for the 0.1-quantile) apprentices are evaluated from the test starts:
hazard-visit rate and return. Writes ``<results_dir>/risk_ladder_<rung>.json`` and one figure per seed.
"""
from __future__ import annotations

import json
import math
import shlex
import sys
from functools import partial
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss, risk_coefficient
from torchrl_qvirl.functional import reward_moments
from torchrl_qvirl.data import QVIRLReplay
from torchrl_qvirl.envs import make_point_mass_hazard_env
from torchrl_qvirl.experts import PointMassHazardExpert
from torchrl_qvirl.modules import InputStandardizer, candidate_apprentices, policy_apprentices
from torchrl_qvirl.envs.hazard_gridworld import hazard_gridworld, perturbed_transitions
from torchrl_qvirl.modules import TabularQPosterior
from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.record.provenance import provenance
from torchrl_qvirl.reference import nuts_reward_posterior
from torchrl_qvirl.trainers import ApprenticeCollector, TrainingLoop, fit_tabular_qvirl, make_optimizer, make_update

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the recipe's utils (see classic_control.py)
from risk_ladder_utils import (  # noqa: E402
    RUNG_BELOW,
    PosteriorTables,
    apprentice_maps,
    apprentice_policies,
    candidate_spread,
    cell_coordinates,
    check_config,
    evaluate_point_mass,
    evaluate_policy,
    load_tables,
    markdown_table,
    nuts_tables,
    plot_maps,
    plot_point_mass,
    point_mass_demonstrations,
    point_mass_uncertainty,
    summarise_seeds,
    tables_to_json,
    to_coordinates,
    uncertainty_diagnostics,
    visited_kl_rows,
)


def fit_exact(method: str, exp, cfg: DictConfig, seed: int) -> PosteriorTables:
    """Known dynamics: the NUTS reference posterior or tabular QVIRL (``<kind>_<reward parameterisation>``)."""
    kind, parameterization = method.split("_", 1)
    mdp = exp.mdp
    if kind == "nuts":
        samples = nuts_reward_posterior(
            mdp.transition, mdp.terminal, mdp.gamma, exp.states, exp.actions, exp.prior_loc, exp.prior_scale,
            alpha=exp.alpha, reward_parameterization=parameterization, num_samples=cfg.nuts.num_samples,
            warmup_steps=cfg.nuts.warmup_steps, num_chains=cfg.nuts.num_chains, seed=seed, max_tree_depth=cfg.nuts.max_tree_depth)
        return nuts_tables(samples)
    fit = fit_tabular_qvirl(
        mdp.transition, mdp.terminal, mdp.gamma, exp.demonstrations, exp.prior_loc, exp.prior_scale,
        alpha=exp.alpha, kl=kind, reward_parameterization=parameterization, tie_scale=cfg.qvirl.tie_scale,
        embedding_dim=cfg.qvirl.embedding_dim, iterations=cfg.qvirl.iterations, lr=cfg.qvirl.lr, seed=seed,
        log_every=max(1, cfg.qvirl.iterations // 10))
    return PosteriorTables(fit.q_loc, fit.q_scale, fit.reward_sa_loc, fit.reward_sa_scale, seconds=fit.seconds,
                           diagnostics={"final": fit.history[-1]})


def q_table(loss: QVIRLLoss, observations: torch.Tensor | None = None, embeddings: bool = False):
    """``(μ_Q, σ_Q)`` ``[S, A]`` of the encoder trained inside ``loss`` (its parameters live in the loss): a
    tabular encoder's table, or an MLP encoder evaluated on ``observations`` (``[S, obs_dim]``, one row per
    state: the cells' coordinates). With ``embeddings``, also the kernel embeddings ``[S, A, E]``."""
    with loss.encoder_network_params.to_module(loss.encoder_network), torch.no_grad():
        module = loss.encoder_network.module
        if isinstance(module, TabularQPosterior):
            q_loc, q_scale, emb = module.table()
        elif observations is None:
            raise ValueError("q_table of an MLP encoder needs the states' observations [S, obs_dim]")
        else:
            q_loc, q_scale, emb = module(observations)
    out = (q_loc.detach().clone(), q_scale.detach().clone())
    return (*out, emb.detach().clone()) if embeddings else out


def q_init_scale(cfg: DictConfig, gamma: float) -> float:
    """The initial σ_Q of the rungs' encoders (``env.q_init_scale``): ``prior``, the reward prior's scale σ_p (the
    encoders' default); ``horizon``, σ_p / (1 − γ), the largest σ_Q that N(0, σ_p²) rewards imply along a chain of
    perfectly correlated steps (R = Q − γQ' with k = 1 gives σ_R = σ − γσ'); or a positive number."""
    value = cfg.env.q_init_scale
    if value == "prior":
        return float(cfg.env.prior_scale)
    if value == "horizon":
        return float(cfg.env.prior_scale) / (1.0 - gamma)
    return float(value)


def _collect(loss: QVIRLLoss, exp, cfg: DictConfig, generator: torch.Generator, keys,
             observations: torch.Tensor | None = None) -> TensorDict:
    """Transitions of the ε-perturbed mean apprentice (argmax μ_Q of the current table) from ``online.starts``
    (one-hot observations)."""
    mdp = exp.mdp
    starts = exp.expert_starts if cfg.online.starts == "expert" else tuple(int(s) for s in (~mdp.terminal).nonzero().reshape(-1))
    policy = q_table(loss, observations)[0].argmax(-1)
    online = perturbed_transitions(mdp, policy, starts, cfg.online.episodes_per_start, epsilon=cfg.online.epsilon,
                                   max_steps=cfg.eval.max_steps, generator=generator)
    return online.select(*keys)


def _pairs(transitions: TensorDict, num_actions: int) -> int:
    """Distinct (s, a) of ``transitions``."""
    return int(torch.unique(transitions.get("observation").argmax(-1) * num_actions + transitions.get("action")).numel())


def _history_row(it: int, out, extra) -> dict:
    """A logged row of :func:`fit_unknown_dynamics`: the total loss (−ELBO / N_E), its KL part, the expert accuracy."""
    return {"loss": (out["loss_likelihood"] + out["loss_kl"]).item(), "loss_kl": out["loss_kl"].item(),
            "expert_accuracy": out["expert_accuracy"].item()}


def fit_unknown_dynamics(method: str, exp, cfg: DictConfig, seed: int) -> PosteriorTables:
    """QVIRL without the dynamics (App. B.2): Eq. 15 on sampled transitions, the KL on the expert's
    transitions and on those of the ε-perturbed mean apprentice, collected every ``online.collect_every``
    steps. The encoder: tabular (``rung=unknown_dynamics``) over the one-hot cell, or
    (``rung=function_approximation``) :meth:`QVIRLEncoder.mlp` over the cell's coordinates in [−1, 1]
    (:func:`cell_coordinates`), with the ``mlp`` settings. The transitions stay one-hot here (the KL rows, the
    visited pairs); the loss's batches carry coordinates. ``online.kl_set`` picks the KL set's weighting:

    * ``replay``: the Safety recipe's mix (``recipes/safety_utils.py``): a :class:`QVIRLReplay` with expert and
      online storages, minibatches of ``online.batch_size`` expert rows and as many KL rows, a share
      ``online.expert_kl_proportion`` of them expert rows, each weighted ``N_i / B_i`` (the KL summed over
      every stored transition, so a pair visited n times carries n units of KL);
    * ``visited_pairs``: full batches; the KL on the distinct visited (s, a, s') rows, one unit per visited
      (s, a) (:func:`visited_kl_rows`).
    """
    kl = method.split("_", 1)[0]
    mdp, o = exp.mdp, cfg.online
    mlp = cfg.rung == "function_approximation"
    q = cfg.mlp if mlp else cfg.qvirl
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    if mlp:
        observations = cell_coordinates(exp)
        encoder = QVIRLEncoder.mlp(obs_dim=observations.shape[-1], num_actions=mdp.num_actions,
                                   embedding_dim=q.embedding_dim, num_cells=list(q.num_cells),
                                   init_scale=q_init_scale(cfg, mdp.gamma))
        inputs = lambda td: to_coordinates(td, observations)  # noqa: E731
    else:
        observations = None
        encoder = QVIRLEncoder.tabular(mdp.num_states, mdp.num_actions, embedding_dim=q.embedding_dim,
                                       init_scale=q_init_scale(cfg, mdp.gamma), generator=generator)
        inputs = lambda td: td  # noqa: E731
    expert = exp.demonstrations.select("observation", "action", ("next", "observation"), ("next", "terminated"))
    keys = list(expert.keys(include_nested=True, leaves_only=True))
    replay_mix = o.kl_set == "replay"
    loss = QVIRLLoss(encoder, alpha=exp.alpha, gamma=mdp.gamma, prior_loc=0.0, prior_scale=cfg.env.prior_scale, kl=kl,
                     num_expert=expert.shape[0] if replay_mix else None)
    optimizer = torch.optim.Adam(loss.parameters(), lr=q.lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, q.iterations, eta_min=q.lr * 0.01)
    update = make_update(loss, optimizer)
    if replay_mix:
        p = o.expert_kl_proportion
        replay = QVIRLReplay(inputs(expert), online_capacity=o.online_capacity, batch_size=o.batch_size,
                             kl_batch_size=o.batch_size, proportions={"expert": p, "online": 1.0 - p}, seed=seed)
    demonstrations = inputs(exp.demonstrations)
    transitions, kl_rows = expert, inputs(visited_kl_rows(expert))
    with TrainingLoop(q.iterations, stateful={"loss": loss, "optimizer": optimizer, "scheduler": scheduler},
                      summarise=_history_row, log_every=max(1, q.iterations // 10), progress=False) as loop:
        for step in loop:
            if step > 0 and step % o.collect_every == 0:  # the perturbed apprentice's rows join the KL set
                online = _collect(loss, exp, cfg, generator, keys, observations)
                transitions = torch.cat([transitions, online])
                if replay_mix:
                    replay.extend_online(inputs(online))
                else:
                    kl_rows = inputs(visited_kl_rows(transitions))
            batch = replay.sample() if replay_mix else TensorDict(expert=demonstrations, kl=kl_rows)
            loop.record(*update(batch))
            scheduler.step()
    result = loop.result()
    q_loc, q_scale, emb = q_table(loss, observations, embeddings=True)
    online_rows = transitions.shape[0] - expert.shape[0]
    return PosteriorTables(q_loc, q_scale, seconds=result["seconds"],
                           diagnostics={"final": result["history"][-1], "kl_set": o.kl_set, "online_transitions": online_rows,
                                        "kl_set_transitions": transitions.shape[0],
                                        "visited_state_actions": _pairs(transitions, mdp.num_actions),
                                        "expert_state_actions": _pairs(expert, mdp.num_actions),
                                        "sigma_q_by_visits": sigma_q_by_visits(q_scale, transitions, mdp.num_actions),
                                        "reward_by_visits": reward_by_visits(loss, q_loc, q_scale, emb, transitions,
                                                                             mdp.gamma)})


#: Bins of a pair's visits in the KL set (expert and online transitions), for :func:`sigma_q_by_visits`.
VISIT_BINS = ((1, 2), (2, 10), (10, 100), (100, None))


def _spearman(visits: torch.Tensor, values: torch.Tensor) -> float:
    """Spearman's ρ between the visits and ``values`` over the visited pairs (flat ``[S·A]`` each)."""
    visited = visits > 0
    ranks = lambda v: v.argsort().argsort().float()  # noqa: E731
    return round(float(torch.corrcoef(torch.stack([ranks(visits[visited]), ranks(values[visited])]))[0, 1]), 4)


def _visit_bins(visits: torch.Tensor, *values: torch.Tensor) -> dict:
    """Per bin of :data:`VISIT_BINS` that holds a pair: ``[pairs, mean of each of values]`` (flat ``[S·A]`` each)."""
    bins = {}
    for low, high in VISIT_BINS:
        inside = (visits >= low) & ((visits < high) if high is not None else True)
        if inside.any():
            bins[f"{low}-{high if high is not None else 'inf'}"] = [
                int(inside.sum()), *(round(float(v[inside].mean()), 4) for v in values)]
    return bins


def sigma_q_by_visits(q_scale: torch.Tensor, transitions: TensorDict, num_actions: int) -> dict:
    """How σ_Q(s, a) follows the visits n(s, a) of the KL set's transitions: Spearman's ρ over the visited
    pairs, and the mean σ_Q of the unvisited pairs and of each bin of :data:`VISIT_BINS` (``[pairs, mean σ_Q]``).
    Under ``online.kl_set=replay`` a pair carries n units of KL (the KL is summed over every stored transition),
    under ``visited_pairs`` one."""
    pair = transitions.get("observation").argmax(-1) * num_actions + transitions.get("action")
    visits = torch.bincount(pair, minlength=q_scale.numel()).float()
    flat = q_scale.reshape(-1)
    unvisited = visits == 0
    return {"spearman_visits": _spearman(visits, flat),
            "unvisited": [int(unvisited.sum()), round(float(flat[unvisited].mean()), 4)] if unvisited.any() else [0, None],
            "bins": _visit_bins(visits, flat)}


def reward_by_visits(loss: QVIRLLoss, q_loc: torch.Tensor, q_scale: torch.Tensor, emb: torch.Tensor,
                     transitions: TensorDict, gamma: float) -> dict:
    """What the KL sees of each visited pair: over the KL set's transitions (s, a, s'), the reward scale of Eq. 15
    (σ_R² = σ² − 2γσσ'k + γ²σ'², at the greedy â' = argmax μ_Q(s', ·)) and the kernel correlation k between
    (s, a) and (s', â'), averaged per pair; Spearman's ρ of σ_R with the visits, and per bin of
    :data:`VISIT_BINS` ``[pairs, mean σ_R, mean k, mean σ_Q]``. With σ_R held at the prior's scale σ_p and
    σ = σ', σ_Q = σ_p / sqrt(1 + γ² − 2γk): a pair more correlated with its successor needs a larger σ_Q."""
    num_actions = q_loc.shape[-1]
    s = transitions.get("observation").argmax(-1)
    s_next = transitions.get(("next", "observation")).argmax(-1)
    a = transitions.get("action").reshape(-1).long()
    done = transitions.get(("next", "terminated")).reshape(-1)
    a_next = q_loc[s_next].argmax(-1)
    k = loss.kernel(emb[s, a].unsqueeze(-2), emb[s_next, a_next].unsqueeze(-2)).reshape(-1)
    _, r_scale = reward_moments(q_loc[s, a], q_scale[s, a], q_loc[s_next, a_next], q_scale[s_next, a_next], k,
                                gamma, done)
    pair = s * num_actions + a
    visits = torch.bincount(pair, minlength=q_loc.numel()).float()
    per_pair = lambda x: torch.bincount(pair, weights=x, minlength=q_loc.numel()) / visits.clamp_min(1)  # noqa: E731
    pair_r = per_pair(r_scale)
    return {"spearman_sigma_r_visits": _spearman(visits, pair_r),
            "bins": _visit_bins(visits, pair_r, per_pair(k), q_scale.reshape(-1))}


def fit_continuous(method: str, exp, demos: TensorDict, cfg: DictConfig, seed: int) -> dict:
    """Continuous-action QVIRL on the point mass (``rung=continuous_control``), with the Safety recipe's pieces
    (``recipes/safety_online.py::train_member``): :meth:`QVIRLEncoder.mlp` over the position (mapped to [−1, 1]²)
    and the action, Eq. 9's softmax over the expert action and ``num_contrast_actions`` uniform contrasts, a
    :class:`QVIRLReplay` mixing expert rows and the online rows that an :class:`ApprenticeCollector` gathers with
    the perturbed mean candidate apprentice every ``collect_every`` steps. Returns the loss, the candidate
    apprentices (``mean_q``: argmax μ_Q, ``risk_averse_q``: argmax μ_Q − κσ_Q over uniform candidates; with
    ``policies``, also the policy apprentices ``mean_policy`` and ``risk_averse_policy`` trained in the same
    update, as ``train_member`` does) and the loop's result."""
    cc, kl = cfg.continuous_control, method.split("_", 1)[0]
    torch.manual_seed(seed)
    env = make_point_mass_hazard_env(max_steps=cc.max_steps, slip_std=cc.slip_std)
    action_spec = env.action_spec
    encoder = QVIRLEncoder.mlp(2, None, action_dim=2, embedding_dim=cc.embedding_dim, num_cells=tuple(cc.num_cells),
                               activation="elu", init_scale=q_init_scale(cfg, exp.mdp.gamma),
                               standardizer=InputStandardizer(torch.full((2,), 0.5), torch.full((2,), 0.5)))
    loss = QVIRLLoss(encoder, alpha=exp.alpha, gamma=exp.mdp.gamma, prior_loc=0.0, prior_scale=cfg.env.prior_scale,
                     kl=kl, num_expert=demos.shape[0],
                     contrast=ContrastActions(action_spec=action_spec, num_contrast_actions=cc.num_contrast_actions))
    p = cc.expert_kl_proportion
    replay = QVIRLReplay(demos, online_capacity=cc.online_capacity, batch_size=cc.batch_size,
                         kl_batch_size=cc.kl_batch_size, proportions={"expert": p, "online": 1.0 - p}, seed=seed)
    actors = candidate_apprentices(encoder, quantile=cfg.quantile, spec=action_spec, num_candidates=cc.num_candidates)
    actors = {"mean_q": actors["QVIRL-mean"], "risk_averse_q": actors["QVIRL-RA"]}
    policy_losses = {}
    if cc.policies:  # TanhNormal apprentices on E_π[μ_Q − κσ_Q] + entropy, trained beside the posterior
        policies, policy_losses = policy_apprentices(2, action_spec, encoder, quantile=cfg.quantile,
                                                     num_cells=tuple(cc.num_cells), activation="elu",
                                                     standardizer=InputStandardizer(torch.full((2,), 0.5), torch.full((2,), 0.5)))
        actors |= {"mean_policy": policies["QVIRL-mean"], "risk_averse_policy": policies["QVIRL-RA"]}
    starts = [exp.cell(s) for s in exp.expert_starts] if cc.collect_starts == "expert" else None
    collector = ApprenticeCollector(partial(make_point_mass_hazard_env, starts, max_steps=cc.max_steps, slip_std=cc.slip_std),
                                    actors["mean_q"], replay, frames_per_collect=cc.frames_per_collect,
                                    action_noise=cc.action_noise, seed=seed, action_spec=action_spec)
    optimizer = make_optimizer(loss, policy_losses, lr=cc.lr, policy_lr=cc.policy_lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, cc.iterations, eta_min=cc.lr * 0.01)
    update = make_update(loss, optimizer, extra_losses=policy_losses)  # Σ loss_* terms, one backward, one step
    stateful = {"loss": loss, "optimizer": optimizer, "scheduler": scheduler, "replay": replay,
                **{f"policy/{k}": p for k, p in policy_losses.items()}}
    try:
        with TrainingLoop(cc.iterations, stateful=stateful, summarise=_continuous_history_row,
                          log_every=max(1, cc.iterations // 10), progress=False) as loop:
            for step in loop:
                if step % cc.collect_every == 0:
                    loop.frames += collector.collect()  # the perturbed mean apprentice's frames, KL rows only
                batch = replay.sample()                 # expert rows (likelihood + KL) and KL rows (expert + online)
                loop.record(*update(batch))
                scheduler.step()
    finally:
        collector.shutdown()
    with torch.no_grad():  # the fit on all demonstrations, fresh contrasts
        out = loss(demos)
    fit = {"expert_accuracy": round(out["expert_accuracy"].item(), 4), "log_likelihood": round(out["log_likelihood"].item(), 4),
           "log_uniform": round(-math.log(1 + cc.num_contrast_actions), 4)}
    return {"loss": loss, "actors": actors, "train": loop.result(), "online_transitions": len(replay.sources["online"]),
            "demonstration_fit": fit}


def _continuous_history_row(it: int, out, extra) -> dict:
    """A logged row of :func:`fit_continuous`: −ELBO / N_E, its KL part, the step's expert accuracy (the expert
    action has the largest μ_Q among it and the contrasts) and mean log-likelihood."""
    return {"loss": (out["loss_likelihood"] + out["loss_kl"]).item(), "loss_kl": out["loss_kl"].item(),
            "expert_accuracy": out["expert_accuracy"].item(), "log_likelihood": out["log_likelihood"].item()}


def run_continuous(cfg: DictConfig, kappa: float) -> tuple[list[dict], str]:
    """``rung=continuous_control``: per seed, the scripted expert's demonstrations, each method's fit, the
    apprentices and the expert evaluated from the test starts, one figure. Returns ``(per_seed, description)``."""
    cc, results_dir = cfg.continuous_control, Path(cfg.results_dir)
    per_seed = []
    for seed in cfg.seeds:
        exp = hazard_gridworld(seed, alpha=cfg.env.alpha, prior_scale=cfg.env.prior_scale)  # the layout, α, γ
        demos, demo_stats = point_mass_demonstrations(exp, cc, seed)
        evaluate = lambda policy, keep=0: evaluate_point_mass(exp, policy, cc, cfg.eval.seed, keep_positions=keep)  # noqa: E731
        apprentices = {"expert": {"path_follower": evaluate(PointMassHazardExpert())}}
        diagnostics, panels = {}, {}
        for method in cfg.methods[cfg.rung]:
            fit = fit_continuous(method, exp, demos, cfg, seed)
            evaluations = {name: evaluate(actor, cc.trajectories_drawn) for name, actor in fit["actors"].items()}
            maps = apprentice_maps(exp, {n: fit["actors"][n] for n in ("mean_q", "risk_averse_q")})
            panels[method] = {"maps": maps, "positions": {n: e.pop("positions") for n, e in evaluations.items()
                                                          if "positions" in e}}
            apprentices[method] = evaluations
            result = fit["train"]
            diagnostics[method] = {"seconds": round(result["seconds"], 2), "final": result["history"][-1],
                                   "history": result["history"], "online_transitions": fit["online_transitions"],
                                   "demonstration_fit": fit["demonstration_fit"],
                                   "uncertainty": point_mass_uncertainty(exp, demos, maps),
                                   "action_spread": candidate_spread(exp, fit["actors"]["mean_q"]),
                                   "actions": {n: [[round(float(x), 3) for x in a] for a in m["action"]] for n, m in maps.items()}}
            print(f"seed {seed} {method} ({result['seconds']:.0f} s, on the demonstrations: expert accuracy "
                  f"{fit['demonstration_fit']['expert_accuracy']:.2f}, log-likelihood {fit['demonstration_fit']['log_likelihood']:.2f}): "
                  + ", ".join(f"{n} hazard {s['hazard_rate']:.3f} return {s['return']:.3f}" for n, s in evaluations.items()))
        plot = results_dir / f"risk_ladder_{cfg.rung}_seed{seed}.png"
        if not cc.trajectories_drawn:
            for p in panels.values():
                p["positions"] = {n: torch.zeros(1, 0, 2) for n in p["maps"]}
        plot_point_mass(plot, exp, demos, panels, kappa, f"{cfg.rung}, seed {seed}: risk-averse apprentices act on "
                        f"μ − {kappa:.2f}σ; orange: test trajectories, white: demonstrations")
        per_seed.append({"seed": seed, "demonstrations": demo_stats, "apprentices": apprentices,
                         "diagnostics": diagnostics, "plot": str(plot)})
    description = (f"Point mass in the unit square with the 7x7 hazard gridworld's layout (cells of side 1/7, x along the "
                   f"columns, y along the rows), actions (dx, dy) in [-1, 1]^2 moving by 1/7 of the square each, slip "
                   f"N(0, {cc.slip_std:g}^2) per coordinate, goal square (3, 6) +1 and terminal, -1 per step started in the "
                   f"hazard block, -0.05 otherwise, gamma {exp.mdp.gamma:g}. Demonstrations: {cc.runs_per_start} runs of the "
                   f"scripted path follower from each expert start's centre, kept when never in the hazard. Test starts: the "
                   f"centres of (2, 0), (3, 0), (4, 0).")
    return per_seed, description


@hydra.main(config_path="config", config_name="risk_ladder", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    check_config(cfg)  # every problem at once, before any work
    torch.set_num_threads(1)  # tiny LAPACK calls (NUTS' solves, the full KL's Cholesky) are fastest on one thread
    kappa = risk_coefficient("quantile", quantile=cfg.quantile)
    if cfg.rung == "continuous_control":
        per_seed, description = run_continuous(cfg, kappa)
        return write_results(cfg, per_seed, description, kappa)
    fit = fit_exact if cfg.rung == "exact" else fit_unknown_dynamics
    results_dir = Path(cfg.results_dir)
    per_seed, exp = [], None
    below, below_name = None, RUNG_BELOW.get(cfg.rung)
    if below_name is not None and cfg.compare_with != "none":
        auto = cfg.compare_with == "auto"
        below_path = results_dir / f"risk_ladder_{below_name}.json" if auto else Path(cfg.compare_with)
        below = load_tables(below_path, q_only=True)
        if not auto:  # the rung the given JSON holds
            below_name = json.loads(below_path.read_text()).get("rung", below_name)
    for seed in cfg.seeds:
        exp = hazard_gridworld(seed, alpha=cfg.env.alpha, prior_scale=cfg.env.prior_scale,
                               runs_per_start=cfg.env.runs_per_start)
        evaluate = lambda policy: evaluate_policy(exp, policy, cfg.eval.episodes_per_start, cfg.eval.max_steps,  # noqa: E731
                                                  cfg.eval.seed)
        apprentices = {"true_reward": {"optimal": evaluate(exp.mdp.optimal_q().argmax(-1))}}
        tables, diagnostics = {}, {}
        for method in cfg.methods[cfg.rung]:
            tables[method] = fit(method, exp, cfg, seed)
            policies = apprentice_policies(exp, tables[method], kappa)
            apprentices[method] = {name: evaluate(policy) for name, policy in policies.items()}
            diagnostics[method] = {"seconds": round(tables[method].seconds, 2), **(tables[method].diagnostics or {}),
                                   "uncertainty": uncertainty_diagnostics(exp, tables[method])}
            print(f"seed {seed} {method} ({tables[method].seconds:.0f} s): " + ", ".join(
                f"{name} hazard {s['hazard_rate']:.3f} return {s['return']:.3f}" for name, s in apprentices[method].items()))
        plot = results_dir / f"risk_ladder_{cfg.rung}_seed{seed}.png"
        drawn = tables
        if below is not None:  # each method's maps beside the same method's at the rung below (same seed)
            drawn = {}
            for method, t in tables.items():
                if method in below.get(seed, {}):
                    drawn[f"{method} ({below_name})"] = below[seed][method]
                drawn[f"{method} ({cfg.rung})"] = t
        plot_maps(plot, exp, drawn, kappa, f"{cfg.rung}, seed {seed}: risk-averse apprentices act on μ − {kappa:.2f}σ")
        per_seed.append({"seed": seed, "demonstration_transitions": exp.demonstrations.shape[0],
                         "apprentices": apprentices, "diagnostics": diagnostics, "plot": str(plot),
                         "tables": {method: tables_to_json(t) for method, t in tables.items()}})
    return write_results(cfg, per_seed, exp.description, kappa)


def write_results(cfg: DictConfig, per_seed: list[dict], description: str, kappa: float) -> dict:
    """``<results_dir>/risk_ladder_<rung>.json``: the command, the summary over seeds, its table, the per-seed
    entries, the config and the provenance."""
    results_dir = Path(cfg.results_dir)
    summary = summarise_seeds(per_seed)
    table = markdown_table(cfg.rung, summary)
    out = {"command": "python " + " ".join(shlex.quote(a) for a in sys.argv), "rung": cfg.rung, "description": description,
           "kappa": kappa, "summary": summary, "table": table,
           "per_seed": per_seed, "config": OmegaConf.to_container(cfg, resolve=True), "provenance": provenance()}
    results_path = results_dir / f"risk_ladder_{cfg.rung}.json"
    atomic_write_json(results_path, out)
    print(table)
    print(f"wrote {results_path}")
    return out


if __name__ == "__main__":
    main()

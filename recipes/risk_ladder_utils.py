"""Glue of ``recipes/risk_ladder.py``: the config check, posterior tables of each method, the
apprentices read from them, their evaluation from the test starts, the maps and the table."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from tensordict import TensorDict

from torchrl_qvirl.envs.hazard_gridworld import HazardGridworldExperiment, episode_statistics, exact_episode_statistics
from torchrl_qvirl.planning import value_iteration
from torchrl_qvirl.record.plots import save_figure

RUNGS = ("exact", "unknown_dynamics", "function_approximation", "continuous_control")
#: The rung each rung's maps are drawn beside (``compare_with=auto``).
RUNG_BELOW = {"unknown_dynamics": "exact", "function_approximation": "unknown_dynamics"}
#: Methods of the exact rung: the NUTS reference and tabular QVIRL, each with its reward parameterisation.
EXACT_METHODS = ("nuts_state", "nuts_state_action", "full_state", "full_state_action", "meanfield_state_action")
UNKNOWN_DYNAMICS_METHODS = ("meanfield_state_action", "full_state_action")
FUNCTION_APPROXIMATION_METHODS = ("meanfield_state_action", "full_state_action")
CONTINUOUS_CONTROL_METHODS = ("meanfield_state_action", "full_state_action")
METHODS = {"exact": EXACT_METHODS, "unknown_dynamics": UNKNOWN_DYNAMICS_METHODS,
           "function_approximation": FUNCTION_APPROXIMATION_METHODS, "continuous_control": CONTINUOUS_CONTROL_METHODS}
ARROWS = {0: (0.0, 0.32), 1: (0.32, 0.0), 2: (0.0, -0.32), 3: (-0.32, 0.0)}  # (dx, dy) of up/right/down/left


def check_config(cfg) -> None:
    """Every problem of a ``risk_ladder`` config at once (a ``ConfigError``), before any work."""
    from config_checks import recipe_checker

    c = recipe_checker(cfg, "risk_ladder")
    c.choice("rung", RUNGS)
    c.seed_entries("seeds")
    c.number("env.alpha", 0, open_min=True)
    c.number("env.prior_scale", 0, open_min=True)
    c.valid("env.q_init_scale", _check_q_init_scale)
    c.integer("env.runs_per_start", 1)
    c.number("quantile", 0, 0.5, open_min=True, open_max=True)
    for rung, methods in METHODS.items():
        c.entries(f"methods.{rung}", lambda m, methods=methods: None if m in methods else f"must be one of {list(methods)}")
    for key in ("nuts.num_samples", "nuts.num_chains", "nuts.max_tree_depth", "qvirl.iterations", "qvirl.embedding_dim",
                "online.collect_every", "online.episodes_per_start", "eval.episodes_per_start", "eval.max_steps"):
        c.integer(key, 1)
    c.integer("nuts.warmup_steps", 0)
    c.number("qvirl.lr", 0, open_min=True)
    c.int_entries("mlp.num_cells", 1)
    c.integer("mlp.embedding_dim", 1)
    c.integer("mlp.iterations", 1)
    c.number("mlp.lr", 0, open_min=True)
    c.number("qvirl.tie_scale", 0, open_min=True)
    c.number("online.epsilon", 0, 1)
    c.choice("online.starts", ["expert", "all"])
    c.valid("compare_with", _check_compare_with)
    c.choice("online.kl_set", ["replay", "visited_pairs"])
    c.integer("online.batch_size", 1)
    c.integer("online.online_capacity", 1)
    c.number("online.expert_kl_proportion", 0, 1, open_min=True)
    cc = "continuous_control"
    for key in ("runs_per_start", "max_steps", "embedding_dim", "iterations", "batch_size", "kl_batch_size",
                "online_capacity", "collect_every", "frames_per_collect", "num_contrast_actions", "num_candidates",
                "eval_episodes_per_start"):
        c.integer(f"{cc}.{key}", 1)
    c.integer(f"{cc}.trajectories_drawn", 0)
    c.int_entries(f"{cc}.num_cells", 1)
    c.number(f"{cc}.slip_std", 0)
    c.number(f"{cc}.lr", 0, open_min=True)
    c.number(f"{cc}.action_noise", 0)
    c.boolean(f"{cc}.policies")
    c.number(f"{cc}.policy_lr", 0, open_min=True)
    c.number(f"{cc}.expert_kl_proportion", 0, 1, open_min=True)
    c.choice(f"{cc}.collect_starts", ["expert", "all"])
    c.seed("eval.seed")
    c.output_dir("results_dir")
    c.raise_if_any()


def _check_q_init_scale(value) -> None:
    if value in ("prior", "horizon"):
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or value == float("inf"):
        raise ValueError("must be prior, horizon or a positive finite number")


def _check_compare_with(value) -> None:
    if value not in ("auto", "none") and not Path(str(value)).is_file():
        raise ValueError("must be auto, none or an existing result JSON of the rung below")


@dataclass
class PosteriorTables:
    """``[S, A]`` posterior moments of Q (and of R when the dynamics are known; None otherwise)."""

    q_loc: torch.Tensor
    q_scale: torch.Tensor
    r_loc: torch.Tensor | None = None
    r_scale: torch.Tensor | None = None
    seconds: float = 0.0
    diagnostics: dict | None = None


def tables_to_json(tables: PosteriorTables) -> dict:
    """The ``[S, A]`` moments as nested lists (4 decimals), for the result JSON and the rung above's maps."""
    out = {}
    for key in ("q_loc", "q_scale", "r_loc", "r_scale"):
        value = getattr(tables, key)
        if value is not None:
            out[key] = [[round(float(x), 4) for x in row] for row in value]
    return out


def load_tables(path: str | Path, *, q_only: bool = False) -> dict | None:
    """``seed -> method -> PosteriorTables`` from a result JSON of this recipe (None when there is none);
    ``q_only`` drops the reward moments (the rung above has none to draw beside them)."""
    import json

    path = Path(path)
    if not path.is_file():
        return None
    out: dict = {}
    for entry in json.loads(path.read_text()).get("per_seed", []):
        for method, t in entry.get("tables", {}).items():
            moments = {k: torch.tensor(v) for k, v in t.items() if not (q_only and k.startswith("r_"))}
            out.setdefault(int(entry["seed"]), {})[method] = PosteriorTables(**moments)
    return out


def nuts_tables(samples: dict) -> PosteriorTables:
    """Marginal moments of the NUTS samples (``nuts_reward_posterior``): Q ``[K, S, A]``; R ``[K, S]``
    (state parameterisation, repeated over actions) or ``[K, S, A]``."""
    q, reward = samples["q"], samples["reward"]
    if reward.ndim == 2:
        reward = reward.unsqueeze(-1).expand_as(q)
    ess = samples["ess"]
    diagnostics = {"runtime_s": round(samples["runtime_s"], 2), "divergences": int(samples["divergences"]),
                   "ess_min": round(float(ess.min()), 1), "ess_median": round(float(ess.median()), 1),
                   "r_hat_max": round(float(samples["r_hat"].max()), 3),
                   "mean_accept_prob": round(float(samples["mean_accept_prob"]), 3),
                   "potential_evals_per_iteration": round(float(samples["potential_evals_per_iteration"]), 1)}
    return PosteriorTables(q.mean(0).float(), q.std(0).float(), reward.mean(0).float(), reward.std(0).float(),
                           seconds=samples["runtime_s"], diagnostics=diagnostics)


def apprentice_policies(exp: HazardGridworldExperiment, tables: PosteriorTables, kappa: float) -> dict:
    """``name -> [S]`` greedy actions: μ_Q and μ_Q − κσ_Q (the library's tabular apprentices, Eq. 11) and,
    with a reward posterior, value iteration on μ_R and on μ_R − κσ_R (App. D.1)."""
    mdp = exp.mdp
    out = {"mean_q": tables.q_loc.argmax(-1), "risk_averse_q": (tables.q_loc - kappa * tables.q_scale).argmax(-1)}
    if tables.r_loc is not None:
        for name, k in (("mean_r_plan", 0.0), ("risk_averse_r_plan", kappa)):
            reward = (tables.r_loc - k * tables.r_scale).double()
            out[name] = value_iteration(mdp.transition, reward, mdp.terminal, mdp.gamma, state_reward=False).argmax(-1)
    return out


def evaluate_policy(exp: HazardGridworldExperiment, policy: torch.Tensor, episodes_per_start: int, max_steps: int,
                    seed: int) -> dict:
    """Hazard-visit rate and return over ``episodes_per_start`` episodes from each test start (pooled), with
    the exact expectations beside them and the first action at each test start."""
    per_start, rates, returns, disc = {}, [], [], []
    for i, start in enumerate(exp.test_starts):
        generator = torch.Generator().manual_seed(seed + i)
        sim = episode_statistics(exp.mdp, policy, start, exp.hazard, episodes_per_start, max_steps=max_steps,
                                 generator=generator)
        exact = exact_episode_statistics(exp.mdp, policy, start, exp.hazard, max_steps=max_steps)
        rates.append(sim["hazard_visit"].double())
        returns.append(sim["return"])
        disc.append(sim["discounted_return"])
        per_start[str(exp.cell(start))] = {
            "hazard_rate": round(float(sim["hazard_visit"].double().mean()), 4),
            "return": round(float(sim["return"].mean()), 4),
            "exact_hazard_probability": round(exact["hazard_probability"], 4),
            "exact_return": round(exact["expected_return"], 4),
            "first_action": "urdl"[int(policy[start])],
        }
    rate, ret, dret = torch.cat(rates), torch.cat(returns), torch.cat(disc)
    num = rate.numel()
    return {"hazard_rate": float(rate.mean()), "hazard_rate_sem": float(rate.std() / math.sqrt(num)),
            "return": float(ret.mean()), "return_sem": float(ret.std() / math.sqrt(num)),
            "discounted_return": float(dret.mean()), "episodes": num, "per_start": per_start}


def _cell_groups(exp: HazardGridworldExperiment) -> dict:
    visited = torch.zeros_like(exp.hazard)
    visited[exp.states] = True
    free = ~exp.hazard & ~visited & ~exp.mdp.terminal
    return {"hazard": exp.hazard, "demonstrated": visited & ~exp.mdp.terminal, "unvisited_safe": free}


def uncertainty_diagnostics(exp: HazardGridworldExperiment, tables: PosteriorTables) -> dict:
    """Where σ is large: the mean σ_Q, σ_R and μ_R (at the μ_Q-greedy action) over the hazard, the demonstrated
    and the other unvisited cells; and how much σ_Q varies across a state's actions relative to μ_Q (the
    Safety study's diagnostic): the median over non-terminal states of range_a σ_Q / range_a μ_Q."""
    greedy = tables.q_loc.argmax(-1, keepdim=True)
    out = {}
    for name, mask in _cell_groups(exp).items():
        entry = {"cells": int(mask.sum()), "sigma_q": round(float(tables.q_scale.gather(-1, greedy).squeeze(-1)[mask].mean()), 4)}
        if tables.r_scale is not None:
            entry["sigma_r"] = round(float(tables.r_scale.gather(-1, greedy).squeeze(-1)[mask].mean()), 4)
            entry["mu_r"] = round(float(tables.r_loc.gather(-1, greedy).squeeze(-1)[mask].mean()), 4)
        out[name] = entry
    live = ~exp.mdp.terminal
    spread = lambda t: (t.amax(-1) - t.amin(-1))[live]  # noqa: E731
    out["sigma_over_mu_action_range_median"] = round(float((spread(tables.q_scale) / spread(tables.q_loc).clamp_min(1e-9)).median()), 4)
    return out


def cell_coordinates(exp: HazardGridworldExperiment) -> torch.Tensor:
    """``[S, 2]`` continuous inputs of the function-approximation rung: cell s = (row, col) = divmod(s, size)
    maps to (2 row / (size − 1) − 1, 2 col / (size − 1) − 1), so row and column 0 are −1, size − 1 are +1."""
    size = exp.grid_size
    rows, cols = torch.arange(size * size).div(size, rounding_mode="floor"), torch.arange(size * size) % size
    return torch.stack([rows, cols], -1).float() * (2.0 / (size - 1)) - 1.0


def to_coordinates(transitions: TensorDict, coordinates: torch.Tensor) -> TensorDict:
    """``transitions`` with its one-hot ``observation`` and ``("next", "observation")`` replaced by the cells'
    ``coordinates`` (``[S, 2]``, :func:`cell_coordinates`); every other entry as it is (a copy)."""
    out = transitions.clone()
    out.set("observation", coordinates[transitions.get("observation").argmax(-1)])
    out.set(("next", "observation"), coordinates[transitions.get(("next", "observation")).argmax(-1)])
    return out


def visited_kl_rows(transitions: TensorDict) -> TensorDict:
    """The KL set of the unknown-dynamics rung: the distinct (s, a, s') rows of ``transitions`` (expert and
    online), each with ``kl_weight = count(s, a, s') / count(s, a)``: every visited (s, a) carries one unit of
    KL, Eq. 15's reward averaged over its sampled next states; unvisited pairs carry none."""
    s = transitions.get("observation").argmax(-1)
    a = transitions.get("action")
    n = transitions.get(("next", "observation")).argmax(-1)
    num_states = transitions.get("observation").shape[-1]
    num_actions = int(a.max()) + 1
    key = (s * num_actions + a) * num_states + n
    unique, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    first = torch.full((unique.shape[0],), key.numel(), dtype=torch.int64).scatter_reduce(
        0, inverse, torch.arange(key.numel()), reduce="amin")
    rows = transitions[first].select("observation", "action", ("next", "observation"), ("next", "terminated"))
    pair = unique // num_states
    pair_counts = torch.zeros(num_states * num_actions, dtype=torch.int64).index_add_(0, pair, counts)
    rows.set("kl_weight", (counts / pair_counts[pair]).float())
    return rows


def summarise_seeds(per_seed: list[dict]) -> dict:
    """``method -> apprentice -> {hazard_rate, return}: {"mean", "std", "per_seed"}`` over seeds."""
    out: dict = {}
    for entry in per_seed:
        for method, apprentices in entry["apprentices"].items():
            for name, stats in apprentices.items():
                slot = out.setdefault(method, {}).setdefault(name, {"hazard_rate": [], "return": []})
                slot["hazard_rate"].append(stats["hazard_rate"])
                slot["return"].append(stats["return"])
    for apprentices in out.values():
        for slot in apprentices.values():
            for key in ("hazard_rate", "return"):
                values = np.asarray(slot[key])
                slot[key] = {"mean": round(float(values.mean()), 4), "std": round(float(values.std(ddof=1)) if len(values) > 1 else 0.0, 4),
                             "per_seed": [round(float(v), 4) for v in values]}
    return out


def markdown_table(rung: str, summary: dict) -> str:
    """One row per (method, apprentice): hazard-visit rate and return, mean ± std over seeds."""
    lines = ["| rung | method | apprentice | hazard-visit rate | return |", "|---|---|---|---|---|"]
    for method, apprentices in summary.items():
        for name, slot in apprentices.items():
            h, r = slot["hazard_rate"], slot["return"]
            lines.append(f"| {rung} | {method} | {name} | {h['mean']:.3f} ± {h['std']:.3f} | {r['mean']:.3f} ± {r['std']:.3f} |")
    return "\n".join(lines)


def _draw_map(ax, exp: HazardGridworldExperiment, values: torch.Tensor, title: str, policy=None, cmap="viridis"):
    size = exp.grid_size
    grid = values.reshape(size, size).numpy()
    image = ax.imshow(grid, cmap=cmap, origin="upper")
    ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.03)
    visited = set(exp.states.tolist())
    for s in range(size * size):
        row, col = divmod(s, size)
        if bool(exp.hazard[s]):
            ax.add_patch(_rect(col, row, "red"))
        if s == exp.goal:
            ax.text(col, row, "G", ha="center", va="center", color="white", fontsize=10, weight="bold")
            continue
        if s in exp.test_starts:
            ax.text(col - 0.45, row - 0.2, "T", color="orange", fontsize=7, weight="bold")
        if s in visited:
            ax.plot(col - 0.33, row, "s", color="white", markeredgecolor="black", markersize=3.5)
        if policy is not None:
            dx, dy = ARROWS[int(policy[s])]
            ax.arrow(col - dx / 2, row + dy / 2, dx, -dy, head_width=0.12, color="white", length_includes_head=True)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def _rect(col, row, color):
    from matplotlib.patches import Rectangle

    return Rectangle((col - 0.5, row - 0.5), 1.0, 1.0, fill=False, edgecolor=color, linewidth=1.5)


def plot_maps(path: str | Path, exp: HazardGridworldExperiment, tables: dict[str, PosteriorTables], kappa: float,
              title: str) -> Path:
    """One row per method: σ_Q(s, â), max_a μ_Q − κσ_Q with the risk-averse Q apprentice's arrows and, with a
    reward posterior, σ_R(s, â) and μ_R − κσ_R at â with the risk-averse plan's arrows (â = argmax μ_Q).
    Red squares: hazard; small white squares: demonstrated states; T: test starts."""
    cols = 4 if any(t.r_loc is not None for t in tables.values()) else 2
    fig = Figure(figsize=((3.3 if cols == 4 else 4.6) * cols, 2.9 * len(tables)))
    axes = np.asarray(fig.subplots(len(tables), cols, squeeze=False))
    for row, (method, t) in enumerate(tables.items()):
        greedy = t.q_loc.argmax(-1, keepdim=True)
        at = lambda x: x.gather(-1, greedy).squeeze(-1)  # noqa: E731
        score = t.q_loc - kappa * t.q_scale
        _draw_map(axes[row, 0], exp, at(t.q_scale), f"{method}: σ_Q(s, argmax μ_Q)")
        _draw_map(axes[row, 1], exp, score.amax(-1), f"{method}: max_a μ_Q − {kappa:.2f}σ_Q", policy=score.argmax(-1))
        if cols == 4:
            if t.r_loc is None:
                axes[row, 2].axis("off")
                axes[row, 3].axis("off")
                continue
            policy = apprentice_policies(exp, t, kappa)["risk_averse_r_plan"]
            _draw_map(axes[row, 2], exp, at(t.r_scale), f"{method}: σ_R(s, argmax μ_Q)", cmap="magma")
            _draw_map(axes[row, 3], exp, at(t.r_loc - kappa * t.r_scale), f"{method}: μ_R − {kappa:.2f}σ_R, plan",
                      policy=policy, cmap="magma")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


# --- continuous_control: the point mass in the unit square (torchrl_qvirl.envs.PointMassHazardEnv) ---------------

def point_mass_demonstrations(exp: HazardGridworldExperiment, cc, seed: int):
    """``(demonstrations [N], stats)``: ``cc.runs_per_start`` runs of the scripted expert
    (:class:`~torchrl_qvirl.experts.PointMassHazardExpert`) from each expert start's centre, each kept only when no
    position of it lies in the hazard (:func:`~torchrl_qvirl.data.collect_demonstrations` with that filter); the
    episodes of start i are seeded ``10000 seed + 1000 i + k``. Trajectory ids run over all starts."""
    from functools import partial

    from torchrl_qvirl.data import collect_demonstrations, concat_rollouts
    from torchrl_qvirl.envs.point_mass_hazard import in_hazard, make_point_mass_hazard_env
    from torchrl_qvirl.experts import PointMassHazardExpert

    def keep(rollout) -> bool:
        return not (in_hazard(rollout["observation"]).any() or in_hazard(rollout["next", "observation"]).any())

    expert, runs, tried = PointMassHazardExpert(), [], 0
    for i, start in enumerate(exp.expert_starts):
        make_env = partial(make_point_mass_hazard_env, [exp.cell(start)], max_steps=cc.max_steps, slip_std=cc.slip_std)
        pool, stats = collect_demonstrations(make_env, expert, cc.runs_per_start, seed=10000 * seed + 1000 * i,
                                             max_steps=cc.max_steps, keep=keep, progress=False)
        runs += [pool[pool["traj_id"] == t].exclude("traj_id", "step") for t in pool["traj_id"].unique().tolist()]
        tried += stats["episodes_tried"]
    demos = concat_rollouts(runs)
    return demos, {"num_trajectories": len(runs), "episodes_tried": tried, "transitions": demos.shape[0]}


def cell_centres(exp: HazardGridworldExperiment) -> torch.Tensor:
    """``[S, 2]`` the centre ``(x, y)`` of every cell s = (row, col) = divmod(s, size) in the unit square."""
    from torchrl_qvirl.envs.point_mass_hazard import cell_centre

    return torch.stack([cell_centre(*exp.cell(s)) for s in range(exp.grid_size ** 2)])


def evaluate_point_mass(exp: HazardGridworldExperiment, policy, cc, seed: int, *, keep_positions: int = 0) -> dict:
    """Hazard-visit rate and return of ``policy`` over ``cc.eval_episodes_per_start`` episodes from each test
    start's centre (:func:`~torchrl_qvirl.envs.simulate_point_mass`, slips from generator ``seed + start index``,
    torch's global seed set to ``seed`` first for any random draw of the policy), pooled; per start too.
    ``keep_positions``: the first that many trajectories per start come back under ``"positions"``."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_qvirl.envs.point_mass_hazard import cell_centre, simulate_point_mass

    torch.manual_seed(seed)
    per_start, rates, returns, positions = {}, [], [], []
    for i, start in enumerate(exp.test_starts):
        starts = cell_centre(*exp.cell(start)).expand(cc.eval_episodes_per_start, 2)
        with set_exploration_type(ExplorationType.DETERMINISTIC):  # a policy apprentice's mode; the candidates' fixed set
            sim = simulate_point_mass(policy, starts, max_steps=cc.max_steps, generator=torch.Generator().manual_seed(seed + i),
                                      slip_std=cc.slip_std)
        rates.append(sim["hazard_visit"].double())
        returns.append(sim["return"].double())
        positions.append(sim["positions"][:, :keep_positions])
        per_start[str(exp.cell(start))] = {"hazard_rate": round(float(sim["hazard_visit"].double().mean()), 4),
                                           "return": round(float(sim["return"].mean()), 4),
                                           "goal_rate": round(float(sim["reached_goal"].double().mean()), 4)}
    rate, ret = torch.cat(rates), torch.cat(returns)
    num = rate.numel()
    out = {"hazard_rate": float(rate.mean()), "hazard_rate_sem": float(rate.std() / math.sqrt(num)),
           "return": float(ret.mean()), "return_sem": float(ret.std() / math.sqrt(num)), "episodes": num,
           "per_start": per_start}
    if keep_positions:
        out["positions"] = torch.cat(positions, 1)
    return out


@torch.no_grad()
def apprentice_maps(exp: HazardGridworldExperiment, actors: dict) -> dict:
    """Each candidate apprentice at every cell centre (deterministic mode: its fixed candidates): ``name ->
    {"action" [S, 2], "q_loc" [S], "q_scale" [S]}``, the moments at the action it picks."""
    out = {}
    centres = cell_centres(exp)
    for name, actor in actors.items():
        td = actor(TensorDict(observation=centres.clone(), batch_size=[centres.shape[0]]))
        out[name] = {"action": td["action"].clone(), "q_loc": td["chosen_q_loc"].reshape(-1).clone(),
                     "q_scale": td["chosen_q_scale"].reshape(-1).clone()}
    return out


@torch.no_grad()
def candidate_spread(exp: HazardGridworldExperiment, actor) -> dict:
    """How much σ_Q varies across a state's candidate actions relative to μ_Q (the gridworld rungs' diagnostic):
    at every non-goal cell centre, range over the actor's fixed candidates of σ_Q / range of μ_Q; the median over
    cells, and the mean ranges."""
    centres = cell_centres(exp)
    candidates = actor.module[0].fixed_candidates  # the deterministic actor's candidates (ContinuousQVIRLActor)
    s, n = centres.shape[0], candidates.shape[0]
    td = TensorDict(observation=centres[:, None].expand(s, n, 2).clone(), action=candidates.expand(s, n, -1).clone(),
                    batch_size=[s, n])
    td = actor.encoder(td)
    loc, scale = td.get(actor.encoder.out_keys[0]), td.get(actor.encoder.out_keys[1])
    live = torch.ones(s, dtype=torch.bool)
    live[exp.goal] = False
    spread = lambda t: (t.amax(-1) - t.amin(-1))[live]  # noqa: E731
    return {"sigma_over_mu_action_range_median": round(float((spread(scale) / spread(loc).clamp_min(1e-9)).median()), 4),
            "mu_action_range_mean": round(float(spread(loc).mean()), 4), "sigma_action_range_mean": round(float(spread(scale).mean()), 4)}


def point_mass_cell_groups(exp: HazardGridworldExperiment, demos: TensorDict) -> dict:
    """``[S]`` masks: hazard cells, cells a demonstration position lies in (not the goal), other cells."""
    from torchrl_qvirl.envs.point_mass_hazard import cell_of

    visited = torch.zeros_like(exp.hazard)
    cells = cell_of(torch.cat([demos["observation"], demos["next", "observation"]]))
    visited[cells[:, 0] * exp.grid_size + cells[:, 1]] = True
    goal = torch.zeros_like(exp.hazard)
    goal[exp.goal] = True
    return {"hazard": exp.hazard, "demonstrated": visited & ~goal & ~exp.hazard,
            "unvisited_safe": ~visited & ~goal & ~exp.hazard}


def point_mass_uncertainty(exp: HazardGridworldExperiment, demos: TensorDict, maps: dict) -> dict:
    """Mean σ_Q at each apprentice's chosen action over the hazard, demonstrated and other cells' centres."""
    groups = point_mass_cell_groups(exp, demos)
    return {name: {group: {"cells": int(mask.sum()), "sigma_q": round(float(m["q_scale"][mask].mean()), 4)}
                   for group, mask in groups.items()} for name, m in maps.items()}


def plot_point_mass(path: str | Path, exp: HazardGridworldExperiment, demos: TensorDict, panels: dict, kappa: float,
                    title: str) -> Path:
    """One row per method, two panels: σ_Q at the mean apprentice's action and max over candidates of μ_Q − κσ_Q
    (the risk-averse one's), each cell's colour at its centre, the apprentice's action arrows at the centres,
    its test trajectories (coloured) and the demonstrations (white) over the layout. ``panels``: ``method ->
    {"maps": apprentice_maps(...), "positions": {name: [T + 1, E, 2]}}``. Red squares: hazard; T: test
    starts; G: goal. Axes: x along the columns, y along the rows (downwards)."""
    size = exp.grid_size
    fig = Figure(figsize=(9.6, 4.4 * len(panels)))
    axes = np.asarray(fig.subplots(len(panels), 2, squeeze=False))
    for row, (method, p) in enumerate(panels.items()):
        mean, ra = p["maps"]["mean_q"], p["maps"]["risk_averse_q"]
        for col, (name, values, label, cmap) in enumerate((
                ("mean_q", mean["q_scale"], "σ_Q at the mean apprentice's action", "viridis"),
                ("risk_averse_q", ra["q_loc"] - kappa * ra["q_scale"], f"max μ_Q − {kappa:.2f}σ_Q (risk-averse)", "viridis"))):
            ax = axes[row, col]
            image = ax.imshow(values.reshape(size, size).numpy(), cmap=cmap, origin="upper", extent=(0, 1, 1, 0))
            fig.colorbar(image, ax=ax, fraction=0.046, pad=0.03)
            for s in range(size * size):
                r, c = divmod(s, size)
                if bool(exp.hazard[s]):
                    ax.add_patch(_square(c, r, size, "red"))
                if s == exp.goal:
                    ax.text((c + 0.5) / size, (r + 0.5) / size, "G", ha="center", va="center", color="white", weight="bold")
                    continue
                if s in exp.test_starts:
                    ax.text(c / size + 0.005, r / size + 0.04, "T", color="orange", fontsize=7, weight="bold")
                a = p["maps"][name]["action"][s] * (0.4 / size)
                ax.arrow((c + 0.5) / size - a[0] / 2, (r + 0.5) / size - a[1] / 2, a[0], a[1], head_width=0.015,
                         color="white", length_includes_head=True)
            for t in demos["traj_id"].unique().tolist():
                xy = demos["observation"][demos["traj_id"] == t]
                ax.plot(xy[:, 0], xy[:, 1], color="white", linewidth=0.6, alpha=0.7)
            traj = p["positions"][name]
            for e in range(traj.shape[1]):
                ax.plot(traj[:, e, 0], traj[:, e, 1], color="orange", linewidth=0.7, alpha=0.6)
            ax.set_xlim(0, 1)
            ax.set_ylim(1, 0)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{method}: {label}", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _square(col, row, size, color):
    from matplotlib.patches import Rectangle

    return Rectangle((col / size, row / size), 1.0 / size, 1.0 / size, fill=False, edgecolor=color, linewidth=1.5)

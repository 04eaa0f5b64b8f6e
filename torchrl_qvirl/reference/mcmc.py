"""Reference ("true") reward posterior of a tabular MDP by NUTS.

The paper uses ValueWalk (Bajgar et al., 2024) for its MCMC reference
posteriors; here we sample the same posterior with Pyro's NUTS:

    R ~ N(prior_loc, prior_scale^2)  (independent per state, or per (s, a))
    p(D | R) = prod_n softmax(alpha * Q*_R(s_n, .))[a_n]      (paper Eqs. 1-2)

where ``Q*_R`` is the optimal Q-function of the reward ``R``, recomputed at every
NUTS gradient evaluation by :func:`torchrl_qvirl.planning.tabular.optimal_q` (policy
iteration warm-started at the previous greedy policy, exact to machine
precision, with the exact implicit gradient ``dQ*/dR = (I - gamma M_pi)^{-1}``;
it agrees with differentiable value iteration, ~3x cheaper). The sampler works
on the whitened reward ``z = (R - prior_loc) / prior_scale`` so that priors of
very different scales (appendix D.1's 0.1 and 10) are equally well conditioned.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Literal

import torch
from torch import Tensor


@contextmanager
def _torch_validation_kept():
    """Keep torch's process-wide ``Distribution`` validation default as the caller set it. pyro sets it to
    ``__debug__`` when imported and, leaving its own validation contexts (``MCMC.run``), to pyro's flag: either
    undoes TorchRL's ``False``, and TorchRL's TanhNormal then fails its support check inside IQL's actor loss."""
    before = torch.distributions.Distribution._validate_args
    try:
        yield
    finally:
        torch.distributions.Distribution.set_default_validate_args(before)


with _torch_validation_kept():
    import pyro
    from pyro.infer import MCMC, NUTS
    from pyro.ops.stats import effective_sample_size, split_gelman_rubin

from torchrl_qvirl.planning.tabular import boltzmann_log_likelihood, optimal_q

__all__ = [
    "nuts_reward_posterior",
    "posterior_summary",
    "reward_at_mean_greedy",
    "compare_to_reference",
    "combine_chains",
    "RewardParameterization",
]

RewardParameterization = Literal["state", "state_action"]
#: NUTS tree depth cap: at most ``2**DEFAULT_MAX_TREE_DEPTH`` leapfrog steps per
#: sample. D.1 needs ~10 steps; D.2's sharp Boltzmann walls (prior std 66 vs
#: walls ~1 reward unit wide) need ~70 (state) and hit the 256 cap (state_action).
DEFAULT_MAX_TREE_DEPTH = 8
#: NUTS dual-averaging target acceptance probability.
DEFAULT_TARGET_ACCEPT_PROB = 0.8
#: Dense mass matrix by default: the posterior's Boltzmann "walls" lie along
#: reward differences; on D.2 a dense metric roughly doubled the ESS per second.
DEFAULT_FULL_MASS = True
#: Sampling dtype; Q differences of rewards ~100 need float64 accuracy.
SAMPLING_DTYPE = torch.float64


def nuts_reward_posterior(
    mdp_transition: Tensor,
    terminal: Tensor,
    gamma: float,
    states: Tensor,
    actions: Tensor,
    prior_loc: Tensor,
    prior_scale: Tensor,
    alpha: float = 1.0,
    reward_parameterization: RewardParameterization = "state",
    num_samples: int = 2000,
    warmup_steps: int = 500,
    num_chains: int = 1,
    seed: int = 0,
    max_tree_depth: int = DEFAULT_MAX_TREE_DEPTH,
    target_accept_prob: float = DEFAULT_TARGET_ACCEPT_PROB,
    full_mass: bool = DEFAULT_FULL_MASS,
) -> dict:
    """Sample the Bayesian IRL posterior over rewards with NUTS.

    The per-step tensors are tiny ([S, A]): intra-op threading only adds overhead, so call it with
    ``torch.set_num_threads(1)`` (``scripts/make_gridworld_reference.py`` does; the library leaves the
    global thread count alone).

    Args:
        mdp_transition: ``[S, A, S]`` transition probabilities.
        terminal: ``[S]`` bool terminal mask.
        gamma: discount factor.
        states: ``[N]`` int64 demonstrated states.
        actions: ``[N]`` int64 demonstrated actions.
        prior_loc: ``[S]`` prior mean of ``R(s)`` (of every ``R(s, a)`` for
            ``"state_action"``).
        prior_scale: ``[S]`` prior std, same convention.
        alpha: Boltzmann rationality coefficient (Eqs. 1-2).
        reward_parameterization: ``"state"`` (``R(s)``, ``S`` parameters) or
            ``"state_action"`` (``R(s, a)``, ``S * A`` parameters).
        num_samples: kept samples per chain.
        warmup_steps: adaptation steps per chain (discarded).
        num_chains: chains, run one after another with seeds ``seed + c``
            (for parallel chains, run one per process and :func:`combine_chains`).
        seed: base seed (``pyro.set_rng_seed``).
        max_tree_depth: NUTS tree depth cap.
        target_accept_prob: NUTS step-size adaptation target.
        full_mass: adapt a dense (True) or diagonal mass matrix.

    Returns:
        dict with ``K = num_chains * num_samples`` samples (float64):
        ``reward`` ``[K, S]`` or ``[K, S, A]``; ``q`` ``[K, S, A]``; ``value``
        ``[K, S]`` = ``max_a Q_k(s, a)``; ``value_at_mean_greedy`` ``[K, S]`` =
        ``Q_k(s, argmax_a mean_k Q(s, a))`` (the paper's Eq. 6 convention);
        ``mean_greedy_action`` ``[S]``; diagnostics ``accept_rate`` (Pyro's
        "acceptance rate": fraction of kept iterations that moved, mean over
        chains), ``mean_accept_prob`` (mean NUTS tree acceptance statistic,
        the adaptation target), ``divergences`` (total), ``r_hat`` and ``ess`` (per reward
        parameter, split-R-hat / ESS over all chains); ``step_size`` (per
        chain, after adaptation); ``potential_evals_per_iteration`` (mean
        leapfrog steps per NUTS iteration); ``runtime_s`` (all chains) and
        ``chain_runtime_s`` (per chain, warmup included); ``chains`` (the
        per-chain samples and diagnostics, see :func:`combine_chains`); and
        ``settings`` (the arguments, JSON-friendly).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d1
        >>> from torchrl_qvirl.reference import nuts_reward_posterior
        >>> exp = gridworld_d1()                                   # 9 state rewards, only R(5) uncertain a priori
        >>> mdp = exp.mdp
        >>> samples = nuts_reward_posterior(mdp.transition, mdp.terminal, mdp.gamma, exp.states, exp.actions,
        ...                                 exp.prior_loc, exp.prior_scale, num_samples=10, warmup_steps=10, seed=0)
        >>> samples["reward"].shape, samples["q"].shape, samples["value"].shape      # K = 10 samples
        (torch.Size([10, 9]), torch.Size([10, 9, 4]), torch.Size([10, 9]))
        >>> samples["reward"].dtype, samples["settings"]["num_samples"]
        (torch.float64, 10)
    """
    if reward_parameterization not in ("state", "state_action"):
        raise ValueError(
            f"reward_parameterization must be 'state' or 'state_action', got {reward_parameterization!r}"
        )
    if num_chains < 1 or num_samples < 1 or warmup_steps < 0:
        raise ValueError("num_chains and num_samples must be >= 1 and warmup_steps >= 0")
    transition = mdp_transition.to(SAMPLING_DTYPE)
    num_states, num_actions, _ = transition.shape
    terminal = terminal.to(torch.bool)
    states = states.to(torch.int64)
    actions = actions.to(torch.int64)
    loc = prior_loc.to(SAMPLING_DTYPE)
    scale = prior_scale.to(SAMPLING_DTYPE)
    if loc.shape != (num_states,) or scale.shape != (num_states,):
        raise ValueError(
            f"prior_loc and prior_scale must be [{num_states}], got {tuple(loc.shape)}, {tuple(scale.shape)}"
        )
    if (scale <= 0).any():
        raise ValueError("prior_scale must be positive")
    if states.ndim != 1 or states.shape != actions.shape:
        raise ValueError(f"states and actions must both be [N], got {tuple(states.shape)}, {tuple(actions.shape)}")
    if ((states < 0) | (states >= num_states)).any() or ((actions < 0) | (actions >= num_actions)).any():
        raise ValueError(f"states must be in [0, {num_states}) and actions in [0, {num_actions})")
    state_reward = reward_parameterization == "state"
    reward_shape = (num_states,) if state_reward else (num_states, num_actions)
    if reward_parameterization == "state_action":
        loc = loc[:, None].expand(reward_shape)
        scale = scale[:, None].expand(reward_shape)

    warm_policy: list[Tensor | None] = [None]

    def potential_fn(params: dict[str, Tensor]) -> Tensor:
        """Negative log joint of the whitened reward ``z`` (prior N(0, I))."""
        z = params["z"]
        # Exact Q* (policy iteration warm-started at the previous greedy policy)
        # with the exact implicit gradient dQ*/dR.
        q = optimal_q(
            transition, loc + scale * z, terminal, gamma, initial_policy=warm_policy[0], state_reward=state_reward
        )
        warm_policy[0] = q.detach().argmax(-1)
        return 0.5 * z.square().sum() - boltzmann_log_likelihood(q, states, actions, alpha)

    settings = {
        "gamma": float(gamma),
        "alpha": float(alpha),
        "reward_parameterization": reward_parameterization,
        "num_samples": num_samples,
        "warmup_steps": warmup_steps,
        "num_chains": num_chains,
        "seed": seed,
        "chain_seeds": [seed + chain for chain in range(num_chains)],
        "max_tree_depth": max_tree_depth,
        "target_accept_prob": target_accept_prob,
        "full_mass": full_mass,
        "sampler": "pyro NUTS on whitened reward z = (R - prior_loc) / prior_scale, "
        + ("dense" if full_mass else "diagonal")
        + " mass matrix; exact Q* by policy iteration with implicit gradient",
    }
    chains = []
    for chain_seed in settings["chain_seeds"]:
        counter = _CountingPotential(potential_fn)
        chain_start = time.perf_counter()
        pyro.set_rng_seed(chain_seed)
        kernel = NUTS(
            potential_fn=counter,
            full_mass=full_mass,
            max_tree_depth=max_tree_depth,
            target_accept_prob=target_accept_prob,
        )
        accept_stat = _AcceptStatistic()
        mcmc = MCMC(
            kernel,
            num_samples=num_samples,
            warmup_steps=warmup_steps,
            initial_params={"z": torch.zeros(reward_shape, dtype=SAMPLING_DTYPE)},
            disable_progbar=True,
            hook_fn=accept_stat,
        )
        with _torch_validation_kept():
            mcmc.run()
        runtime = time.perf_counter() - chain_start
        diag = mcmc.diagnostics()
        reward = loc + scale * mcmc.get_samples()["z"].detach()
        with torch.no_grad():
            q = optimal_q(transition, reward, terminal, gamma, state_reward=state_reward)
        chains.append(
            {
                "seed": chain_seed,
                "reward": reward,
                "q": q,
                "accept_rate": float(diag["acceptance rate"]["chain 0"]),
                "mean_accept_prob": accept_stat.value,
                "divergences": len(diag["divergences"]["chain 0"]),
                "step_size": float(kernel.step_size),
                "potential_evals_per_iteration": counter.calls / (num_samples + warmup_steps),
                "runtime_s": runtime,
            }
        )
    return _assemble(chains, settings)


def _assemble(chains: list[dict], settings: dict) -> dict:
    """Pool per-chain samples; derived values and cross-chain diagnostics."""
    reward_chains = torch.stack([chain["reward"] for chain in chains])  # [C, N, *reward_shape]
    q = torch.cat([chain["q"] for chain in chains])
    reward = reward_chains.reshape(-1, *reward_chains.shape[2:])
    mean_greedy_action = q.mean(0).argmax(-1)  # [S]
    value_at_mean_greedy = q.gather(-1, mean_greedy_action.expand(q.shape[0], -1).unsqueeze(-1)).squeeze(-1)
    num_samples = reward_chains.shape[1]
    # Split-R-hat needs >= 2 samples per half chain.
    r_hat = (
        split_gelman_rubin(reward_chains, chain_dim=0, sample_dim=1)
        if num_samples >= 4
        else torch.full(reward_chains.shape[2:], float("nan"), dtype=reward.dtype)
    )
    mean = lambda key: sum(chain[key] for chain in chains) / len(chains)  # noqa: E731
    return {
        "reward": reward,
        "q": q,
        "value": q.amax(-1),
        "value_at_mean_greedy": value_at_mean_greedy,
        "mean_greedy_action": mean_greedy_action,
        "accept_rate": mean("accept_rate"),
        "mean_accept_prob": mean("mean_accept_prob"),
        "divergences": sum(chain["divergences"] for chain in chains),
        "step_size": [chain["step_size"] for chain in chains],
        "potential_evals_per_iteration": mean("potential_evals_per_iteration"),
        "r_hat": r_hat,
        "ess": effective_sample_size(reward_chains, chain_dim=0, sample_dim=1),
        "runtime_s": sum(chain["runtime_s"] for chain in chains),
        "chain_runtime_s": [chain["runtime_s"] for chain in chains],
        "chains": chains,
        "settings": {**settings, "num_chains": len(chains), "chain_seeds": [chain["seed"] for chain in chains]},
    }


def combine_chains(results: list[dict]) -> dict:
    """Pool :func:`nuts_reward_posterior` results of the same problem (e.g. chains run in parallel processes).

    Chains are concatenated in order; ``r_hat``/``ess`` are recomputed across
    all of them; ``runtime_s`` is the summed sampling time (not wall time).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d1
        >>> from torchrl_qvirl.reference import combine_chains, nuts_reward_posterior
        >>> exp = gridworld_d1()
        >>> mdp = exp.mdp
        >>> chains = [nuts_reward_posterior(mdp.transition, mdp.terminal, mdp.gamma, exp.states, exp.actions,
        ...                                 exp.prior_loc, exp.prior_scale, num_samples=5, warmup_steps=5, seed=seed)
        ...           for seed in (0, 1)]                           # e.g. one chain per process
        >>> pooled = combine_chains(chains)
        >>> pooled["reward"].shape, pooled["r_hat"].shape          # R-hat across both chains, per reward
        (torch.Size([10, 9]), torch.Size([9]))
    """
    if not results:
        raise ValueError("combine_chains needs at least one result")
    keys = ("gamma", "alpha", "reward_parameterization", "num_samples", "warmup_steps", "max_tree_depth")
    first = results[0]["settings"]
    for result in results[1:]:
        if any(result["settings"][key] != first[key] for key in keys):
            raise ValueError(f"combine_chains: results differ in settings {keys}")
    return _assemble([chain for result in results for chain in result["chains"]], first)


class _AcceptStatistic:
    """MCMC ``hook_fn`` keeping the running mean NUTS acceptance statistic of the kept samples.

    Pyro resets the kernel's (private) ``_mean_accept_prob`` in ``cleanup()`` at
    the end of ``MCMC.run``, so it is read after every kept sample instead.
    """

    def __init__(self) -> None:
        self.value = float("nan")

    def __call__(self, kernel, params, stage: str, index: int) -> None:
        if stage.startswith("Sample"):
            self.value = float(getattr(kernel, "_mean_accept_prob", float("nan")))


class _CountingPotential:
    """Wraps a potential function and counts its (gradient) evaluations."""

    def __init__(self, fn) -> None:
        self.fn = fn
        self.calls = 0

    def __call__(self, params: dict[str, Tensor]) -> Tensor:
        self.calls += 1
        return self.fn(params)


def _loc_scale(x: Tensor) -> tuple[list, list]:
    return x.mean(0).tolist(), x.std(0).tolist()


def reward_at_mean_greedy(samples: dict) -> Tensor:
    """``[K, S]`` reward per state: ``R_k(s)``, or ``R_k(s, a*(s))`` at the posterior-mean greedy action.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d1
        >>> from torchrl_qvirl.reference import nuts_reward_posterior
        >>> exp = gridworld_d1()                                   # 9 state rewards, only R(5) uncertain a priori
        >>> mdp = exp.mdp
        >>> samples = nuts_reward_posterior(mdp.transition, mdp.terminal, mdp.gamma, exp.states, exp.actions,
        ...                                 exp.prior_loc, exp.prior_scale, num_samples=10, warmup_steps=10, seed=0)
        >>> from torchrl_qvirl.reference import reward_at_mean_greedy
        >>> torch.equal(reward_at_mean_greedy(samples), samples["reward"])   # a state-only reward: R_k(s) itself
        True
    """
    reward = samples["reward"]
    if reward.ndim == 2:
        return reward
    action = samples["mean_greedy_action"].expand(reward.shape[0], -1).unsqueeze(-1)
    return reward.gather(-1, action).squeeze(-1)


def posterior_summary(samples: dict) -> dict:
    """Per-state posterior sample means (``*_loc``) and stds (``*_scale``), nested lists of floats.

    Uses the schema of ``TabularFit.summary`` so QVIRL fits and references compare key by key:

    * ``reward_loc``/``reward_scale`` ``[S]``: ``R(s)`` (``"state"``) or
      ``R(s, a*(s))`` at the posterior-mean greedy action (``"state_action"``);
    * ``reward_sa_loc``/``reward_sa_scale`` ``[S][A]`` (``R(s)`` repeated for ``"state"``);
    * ``value_loc``/``value_scale`` ``[S]``: ``V(s) = max_a Q(s, a)``;
    * ``value_at_mean_greedy_loc``/``..._scale`` ``[S]``: ``Q(s, a*(s))`` (Eq. 6 convention);
    * ``q_loc``/``q_scale`` ``[S][A]``; ``mean_greedy_action`` ``[S]``.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d1
        >>> from torchrl_qvirl.reference import nuts_reward_posterior
        >>> exp = gridworld_d1()                                   # 9 state rewards, only R(5) uncertain a priori
        >>> mdp = exp.mdp
        >>> samples = nuts_reward_posterior(mdp.transition, mdp.terminal, mdp.gamma, exp.states, exp.actions,
        ...                                 exp.prior_loc, exp.prior_scale, num_samples=10, warmup_steps=10, seed=0)
        >>> from torchrl_qvirl.reference import posterior_summary
        >>> summary = posterior_summary(samples)                  # the schema of TabularFit.summary
        >>> len(summary["reward_loc"]), len(summary["q_loc"]), len(summary["q_loc"][0])
        (9, 9, 4)
        >>> summary["reward_loc"][5] == float(samples["reward"][:, 5].mean())
        True
    """
    q = samples["q"]
    reward_sa = samples["reward"]
    if reward_sa.ndim == 2:
        reward_sa = reward_sa.unsqueeze(-1).expand_as(q)
    summary = {}
    for key, value in (
        ("reward", reward_at_mean_greedy(samples)),
        ("reward_sa", reward_sa),
        ("value", samples["value"]),
        ("value_at_mean_greedy", samples["value_at_mean_greedy"]),
        ("q", q),
    ):
        summary[f"{key}_loc"], summary[f"{key}_scale"] = _loc_scale(value)
    summary["mean_greedy_action"] = samples["mean_greedy_action"].tolist()
    return summary


#: Floor on reference stds when standardising errors (terminal/known states).
MIN_REFERENCE_SCALE = 1e-6
#: (QVIRL key, reference key) pairs compared by :func:`compare_to_reference`.
COMPARED_QUANTITIES = (
    ("value", "value"),
    ("value", "value_at_mean_greedy"),
    ("reward", "reward"),
    ("q", "q"),
)


def _compare(loc, scale, ref_loc, ref_scale) -> dict:
    loc, scale = torch.as_tensor(loc, dtype=torch.float64), torch.as_tensor(scale, dtype=torch.float64)
    ref_loc = torch.as_tensor(ref_loc, dtype=torch.float64)
    ref_scale = torch.as_tensor(ref_scale, dtype=torch.float64).clamp_min(MIN_REFERENCE_SCALE)
    standardized = (loc - ref_loc) / ref_scale
    log_ratio = (scale.clamp_min(MIN_REFERENCE_SCALE) / ref_scale).log()
    return {
        "mean_error": (loc - ref_loc).tolist(),
        "standardized_mean_error": standardized.tolist(),
        "scale_ratio": log_ratio.exp().tolist(),
        "summary": {
            "mean_abs_standardized_error": float(standardized.abs().mean()),
            "max_abs_standardized_error": float(standardized.abs().max()),
            "mean_abs_log_scale_ratio": float(log_ratio.abs().mean()),
        },
    }


def compare_to_reference(result: dict, reference: dict, reward_parameterization: str) -> dict:
    """Compare a posterior summary (e.g. ``TabularFit.summary()``) with an MCMC reference file.

    Args:
        result: dict with ``value_loc``/``value_scale``, ``reward_loc``/``reward_scale``
            ``[S]`` and ``q_loc``/``q_scale`` ``[S][A]``; optionally
            ``decisions_at_state`` (``{"state": s, name: {"action": ...}}``).
        reference: the JSON of ``scripts/make_gridworld_reference.py``.
        reward_parameterization: which reference posterior to use; falls back
            to ``"state"`` when the file has no such entry (D.1).

    Returns:
        a dict with ``"reference_parameterization"``, ``"<qvirl>_vs_<reference>"`` (per-state errors),
        ``"decisions"`` and ``"summary"`` (aggregates); per state the mean error, the error in
        reference stds and the std ratio QVIRL / reference.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d1
        >>> from torchrl_qvirl.reference import nuts_reward_posterior
        >>> exp = gridworld_d1()                                   # 9 state rewards, only R(5) uncertain a priori
        >>> mdp = exp.mdp
        >>> samples = nuts_reward_posterior(mdp.transition, mdp.terminal, mdp.gamma, exp.states, exp.actions,
        ...                                 exp.prior_loc, exp.prior_scale, num_samples=10, warmup_steps=10, seed=0)
        >>> from torchrl_qvirl.reference import compare_to_reference, posterior_summary
        >>> reference = {"posteriors": {"state": posterior_summary(samples)}}    # the layout of the reference files
        >>> comparison = compare_to_reference(posterior_summary(samples), reference, "state")
        >>> comparison["reference_parameterization"], comparison["summary"]["reward_vs_reward"]["mean_abs_standardized_error"]
        ('state', 0.0)
    """
    posteriors = reference["posteriors"]
    ref_param = reward_parameterization if reward_parameterization in posteriors else "state"
    ref = posteriors[ref_param]
    out: dict = {"reference_parameterization": ref_param, "summary": {}}
    for key, ref_key in COMPARED_QUANTITIES:
        if f"{key}_loc" not in result:
            continue
        name = f"{key}_vs_{ref_key}"
        out[name] = _compare(
            result[f"{key}_loc"], result[f"{key}_scale"], ref[f"{ref_key}_loc"], ref[f"{ref_key}_scale"]
        )
        out["summary"][name] = out[name].pop("summary")
    decisions = result.get("decisions_at_state")
    ref_decisions = ref.get("decisions_at_state")
    if decisions is not None and ref_decisions is not None:
        out["decisions"] = {
            name: {
                "qvirl": decisions[name]["action"],
                "reference": ref_decisions[name]["action"],
                "match": decisions[name]["action"] == ref_decisions[name]["action"],
            }
            for name in decisions
            if name != "state" and name in ref_decisions
        }
        out["summary"]["decisions_match"] = all(d["match"] for d in out["decisions"].values())
    return out

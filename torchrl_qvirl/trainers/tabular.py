"""Fitting tabular QVIRL on a finite MDP with known dynamics (App. D)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import torch
from tensordict import TensorDictBase

from torchrl_qvirl.planning.tabular import value_iteration
from torchrl_qvirl.modules.encoder import QVIRLEncoder
from torchrl_qvirl.objectives.qvirl import QVIRLLoss
from torchrl_qvirl.trainers.loop import run_loop
from torchrl_qvirl.trainers.update import sum_losses

__all__ = ["StatePrior", "TabularFit", "TiedStatePriorCovariance", "fit_tabular_qvirl", "state_prior",
           "tied_state_prior_covariance"]

RewardParameterization = Literal["state", "state_action"]


@dataclass
class TabularFit:
    """Posterior of a tabular QVIRL fit. Shapes: ``[S, A]`` for Q/reward tables, ``[S]`` per state.

    Per-state summaries are taken at the greedy action a*(s) = argmax_a μ_Q(s, a):
    V(s) = Q(s, a*(s)), and ``reward_loc``/``reward_scale`` are μ_R(s, a*(s)), σ_R(s, a*(s)).
    ``alpha_posterior`` is q(α) of a fit with ``alpha="learn"`` (``None`` for a fixed α).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d1
        >>> from torchrl_qvirl.trainers import fit_tabular_qvirl
        >>> exp = gridworld_d1()
        >>> mdp = exp.mdp
        >>> fit = fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, exp.demonstrations, exp.prior_loc,
        ...                         exp.prior_scale, kl="full", iterations=30, log_every=10, seed=0)
        >>> from torchrl_qvirl.trainers import TabularFit
        >>> isinstance(fit, TabularFit), fit.value_loc.shape             # per state, at the greedy action
        (True, torch.Size([9]))
        >>> torch.equal(fit.value_loc, fit.q_loc.gather(-1, fit.greedy_action.unsqueeze(-1)).squeeze(-1))
        True
        >>> fit.planned_q(kappa=2.0).shape                                # value iteration on mu_R - 2 sigma_R
        torch.Size([9, 4])
    """

    q_loc: torch.Tensor
    q_scale: torch.Tensor
    reward_sa_loc: torch.Tensor
    reward_sa_scale: torch.Tensor
    reward_parameterization: str
    kl: str
    loss: QVIRLLoss
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    alpha_posterior: torch.distributions.LogNormal | None = None

    @property
    def greedy_action(self) -> torch.Tensor:
        return self.q_loc.argmax(-1)

    def _at_greedy(self, table: torch.Tensor) -> torch.Tensor:
        return table.gather(-1, self.greedy_action.unsqueeze(-1)).squeeze(-1)

    @property
    def value_loc(self) -> torch.Tensor:
        return self._at_greedy(self.q_loc)

    @property
    def value_scale(self) -> torch.Tensor:
        return self._at_greedy(self.q_scale)

    @property
    def reward_loc(self) -> torch.Tensor:
        return self._at_greedy(self.reward_sa_loc)

    @property
    def reward_scale(self) -> torch.Tensor:
        return self._at_greedy(self.reward_sa_scale)

    def planned_q(self, kappa: float = 0.0) -> torch.Tensor:
        """Optimal Q ``[S, A]`` under the reward μ_R - κ σ_R (value iteration with the known dynamics).

        κ = 0 is the mean-reward apprentice; κ = 2 the risk-averse "mean - 2 std" one of App. D.1.
        """
        reward = self.reward_sa_loc - kappa * self.reward_sa_scale
        return value_iteration(self.loss.transition, reward, self.loss.terminal, self.loss.gamma)

    def summary(self) -> dict:
        """JSON-ready summary (the schema of ``recipes/gridworld.py``)."""
        tolist = lambda t: [round(float(x), 6) for x in t.reshape(-1)]  # noqa: E731
        num_actions = self.q_loc.shape[-1]
        table = lambda t: [tolist(row) for row in t.reshape(-1, num_actions)]  # noqa: E731
        out = {
            "reward_parameterization": self.reward_parameterization,
            "kl": self.kl,
            "reward_loc": tolist(self.reward_loc),
            "reward_scale": tolist(self.reward_scale),
            "value_loc": tolist(self.value_loc),
            "value_scale": tolist(self.value_scale),
            "q_loc": table(self.q_loc),
            "q_scale": table(self.q_scale),
            "reward_sa_loc": table(self.reward_sa_loc),
            "reward_sa_scale": table(self.reward_sa_scale),
            "train_seconds": round(self.seconds, 3),
        }
        if self.alpha_posterior is not None:  # alpha="learn": q(α) = LogNormal(m, s²)
            low, high = self.loss.alpha_interval(0.9)
            out["alpha_posterior"] = {"log_loc": round(float(self.alpha_posterior.loc), 6),
                                      "log_scale": round(float(self.alpha_posterior.scale), 6),
                                      "mean": round(float(self.alpha_posterior.mean), 6),
                                      "interval_90": [round(low, 6), round(high, 6)]}
        return out


def _state_index(points: TensorDictBase, key="observation") -> torch.Tensor:
    return points.get(key).argmax(-1)


class StatePrior:
    """Per-(s, a) prior moment from a per-state tensor ``values [S]`` (a callable prior for
    :class:`QVIRLLoss`; :func:`~torchrl_qvirl.save_model` saves it by its tensor)."""

    def __init__(self, values: torch.Tensor):
        self.values = torch.as_tensor(values)

    def __call__(self, points: TensorDictBase) -> torch.Tensor:
        return self.values.to(points.get("observation").device)[_state_index(points)]

    def saved_form(self) -> tuple[dict, dict]:
        """``(tensors, numbers)`` that rebuild it: ``StatePrior(**tensors, **numbers)``."""
        return {"values": self.values}, {}


class TiedStatePriorCovariance:
    """Prior covariance of R(s, a) for a state-only reward R(s) ~ N(·, prior_scale[s]²).

    R(s, a) = R(s) + ε(s, a) with ε ~ N(0, tie_scale²): Cov = σ_s² [s = s'] + tie² [(s,a) = (s',a')].
    ``tie_scale → 0`` recovers the exact state-only model (a degenerate Gaussian over S·A).
    """

    def __init__(self, prior_scale: torch.Tensor, tie_scale: float):
        self.prior_scale, self.tie_scale = torch.as_tensor(prior_scale), float(tie_scale)

    def __call__(self, points: TensorDictBase) -> torch.Tensor:
        s = _state_index(points)
        same_state = (s.unsqueeze(-1) == s.unsqueeze(-2)).to(self.prior_scale.dtype)
        scale = self.prior_scale.to(s.device)[s]
        eye = torch.eye(s.shape[0], dtype=self.prior_scale.dtype, device=s.device)
        return same_state * scale.unsqueeze(-1) * scale.unsqueeze(-2) + self.tie_scale**2 * eye

    def saved_form(self) -> tuple[dict, dict]:
        return {"prior_scale": self.prior_scale}, {"tie_scale": self.tie_scale}


def state_prior(values: torch.Tensor) -> StatePrior:
    """Per-(s, a) prior moment from a per-state tensor ``[S]`` (a callable for :class:`QVIRLLoss`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.trainers import state_prior
        >>> prior_loc = state_prior(torch.tensor([0.0, 5.0, 10.0]))       # per state [S = 3]
        >>> points = TensorDict(observation=torch.eye(3)[[2, 0, 2]], batch_size=[3])   # one-hot KL points
        >>> prior_loc(points)                                             # each point's state's value
        tensor([10.,  0., 10.])
    """
    return StatePrior(values)


def tied_state_prior_covariance(prior_scale: torch.Tensor, tie_scale: float) -> TiedStatePriorCovariance:
    """:class:`TiedStatePriorCovariance` (a callable ``prior_covariance`` for :class:`QVIRLLoss`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.trainers import tied_state_prior_covariance
        >>> cov = tied_state_prior_covariance(torch.tensor([2.0, 3.0]), tie_scale=0.5)
        >>> points = TensorDict(observation=torch.eye(2)[[0, 0, 1]], batch_size=[3])   # (s=0, a), (s=0, a'), (s=1, a)
        >>> cov(points)                                                   # sigma_s^2 within a state, + tie^2 on the diagonal
        tensor([[4.2500, 4.0000, 0.0000],
                [4.0000, 4.2500, 0.0000],
                [0.0000, 0.0000, 9.2500]])
    """
    return TiedStatePriorCovariance(prior_scale, tie_scale)


def fit_tabular_qvirl(
    transition: torch.Tensor,
    terminal: torch.Tensor,
    gamma: float,
    demonstrations: TensorDictBase,
    prior_loc: torch.Tensor,
    prior_scale: torch.Tensor,
    *,
    alpha: float | Literal["learn"] = 1.0,
    alpha_prior_loc: float | None = None,
    alpha_prior_scale: float | None = None,
    alpha_init: float | None = None,
    kl: Literal["meanfield", "full"] = "meanfield",
    reward_parameterization: RewardParameterization = "state_action",
    tie_scale: float = 1.0,
    embedding_dim: int = 4,
    embedding_init_std: float = 1.0,
    iterations: int = 10_000,
    lr: float = 0.1,
    final_lr_fraction: float = 0.01,
    seed: int = 0,
    log_every: int = 500,
    checkpoint=None,
) -> TabularFit:
    """Fit tabular QVIRL with known dynamics by full-batch Adam on -ELBO (Eq. 10).

    Args:
        transition: P[s, a, s'] ``[S, A, S]``; terminal: bool ``[S]``; gamma: γ.
        demonstrations: expert transitions ``[N]`` with one-hot ``observation`` ``[N, S]``,
            ``action`` ``[N]`` and ``("next", "terminated")``.
        prior_loc, prior_scale: state-only reward prior ``[S]``.
        alpha: the expert's Boltzmann rationality α, or ``"learn"`` to infer it jointly (a log-normal
            q(α); ``alpha_prior_loc``, ``alpha_prior_scale``, ``alpha_init`` as in :class:`QVIRLLoss`,
            and the fit's ``alpha_posterior``). α trades off against the reward scale in Eq. 9: it is
            identified only through the reward prior's scale (and p(α)).
        reward_parameterization: how the state-only prior enters the S·A KL of Eq. 10:
            ``"state_action"``: every R(s, a) gets the independent prior N(loc[s], scale[s]²);
            ``"state"``: R(s, a) are tied within a state (:func:`tied_state_prior_covariance`),
            which needs ``kl="full"``.
        tie_scale: std of the within-state deviations for ``"state"``.
        embedding_init_std: std of the initial embeddings (small: all Q-values start highly correlated).
        iterations, lr, final_lr_fraction: Adam steps with a cosine decay to ``lr · final_lr_fraction``.
        checkpoint: a :class:`~torchrl_qvirl.trainers.checkpoint.Checkpointer`: the fit runs in the library's
            one loop (:func:`~torchrl_qvirl.trainers.loop.run_loop`) and resumes from it.

    Threads: this function leaves torch's thread count alone. Its small LAPACK calls (the full KL's
    Cholesky of an S·A covariance) are much faster with one OpenMP thread than with several (on this
    stack 0.015 ms vs 7.9 ms for 36x36), so callers should ``torch.set_num_threads(1)`` around it
    (as ``recipes/gridworld.py`` does).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs import gridworld_d1
        >>> from torchrl_qvirl.trainers import fit_tabular_qvirl
        >>> exp = gridworld_d1()
        >>> mdp = exp.mdp
        >>> fit = fit_tabular_qvirl(mdp.transition, mdp.terminal, mdp.gamma, exp.demonstrations, exp.prior_loc,
        ...                         exp.prior_scale, kl="full", iterations=30, log_every=10, seed=0)
        >>> fit.q_loc.shape, fit.reward_sa_scale.shape
        (torch.Size([9, 4]), torch.Size([9, 4]))
        >>> [row["iteration"] for row in fit.history]          # every log_every iterations and the last
        [0, 10, 20, 29]
        >>> sorted(fit.summary())[:4]
        ['kl', 'q_loc', 'q_scale', 'reward_loc']
    """
    if reward_parameterization not in ("state", "state_action"):
        raise ValueError(f"reward_parameterization must be 'state' or 'state_action', got {reward_parameterization!r}")
    if reward_parameterization == "state" and kl != "full":
        raise ValueError("reward_parameterization='state' ties R(s, ·) through a prior covariance: it needs kl='full'")
    if demonstrations.numel() == 0:
        raise ValueError("demonstrations are empty")
    num_states, num_actions = transition.shape[:2]
    generator = torch.Generator().manual_seed(seed)
    encoder = QVIRLEncoder.tabular(
        num_states, num_actions, embedding_dim=embedding_dim, embedding_init_std=embedding_init_std,
        init_scale=float(prior_scale.mean()), generator=generator,
    )
    observations = torch.eye(num_states)
    loss = QVIRLLoss(
        encoder,
        alpha=alpha,
        alpha_prior_loc=alpha_prior_loc,
        alpha_prior_scale=alpha_prior_scale,
        alpha_init=alpha_init,
        gamma=gamma,
        prior_loc=state_prior(prior_loc.float()),
        prior_scale=state_prior(prior_scale.float()),
        prior_covariance=tied_state_prior_covariance(prior_scale.float(), tie_scale)
        if reward_parameterization == "state"
        else None,
        kl=kl,
        transition=transition,
        terminal=terminal,
        state_observations=observations,
    )
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, iterations, eta_min=lr * final_lr_fraction)
    start = time.perf_counter()
    # alpha="learn" draws α from the global generator: seed a fork of it (the caller's stream is left alone)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        history = _optimise(loss, optimizer, scheduler, demonstrations, iterations, log_every, checkpoint)
    seconds = time.perf_counter() - start
    with torch.no_grad():
        _, r_loc, r_scale, _ = loss.tabular_rewards()
    with loss.encoder_network_params.to_module(loss.encoder_network), torch.no_grad():
        q_loc, q_scale, _ = loss.encoder_network.module.table()
    return TabularFit(
        q_loc=q_loc.detach().clone(),
        q_scale=q_scale.detach().clone(),
        reward_sa_loc=r_loc.detach(),
        reward_sa_scale=r_scale.detach(),
        reward_parameterization=reward_parameterization,
        kl=kl,
        loss=loss,
        history=history,
        seconds=seconds,
        alpha_posterior=loss.alpha_posterior() if loss.learn_alpha else None,
    )


def _optimise(loss, optimizer, scheduler, demonstrations, iterations, log_every, checkpoint=None) -> list[dict]:
    """Full-batch Adam steps with the cosine schedule, in the library's one loop (checkpointed when asked)."""

    def update(batch):
        out = loss(batch)
        total = sum_losses(out)  # every loss_* term (loss_alpha_kl too with alpha="learn")
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        scheduler.step()
        return out, total

    def summarise(it, out, total):
        entry = {"loss": total.item(), "expert_accuracy": out["expert_accuracy"].item()}
        if "alpha_mean" in out.keys():
            entry["alpha_mean"] = out["alpha_mean"].item()
        return entry

    stats = run_loop(update, lambda: demonstrations, iterations, stateful={"loss": loss, "optimizer": optimizer,
                     "scheduler": scheduler}, checkpoint=checkpoint, summarise=summarise, log_every=log_every,
                     progress=False)
    return stats["history"]

"""AVRIL (Chan & van der Schaar, 2021) as a TorchRL loss: the closest prior method (Sec. 2.1)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from torchrl_qvirl.functional import gaussian_kl
from torchrl_qvirl.modules.action_box import action_box, scores_state_action_pairs, uniform_box_actions
from torchrl_qvirl.objectives.contrast_actions import ContrastActions
from torchrl_qvirl.objectives.conventions import LossConventionsMixin, unique_keys

__all__ = ["AVRILLoss", "add_next_action"]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def add_next_action(td: TensorDictBase, action_key: NestedKey = "action") -> TensorDictBase:
    """Write ``("next", action_key)``: the demonstrated action of the following row of the same
    trajectory (``traj_id``), and ``("next", "has_action")`` (False on each trajectory's last row,
    where the next action is unknown; the row keeps its own action as a placeholder).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.objectives import add_next_action
        >>> td = TensorDict(action=torch.tensor([0, 1, 1, 0, 1]), traj_id=torch.tensor([0, 0, 0, 1, 1]), batch_size=[5])
        >>> td = add_next_action(td)
        >>> td["next", "action"]                       # each trajectory's last row keeps its own action
        tensor([1, 1, 1, 1, 1])
        >>> td["next", "has_action"].squeeze(-1)
        tensor([ True,  True, False,  True, False])
    """
    traj = td.get("traj_id").reshape(-1)
    action = td.get(action_key)
    same = torch.zeros_like(traj, dtype=torch.bool)
    same[:-1] = traj[1:] == traj[:-1]
    nxt = action.clone()
    nxt[:-1][same[:-1]] = action[1:][same[:-1]]
    td.set(("next", action_key), nxt)
    td.set(("next", "has_action"), same.unsqueeze(-1))
    return td


def _entry(td: TensorDictBase, key: NestedKey, where: str = "") -> torch.Tensor:
    value = td.get(key, default=None)
    if value is None:
        raise KeyError(f"AVRILLoss: {where}batch has no entry {key!r}")
    return value


class AVRILLoss(LossConventionsMixin, LossModule):
    r"""Approximate Variational Reward Imitation Learning.

    A reward encoder q_φ(R | s) = N(μ_φ, σ_φ²) and a Q-network Q_θ are trained jointly on::

        L = -mean log softmax(Q_θ(s, ·))[a]                              (action NLL)
            + mean KL(q_φ(R(s, a)) || N(0, prior_scale²))                (KL to the prior)
            + λ · -mean log q_φ(R = Q_θ(s, a) - γ Q_θ(s', a'))           (TD consistency)

    Defaults follow the reference code (XanderJC/scalable-birl, ``sbirl/models.py``): no discount
    in the TD term (γ = 1), λ = 1, prior N(0, 1), and a' the *demonstrated* next action (rows
    need ``("next", "action")``, see :func:`add_next_action`; rows without one use argmax Q).
    The paper's variant is ``gamma=0.99`` (and ``next_action="max"`` for a' = argmax_a' Q(s', a')).
    Terminated transitions use R = Q(s, a).

    AVRIL-online / dynamics-aware (App. D.3): pass a ``"kl"`` batch (expert + online transitions)
    and the TD and KL terms are evaluated there with a' = argmax Q(s', ·) (no demonstrated next
    action exists for those rows); the action NLL stays on the expert batch.

    Args:
        q_network: writes ``action_value [*B, A]`` from the observation.
        reward_network: writes ``reward_loc`` and ``reward_log_scale``, each ``[*B, 1]`` (a
            state-only reward, the code's default) or ``[*B, A]`` (state-action reward).

    Keyword Args:
        gamma: discount in the TD term (default 1.0, the code's; the paper writes γ).
        lambda_td: weight λ of the TD term (default 1.0).
        prior_scale: std of the N(0, prior_scale²) reward prior (default 1.0).
        reduction: over the rows of each term, as TorchRL's ``BCLoss``: ``"mean"`` (default),
            ``"sum"`` or ``"none"`` (``loss_likelihood [B_E]``, ``loss_kl`` / ``loss_td`` per TD row).
        next_action: ``"demonstrated"`` (default) or ``"max"``.
        contrast: continuous actions (the QVIRL paper's App. B.3 applied to AVRIL), required for a
            ``q_network`` over (s, a) writing ``action_value [*B]`` or ``[*B, 1]``: a
            :class:`~torchrl_qvirl.objectives.ContrastActions` whose ``action_spec`` is the box and
            ``num_contrast_actions`` C the uniform contrasts: the action NLL is a softmax over the expert
            action and C uniform actions; argmax_a' Q(s', a') runs over as many uniform candidates; the
            reward network is state-only (``[*B, 1]``). Its other fields (KL contrasts, a proposal,
            ``num_next_candidates``, face atoms) are QVIRL's and must keep their defaults here.
            ``None`` (default): discrete actions.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.modules.baselines import make_avril_networks
        >>> from torchrl_qvirl.objectives.avril import AVRILLoss, add_next_action
        >>> q_net, r_net = make_avril_networks(4, 2, num_cells=(16,))
        >>> loss = AVRILLoss(q_net, r_net, gamma=0.99)
        >>> n = 6
        >>> demos = TensorDict(observation=torch.randn(n, 4), action=torch.randint(2, (n,)), traj_id=torch.zeros(n, dtype=torch.long),
        ...                    next=TensorDict(observation=torch.randn(n, 4), terminated=torch.zeros(n, 1, dtype=torch.bool),
        ...                                    done=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
        ...                    batch_size=[n])
        >>> out = loss(add_next_action(demos))      # the demonstrated next action a' of the TD term
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_kl', 'loss_likelihood', 'loss_td']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``expert``, ``kl`` sub-TensorDicts; ``action``; ``terminated`` and
        ``has_action`` (read under ``"next"``); the networks' outputs."""

        expert: NestedKey = "expert"
        kl: NestedKey = "kl"
        action: NestedKey = "action"
        terminated: NestedKey = "terminated"
        has_action: NestedKey = "has_action"
        action_value: NestedKey = "action_value"
        reward_loc: NestedKey = "reward_loc"
        reward_log_scale: NestedKey = "reward_log_scale"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_likelihood", "loss_kl", "loss_td", "expert_accuracy", "reward_loc_mean", "reward_scale_mean"]

    q_network: TensorDictModule
    q_network_params: TensorDictParams
    target_q_network_params: TensorDictParams  # TorchRL's detached views (no target network is trained)
    reward_network: TensorDictModule
    reward_network_params: TensorDictParams
    target_reward_network_params: TensorDictParams

    def __init__(
        self,
        q_network: TensorDictModule,
        reward_network: TensorDictModule,
        *,
        gamma: float = 1.0,
        lambda_td: float = 1.0,
        prior_scale: float = 1.0,
        next_action: Literal["demonstrated", "max"] = "demonstrated",
        contrast: ContrastActions | None = None,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ):
        super().__init__()
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        self.reduction = reduction
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if lambda_td < 0:
            raise ValueError(f"lambda_td must be >= 0, got {lambda_td}")
        if prior_scale <= 0:
            raise ValueError(f"prior_scale must be positive, got {prior_scale}")
        if next_action not in ("demonstrated", "max"):
            raise ValueError(f"next_action must be 'demonstrated' or 'max', got {next_action!r}")
        self.continuous = scores_state_action_pairs(q_network, self.tensor_keys.action)
        if contrast is not None and not self.continuous:
            raise ValueError(f"continuous AVRIL needs a Q-network over (s, a): its in_keys {q_network.in_keys} "
                             f"lack the action key {self.tensor_keys.action!r}")
        num_contrast_actions = 100
        if self.continuous:
            if contrast is None:
                raise ValueError("a Q-network over (s, a) (continuous actions) needs action_spec=Bounded(...) "
                                 "to draw the contrast actions: pass contrast=ContrastActions(action_spec=...)")
            if not isinstance(contrast, ContrastActions):
                raise TypeError(f"contrast must be a ContrastActions, got {type(contrast).__name__}")
            prob = contrast.contrast_boundary_prob  # checked: a nonzero tensor, or a float
            given = [name for name, set_ in (("kl_contrast_actions", bool(contrast.kl_contrast_actions)),
                                             ("proposal", contrast.proposal is not None),
                                             ("num_next_candidates", contrast.num_next_candidates is not None),
                                             ("contrast_boundary_prob", isinstance(prob, torch.Tensor) or bool(prob)))
                     if set_]
            if given:
                raise ValueError(f"AVRILLoss draws uniform contrasts only (ContrastActions' action_spec and "
                                 f"num_contrast_actions); {', '.join(given)} are QVIRLLoss's")
            low, high = action_box(contrast.action_spec)
            self.register_buffer("action_low", low)
            self.register_buffer("action_high", high)
            num_contrast_actions = contrast.num_contrast_actions
        self.num_contrast_actions = int(num_contrast_actions)
        self.convert_to_functional(q_network, "q_network")
        self.convert_to_functional(reward_network, "reward_network")
        self.gamma, self.lambda_td, self.prior_scale = float(gamma), float(lambda_td), float(prior_scale)
        self.next_action = next_action

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _draws_random_numbers(self) -> bool:
        """Continuous actions draw the contrast actions and next-state candidates."""
        return self.continuous

    @property
    def in_keys(self):
        """The entries :meth:`forward` reads from an expert batch (an ``"expert"`` / ``"kl"`` split is
        optional): the networks' observation entries, the action, ``("next", <observation>)`` and
        ``("next", terminated)``; with ``next_action="demonstrated"`` also ``("next", action)`` and
        ``("next", has_action)`` (written by :func:`add_next_action`)."""
        keys = self.tensor_keys
        obs = [k for k in self.q_network.in_keys if k != keys.action]
        out = obs + [keys.action] + [k for k in self.reward_network.in_keys if k != keys.action]
        out += [("next", k) for k in obs] + [("next", keys.terminated)]
        if self.next_action == "demonstrated":
            out += [("next", keys.action), ("next", keys.has_action)]
        return unique_keys(out)

    def _q(self, td: TensorDictBase) -> torch.Tensor:
        """Discrete: ``Q(s, ·) [*B, A]``. Continuous: ``Q(s, a) [*B]`` at ``td``'s action."""
        td = td.select(*self.q_network.in_keys).copy()
        with self.q_network_params.to_module(self.q_network):
            q = self.q_network(td).get(self.tensor_keys.action_value)
        if self.continuous and q.shape == (*td.batch_size, 1):
            q = q.squeeze(-1)
        return q

    def _uniform_actions(self, batch_shape) -> torch.Tensor:
        return uniform_box_actions(self.action_low, self.action_high, batch_shape, self.num_contrast_actions)

    def _q_candidates(self, td: TensorDictBase, actions: torch.Tensor) -> torch.Tensor:
        """Continuous: ``Q(s, a_n) [*B, N]`` for candidates ``actions [*B, N, act]``."""
        obs_keys = [k for k in self.q_network.in_keys if k != self.tensor_keys.action]
        cand = td.select(*obs_keys).unsqueeze(-1).expand(*td.batch_size, actions.shape[-2]).clone(False)
        cand.set(self.tensor_keys.action, actions)
        return self._q(cand)

    def _continuous_action(self, td: TensorDictBase, key) -> torch.Tensor:
        action = td.get(key, default=None)
        if action is None:
            raise KeyError(f"AVRILLoss: batch has no entry {key!r}")
        if action.shape != (*td.batch_size, self.action_low.shape[-1]):
            raise ValueError(f"continuous action must be {(*td.batch_size, self.action_low.shape[-1])}, got {tuple(action.shape)}")
        return action.to(self.action_low.dtype)

    def _reward(self, td: TensorDictBase, action: torch.Tensor):
        td = td.select(*self.reward_network.in_keys).copy()
        with self.reward_network_params.to_module(self.reward_network):
            td = self.reward_network(td)
        loc, log_scale = td.get(self.tensor_keys.reward_loc), td.get(self.tensor_keys.reward_log_scale)
        if loc.shape[-1] != 1 and action is not None:  # discrete state-action reward
            loc, log_scale = loc.gather(-1, action.unsqueeze(-1)), log_scale.gather(-1, action.unsqueeze(-1))
        return loc.squeeze(-1), log_scale.squeeze(-1)

    def _action(self, td: TensorDictBase, key) -> torch.Tensor:
        action = td.get(key, default=None)
        if action is None:
            raise KeyError(f"AVRILLoss: batch has no entry {key!r}")
        if action.shape == (*td.batch_size, 1):
            action = action.squeeze(-1)
        if action.is_floating_point() or action.shape != td.batch_size:
            raise ValueError(f"AVRILLoss needs categorical integer actions [B], got {action.dtype} {tuple(action.shape)}")
        return action.long()

    def _demonstrated_next(self, next_td: TensorDictBase) -> torch.Tensor:
        """``("next", "has_action")`` after checking that add_next_action ran."""
        has = next_td.get(self.tensor_keys.has_action, default=None)
        if next_td.get(self.tensor_keys.action, default=None) is None or has is None:
            raise KeyError("next_action='demonstrated' needs ('next', 'action') and ('next', 'has_action'): call add_next_action")
        return has

    def _td_and_kl(self, td: TensorDictBase, use_demonstrated: bool):
        """Per-row TD term −log q(R = Q(s, a) − γ Q(s', a')) and KL ``[B]``, plus the reward moments."""
        keys = self.tensor_keys
        next_td = _entry(td, "next")
        if self.continuous:
            self._continuous_action(td, keys.action)  # validates the shape
            action = None
            q_sa = self._q(td)
            # a' = argmax over uniform candidates, scored only on rows without a demonstrated a'.
            need = torch.ones(td.batch_size, dtype=torch.bool, device=q_sa.device)
            q_next_a = torch.zeros_like(q_sa)
            if use_demonstrated:
                need = ~self._demonstrated_next(next_td).reshape(td.batch_size)
                q_next_a = self._q(next_td.select(*self.q_network.in_keys))
            if need.any():
                rows = need.nonzero().squeeze(-1)
                q_next = self._q_candidates(next_td[rows], self._uniform_actions(rows.shape))
                q_max = q_next.gather(-1, q_next.detach().argmax(-1, keepdim=True)).squeeze(-1)
                q_next_a = q_next_a.index_put((rows,), q_max)
        else:
            action = self._action(td, keys.action)
            q_sa = self._q(td).gather(-1, action.unsqueeze(-1)).squeeze(-1)
            q_next = self._q(next_td)
            next_a = q_next.detach().argmax(-1)
            if use_demonstrated:
                has = self._demonstrated_next(next_td).reshape(next_a.shape)
                next_a = torch.where(has, self._action(next_td, keys.action), next_a)
            q_next_a = q_next.gather(-1, next_a.unsqueeze(-1)).squeeze(-1)
        terminated = _entry(next_td, keys.terminated, "('next', ...) ").reshape(q_sa.shape)
        reward_sample = q_sa - self.gamma * (~terminated).to(q_sa.dtype) * q_next_a
        loc, log_scale = self._reward(td, action)
        log_q = -0.5 * ((reward_sample - loc) / log_scale.exp()).pow(2) - log_scale - _HALF_LOG_2PI
        kl = gaussian_kl(loc, log_scale.exp(), 0.0, self.prior_scale)
        return -log_q, kl, loc, log_scale.exp()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        expert = tensordict.get(keys.expert, default=None)
        if expert is None:
            expert = tensordict
        if expert.batch_dims != 1 or expert.batch_size[0] == 0:
            raise ValueError(f"expert batch must be a non-empty [B] TensorDict, got batch_size={tuple(expert.batch_size)}")
        if self.continuous:  # softmax over the expert action and uniform contrast actions (App. B.3)
            expert_action = self._continuous_action(expert, keys.action)
            candidates = torch.cat([expert_action.unsqueeze(-2), self._uniform_actions(expert.batch_size)], -2)
            q = self._q_candidates(expert, candidates)
            action = torch.zeros(expert.batch_size, dtype=torch.long, device=q.device)
        else:
            action = self._action(expert, keys.action)
            q = self._q(expert)
        nll = -torch.log_softmax(q, -1).gather(-1, action.unsqueeze(-1)).squeeze(-1)
        kl_td = tensordict.get(keys.kl, default=None) if expert is not tensordict else None
        if kl_td is not None and kl_td.batch_size.numel() > 0:  # AVRIL-online (App. D.3)
            td_term, kl, loc, scale = self._td_and_kl(kl_td, use_demonstrated=False)
        else:
            td_term, kl, loc, scale = self._td_and_kl(expert, use_demonstrated=self.next_action == "demonstrated")
        with torch.no_grad():
            accuracy = (q.argmax(-1) == action).float().mean()
        reduce = {"mean": torch.mean, "sum": torch.sum, "none": lambda x: x}[self.reduction]
        return TensorDict(
            {
                "loss_likelihood": reduce(nll),
                "loss_kl": reduce(kl),
                "loss_td": self.lambda_td * reduce(td_term),
                "expert_accuracy": accuracy,
                "reward_loc_mean": loc.detach().mean(),
                "reward_scale_mean": scale.detach().mean(),
            },
            batch_size=[],
        )

"""QVIRLLoss with continuous actions (App. B.3): the sampled action sets and their encoder calls.

Eq. 9's contrast set, Eq. 6's next-state argmax over sampled candidates, and Eq. 10's KL at sampled
actions (their next states recorded or simulated) all replace "every action" by actions drawn from the
box (:func:`~torchrl_qvirl.modules.action_box.uniform_box_actions`, or proposed by a policy). This mixin
holds those draws and the grouped encoder calls that score them; :class:`~torchrl_qvirl.objectives.QVIRLLoss`
uses it (its attributes, set from its :class:`~torchrl_qvirl.objectives.ContrastActions`: ``action_low/high``,
``num_contrast_actions``, ``num_next_candidates``, ``kl_contrast_*``, ``contrast_boundary_prob``, ``_proposal``;
and ``kernel``, ``gamma``).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_qvirl.functional import reward_moments
from torchrl_qvirl.modules.action_box import uniform_box_actions
from torchrl_qvirl.objectives.entries import get_entry as _get

__all__ = ["ContinuousCandidatesMixin"]


class ContinuousCandidatesMixin:
    """The continuous-action parts of :class:`~torchrl_qvirl.objectives.QVIRLLoss` (see the module)."""

    def _uniform_actions(self, batch_shape, num: int | None = None) -> torch.Tensor:
        """``num`` (default ``num_contrast_actions``) actions per row from the box, uniform with
        ``contrast_boundary_prob`` atoms on its faces: ``[*batch_shape, num, act]``."""
        num = self.num_contrast_actions if num is None else num
        return uniform_box_actions(self.action_low, self.action_high, batch_shape, num,
                                   boundary_prob=self.contrast_boundary_prob)

    def _candidate_posterior(self, td: TensorDictBase, actions: torch.Tensor):
        """Continuous actions: (μ_Q, σ_Q, e) at (s, a_n) for candidates ``actions [*B, N, act]``:
        ``[*B, N]``, ``[*B, N]``, ``[*B, N, E]``."""
        action_key = self.tensor_keys.action
        obs_keys = [k for k in self.encoder_network.in_keys if k != action_key]
        n = actions.shape[-2]
        cand = td.select(*obs_keys).unsqueeze(-1).expand(*td.batch_size, n).clone(False)
        cand.set(action_key, actions)
        return self._posterior(cand)

    def _score_groups(self, groups):
        """Continuous actions: (μ_Q, σ_Q, e) ``[n, N]``, ``[n, N]``, ``[n, N, E]`` for each group
        ``(td [n], actions [n, N, act])``. A :meth:`QVIRLEncoder.mlp` encoder scores all groups in
        one pass with its first layer factorised (``score_candidate_groups``); any other encoder
        is called once per group on an expanded TensorDict."""
        module = self.encoder_network.module
        action_key = self.tensor_keys.action
        obs_keys = [k for k in self.encoder_network.in_keys if k != action_key]
        if getattr(module, "scores_candidate_groups", False) and len(obs_keys) == 1:
            inputs = [(_get(td, obs_keys[0], "encoder input"), actions) for td, actions in groups]
            with self.encoder_network_params.to_module(self.encoder_network):
                return module.score_candidate_groups(inputs)
        return [self._candidate_posterior(td, actions) for td, actions in groups]

    def _continuous_moments(self, expert: TensorDictBase, kl_td: TensorDictBase):
        """All encoder outputs of one continuous-action step (App. B.3).

        Returns ``(expert [B_E, 1+C], (kl_taken [B_KL], kl_next [B_KL], kl_contrast [B_KL, M] or None))``,
        each a (μ_Q, σ_Q, e) triple: Eq. 9 over the expert action and C contrast actions (uniform, the
        first ``num_proposed_contrast`` of them drawn from the ``proposal`` policy at s); Eq. 15 at the
        recorded (s, a) and at â' = argmax of μ_Q(s', ·) over ``num_next_candidates`` candidates
        (Eq. 6; uniform, the first replaced by the proposal's deterministic action at s'), plus the
        ``kl_contrast_actions``. The argmax is scored without autograd and only
        â' is re-scored with it: the same values and gradients as scoring all C with autograd
        (the gather passes gradient to â' alone), without C backward rows per transition.
        """
        keys = self.tensor_keys
        action = _get(expert, keys.action, "expert")
        contrast = self._uniform_actions(expert.batch_size)
        next_td = _get(kl_td, "next", "KL")
        next_action = self._greedy_next_action(next_td)
        proposal = self._proposal[0]
        if proposal is not None and self.num_proposed_contrast:  # App. B.3: the apprentice proposes contrasts
            with torch.no_grad():
                drawn = proposal.get_dist(expert.select(*proposal.in_keys).copy()).sample((self.num_proposed_contrast,))
            contrast = torch.cat([drawn.movedim(0, -2), contrast[..., self.num_proposed_contrast:, :]], -2)
        expert_actions = torch.cat([action.unsqueeze(-2).to(self.action_low.dtype), contrast.to(self.action_low.dtype)], -2)
        kl_actions = _get(kl_td, keys.action, "KL").unsqueeze(-2).to(self.action_low.dtype)
        if self.kl_contrast_actions and self.kl_contrast_next == "recorded":
            kl_actions = torch.cat([kl_actions, self._uniform_actions(kl_td.batch_size, self.kl_contrast_actions)], -2)
        groups = [(expert, expert_actions), (kl_td, kl_actions), (next_td, next_action)]
        simulated = self._simulated_contrast_groups(kl_td) if self.kl_contrast_next == "simulated" else None
        if simulated is not None:
            groups += simulated[1:]
        scored = self._score_groups(groups)
        expert_q, (k_loc, k_scale, k_e), (n_loc, n_scale, n_e) = scored[:3]
        taken = (k_loc[..., 0], k_scale[..., 0], k_e[..., 0, :])
        greedy_next = (n_loc[..., 0], n_scale[..., 0], n_e[..., 0, :])
        contrast = None
        if simulated is not None:
            rows, (c_loc, c_scale, c_e), (s_loc, s_scale, s_e) = simulated[0], scored[3], scored[4]
            shape = c_loc.shape  # [V, M]
            contrast = ("simulated", rows, (c_loc, c_scale, c_e),
                        (s_loc.reshape(shape), s_scale.reshape(shape), s_e.reshape(*shape, -1)))
        elif self.kl_contrast_actions and self.kl_contrast_next == "recorded":
            contrast = (k_loc[..., 1:], k_scale[..., 1:], k_e[..., 1:, :])
        return expert_q, (taken, greedy_next, contrast)

    def _simulated_contrast_groups(self, kl_td: TensorDictBase):
        """``kl_contrast_next="simulated"``: ``(rows [V], (td [V], a_m [V, M, act]), (s'_m td [V·M], â'_m [V·M, 1, act]))``
        for the V rows that carry simulator branches, or None when none does."""
        from torchrl_qvirl.envs.simulated_contrasts import CONTRAST_ACTION_KEY, CONTRAST_NEXT_OBSERVATION_KEY

        actions = kl_td.get(CONTRAST_ACTION_KEY, default=None)
        if actions is None:
            source = kl_td.get("source", default=None)
            if source is not None and bool((source == 0).all()):  # demonstrations only: no simulator branches
                return None
            raise KeyError(f"kl_contrast_next='simulated' needs {CONTRAST_ACTION_KEY!r} and {CONTRAST_NEXT_OBSERVATION_KEY!r} "
                           "entries in the KL batch (collect with torchrl_qvirl.envs.SimulatedContrastActions)")
        valid = kl_td.get("contrast_valid", default=None)
        rows = (valid.reshape(-1).nonzero().squeeze(-1) if valid is not None
                else torch.arange(kl_td.batch_size[0], device=actions.device))
        if rows.numel() == 0:
            return None
        if actions.shape[-2] != self.kl_contrast_actions:
            raise ValueError(f"the KL rows carry {actions.shape[-2]} simulated contrast actions, the loss has "
                             f"kl_contrast_actions={self.kl_contrast_actions}")
        obs_keys = [k for k in self.encoder_network.in_keys if k != self.tensor_keys.action]
        if len(obs_keys) != 1:
            raise ValueError("kl_contrast_next='simulated' needs an encoder over one observation entry and the action")
        sub = kl_td[rows]
        next_obs = _get(sub, CONTRAST_NEXT_OBSERVATION_KEY, "KL")
        num_rows, num = next_obs.shape[:2]
        branch_td = TensorDict({obs_keys[0]: next_obs.reshape(num_rows * num, *next_obs.shape[2:])},
                               batch_size=[num_rows * num])
        return rows, (sub, actions[rows].to(self.action_low.dtype)), (branch_td, self._greedy_next_action(branch_td))

    def _greedy_next_action(self, next_td: TensorDictBase) -> torch.Tensor:
        """Continuous actions: â' = argmax of μ_Q(s', ·) (Eq. 6) over ``num_next_candidates`` box draws, the
        first replaced by the ``proposal``'s deterministic action at s' when one is set (App. B.3), scored
        without autograd: ``[B, 1, act]``."""
        candidates = self._uniform_actions(next_td.batch_size, self.num_next_candidates)
        proposal = self._proposal[0]
        with torch.no_grad():
            if proposal is not None:
                greedy = proposal.get_dist(next_td.select(*proposal.in_keys).copy()).deterministic_sample
                candidates = torch.cat([greedy.unsqueeze(-2), candidates[..., 1:, :]], -2)
            next_loc = self._score_groups([(next_td, candidates)])[0][0]
        pick = next_loc.argmax(-1)[..., None, None].expand(*next_td.batch_size, 1, candidates.shape[-1])
        return candidates.gather(-2, pick)

    def _contrast_rewards(self, contrast_q, n_loc, n_scale, n_e, terminated):
        """Reward moments of M uniform actions at each KL row's state (their Q moments
        ``contrast_q`` ``[B, M]``), with the recorded next state's greedy (μ_Q, σ_Q, e) standing in
        for theirs: ``(r_loc, r_scale)``, each ``[B, M]``."""
        c_loc, c_scale, c_e = contrast_q
        cross = self.kernel(c_e, n_e.unsqueeze(-2)).squeeze(-1)  # [B, M]
        expand = lambda x: x.unsqueeze(-1).expand_as(c_loc)  # noqa: E731
        return reward_moments(c_loc, c_scale, expand(n_loc), expand(n_scale), cross, self.gamma, expand(terminated))

    def _simulated_contrast_rewards(self, contrast_q):
        """``kl_contrast_next="simulated"``: reward moments (Lemma 1) of the M branched actions at each of the
        V rows, each with its own simulated next state's greedy (μ_Q, σ_Q, e), non-terminal:
        ``(r_loc [V, M], r_scale [V, M], rows [V])``."""
        _, rows, (c_loc, c_scale, c_e), (s_loc, s_scale, s_e) = contrast_q
        cross = self.kernel(c_e.unsqueeze(-2), s_e.unsqueeze(-2)).squeeze(-1).squeeze(-1)  # [V, M]
        return (*reward_moments(c_loc, c_scale, s_loc, s_scale, cross, self.gamma,
                                torch.zeros_like(c_loc, dtype=torch.bool)), rows)

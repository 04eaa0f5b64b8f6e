"""QVIRLLoss's reward posterior and its KL to the prior (Lemma 1 / Eq. 15, Eq. 10).

R = A Q (App. A): from the Q moments of each transition's (s, a) and (s', â') the reward's mean, std and,
for ``kl="full"``, covariance; with known tabular dynamics over all S·A pairs at once (Eq. 8). Then the
KL of those rewards to the prior, per point (mean-field) or joint (full).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_qvirl.functional import gaussian_kl, gaussian_kl_full, reward_moments, tabular_reward_moments, transition_reward_covariance
from torchrl_qvirl.objectives.conventions import under_sampling_mode
from torchrl_qvirl.objectives.entries import get_entry as _get

__all__ = ["KERNEL_NUGGET", "RewardTermsMixin"]

#: Weight of the identity mixed into kernel matrices used as full covariances: keeps Σ_Q
#: positive definite when embeddings coincide, while keeping a unit diagonal.
KERNEL_NUGGET = 1e-4


class RewardTermsMixin:
    """The reward moments and KL terms of :class:`~torchrl_qvirl.objectives.QVIRLLoss` (see the module)."""

    def _prior_moments(self, points: TensorDictBase, like: torch.Tensor):
        def resolve(value):
            if callable(value):
                out = value(points)
            else:
                out = torch.as_tensor(value, dtype=like.dtype, device=like.device)
            return out.to(like.dtype).expand_as(like)

        return resolve(self.prior_loc), resolve(self.prior_scale)

    def _transition_rewards(self, td: TensorDictBase, continuous_moments=None, covariance: bool = True,
                            discrete_moments=None):
        """Reward moments (Eq. 15) of the transitions in ``td`` ``[B]``: (points, μ_R, σ_R, cov_R or None,
        the ``kl_contrast_actions``' ``(μ_R, σ_R, rows)``: ``[B, M]`` each and None, or ``[V, M]`` for the
        rows ``[V]`` with simulator branches; or None). Continuous actions take the
        Q moments from :meth:`_continuous_moments` (``continuous_moments``); discrete actions take
        ``discrete_moments`` = ((μ_Q, σ_Q, e) at s, the same at s'), each ``[B, A(, E)]``, when the
        caller computed them (one grouped encoder call), else call the encoder here."""
        take = lambda x, i: x.gather(-1, i.unsqueeze(-1)).squeeze(-1)  # noqa: E731
        take_emb = lambda x, i: x.gather(-2, i[..., None, None].expand(*i.shape, 1, x.shape[-1])).squeeze(-2)  # noqa: E731
        next_td = _get(td, "next", "KL")
        contrast_q = None
        if self.continuous:
            (q_loc, q_scale, e), (n_loc, n_scale, n_e), contrast_q = continuous_moments
            idx = _get(td, self.tensor_keys.action, "KL")
        else:
            if discrete_moments is None:
                discrete_moments = self._posterior_groups([td, next_td])
            (loc, scale, emb), (next_loc, next_scale, next_emb) = discrete_moments
            idx = self._action_index(_get(td, self.tensor_keys.action, "KL"), loc.shape[-1], td.batch_size)
            q_loc, q_scale, e = take(loc, idx), take(scale, idx), take_emb(emb, idx)
            next_idx = next_loc.detach().argmax(-1)  # â' = argmax μ_Q(s', ·) (Eq. 6)
            n_loc, n_scale, n_e = take(next_loc, next_idx), take(next_scale, next_idx), take_emb(next_emb, next_idx)
        terminated = _get(next_td, self.tensor_keys.terminated, "KL ('next')")
        if terminated.shape == (*td.batch_size, 1):
            terminated = terminated.squeeze(-1)
        cross = self.kernel(e.unsqueeze(-2), n_e.unsqueeze(-2)).squeeze(-1).squeeze(-1)
        r_loc, r_scale = reward_moments(q_loc, q_scale, n_loc, n_scale, cross, self.gamma, terminated)
        contrast = None
        if contrast_q is not None and contrast_q[0] == "simulated":
            contrast = self._simulated_contrast_rewards(contrast_q)
        elif contrast_q is not None:
            contrast = (*self._contrast_rewards(contrast_q, n_loc, n_scale, n_e, terminated), None)
        r_cov = None
        if self.kl == "full" and covariance:
            joint = torch.cat([e, n_e], dim=-2)
            corr = self._nugget(self.kernel(joint, joint))
            r_cov = transition_reward_covariance(q_scale, n_scale, corr, self.gamma, terminated)
        points = TensorDict(
            {k: td.get(k) for k in self.encoder_network.in_keys} | {self.tensor_keys.action: idx},
            batch_size=td.batch_size,
        )
        return points, r_loc, r_scale, r_cov, contrast

    @staticmethod
    def _nugget(corr: torch.Tensor) -> torch.Tensor:
        eye = torch.eye(corr.shape[-1], dtype=corr.dtype, device=corr.device)
        return (1.0 - KERNEL_NUGGET) * corr + KERNEL_NUGGET * eye

    @under_sampling_mode
    def tabular_rewards(self):
        """Reward posterior of every (s, a) under known dynamics (Lemma 1):
        ``(points [S·A], r_loc [S, A], r_scale [S, A], r_cov [S·A, S·A])``."""
        if not self.known_dynamics:
            raise RuntimeError("tabular_rewards needs known dynamics (transition=...)")
        obs = self.state_observations
        td = TensorDict({self.encoder_network.in_keys[0]: obs}, batch_size=obs.shape[:1])
        loc, scale, emb = self._posterior(td)
        num_states, num_actions = loc.shape
        flat_emb = emb.reshape(num_states * num_actions, -1)
        corr = self._nugget(self.kernel(flat_emb, flat_emb))
        r_loc, r_scale, r_cov = tabular_reward_moments(
            loc, scale, corr, self.transition, self.gamma, self.terminal, return_cov=True
        )
        points = TensorDict(
            {
                self.encoder_network.in_keys[0]: obs.repeat_interleave(num_actions, dim=0),
                self.tensor_keys.action: torch.arange(num_actions, device=obs.device).repeat(num_states),
            },
            batch_size=[num_states * num_actions],
        )
        return points, r_loc, r_scale, r_cov

    def _kl_terms(self, points, r_loc, r_scale, r_cov, weight=None):
        """Per-point KL_i (mean-field, ``[N]``; w_i KL_i with weights) or the joint KL (full, a scalar;
        times mean w)."""
        prior_loc, prior_scale = self._prior_moments(points, r_loc)
        if self.kl == "meanfield":
            kl = gaussian_kl(r_loc, r_scale, prior_loc, prior_scale)
            return kl * weight if weight is not None else kl
        if self.prior_covariance is not None:
            prior_cov = self.prior_covariance(points).to(r_cov.dtype)
        else:
            prior_cov = torch.diag_embed(prior_scale.pow(2))
        kl = gaussian_kl_full(r_loc, r_cov, prior_loc, prior_cov)
        if weight is not None:
            kl = kl * weight.mean()
        return kl

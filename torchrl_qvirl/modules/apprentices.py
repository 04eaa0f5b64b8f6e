"""The paper's pair of apprentices over one posterior (Sec. 4.3): QVIRL-mean (κ = 0) and QVIRL-RA (the
q-quantile of the Q-posterior, κ = −Φ⁻¹(q)), as candidate-argmax actors or as TanhNormal policies with
their actor losses."""
from __future__ import annotations

import copy
from collections.abc import Sequence

from torchrl_qvirl.modules.actor import QVIRLActor, risk_coefficient
from torchrl_qvirl.modules.normalization import InputStandardizer
from torchrl_qvirl.modules.policy import make_posterior_policy

__all__ = ["candidate_apprentices", "policy_apprentices"]


def candidate_apprentices(encoder, *, quantile: float, **candidates) -> dict:
    """``{"QVIRL-mean", "QVIRL-RA"}``: :class:`~torchrl_qvirl.modules.QVIRLActor` over ``encoder``, the argmax
    of μ_Q and of the ``quantile``-quantile of the posterior, over the candidates ``candidates`` (the actor's
    keyword arguments: ``spec``, ``num_candidates``, ``boundary_prob``, ``proposal``, ...). Each maps
    ``observation [*B, obs]`` to ``action [*B, act]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_qvirl import QVIRLEncoder
        >>> from torchrl_qvirl.modules import candidate_apprentices
        >>> encoder = QVIRLEncoder.mlp(5, None, action_dim=2, num_cells=(16,))
        >>> actors = candidate_apprentices(encoder, quantile=0.1, spec=Bounded(-1.0, 1.0, shape=(2,)), num_candidates=8)
        >>> sorted(actors)
        ['QVIRL-RA', 'QVIRL-mean']
        >>> actors["QVIRL-RA"](TensorDict(observation=torch.randn(3, 5), batch_size=[3]))["action"].shape
        torch.Size([3, 2])
    """
    return {"QVIRL-mean": QVIRLActor(encoder, mode="mean", **candidates),
            "QVIRL-RA": QVIRLActor(encoder, mode="quantile", quantile=quantile, **candidates)}


def policy_apprentices(obs_dim: int, action_spec, encoder, *, quantile: float, num_cells: Sequence[int] = (128, 128),
                       activation: str = "relu", standardizer: InputStandardizer | None = None,
                       alpha_init: float = 0.1, fixed_alpha: bool = False) -> tuple[dict, dict]:
    """``(policies, losses)``, both keyed ``"QVIRL-mean"`` and ``"QVIRL-RA"``: fresh TanhNormal policies
    (:func:`~torchrl_qvirl.modules.make_posterior_policy`, ``observation [*B, obs_dim]`` → ``action [*B, act]``,
    each with its own copy of ``standardizer``) and their
    :class:`~torchrl_qvirl.objectives.PosteriorPolicyLoss` on the frozen ``encoder`` (E_π[μ_Q − κσ_Q] + entropy;
    κ = 0 and κ = −Φ⁻¹(``quantile``)).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_qvirl import QVIRLEncoder
        >>> from torchrl_qvirl.modules import policy_apprentices
        >>> encoder = QVIRLEncoder.mlp(5, None, action_dim=2, num_cells=(16,))
        >>> policies, losses = policy_apprentices(5, Bounded(-1.0, 1.0, shape=(2,)), encoder, quantile=0.1, num_cells=(16,))
        >>> round(losses["QVIRL-RA"].kappa, 4), losses["QVIRL-mean"].kappa
        (1.2816, 0.0)
        >>> policies["QVIRL-mean"](TensorDict(observation=torch.randn(3, 5), batch_size=[3]))["action"].shape
        torch.Size([3, 2])
    """
    from torchrl_qvirl.objectives.posterior_policy import PosteriorPolicyLoss  # objectives import modules

    kappas = {"QVIRL-mean": 0.0, "QVIRL-RA": risk_coefficient("quantile", quantile=quantile)}
    policies, losses = {}, {}
    for name, kappa in kappas.items():
        policies[name] = make_posterior_policy(obs_dim, action_spec, num_cells=tuple(num_cells), activation=activation,
                                               standardizer=copy.deepcopy(standardizer))
        losses[name] = PosteriorPolicyLoss(policies[name], encoder, kappa=kappa, alpha_init=alpha_init,
                                           fixed_alpha=fixed_alpha)
    return policies, losses

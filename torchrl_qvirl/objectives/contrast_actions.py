"""The continuous-action settings of App. B.3 as one value: :class:`ContrastActions`.

With continuous actions, "every action" in Eq. 9 (the likelihood's softmax), Eq. 6 (the next-state
argmax) and Eq. 10 (the KL over S×A) is replaced by actions drawn from the action box, or proposed by a
policy. :class:`~torchrl_qvirl.objectives.QVIRLLoss` (and :class:`~torchrl_qvirl.objectives.AVRILLoss`,
for its uniform contrasts) take them as ``contrast=ContrastActions(...)``; the draws themselves are made
by :class:`~torchrl_qvirl.objectives.continuous_candidates.ContinuousCandidatesMixin`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict.nn import TensorDictModule
from torchrl.data.tensor_specs import Bounded

from torchrl_qvirl.modules.action_box import action_box, check_boundary_prob

__all__ = ["ContrastActions"]


@dataclass(frozen=True, eq=False)
class ContrastActions:
    """The sampled action sets of a continuous-action loss (App. B.3), checked on construction.

    Frozen (derive variants with :func:`dataclasses.replace`); compared by identity, since it may hold a
    tensor and a policy module. ``act`` below is the action dimension of ``action_spec``.

    Attributes:
        action_spec: the ``Bounded`` box every sampled action is drawn from (an env's action spec; a
            batched env's ``[*B, act]`` spec gives one action's box ``[act]``). Required.
        num_contrast_actions: C ≥ 1, Eq. 9's contrast actions per expert row: the softmax runs over
            the expert action plus C actions drawn uniformly from the box (``[B_E, 1 + C, act]``).
            Default 100, the paper's.
        kl_contrast_actions: M ≥ 0. App. B.3 replaces the action space by the sampled actions "in all
            equations", Eq. 10's KL over S×A included: with M > 0 each KL row (s, a, s') adds the
            mean-field KL of R(s, a_m) ≈ Q(s, a_m) − γ Q(s', â') at M actions a_m (``[B_KL, M, act]``).
            Default 0: the KL runs over recorded (s, a) only.
        kl_contrast_weight: ≥ 0, the weight of those M terms per row, each weighted
            ``kl_contrast_weight / M`` (so the M actions count as ``kl_contrast_weight`` extra actions
            of the state). Default 1.
        kl_contrast_next: where each a_m's next state comes from. ``"recorded"`` (default): the M
            actions are uniform draws and the row's recorded next state s' stands in for each a_m's
            (one short control step apart). ``"simulated"`` (needs M > 0): the M actions and the next
            state each reaches are read from the KL rows' ``"contrast_action"`` ``[B, M, act]`` and
            ``"contrast_next_observation"`` ``[B, M, obs]`` entries (recorded at collection time by
            :class:`~torchrl_qvirl.envs.SimulatedContrastActions`), so R(s, a_m) = Q(s, a_m) − γ Q(s'_m, â'_m)
            with â'_m the argmax of Eq. 6 at s'_m (branches are non-terminal). Rows without such
            entries (``"contrast_valid"`` False, as :class:`~torchrl_qvirl.data.QVIRLReplay` pads the
            demonstrations' rows; or a batch of expert rows only) add no contrast term.
        proposal: App. B.3's suggested improvement: a probabilistic actor (with ``get_dist``; e.g. the
            mean apprentice of :func:`~torchrl_qvirl.modules.make_posterior_policy`, trained by
            :class:`~torchrl_qvirl.objectives.PosteriorPolicyLoss`), called without autograd and not
            registered as a submodule of the loss. Its deterministic action at s' is one of Eq. 6's
            candidates. Default None: uniform draws only. Not saved by
            :func:`~torchrl_qvirl.save_model` (pass it again after loading).
        num_proposed_contrast: P in [0, C], how many of the C contrast actions of Eq. 9 are the
            ``proposal``'s samples at the expert state (the first P; the rest stay uniform); P > 0
            needs a ``proposal``. Default 0.
        num_next_candidates: N ≥ 1, the candidates of Eq. 6's argmax at each next state
            (``[B, N, act]``; the first is the ``proposal``'s deterministic action when one is set).
            Default None: N = C.
        contrast_boundary_prob: each coordinate of every sampled action (Eq. 9's contrasts, Eq. 6's
            candidates, the KL contrasts) sits on its nearer face of the box with this probability: a
            number in [0, 1], or a tensor ``[act]`` of them (e.g. the demonstrations'
            :func:`~torchrl_qvirl.modules.action_box.face_share`; see
            :func:`~torchrl_qvirl.modules.action_box.uniform_box_actions`). Default 0, the paper's
            uniform draws. For envs that clip actions to the box, whose experts saturate. Stored
            checked: a float, or a float32 tensor ``[act]`` (all zeros become 0.0).

    Raises:
        TypeError: ``action_spec`` is not ``Bounded``, or ``proposal`` has no ``get_dist``.
        ValueError: a number out of its range, ``num_proposed_contrast > 0`` without a ``proposal``,
            ``kl_contrast_next="simulated"`` without ``kl_contrast_actions``, or a
            ``contrast_boundary_prob`` tensor whose length is not the box's.

    Examples:
        >>> import dataclasses
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from torchrl_qvirl import ContrastActions, QVIRLEncoder, QVIRLLoss
        >>> box = Bounded(low=-1.0, high=1.0, shape=(2,))
        >>> contrast = ContrastActions(action_spec=box, num_contrast_actions=16, kl_contrast_actions=4)
        >>> contrast.num_next_candidates is None        # Eq. 6's argmax runs over 16 draws too
        True
        >>> loss = QVIRLLoss(QVIRLEncoder.mlp(3, None, action_dim=2, num_cells=(16,)), contrast=contrast, num_expert=100)
        >>> n = 8
        >>> expert = TensorDict(observation=torch.randn(n, 3), action=torch.rand(n, 2) * 2 - 1,
        ...                     next=TensorDict(observation=torch.randn(n, 3),
        ...                                     terminated=torch.zeros(n, 1, dtype=torch.bool), batch_size=[n]),
        ...                     batch_size=[n])
        >>> sorted(k for k in loss(expert).keys() if k.startswith("loss_"))
        ['loss_kl', 'loss_likelihood']
        >>> dataclasses.replace(contrast, contrast_boundary_prob=[0.5, 0.0]).contrast_boundary_prob   # checked
        tensor([0.5000, 0.0000])
        >>> ContrastActions(action_spec=box, num_proposed_contrast=2)
        Traceback (most recent call last):
        ...
        ValueError: num_proposed_contrast > 0 needs a proposal policy
    """

    action_spec: Bounded
    num_contrast_actions: int = 100
    kl_contrast_actions: int = 0
    kl_contrast_weight: float = 1.0
    kl_contrast_next: Literal["recorded", "simulated"] = "recorded"
    proposal: TensorDictModule | None = None
    num_proposed_contrast: int = 0
    num_next_candidates: int | None = None
    contrast_boundary_prob: float | torch.Tensor = 0.0

    def __post_init__(self):
        if not isinstance(self.action_spec, Bounded):
            raise TypeError("ContrastActions needs action_spec=Bounded(...) (the box the contrast actions of App. B.3 "
                            f"are drawn from), got {type(self.action_spec).__name__}")
        low = action_box(self.action_spec)[0]  # one action's box [act] (a batched env's spec is [*B, act])
        num = self.num_contrast_actions
        if num < 1:
            raise ValueError(f"num_contrast_actions must be >= 1, got {num}")
        if self.kl_contrast_actions < 0:
            raise ValueError(f"kl_contrast_actions must be >= 0, got {self.kl_contrast_actions}")
        if self.proposal is not None and not hasattr(self.proposal, "get_dist"):
            raise TypeError(f"proposal must be a probabilistic actor with get_dist, got {type(self.proposal).__name__}")
        if self.num_proposed_contrast and self.proposal is None:
            raise ValueError("num_proposed_contrast > 0 needs a proposal policy")
        if not 0 <= self.num_proposed_contrast <= num:
            raise ValueError(f"num_proposed_contrast must be in [0, num_contrast_actions={num}], "
                             f"got {self.num_proposed_contrast}")
        if self.num_next_candidates is not None and self.num_next_candidates < 1:
            raise ValueError(f"num_next_candidates must be >= 1, got {self.num_next_candidates}")
        prob = check_boundary_prob(self.contrast_boundary_prob, "contrast_boundary_prob")
        if isinstance(prob, torch.Tensor) and prob.shape != low.shape:
            raise ValueError(f"contrast_boundary_prob has {tuple(prob.shape)} entries, the action box {tuple(low.shape)}")
        object.__setattr__(self, "contrast_boundary_prob", prob)
        if self.kl_contrast_next not in ("recorded", "simulated"):
            raise ValueError(f"kl_contrast_next must be 'recorded' or 'simulated', got {self.kl_contrast_next!r}")
        if self.kl_contrast_next == "simulated" and not self.kl_contrast_actions:
            raise ValueError("kl_contrast_next='simulated' needs kl_contrast_actions = M > 0 (the branches per state)")
        if self.kl_contrast_weight < 0:
            raise ValueError(f"kl_contrast_weight must be >= 0, got {self.kl_contrast_weight}")

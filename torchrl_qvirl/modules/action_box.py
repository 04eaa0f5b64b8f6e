"""The box of a continuous action spec and candidate actions from it (App. B.3): uniform, with
optional atoms on the box's faces."""
from __future__ import annotations

import torch
from torchrl.data.tensor_specs import Bounded

from torchrl_qvirl.modules.normalization import InputStandardizer

__all__ = ["action_box", "action_box_standardizer", "box_spec", "canonical_action_space", "check_boundary_prob",
           "demonstration_action_box", "face_share", "resolve_boundary_prob", "scores_state_action_pairs",
           "set_boundary_prob", "uniform_box_actions"]


def action_box(spec) -> tuple[torch.Tensor, torch.Tensor]:
    """``(low, high)``, each ``[act]``, of a ``Bounded`` spec. Actions are vectors (the spec's last
    dim); a batched env's spec ``[*E, act]`` must have the same box in every env and is reduced to it."""
    space = getattr(spec, "space", None)
    if not hasattr(space, "low"):
        raise TypeError(f"continuous actions need a Bounded spec, got {type(spec).__name__}")
    act = space.low.shape[-1:]
    low, high = space.low.reshape(-1, *act), space.high.reshape(-1, *act)
    if not (bool((low == low[:1]).all()) and bool((high == high[:1]).all())):
        raise ValueError("the action spec's bounds differ between envs: candidates need one box")
    return low[0].clone().float(), high[0].clone().float()


def box_spec(low: torch.Tensor, high: torch.Tensor, like) -> Bounded:
    """A ``Bounded`` spec with box ``[low, high]`` (each ``[act]``) and ``like``'s shape, dtype and device."""
    return Bounded(low=low.expand(like.shape).to(like.dtype), high=high.expand(like.shape).to(like.dtype),
                   shape=like.shape, dtype=like.dtype, device=like.device)


def demonstration_action_box(actions: torch.Tensor, spec, margin: float = 0.0):
    """The ``Bounded`` spec of the box the demonstrations' actions span: per coordinate
    [min, max] of ``actions`` ``[*N, act]``, widened by ``margin`` × (max − min) on each side and
    clipped to ``spec``'s box (shape, dtype and device as ``spec``).

    App. B.3 draws the contrast actions of Eq. 9 and the candidates of Eq. 6 uniformly from the
    action space. Where the expert acts in a small part of it (the scripted SafetyCarGoal1 expert:
    |a| ≤ 0.02 in a [−1, 1] box), 100 uniform draws put about one candidate in the expert's range,
    and the nearest is ~0.1 away from a given action: this box makes the same draws resolve it. With
    ``margin = 0`` a controller that saturates at its own limit has its actions on this box's faces
    (for :func:`face_share`); an expert that spans the whole box gets the box back unchanged, and a
    coordinate the demonstrations hold constant keeps the env's range.
    """
    low, high = action_box(spec)
    flat = actions.reshape(-1, low.shape[-1]).float()
    if flat.shape[0] == 0:
        raise ValueError("demonstration_action_box: no demonstrated actions")
    if not bool(torch.isfinite(flat).all()):
        raise ValueError("demonstration_action_box: the demonstrated actions hold NaN or inf")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    a_min, a_max = flat.min(0).values, flat.max(0).values
    width = a_max - a_min
    constant = width <= 0  # no box to draw from there: those coordinates keep the env's range
    new_low = torch.where(constant, low, torch.maximum(a_min - margin * width, low))
    new_high = torch.where(constant, high, torch.minimum(a_max + margin * width, high))
    return box_spec(new_low, new_high, spec)


def scores_state_action_pairs(network, action_key="action") -> bool:
    """The one rule for "continuous actions" of the QVIRL and AVRIL losses: the network scores
    (s, a) pairs rather than all actions of a discrete space from the state. A network that states
    it (a :class:`~torchrl_qvirl.modules.QVIRLEncoder`: ``num_actions=None``) is taken at its word;
    any other reads the action, i.e. its ``in_keys`` hold ``action_key``."""
    if hasattr(network, "num_actions"):
        return network.num_actions is None
    return action_key in list(getattr(network, "in_keys", ()))


_ACTION_SPACES = {"categorical": "categorical", "one_hot": "one_hot", "one-hot": "one_hot"}


def canonical_action_space(action_space: str | None) -> str | None:
    """``"categorical"`` / ``"one_hot"`` (also TorchRL's spelling ``"one-hot"``) or None; a clear
    ValueError otherwise."""
    if action_space is None:
        return None
    try:
        return _ACTION_SPACES[action_space]
    except (KeyError, TypeError):
        raise ValueError(f"action_space must be 'categorical', 'one_hot' ('one-hot') or None, got {action_space!r}") from None


def check_boundary_prob(boundary_prob, name: str = "boundary_prob"):
    """``boundary_prob`` as a float, or a float32 tensor ``[act]`` (one probability per action
    coordinate), with values in [0, 1]; else a ValueError naming ``name``."""
    if isinstance(boundary_prob, (int, float)) and not isinstance(boundary_prob, bool):
        p = float(boundary_prob)
        if not 0.0 <= p <= 1.0:  # also False for NaN
            raise ValueError(f"{name} must be in [0, 1], got {boundary_prob!r}")
        return p
    try:
        p = torch.as_tensor(boundary_prob, dtype=torch.float32)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name} must be a number or one number per action coordinate in [0, 1], got {boundary_prob!r}") from None
    if p.ndim != 1 or not bool(((p >= 0) & (p <= 1)).all()):
        raise ValueError(f"{name} must be in [0, 1] (a number or a 1-D tensor of them), got {boundary_prob!r}")
    return 0.0 if not bool((p > 0).any()) else p  # all zero: exactly the uniform draws (no extra RNG draws)


def set_boundary_prob(module, name: str, boundary_prob, low: torch.Tensor) -> None:
    """Store a checked ``boundary_prob`` on ``module`` as ``name``: a per-coordinate tensor as a
    buffer (so ``.to(device)`` moves it; its length must match the box ``low [act]``), a number as is."""
    boundary_prob = check_boundary_prob(boundary_prob, name)
    if isinstance(boundary_prob, torch.Tensor):
        if boundary_prob.shape != low.shape:
            raise ValueError(f"{name} has {tuple(boundary_prob.shape)} entries, the action box {tuple(low.shape)}")
        module.register_buffer(name, boundary_prob.to(low.device))
    else:
        setattr(module, name, boundary_prob)


def face_share(actions: torch.Tensor, low: torch.Tensor, high: torch.Tensor, atol: float = 1e-6) -> torch.Tensor:
    """``[act]``: the share of ``actions [N, act]`` lying on a face of the box in each coordinate
    (within ``atol``) -- a demonstration set's own ``boundary_prob`` (0 where the expert never
    saturates, e.g. SafetyCarGoal1's small actions; 0.75 / 0.30 for SafetyPointGoal1's two coordinates)."""
    if actions.ndim != 2 or actions.shape[0] == 0:
        raise ValueError(f"face_share needs actions [N > 0, act], got {tuple(actions.shape)}")
    on_face = ((actions - low).abs() <= atol) | ((actions - high).abs() <= atol)
    return on_face.float().mean(0)


def resolve_boundary_prob(value, actions: torch.Tensor, spec):
    """A ``boundary_prob`` setting made concrete: a number (or tensor) as given, or ``"auto"``: the
    per-coordinate share ``[act]`` of ``actions [..., act]`` on a face of ``spec``'s box
    (:func:`face_share`), so a saturating expert gets face atoms where it saturates and one that never
    does gets the paper's uniform draws.

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl_qvirl.modules import resolve_boundary_prob
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> actions = torch.tensor([[1.0, 0.2], [-1.0, 0.3], [0.5, 1.0], [1.0, 0.0]])
        >>> resolve_boundary_prob("auto", actions, spec)
        tensor([0.7500, 0.2500])
        >>> resolve_boundary_prob(0.5, actions, None)
        0.5
    """
    if isinstance(value, str) and value == "auto":
        low, high = action_box(spec)
        return face_share(actions.reshape(-1, low.shape[-1]), low, high)
    return value


def action_box_standardizer(spec) -> InputStandardizer | None:
    """``[*B, act] → [*B, act]``: an :class:`~torchrl_qvirl.modules.InputStandardizer` mapping
    ``spec``'s box onto [−1, 1] (centre and half-width per coordinate), so that a narrow box (e.g. the
    demonstrations' own, :func:`demonstration_action_box`) does not shrink an action input to a network;
    None where the box is already [−1, 1] (the identity).

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> from torchrl_qvirl.modules import action_box_standardizer
        >>> norm = action_box_standardizer(Bounded(torch.tensor([0.0, -0.02]), torch.tensor([2.0, 0.02]), shape=(2,)))
        >>> norm(torch.tensor([[2.0, -0.02], [1.0, 0.01]]))
        tensor([[ 1.0000, -1.0000],
                [ 0.0000,  0.5000]])
        >>> action_box_standardizer(Bounded(-1.0, 1.0, shape=(2,))) is None
        True
    """
    low, high = action_box(spec)
    if bool((low == -1).all()) and bool((high == 1).all()):
        return None
    return InputStandardizer((low + high) / 2, (high - low) / 2)


def uniform_box_actions(low: torch.Tensor, high: torch.Tensor, batch_shape, num: int,
                        generator: torch.Generator | None = None, boundary_prob: float | torch.Tensor = 0.0) -> torch.Tensor:
    """``[*B, num, act]`` actions drawn uniformly from the box [low, high] (``[act]``; App. B.3),
    from ``generator`` (on ``low``'s device) when given, else from the global RNG.

    ``boundary_prob`` > 0 (a number, or a tensor ``[act]`` with one per coordinate, see
    :func:`face_share`): each coordinate is independently moved to its nearer face (``low`` if the
    uniform draw is below the middle, else ``high``) with that probability. Envs clip actions to the
    box (MuJoCo, Safety Gymnasium), so a saturating expert puts mass *on* the faces (75 % of the
    SafetyPointGoal1 scripted expert's first action coordinate is exactly ±1), where a uniform draw
    never lands: the contrast set of Eq. 9 then never contains the actions the expert did not take
    next to the ones it took, and the candidate argmax cannot return them.
    """
    u = torch.rand(*batch_shape, num, low.shape[-1], device=low.device, generator=generator)
    if isinstance(boundary_prob, torch.Tensor) or boundary_prob > 0:
        snap = torch.rand(u.shape, device=low.device, generator=generator) < boundary_prob
        u = torch.where(snap, (u >= 0.5).to(u.dtype), u)
    return low + (high - low) * u

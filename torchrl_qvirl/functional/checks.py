"""Value checks of the functional API's inputs: each bad value gets a ``ValueError`` naming the argument.

Every function of :mod:`torchrl_qvirl.functional` checks its tensor inputs the same way:

* locations (``loc``, ``q_loc``, ``next_q_loc``, ``prior_loc``): finite (:func:`check_finite`);
* standard deviations: finite and ≥ 0, a prior's > 0 (:func:`check_scale`);
* kernel correlations: in [−1, 1] up to :data:`CORRELATION_TOLERANCE` (:func:`check_correlation`);
* covariance and kernel matrices: finite and symmetric up to :data:`SYMMETRY_TOLERANCE` (:func:`check_symmetric`);
* transition tensors: entries ≥ 0, rows summing to 1 up to :data:`TRANSITION_TOLERANCE` (:func:`check_transition`);
* action indices: integers in [0, A) (:func:`check_index`); termination flags: bool or 0/1 (:func:`check_flags`);
* the rationality α: in (0, :data:`ALPHA_MAX`] (:func:`check_alpha`).

NaN fails every check (each compares with ``>=``/``<=``, false for NaN); a NaN or ±inf raises
:class:`NonFiniteValueError` (a ``ValueError``: in training, the sign of a diverging run, which
:func:`~torchrl_qvirl.trainers.loop.run_loop` reports as such). Each check is one reduction of its
tensor (a sum of a location, an ``aminmax`` of anything else: O(n) for n entries) read back as Python
numbers, about 3 µs on a CPU; the element-wise comparisons that name the bad values run only once a
check has failed. The symmetry check also reads the n×n matrix minus its transpose once.
:func:`set_value_checks` turns them all off.

A data-dependent check (``if (x < 0).any()``) cannot run inside :func:`torch.vmap` (the vmapped
ensembles call these functions) or a ``torch.compile`` graph, so it is skipped there; a NaN that
reaches a loss there is still caught by the training loop's finiteness check
(:func:`~torchrl_qvirl.trainers.loop.run_loop`).
"""
from __future__ import annotations

import math

import torch

__all__ = [
    "ALPHA_MAX",
    "NonFiniteValueError",
    "CORRELATION_TOLERANCE",
    "SYMMETRY_TOLERANCE",
    "TRANSITION_TOLERANCE",
    "VARIANCE_MAX",
    "check_alpha",
    "check_correlation",
    "check_finite",
    "check_flags",
    "check_index",
    "check_scale",
    "check_symmetric",
    "check_transition",
    "inspectable",
    "set_value_checks",
]

#: Kernel values may exceed 1 by float rounding (exp of a tiny negative number); beyond this they are wrong.
CORRELATION_TOLERANCE = 1e-4

#: Ceiling on pairwise and reward variances: σ² overflows float32 (3.4e38) once σ > 1.8e19, and
#: inf · 0 = NaN on a diagonal; capped, such a pair's Eq. 9 term is 0 (its difference is drowned).
VARIANCE_MAX = 1e30

#: Largest Boltzmann rationality α accepted. Eq. 9 computes ``1 + 3π⁻² α² v`` with pair variances v ≤
#: :data:`VARIANCE_MAX`: for α ≤ 1e4 that is ≤ 3.1e37, finite in float32, so finite inputs give no NaN
#: (for α > 1.8e19, α² itself overflows float32 and ``inf · 0`` on the diagonal a' = a is NaN). An
#: α above 1e4 is a greedy demonstrator to float32 precision for Q gaps above 1e-2 (exp(-100) ≈ 4e-44).
ALPHA_MAX = 1e4

#: Largest asymmetry max|C - Cᵀ| of a covariance or kernel matrix C, relative to max|C|: float32
#: products such as (A Σ) Aᵀ are symmetric to ~1e-7 relative; a transposed factor or a wrong
#: matrix is off by order 1.
SYMMETRY_TOLERANCE = 1e-4

#: Largest deviation of a transition row's sum Σ_s' P(s'|s, a) from 1 (float32 rows of a few hundred
#: states normalised by division sum to 1 within ~1e-6).
TRANSITION_TOLERANCE = 1e-4


class NonFiniteValueError(ValueError):
    """A NaN or ±inf where a function of the functional API needs finite values.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import NonFiniteValueError, gaussian_kl
        >>> try:
        ...     gaussian_kl(torch.tensor([0.0, float("nan")]), torch.ones(2), 0.0, 1.0)
        ... except NonFiniteValueError as err:
        ...     print(isinstance(err, ValueError), err)
        True loc must be finite (no NaN or inf); got values such as [nan]
    """


_ENABLED = True


def set_value_checks(enabled: bool) -> bool:
    """Turn the value checks of the functional API on or off (on by default), as
    ``torch.distributions.Distribution.set_default_validate_args`` does for distributions; returns the
    previous setting. Off, a NaN passes through as NaN (a training loop's divergence check still sees
    it in the loss); shapes and Python-number arguments (γ, α, a prior's numbers) are always checked.

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.functional import gaussian_kl, set_value_checks
        >>> previous = set_value_checks(False)          # off: a NaN passes through as NaN
        >>> gaussian_kl(torch.tensor([float("nan")]), torch.ones(1), 0.0, 1.0)
        tensor([nan])
        >>> set_value_checks(previous)                  # back on; it returns the setting it replaced
        False
    """
    global _ENABLED
    previous, _ENABLED = _ENABLED, bool(enabled)
    return previous


def inspectable(x) -> bool:
    """Whether ``x``'s values are to be checked here: checks on (:func:`set_value_checks`), not under
    ``torch.compile`` tracing, and not a functorch-wrapped tensor (a :func:`torch.vmap` batch or a
    ``torch.func.grad`` input)."""
    if not _ENABLED or torch.compiler.is_compiling():
        return False
    return not (isinstance(x, torch.Tensor) and torch._C._functorch.is_functorch_wrapped_tensor(x))


def _readable(x) -> bool:
    """:func:`inspectable` and not empty (an empty tensor has no bad value)."""
    return inspectable(x) and (not isinstance(x, torch.Tensor) or x.numel() > 0)


def _bounds(x: torch.Tensor) -> tuple[float, float]:
    """(min, max) of ``x`` as numbers (NaN if any entry is NaN), from one ``aminmax``."""
    lo, hi = torch.aminmax(x.detach() if x.requires_grad else x)
    return lo.item(), hi.item()


def _raise(name: str, x: torch.Tensor, ok: torch.Tensor, what: str, suffix: str = "") -> None:
    """Raise for the entries of ``x`` where ``ok`` is False (showing three):
    :class:`NonFiniteValueError` if one of them is NaN or ±inf, else ``ValueError``."""
    bad = x.detach()[~ok].flatten()
    error = NonFiniteValueError if bad.is_floating_point() and not bool(torch.isfinite(bad).all()) else ValueError
    raise error(f"{name} must be {what}; got values such as {bad[:3].tolist()}{suffix}")


def check_finite(name: str, x: torch.Tensor) -> None:
    """``x`` (a location: μ_Q, μ_R, a prior mean) must be finite: no NaN, no ±inf.

    One sum: a NaN or ±inf anywhere makes it non-finite; only then (or when finite values overflow it)
    are the entries compared one by one. A Python number is checked as such."""
    if not isinstance(x, torch.Tensor):
        if not math.isfinite(float(x)):
            raise NonFiniteValueError(f"{name} must be finite (no NaN or inf); got {x}")
        return
    if not _readable(x) or not x.is_floating_point():
        return
    if math.isfinite((x.detach() if x.requires_grad else x).sum().item()):
        return
    ok = torch.isfinite(x)
    if not bool(ok.all()):
        _raise(name, x, ok, "finite (no NaN or inf)")


def check_scale(name: str, x: torch.Tensor, *, positive: bool = False) -> None:
    """``x`` (a standard deviation, a tensor or a Python number) must be finite and ≥ 0 (> 0 with
    ``positive``, e.g. a prior's)."""
    if not isinstance(x, torch.Tensor):
        lo = hi = float(x)
    elif not _readable(x):
        return
    else:
        lo, hi = _bounds(x)
    if not ((lo > 0 if positive else lo >= 0) and hi < float("inf")):  # False for NaN too
        what = "a positive standard deviation" if positive else "a non-negative standard deviation"
        if not isinstance(x, torch.Tensor):
            error = ValueError if math.isfinite(lo) else NonFiniteValueError
            raise error(f"{name} must be {what}; got values such as [{lo}] (finite values required)")
        ok = torch.isfinite(x) & ((x > 0) if positive else (x >= 0))
        _raise(name, x, ok, what, " (finite values required)")


def check_correlation(name: str, x: torch.Tensor) -> None:
    """``x`` (kernel correlations) must lie in [−1, 1] (up to :data:`CORRELATION_TOLERANCE`) and not be NaN."""
    if not _readable(x):
        return
    lo, hi = _bounds(x)
    if not (lo >= -1.0 - CORRELATION_TOLERANCE and hi <= 1.0 + CORRELATION_TOLERANCE):
        _raise(name, x, x.abs() <= 1.0 + CORRELATION_TOLERANCE, "correlations in [-1, 1]")


def check_symmetric(name: str, x: torch.Tensor, *, magnitude: float | None = None) -> None:
    """``x`` ``[..., n, n]`` (a covariance or kernel matrix) must be finite and symmetric:
    max|x - xᵀ| ≤ :data:`SYMMETRY_TOLERANCE` · max|x| (maxima over the whole tensor). ``magnitude``:
    max|x| when known (1 for a correlation matrix :func:`check_correlation` has bounded), so that its
    bounds are not read again."""
    if not _readable(x):
        return
    if magnitude is None:
        lo, hi = _bounds(x)
        if not (-float("inf") < lo and hi < float("inf")):
            _raise(name, x, torch.isfinite(x), "finite (no NaN or inf)")
        magnitude = max(-lo, hi)
    x, size = x.detach(), magnitude
    asymmetry = (x - x.mT).abs_().max().item()  # abs_ on the temporary: one n×n buffer
    if not asymmetry <= SYMMETRY_TOLERANCE * size:
        worst = asymmetry / max(size, torch.finfo(x.dtype).tiny)
        raise ValueError(f"{name} must be symmetric; max|{name} - {name}ᵀ| is {worst:.3g} of max|{name}| "
                         f"(tolerance {SYMMETRY_TOLERANCE:g})")


def check_transition(name: str, p: torch.Tensor) -> None:
    """``p`` ``[..., S]`` (transition probabilities P(s'|s, a) along the last dimension) must be ≥ 0,
    with every row summing to 1 up to :data:`TRANSITION_TOLERANCE`."""
    if not _readable(p):
        return
    lo, hi = _bounds(p)
    if not (lo >= 0.0 and hi <= 1.0 + TRANSITION_TOLERANCE):
        _raise(name, p, (p >= 0) & (p <= 1.0 + TRANSITION_TOLERANCE), "probabilities in [0, 1]")
    worst = (p.detach().sum(-1) - 1.0).abs().max().item()
    if not worst <= TRANSITION_TOLERANCE:
        raise ValueError(f"{name} rows must sum to 1; the largest deviation is {worst:.3g} "
                         f"(tolerance {TRANSITION_TOLERANCE:g})")


def check_index(name: str, index: torch.Tensor, size: int) -> None:
    """``index`` must hold integers in [0, ``size``) (an integer dtype, or floats with integral values)."""
    if not _readable(index):
        return
    if index.dtype == torch.bool or index.is_complex():
        raise ValueError(f"{name} must be integer indices, got dtype {index.dtype}")
    lo, hi = _bounds(index)
    if not (lo >= 0 and hi <= size - 1):
        _raise(name, index, (index >= 0) & (index <= size - 1), f"indices in [0, {size})")
    if index.is_floating_point() and not bool((index == index.round()).all()):
        _raise(name, index, index == index.round(), "integer indices")


def check_flags(name: str, flags: torch.Tensor) -> None:
    """``flags`` (termination flags) must be bool, or numbers equal to 0 or 1."""
    if flags.dtype == torch.bool or not _readable(flags):
        return
    lo, hi = _bounds(flags)
    if not (lo >= 0 and hi <= 1) or (flags.is_floating_point() and not bool(((flags == 0) | (flags == 1)).all())):
        _raise(name, flags, (flags == 0) | (flags == 1), "bool or 0/1 flags")


def check_alpha(alpha) -> None:
    """α (a number, or a tensor of draws of an inferred α) must lie in (0, :data:`ALPHA_MAX`]."""
    if isinstance(alpha, torch.Tensor):
        if not _readable(alpha):
            return
        lo, hi = _bounds(alpha)
    else:
        lo = hi = float(alpha)
    if not (lo > 0 and hi <= ALPHA_MAX):  # False for NaN too
        shown = alpha if not isinstance(alpha, torch.Tensor) else (lo if not lo > 0 else hi)
        error = NonFiniteValueError if not (math.isfinite(lo) and math.isfinite(hi)) else ValueError
        raise error(f"alpha must be positive and at most ALPHA_MAX = {ALPHA_MAX:g} (beyond it Eq. 9 overflows "
                    f"float32 and the demonstrator is greedy to float precision), got {shown}")

"""The one training loop of the library: Adam steps on sampled batches, optional periodic collection,
logging, checkpoint and resume.

Why not TorchRL's ``Trainer``: its hooks cover the optimisation and logging, but QVIRL's batches come
from :class:`~torchrl_qvirl.data.QVIRLReplay` (expert + KL rows), vmapped ensembles step K members at
once, and a bit-identical resume needs the global RNGs and the collector's env, which its checkpoint
does not hold. This loop is short and does exactly that; every trainer (``train_steps``,
``train_online``, ``train_offline``) is a thin call of it.
"""
from __future__ import annotations

import signal
import time
from collections.abc import Callable, Mapping

import torch
from tqdm.auto import tqdm

from torchrl_qvirl.functional.checks import NonFiniteValueError
from torchrl_qvirl.trainers.checkpoint import Checkpointer, get_rng_state, set_rng_state

__all__ = ["TrainingDivergedError", "run_loop"]

#: The suggested learning rate of a diverged run is the optimiser's divided by this.
LR_REDUCTION = 10.0
#: How many offending parameter names (or members) a divergence error lists.
SHOWN_NAMES = 3


class TrainingDivergedError(RuntimeError):
    """A training step gave a non-finite loss term or non-finite parameters.

    Attributes: ``iteration`` (the step, counted from 0 as in the history rows), ``term`` (the loss term
    that was non-finite, or the largest term of the last finite step; None if unknown) and ``lrs`` (the
    optimisers' learning rates).
    """

    def __init__(self, message: str, *, iteration: int, term: str | None, lrs: list[float]):
        super().__init__(message)
        self.iteration, self.term, self.lrs = iteration, term, lrs


def _loss_terms(out, extra) -> list[tuple[str, torch.Tensor]]:
    """The ``loss*`` entries of a step's outputs: ``out`` (a TensorDict or mapping) and ``extra`` (a
    mapping of further loss outputs, named ``name.key``; anything else in ``extra`` is not a term)."""
    def terms(mapping, prefix=""):
        if not isinstance(mapping, Mapping) and not hasattr(mapping, "items"):
            return []
        return [(prefix + k, v) for k, v in mapping.items()
                if isinstance(k, str) and k.startswith("loss") and isinstance(v, torch.Tensor)]

    found = terms(out)
    if isinstance(extra, Mapping):
        for name, value in extra.items():
            found += terms(value, f"{name}.")
    return found


def _all_finite(terms: list[tuple[str, torch.Tensor]]) -> bool:
    """One read of all terms' finiteness (a single device synchronisation)."""
    if not terms:
        return True
    flat = torch.cat([t.detach().reshape(-1).float() for _, t in terms])
    return bool(torch.isfinite(flat).all())


def _non_finite_parameters(stateful: dict) -> list[str]:
    """Names of the non-finite parameters of the modules in ``stateful`` (O(parameters))."""
    bad = []
    for owner, obj in stateful.items():
        if isinstance(obj, torch.nn.Module):
            bad += [f"{owner}.{name}" for name, p in obj.named_parameters() if not bool(torch.isfinite(p).all())]
    return bad


def _learning_rates(stateful: dict) -> list[float]:
    lrs = []
    for obj in stateful.values():
        if isinstance(obj, torch.optim.Optimizer):
            lrs += [float(g["lr"]) for g in obj.param_groups if float(g["lr"]) not in lrs]
    return lrs


def _advice(lrs: list[float]) -> str:
    if not lrs:
        return "try a smaller learning rate"
    now = ", ".join(f"{lr:g}" for lr in lrs)
    smaller = ", ".join(f"{lr / LR_REDUCTION:g}" for lr in lrs)
    return f"try a smaller learning rate, e.g. lr={smaller} (the configured lr {now} / {LR_REDUCTION:g})"


def _names(names: list) -> str:
    shown = ", ".join(str(n) for n in names[:SHOWN_NAMES])
    return shown + (f" and {len(names) - SHOWN_NAMES} more" if len(names) > SHOWN_NAMES else "")


def _diverged_loss(terms, it: int, iterations: int, stateful: dict) -> TrainingDivergedError:
    """The error for a step whose loss terms are not all finite: the first such term (and, for a vmapped
    ensemble's ``[K]`` terms, its members), and the non-finite parameters."""
    name, value = next((n, t) for n, t in terms if not bool(torch.isfinite(t.detach()).all()))
    value = value.detach()
    where = ""
    if value.ndim == 1 and value.numel() > 1:
        where = f" for members {_names((~torch.isfinite(value)).nonzero().flatten().tolist())}"
    shown = value[~torch.isfinite(value)].flatten()[0].item()
    params = _non_finite_parameters(stateful)
    lrs = _learning_rates(stateful)
    msg = (f"training diverged at iteration {it} of {iterations}: the loss term {name} is {shown}{where}"
           + (f", and the parameters {_names(params)} are non-finite" if params else "")
           + f"; {_advice(lrs)}")
    return TrainingDivergedError(msg, iteration=it, term=name, lrs=lrs)


def _diverged_parameters(params, it: int, iterations: int, stateful: dict, last_terms,
                         cause: str) -> TrainingDivergedError:
    """The error for non-finite parameters (``params``; or, with none, non-finite values computed from
    finite ones, ``cause``) found after a step whose loss terms were finite (an overflowing gradient or
    activation): the largest of those terms is named."""
    term, detail = None, ""
    if last_terms:
        values = [(n, t.detach().float().abs().max().item()) for n, t in last_terms]
        term = max(values, key=lambda nv: nv[1])[0]
        detail = ("; the last step's loss terms were finite ("
                  + ", ".join(f"{n} {v:.3g}" for n, v in values) + f"; the largest: {term})")
    lrs = _learning_rates(stateful)
    what = (f"the parameters {_names(params)} are non-finite" if params
            else "the parameters are finite but so large that computing the loss overflows")
    msg = f"training diverged at iteration {it} of {iterations}: {what}{detail}{cause}; {_advice(lrs)}"
    return TrainingDivergedError(msg, iteration=it, term=term, lrs=lrs)


class _StopSignals:
    """SIGINT/SIGTERM set a flag; the loop checkpoints at the end of the step and exits."""

    def __init__(self, active: bool):
        self.active, self.received, self._old = active, None, {}

    def __enter__(self):
        if self.active:
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    self._old[sig] = signal.signal(sig, self._handle)
                except ValueError:  # not the main thread: leave the handlers alone
                    pass
        return self

    def _handle(self, signum, frame):
        self.received = signum

    def __exit__(self, *exc):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        return False


def run_loop(
    update: Callable,
    sample: Callable,
    iterations: int,
    *,
    stateful: dict,
    collect: Callable[[], int] | None = None,
    collect_every: int = 1,
    resume_collect: Callable[[int], None] | None = None,
    checkpoint: Checkpointer | None = None,
    summarise: Callable[[int, object, object], dict] | None = None,
    logger=None,
    prefix: str = "train",
    log_every: int = 500,
    progress: bool = True,
    desc: str | None = None,
    stop: Callable[[], bool] | None = None,
    evaluate: Callable[[int], dict] | None = None,
    evaluate_every: int | None = None,
) -> dict:
    """``iterations`` steps of ``update(sample())``; ``collect()`` (returning the frames it added)
    before every ``collect_every``-th step. ``summarise(it, out, extra)`` turns a step's outputs into
    the logged row (default: ``.item()`` of every entry of ``out``).

    With ``checkpoint``: every ``checkpoint.every`` steps, and at SIGINT/SIGTERM (then the process
    exits with ``128 + signal``), the loop saves ``stateful`` (name → object with ``state_dict``: the
    loss, the optimiser, the replay, ...), the RNGs, the step, the frames and the history. Started
    again with the same checkpoint dir it restores them, calls ``resume_collect(frames)`` to bring
    the collector's env back to where it was (before the RNGs are restored), and continues: the
    result equals an uninterrupted run's.

    ``stop()`` (checked after every step) ends the loop early, with a final checkpoint (e.g. once an
    evaluation reaches its target).

    ``evaluate(step)`` (returning a dict of figures) runs after every ``evaluate_every``-th step and after
    the last, with the torch, numpy and Python RNGs saved before and restored after, so evaluating never
    changes the training that follows; its rows (``{"iteration": step, **figures}``) are checkpointed
    with the history.

    Divergence: every step's ``loss*`` terms (of ``out`` and of a mapping ``extra``) are checked to be
    finite (one read of a flag per step); the parameters of the ``nn.Module`` entries of ``stateful``
    are checked before each evaluation and checkpoint and after the last step, and when a step raises a
    ``ValueError``/``RuntimeError``. A non-finite loss term, non-finite parameters, or a step refused
    by the functional API for NaN/inf values (:class:`~torchrl_qvirl.functional.NonFiniteValueError`,
    e.g. an overflowing ``exp`` of a log-scale) raise :class:`TrainingDivergedError` naming the
    iteration, the loss term and a smaller learning rate to try (the configured one /
    :data:`LR_REDUCTION`); a checkpoint is never written with non-finite parameters.

    Returns ``{"seconds", "history", "evaluations", "online_frames", "resumed_from", "stopped_at"}``
    (``stopped_at``: the step count at an early stop, else None).
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if collect is not None and collect_every < 1:
        raise ValueError(f"collect_every must be >= 1, got {collect_every}")
    if evaluate is not None and (evaluate_every is None or evaluate_every < 1):
        raise ValueError(f"evaluate needs evaluate_every >= 1, got {evaluate_every}")
    start_it, history, frames, resumed_from, evaluations = 0, [], 0, None, []
    if checkpoint is not None:
        restored = checkpoint.load(stateful)
        if restored is not None:
            start_it, resumed_from = restored["iteration"], restored["iteration"]
            history, frames = list(restored["extra"]["history"]), int(restored["extra"]["frames"])
            evaluations = list(restored["extra"].get("evaluations", []))
            if resume_collect is not None and frames:
                resume_collect(frames)
            set_rng_state(restored["rng"])
    summarise = summarise or (lambda it, out, extra: {k: v.item() for k, v in out.items()})
    start = time.perf_counter()
    stopped_at, last_terms = None, None

    def check_parameters(it: int, cause: str = "", non_finite: bool = False) -> None:
        params = _non_finite_parameters(stateful)
        if params or non_finite:
            raise _diverged_parameters(params, it, iterations, stateful, last_terms, cause)

    with _StopSignals(checkpoint is not None) as signals:
        for it in tqdm(range(start_it, iterations), desc=desc or prefix, disable=not progress, mininterval=2,
                       initial=start_it, total=iterations):
            if collect is not None and it % collect_every == 0:
                frames += collect()
            try:
                out, extra = update(sample())
            except (ValueError, RuntimeError) as err:  # e.g. a NaN scale refused inside the loss
                check_parameters(it, f"; the step raised {type(err).__name__}: {err}",
                                 non_finite=isinstance(err, NonFiniteValueError))
                raise
            terms = _loss_terms(out, extra)
            if not _all_finite(terms):
                raise _diverged_loss(terms, it, iterations, stateful)
            last_terms = terms
            if it % log_every == 0 or it == iterations - 1:
                row = {"iteration": it, **({"online_frames": frames} if collect is not None else {}),
                       **summarise(it, out, extra)}
                history.append(row)
                if logger is not None:
                    for k, v in row.items():
                        if k != "iteration":
                            logger.log_scalar(f"{prefix}/{k}", v, step=it)
            done = it + 1
            if evaluate is not None and (done % evaluate_every == 0 or done == iterations):
                check_parameters(it)
                rng = get_rng_state()
                row = {"iteration": done, **evaluate(done)}
                set_rng_state(rng)
                evaluations.append(row)
                if logger is not None:
                    for k, v in row.items():
                        if k != "iteration" and isinstance(v, (int, float)):
                            logger.log_scalar(f"{prefix}/eval/{k}", v, step=done)
            early = stop is not None and stop()
            if checkpoint is not None and (done % checkpoint.every == 0 or signals.received or early or done == iterations):
                check_parameters(it)
                checkpoint.save(done if not early else iterations, stateful,
                                {"history": history, "frames": frames, "evaluations": evaluations})
            if signals.received:
                raise SystemExit(128 + signals.received)
            if early:
                stopped_at = done
                break
    if last_terms is not None:
        check_parameters(iterations - 1 if stopped_at is None else stopped_at - 1)
    return {"seconds": time.perf_counter() - start, "history": history, "evaluations": evaluations, "online_frames": frames,
            "resumed_from": resumed_from, "stopped_at": stopped_at}

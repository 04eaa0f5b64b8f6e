"""The one training loop of the library: Adam steps on sampled batches, optional periodic collection,
logging, checkpoint and resume.

:class:`TrainingLoop` is the loop as an iterable, so a recipe writes its collect → sample → update
steps in view (TorchRL's sota-implementations shape) while the loop keeps the bookkeeping;
:func:`run_loop` is the same loop for callers that pass the steps as functions.

Why not TorchRL's ``Trainer``: its hooks cover the optimisation and logging, but QVIRL's batches come
from :class:`~torchrl_qvirl.data.QVIRLReplay` (expert + KL rows), vmapped ensembles step K members at
once, and a bit-identical resume needs the global RNGs and the collector's env, which its checkpoint
does not hold. This loop is short and does exactly that; every trainer (``train_steps``,
``train_online``, ``train_offline``, ...) is a thin call of it.
"""
from __future__ import annotations

import signal
import time
from collections.abc import Callable, Mapping

import torch
from tqdm.auto import tqdm

from torchrl_qvirl.functional.checks import NonFiniteValueError
from torchrl_qvirl.trainers.checkpoint import Checkpointer, get_rng_state, set_rng_state

__all__ = ["TrainingDivergedError", "TrainingLoop", "run_loop"]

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


def default_row(it: int, out, extra) -> dict:
    """A step's logged row: ``.item()`` of every entry of ``out`` and, for a mapping ``extra`` of further
    loss outputs (``make_update``'s), of every entry of each as ``<name>/<key>``."""
    row = {k: v.item() for k, v in out.items()}
    if isinstance(extra, Mapping):
        row |= {f"{name}/{k}": v.item() for name, value in extra.items() if hasattr(value, "items")
                for k, v in value.items()}
    return row


class TrainingLoop:
    """The library's training loop as an iterable: the caller writes each step's work, the loop keeps
    the bookkeeping (resume, divergence checks, logging, evaluation, checkpoints, stop signals).

    Use it as a context manager, iterate the steps still to run, and end every step with :meth:`record`::

        with TrainingLoop(iterations, stateful={"loss": loss, "optimizer": optimizer, "replay": replay},
                          checkpoint=checkpointer, resume_collect=collector.resume) as loop:
            for step in loop:                                   # a resumed run starts where it stopped
                if step % collect_every == 0:
                    loop.frames += collector.collect()          # collect
                loop.record(*update(replay.sample()))           # sample, update; then log, evaluate, checkpoint
        stats = loop.result()

    Args:
        iterations (int): the total number of steps (>= 1).
        stateful (dict): name → object with ``state_dict`` (the loss, the optimiser, the replay, ...):
            what a checkpoint saves and a resumed run restores.
        checkpoint (Checkpointer, optional): every ``checkpoint.every`` steps, and at SIGINT/SIGTERM (then
            the process exits with ``128 + signal``), saves ``stateful``, the RNGs, the step, the frames and
            the history. Entered again with the same checkpoint dir, the loop restores them, calls
            ``resume_collect(frames)`` to bring a collector's env back to where it was (before the RNGs are
            restored), and continues: the result equals an uninterrupted run's.
        resume_collect (Callable[[int], None], optional): see ``checkpoint``.
        summarise (Callable[[int, out, extra], dict], optional): a step's outputs → its logged row
            (default :func:`default_row`).
        logger: a TorchRL logger; rows are logged as ``<prefix>/<key>`` every ``log_every`` steps and at
            the last step.
        stop (Callable[[], bool], optional): checked after every step; True ends the loop early, with a
            final checkpoint (e.g. once an evaluation reaches its target).
        evaluate (Callable[[int], dict], optional): runs after every ``evaluate_every``-th step and after the
            last, with the torch, numpy and Python RNGs saved before and restored after, so evaluating never
            changes the training that follows; its rows (``{"iteration": step, **figures}``) are
            checkpointed with the history.

    Divergence: every step's ``loss*`` terms (of ``out`` and of a mapping ``extra``) are checked to be
    finite (one read of a flag per step); the parameters of the ``nn.Module`` entries of ``stateful``
    are checked before each evaluation and checkpoint and after the last step, and when the step raises
    a ``ValueError``/``RuntimeError`` inside the ``with`` block. A non-finite loss term, non-finite
    parameters, or a step refused by the functional API for NaN/inf values
    (:class:`~torchrl_qvirl.functional.NonFiniteValueError`, e.g. an overflowing ``exp`` of a log-scale)
    raise :class:`TrainingDivergedError` naming the iteration, the loss term and a smaller learning rate
    to try (the configured one / :data:`LR_REDUCTION`); a checkpoint is never written with non-finite
    parameters.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_qvirl.trainers.loop import TrainingLoop
        >>> from torchrl_qvirl.trainers.update import make_update
        >>> class Quadratic(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.w = torch.nn.Parameter(torch.tensor(3.0))
        ...     def forward(self, batch):
        ...         return TensorDict({"loss_sq": ((self.w - batch["target"]) ** 2).mean()})
        >>> loss = Quadratic()
        >>> optimizer = torch.optim.SGD(loss.parameters(), lr=0.1)
        >>> update = make_update(loss, optimizer)
        >>> with TrainingLoop(50, stateful={"loss": loss, "optimizer": optimizer}, progress=False, log_every=10) as loop:
        ...     for step in loop:
        ...         batch = TensorDict({"target": torch.ones(8)}, batch_size=[8])
        ...         loop.record(*update(batch))
        >>> stats = loop.result()
        >>> [row["iteration"] for row in stats["history"]]
        [0, 10, 20, 30, 40, 49]
        >>> round(loss.w.item(), 3)
        1.0
    """

    def __init__(
        self,
        iterations: int,
        *,
        stateful: dict,
        checkpoint: Checkpointer | None = None,
        resume_collect: Callable[[int], None] | None = None,
        summarise: Callable[[int, object, object], dict] | None = None,
        logger=None,
        prefix: str = "train",
        log_every: int = 500,
        progress: bool = True,
        desc: str | None = None,
        stop: Callable[[], bool] | None = None,
        evaluate: Callable[[int], dict] | None = None,
        evaluate_every: int | None = None,
    ):
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if log_every < 1:
            raise ValueError(f"log_every must be >= 1, got {log_every}")
        if evaluate is not None and (evaluate_every is None or evaluate_every < 1):
            raise ValueError(f"evaluate needs evaluate_every >= 1, got {evaluate_every}")
        self.iterations, self.stateful, self.checkpoint = iterations, stateful, checkpoint
        self.resume_collect, self.summarise = resume_collect, summarise or default_row
        self.logger, self.prefix, self.log_every = logger, prefix, log_every
        self.progress, self.desc, self.stop, self.evaluate, self.evaluate_every = progress, desc, stop, evaluate, evaluate_every
        self._frames, self._collects = 0, False
        self.history: list[dict] = []
        self.evaluations: list[dict] = []
        self.resumed_from: int | None = None
        self.stopped_at: int | None = None
        self._start_it, self._step, self._recorded = 0, None, False
        self._last_terms, self._signals, self._seconds, self._started = None, None, None, None

    @property
    def frames(self) -> int:
        """The frames collected so far: the caller adds what each collection returns (``loop.frames += n``);
        once set, every logged row carries it as ``online_frames``. Checkpointed with the run."""
        return self._frames

    @frames.setter
    def frames(self, value: int) -> None:
        self._frames, self._collects = int(value), True

    # -- the context: restore, signals, errors of the step ------------------------------------------
    def __enter__(self) -> "TrainingLoop":
        if self._signals is not None:
            raise RuntimeError("a TrainingLoop runs once: make a new one for another run")
        if self.checkpoint is not None:
            restored = self.checkpoint.load(self.stateful)
            if restored is not None:
                self._start_it = self.resumed_from = restored["iteration"]
                self.history = list(restored["extra"]["history"])
                self._frames = int(restored["extra"]["frames"])
                self._collects = self._frames > 0
                self.evaluations = list(restored["extra"].get("evaluations", []))
                if self.resume_collect is not None and self.frames:
                    self.resume_collect(self.frames)
                set_rng_state(restored["rng"])
        self._signals = _StopSignals(self.checkpoint is not None).__enter__()
        self._started = time.perf_counter()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self._signals.__exit__(exc_type, exc, tb)
        self._seconds = time.perf_counter() - self._started
        if exc_type is not None and issubclass(exc_type, (ValueError, RuntimeError)) \
                and not isinstance(exc, TrainingDivergedError) and self._step is not None:
            # e.g. a NaN scale refused inside the loss: a diverged run says so
            self._check_parameters(self._step, f"; the step raised {exc_type.__name__}: {exc}",
                                   non_finite=isinstance(exc, NonFiniteValueError))
        if exc_type is None and self._last_terms is not None:
            self._check_parameters(self.iterations - 1 if self.stopped_at is None else self.stopped_at - 1)
        return False

    def __iter__(self):
        if self._signals is None:
            raise RuntimeError("iterate a TrainingLoop inside its context: `with TrainingLoop(...) as loop: for step in loop: ...`")
        steps = range(self._start_it, self.iterations)
        for it in tqdm(steps, desc=self.desc or self.prefix, disable=not self.progress, mininterval=2,
                       initial=self._start_it, total=self.iterations):
            self._step, self._recorded = it, False
            yield it
            if not self._recorded:
                raise RuntimeError(f"step {it} ended without loop.record(out, extra): every step records its outputs")
            if self.stopped_at is not None:
                break

    # -- one step's bookkeeping --------------------------------------------------------------------------
    def record(self, out, extra=None) -> None:
        """End the current step with its outputs (``out`` a TensorDict of ``loss_*`` terms and diagnostics;
        ``extra`` a mapping name → further loss outputs): check, log, evaluate, checkpoint, stop."""
        it = self._step
        if it is None or self._recorded:
            raise RuntimeError("loop.record is called once per step, inside `for step in loop`")
        self._recorded = True
        terms = _loss_terms(out, extra)
        if not _all_finite(terms):
            raise _diverged_loss(terms, it, self.iterations, self.stateful)
        self._last_terms = terms
        if it % self.log_every == 0 or it == self.iterations - 1:
            row = {"iteration": it, **({"online_frames": self._frames} if self._collects else {}),
                   **self.summarise(it, out, extra)}
            self.history.append(row)
            self._log(row, it)
        done = it + 1
        if self.evaluate is not None and (done % self.evaluate_every == 0 or done == self.iterations):
            self._check_parameters(it)
            rng = get_rng_state()
            row = {"iteration": done, **self.evaluate(done)}
            set_rng_state(rng)
            self.evaluations.append(row)
            self._log({k: v for k, v in row.items() if isinstance(v, (int, float))}, done, "eval/")
        early = self.stop is not None and self.stop()
        received = self._signals.received
        if self.checkpoint is not None and (done % self.checkpoint.every == 0 or received or early or done == self.iterations):
            self._check_parameters(it)
            self.checkpoint.save(done if not early else self.iterations, self.stateful,
                                 {"history": self.history, "frames": self.frames, "evaluations": self.evaluations})
        if received:
            raise SystemExit(128 + received)
        if early:
            self.stopped_at = done

    def result(self) -> dict:
        """``{"seconds", "history", "evaluations", "online_frames", "resumed_from", "stopped_at"}`` (``seconds``:
        of this process's part of the run; ``stopped_at``: the step count at an early stop, else None)."""
        if self._seconds is None:
            raise RuntimeError("loop.result() is read after the `with TrainingLoop(...)` block")
        return {"seconds": self._seconds, "history": self.history, "evaluations": self.evaluations,
                "online_frames": self.frames, "resumed_from": self.resumed_from, "stopped_at": self.stopped_at}

    def _log(self, row: dict, step: int, group: str = "") -> None:
        if self.logger is not None:
            for k, v in row.items():
                if k != "iteration":
                    self.logger.log_scalar(f"{self.prefix}/{group}{k}", v, step=step)

    def _check_parameters(self, it: int, cause: str = "", non_finite: bool = False) -> None:
        params = _non_finite_parameters(self.stateful)
        if params or non_finite:
            raise _diverged_parameters(params, it, self.iterations, self.stateful, self._last_terms, cause)


def run_loop(
    update: Callable,
    sample: Callable,
    iterations: int,
    *,
    stateful: dict,
    collect: Callable[[], int] | None = None,
    collect_every: int = 1,
    resume_collect: Callable[[int], None] | None = None,
    **loop_kwargs,
) -> dict:
    """``iterations`` steps of ``update(sample())`` in a :class:`TrainingLoop` (``loop_kwargs``: its
    ``checkpoint``, ``summarise``, ``logger``, ``prefix``, ``log_every``, ``progress``, ``desc``, ``stop``,
    ``evaluate``, ``evaluate_every``), with ``collect()`` (returning the frames it added) before every
    ``collect_every``-th step. Returns :meth:`TrainingLoop.result`."""
    if collect is not None and collect_every < 1:
        raise ValueError(f"collect_every must be >= 1, got {collect_every}")
    with TrainingLoop(iterations, stateful=stateful, resume_collect=resume_collect, **loop_kwargs) as loop:
        for step in loop:
            if collect is not None and step % collect_every == 0:
                loop.frames += collect()
            loop.record(*update(sample()))
    return loop.result()

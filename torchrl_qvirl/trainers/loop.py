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
from collections.abc import Callable

from tqdm.auto import tqdm

from torchrl_qvirl.trainers.checkpoint import Checkpointer, get_rng_state, set_rng_state

__all__ = ["run_loop"]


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
    stopped_at = None
    with _StopSignals(checkpoint is not None) as signals:
        for it in tqdm(range(start_it, iterations), desc=desc or prefix, disable=not progress, mininterval=2,
                       initial=start_it, total=iterations):
            if collect is not None and it % collect_every == 0:
                frames += collect()
            out, extra = update(sample())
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
                checkpoint.save(done if not early else iterations, stateful,
                                {"history": history, "frames": frames, "evaluations": evaluations})
            if signals.received:
                raise SystemExit(128 + signals.received)
            if early:
                stopped_at = done
                break
    return {"seconds": time.perf_counter() - start, "history": history, "evaluations": evaluations, "online_frames": frames,
            "resumed_from": resumed_from, "stopped_at": stopped_at}

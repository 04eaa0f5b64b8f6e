"""Independent jobs in worker processes: the recipes' ensemble members and evaluation chunks, side by
side on a machine's cores.

Why not ``torch.vmap`` (:mod:`torchrl_qvirl.trainers.ensemble`): a member of an online recipe also
collects from its own simulator, and on CPU the vmapped Safety step is slower than separate steps
(``results/train_speed.md``); whole processes use every core for the step *and* the env. Why not
hydra's joblib launcher: it runs separate recipe runs, not parts of one run whose results are combined.

Jobs go to fresh interpreters (``spawn``: no forked OpenMP or MuJoCo state), each with ``threads``
intra-op threads; arguments and results travel as ``torch.save`` bytes (modules, TensorDicts and
tensors by value, not through shared-memory handles). A job computes what it would in this process,
so with seeded jobs the results are the same whatever ``workers`` is.
"""
from __future__ import annotations

import io
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

import torch

__all__ = ["map_in_processes"]


def _dumps(obj) -> bytes:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return buffer.getvalue()


def _loads(data: bytes):
    return torch.load(io.BytesIO(data), weights_only=False)


def _run_job(payload: bytes, threads: int) -> bytes:
    torch.set_num_threads(threads)
    fn, args = _loads(payload)
    return _dumps(fn(*args))


def map_in_processes(fn: Callable, jobs: Sequence[tuple], *, workers: int = 1, threads: int = 1,
                     on_result: Callable[[int, object], None] | None = None) -> list:
    """``[fn(*job) for job in jobs]``, in ``min(workers, len(jobs))`` worker processes (``workers=1``,
    or a single job: in this process, unchanged). ``fn`` must be importable by name (a module-level
    function of a module on ``sys.path``; the children get this process's ``sys.path``).
    ``on_result(i, result)`` is called in this process as each job ends (in completion order), e.g.
    to advance a progress bar. A failed job raises here, naming the job, after the others are cancelled."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    jobs = [tuple(job) for job in jobs]
    if workers == 1 or len(jobs) <= 1:
        results = []
        for i, job in enumerate(jobs):
            results.append(fn(*job))
            if on_result is not None:
                on_result(i, results[-1])
        return results
    results: list = [None] * len(jobs)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context) as pool:
        futures = {pool.submit(_run_job, _dumps((fn, job)), threads): i for i, job in enumerate(jobs)}
        for future in as_completed(futures):
            i = futures[future]
            try:
                results[i] = _loads(future.result())
            except BaseException as error:
                for other in futures:
                    other.cancel()
                raise RuntimeError(f"job {i} of {len(jobs)} ({getattr(fn, '__name__', fn)}) failed in its "
                                   f"worker process: {error!r}") from error
            if on_result is not None:
                on_result(i, results[i])
    return results

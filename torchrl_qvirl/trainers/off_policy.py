"""The off-policy agent loop shared by DQN (classic-control experts, reward transfer) and SAC (MuJoCo
experts): a TorchRL ``Collector`` fills a replay buffer, and every batch of frames is followed by a fixed
number of gradient updates, inside the library's one loop (:func:`~torchrl_qvirl.trainers.loop.run_loop`).

Every ``eval_interval_frames`` the actor is scored by ``score(actor)`` (in eval mode) and the best
weights are kept; training stops once ``stop_score`` is reached. The score is the caller's: the env's
true return for an expert, the return under the learned reward for reward transfer.
"""
from __future__ import annotations

import copy
import time
from collections.abc import Callable

import torch
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from tqdm.auto import tqdm

from torchrl_qvirl.data.replay_state import FilledReplayState
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.loop import run_loop

__all__ = ["run_off_policy"]


class _Selection:
    """The periodic scores, the best weights so far and the collection bookkeeping, as one
    checkpointable object (``state_dict`` / ``load_state_dict``)."""

    def __init__(self, actor):
        self.best = {"score": -float("inf"), "frames": 0, "state_dict": copy.deepcopy(actor.state_dict())}
        self.history: list[dict] = []
        self.frames, self.updates, self.next_eval, self.pending, self.score_seconds, self.reached = 0, 0, 0, 0, 0.0, False

    def state_dict(self) -> dict:
        return {"best": self.best, "history": self.history, "frames": self.frames, "updates": self.updates,
                "next_eval": self.next_eval, "pending": self.pending, "score_seconds": self.score_seconds,
                "reached": self.reached}

    def load_state_dict(self, state: dict) -> None:
        for key, value in state.items():
            setattr(self, key, value)


def run_off_policy(
    *,
    create_env: Callable[[int], object],
    explore_policy,
    actor: torch.nn.Module,
    update_step: Callable,
    buffer: TensorDictReplayBuffer,
    stateful: dict,
    score: Callable[[torch.nn.Module], float],
    total_frames: int,
    frames_per_batch: int,
    init_random_frames: int,
    updates_per_batch: int,
    eval_interval_frames: int,
    stop_score: float | None = None,
    seed: int = 0,
    after_batch: Callable[[int], None] | None = None,
    postproc: Callable | None = None,
    on_best: Callable[[torch.nn.Module, dict], None] | None = None,
    checkpoint: Checkpointer | None = None,
    progress: bool = True,
    logger=None,
    desc: str = "agent",
) -> tuple[torch.nn.Module, dict]:
    """Collect ``total_frames`` frames in batches of ``frames_per_batch`` (the first ones, up to
    ``init_random_frames``, with random actions and no updates), each batch followed by
    ``updates_per_batch`` calls of ``update_step(buffer.sample())`` (returning a TensorDict with
    ``"loss"``), then ``after_batch(frames)`` (e.g. an epsilon schedule), the collector's weights
    update and, when due, an evaluation. One loop iteration is one update. ``postproc`` (the collector's:
    a callable or transform on each collected batch ``[frames_per_batch]``, before it enters the buffer)
    rewrites a batch at once, e.g. a :class:`~torchrl_qvirl.envs.QVIRLReward` scoring 1000 transitions
    in one call instead of one per env step.

    ``on_best(actor, {"score", "frames", "updates", "history"})`` runs after every evaluation that beats the best
    so far, the actor holding those weights (in eval mode): e.g. write the best policy to disk at once, so that a
    run stopped between checkpoints, or whose checkpoint is lost, still leaves its best policy behind.

    ``create_env(seed)`` builds the collector's env. ``stateful`` (the loss, optimiser, schedules, ...)
    is checkpointed with the buffer and the scores; a resumed run continues the learner exactly while
    its env restarts from fresh episodes seeded ``seed + frames`` (a gym env's state is not
    serialisable; an agent's training does not need its episodes bit-identical).

    Returns ``(actor with the best-scoring weights, {"history", "frames", "updates",
    "selected_at_frames", "best_score", "stopped_early", "train_seconds", "score_seconds", "resumed_from"})``.
    """
    num_batches = -(-int(total_frames) // frames_per_batch)
    warmup_batches = max(1, -(-int(init_random_frames) // frames_per_batch))
    if warmup_batches > num_batches:
        raise ValueError(f"init_random_frames ({init_random_frames}) leaves no frames to train on (total_frames {total_frames})")
    iterations = (num_batches - warmup_batches + 1) * updates_per_batch
    stop_at = float(stop_score) if stop_score is not None else float("inf")
    sel = _Selection(actor)
    sel.next_eval = int(eval_interval_frames)
    stateful = {**stateful, "replay": FilledReplayState(buffer), "selection": sel}  # the buffer's filled rows only
    # the collector starts at the first collection, i.e. after run_loop restored a checkpoint: its env is
    # seeded seed + frames (fresh episodes after a resume) and its random warm-up covers what is left
    collection: dict = {}

    def batches():
        if "collector" not in collection:
            collection["collector"] = Collector(
                lambda: create_env(seed + sel.frames), explore_policy, frames_per_batch=frames_per_batch,
                total_frames=-1, device="cpu", init_random_frames=max(0, int(init_random_frames) - sel.frames),
                auto_register_policy_transforms=False,  # MLP policies need no InitTracker
                postproc=postproc,
            )
            collection["batches"] = iter(collection["collector"])
        return collection["batches"]

    t0 = time.perf_counter()

    def evaluate() -> None:
        start = time.perf_counter()
        actor.eval()
        value = float(score(actor))
        sel.score_seconds += time.perf_counter() - start
        sel.history.append({"frames": sel.frames, "updates": sel.updates, "score": value,
                            "wall_s": round(time.perf_counter() - t0, 1)})
        if value > sel.best["score"]:
            sel.best = {"score": value, "frames": sel.frames, "state_dict": copy.deepcopy(actor.state_dict())}
            if on_best is not None:
                on_best(actor, {"score": value, "frames": sel.frames, "updates": sel.updates,
                                "history": list(sel.history)})
        actor.train()
        sel.reached = value >= stop_at
        if progress:
            tqdm.write(f"[{desc}] frames {sel.frames} score {value:.2f} (best {sel.best['score']:.2f} @ {sel.best['frames']})")
        if logger is not None:
            logger.log_scalar("eval/score", value, step=sel.frames)

    def finish_batch() -> None:
        """After a batch's updates: the schedule, the collector's weights, a due evaluation."""
        if sel.pending:
            if after_batch is not None:
                after_batch(sel.pending)
            if "collector" in collection:  # after a resume mid-batch it starts later, with the current weights
                collection["collector"].update_policy_weights_()
            sel.pending = 0
            if sel.frames >= sel.next_eval:
                sel.next_eval += int(eval_interval_frames)
                evaluate()

    def collect() -> int:
        added = 0
        while True:  # the warm-up batches (no updates) and then the batch the next updates train on
            data = next(batches())
            buffer.extend(data.reshape(-1))
            sel.frames += data.numel()
            added += data.numel()
            sel.pending = data.numel()
            if sel.frames >= int(init_random_frames):
                return added
            finish_batch()

    def update(batch):
        out = update_step(batch)
        sel.updates += 1
        if sel.updates % updates_per_batch == 0:  # the batch's last update
            finish_batch()
        return out, None

    try:
        stats = run_loop(update, buffer.sample, iterations, stateful=stateful, collect=collect,
                         collect_every=updates_per_batch, checkpoint=checkpoint, progress=progress,
                         summarise=lambda it, out, extra: {"loss": out["loss"].item(), "frames": sel.frames},
                         log_every=10 * updates_per_batch, logger=logger, prefix=desc, desc=desc,
                         stop=lambda: sel.reached)
        if not sel.reached and (not sel.history or sel.history[-1]["frames"] != sel.frames):
            evaluate()
    finally:
        if "collector" in collection:
            collection["collector"].shutdown()
    actor.load_state_dict(sel.best["state_dict"])
    actor.eval()
    return actor, {
        "history": sel.history, "frames": sel.frames, "updates": sel.updates, "selected_at_frames": sel.best["frames"],
        "best_score": sel.best["score"], "stopped_early": sel.reached,
        "train_seconds": time.perf_counter() - t0, "score_seconds": sel.score_seconds,
        "resumed_from": stats["resumed_from"],
    }

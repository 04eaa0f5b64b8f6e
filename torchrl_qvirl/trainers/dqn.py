"""DQN on a classic-control env, for the experts (``recipes/train_expert.py``) and for agents trained on
the learned reward (``recipes/reward_transfer.py``).

Structure after TorchRL's ``sota-implementations/dqn``: a ``Collector`` runs an epsilon-greedy
``QValueActor`` on in-process vectorised envs, frames go to a ``TensorDictReplayBuffer(LazyTensorStorage)``,
``DQNLoss`` (double DQN, Huber) is optimised with Adam and a ``SoftUpdate`` target network. Every
``eval_interval_frames`` the greedy policy is scored by ``score(actor)`` and the best weights are kept
(training stops once ``stop_score`` is reached). The score is the caller's: the env's true return for
an expert, the return under the learned reward for reward transfer (the true reward is never seen there).

The steps run in the library's one loop (:func:`~torchrl_qvirl.trainers.loop.run_loop`), so a run
checkpoints and resumes (``checkpoint=``) like the QVIRL trainers.
"""
from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule
from torchrl.objectives import DQNLoss, SoftUpdate
from tqdm.auto import tqdm

from torchrl_qvirl.envs.classic_control import make_classic_env
from torchrl_qvirl.experts.classic import make_expert_policy
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.loop import run_loop

__all__ = ["DQNConfig", "train_dqn"]


@dataclass
class DQNConfig:
    """DQN hyper-parameters (defaults: the CartPole-v1 preset of ``recipes/config/train_expert.yaml``)."""

    total_frames: int = 100_000
    frames_per_batch: int = 256
    num_envs: int = 16
    init_random_frames: int = 1_024
    eps_start: float = 1.0
    eps_end: float = 0.04
    annealing_frames: int = 8_000
    lr: float = 2.3e-3
    batch_size: int = 64
    buffer_size: int = 100_000
    gamma: float = 0.99
    tau: float = 0.1
    updates_per_frame: float = 0.5
    max_grad_norm: float = 10.0
    loss_function: str = "smooth_l1"
    double_dqn: bool = True
    num_cells: Sequence[int] = (256, 256)
    activation: str = "relu"
    eval_interval_frames: int = 5_000
    stop_score: float | None = None

    def __post_init__(self):
        if self.frames_per_batch % self.num_envs:
            raise ValueError(f"frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs ({self.num_envs})")
        for name in ("total_frames", "frames_per_batch", "num_envs", "batch_size", "buffer_size", "eval_interval_frames"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")


class _Selection:
    """The periodic scores, the best weights so far and the collection bookkeeping, as one
    checkpointable object (``state_dict`` / ``load_state_dict``)."""

    def __init__(self, actor):
        self.actor = actor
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


def train_dqn(
    env_name: str,
    cfg: DQNConfig,
    score: Callable[[torch.nn.Module], float],
    *,
    seed: int = 0,
    reward_transform=None,
    progress: bool = True,
    logger=None,
    desc: str | None = None,
    checkpoint: Checkpointer | None = None,
) -> tuple[torch.nn.Module, dict]:
    """Train a DQN agent; return the greedy actor with the best-scoring weights and the run's record.

    ``reward_transform`` (e.g. :class:`~torchrl_qvirl.envs.QVIRLReward`) replaces the env's reward for
    training (:func:`~torchrl_qvirl.envs.make_classic_env`); ``score(actor)`` is called every
    ``eval_interval_frames`` on the greedy actor (in eval mode) and at the end.

    Through the library's one loop (:func:`~torchrl_qvirl.trainers.loop.run_loop`): one iteration is one
    gradient update, and a collector batch of ``frames_per_batch`` frames comes before every
    ``updates_per_frame · frames_per_batch`` updates (the first batches, up to ``init_random_frames``,
    without updates). ``checkpoint`` saves the Q-network, its target, the optimiser, the replay buffer,
    the epsilon schedule, the scores and the best weights; a resumed run continues the learner exactly,
    while its env restarts from fresh episodes seeded ``seed + frames`` (the vectorised gym env's state
    is not serialisable; an expert's training does not need its episodes bit-identical).

    Returns ``(actor, {"history", "frames", "updates", "selected_at_frames", "best_score",
    "stopped_early", "train_seconds", "score_seconds", "resumed_from"})``.
    """
    torch.manual_seed(seed)
    actor = make_expert_policy(env_name, num_cells=cfg.num_cells, activation=cfg.activation)
    greedy = EGreedyModule(actor.spec["action"], eps_init=cfg.eps_start, eps_end=cfg.eps_end,
                           annealing_num_steps=int(cfg.annealing_frames))
    loss_module = DQNLoss(actor, loss_function=cfg.loss_function, delay_value=True,
                          double_dqn=bool(cfg.double_dqn), action_space="categorical")
    loss_module.make_value_estimator(gamma=cfg.gamma)
    target_updater = SoftUpdate(loss_module, tau=cfg.tau)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.lr)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(int(cfg.buffer_size)), batch_size=int(cfg.batch_size))
    fpb = int(cfg.frames_per_batch)
    updates_per_batch = max(1, round(float(cfg.updates_per_frame) * fpb))
    num_batches = -(-int(cfg.total_frames) // fpb)
    warmup_batches = max(1, -(-int(cfg.init_random_frames) // fpb))
    if warmup_batches > num_batches:
        raise ValueError(f"init_random_frames ({cfg.init_random_frames}) leaves no frames to train on (total_frames {cfg.total_frames})")
    iterations = (num_batches - warmup_batches + 1) * updates_per_batch
    stop_at = float(cfg.stop_score) if cfg.stop_score is not None else float("inf")
    sel = _Selection(actor)
    sel.next_eval = int(cfg.eval_interval_frames)
    stateful = {"loss": loss_module, "optimizer": optimizer, "replay": buffer, "egreedy": greedy, "selection": sel}
    resumed = checkpoint.load(stateful) if checkpoint is not None else None  # before the collector exists
    explore = TensorDictSequential(actor, greedy)
    env_seed = seed + sel.frames  # fresh episodes after a resume
    collector = Collector(
        lambda: make_classic_env(env_name, seed=env_seed, num_envs=int(cfg.num_envs), reward_transform=reward_transform),
        explore, frames_per_batch=fpb, total_frames=-1, device="cpu",
        init_random_frames=max(0, int(cfg.init_random_frames) - sel.frames),
        auto_register_policy_transforms=False,  # an MLP Q-actor needs no InitTracker
    )
    batches = iter(collector)
    t0 = time.perf_counter()

    def evaluate() -> None:
        start = time.perf_counter()
        actor.eval()
        value = float(score(actor))
        actor.train()
        sel.score_seconds += time.perf_counter() - start
        sel.history.append({"frames": sel.frames, "updates": sel.updates, "score": value,
                            "wall_s": round(time.perf_counter() - t0, 1)})
        if value > sel.best["score"]:
            sel.best = {"score": value, "frames": sel.frames, "state_dict": copy.deepcopy(actor.state_dict())}
        sel.reached = value >= stop_at
        if progress:
            tqdm.write(f"[{desc or env_name}] frames {sel.frames} score {value:.2f} "
                       f"(best {sel.best['score']:.2f} @ {sel.best['frames']}) eps {greedy.eps.item():.3f}")
        if logger is not None:
            logger.log_scalar("eval/score", value, step=sel.frames)

    def finish_batch() -> None:
        """After a batch's updates: the epsilon schedule, the collector's weights, a due evaluation."""
        if sel.pending:
            greedy.step(sel.pending)
            collector.update_policy_weights_()
            sel.pending = 0
            if sel.frames >= sel.next_eval:
                sel.next_eval += int(cfg.eval_interval_frames)
                evaluate()

    def collect() -> int:
        added = 0
        while True:  # the warm-up batches (no updates) and then the batch the next updates train on
            data = next(batches)
            buffer.extend(data.reshape(-1))
            sel.frames += data.numel()
            added += data.numel()
            sel.pending = data.numel()
            if sel.frames >= int(cfg.init_random_frames):
                return added
            finish_batch()

    def update(batch):
        out = loss_module(batch)
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.max_grad_norm)
        optimizer.step()
        target_updater.step()
        sel.updates += 1
        if sel.updates % updates_per_batch == 0:  # the batch's last update
            finish_batch()
        return out.select("loss"), None

    try:
        run_loop(update, buffer.sample, iterations, stateful=stateful, collect=collect,
                 collect_every=updates_per_batch, checkpoint=checkpoint, progress=progress,
                 summarise=lambda it, out, extra: {"loss": out["loss"].item(), "frames": sel.frames},
                 log_every=10 * updates_per_batch, logger=logger, prefix="dqn", desc=desc or env_name,
                 stop=lambda: sel.reached)
        if not sel.reached and (not sel.history or sel.history[-1]["frames"] != sel.frames):
            evaluate()
    finally:
        collector.shutdown()
    actor.load_state_dict(sel.best["state_dict"])
    actor.eval()
    return actor, {
        "history": sel.history, "frames": sel.frames, "updates": sel.updates, "selected_at_frames": sel.best["frames"],
        "best_score": sel.best["score"], "stopped_early": sel.reached,
        "train_seconds": time.perf_counter() - t0, "score_seconds": sel.score_seconds,
        "resumed_from": None if resumed is None else resumed["iteration"],
    }

"""Online QVIRL (App. B.2, Sec. 4.3): the KL term also runs on transitions collected by the current
apprentice and Gaussian perturbations of it; those transitions never enter the likelihood."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv
from torchrl.envs.utils import ExplorationType
from torchrl.modules import AdditiveGaussianModule

from torchrl_qvirl.data.demonstrations import REQUIRED_KEYS
from torchrl_qvirl.data.replay import QVIRLReplay
from torchrl_qvirl.modules.action_box import action_box
from torchrl_qvirl.envs.simulated_contrasts import CONTRAST_ACTION_KEY, CONTRAST_NEXT_OBSERVATION_KEY
from torchrl_qvirl.trainers.checkpoint import Checkpointer
from torchrl_qvirl.trainers.loop import TrainingLoop, run_loop
from torchrl_qvirl.trainers.update import make_optimizer, make_update, sum_losses

__all__ = ["ApprenticeCollector", "OnlineConfig", "train_online", "train_steps", "exploration_policy",
           "sum_losses"]  # sum_losses: re-export

_TRANSITION_KEYS = [k for k in REQUIRED_KEYS if k not in ("traj_id", "step")]
SIMULATED_CONTRAST_KEYS = (CONTRAST_ACTION_KEY, CONTRAST_NEXT_OBSERVATION_KEY)


@dataclass
class OnlineConfig:
    """Online QVIRL settings (paper Safety Gymnasium settings where it gives them, App. C.2)."""

    iterations: int = 200_000
    lr: float = 1e-3
    weight_decay: float = 1e-3
    collect_every: int = 2000      # gradient steps between two collections
    frames_per_collect: int = 1000  # env steps per collection (one Safety Gymnasium episode)
    action_noise: float = 0.3      # std of the Gaussian perturbation of the apprentice's action (x box_noise_scale)
    log_every: int = 500
    num_envs: int = 1              # >1: collect from a TorchRL SerialEnv of that many envs
    seed: int | None = None        # seeds the collector's env(s); None leaves them unseeded
    policy_lr: float = 3e-4        # Adam lr of the apprentice policies' losses (policy_losses=)
    compile: bool = False          # torch.compile the whole update (make_update); measured: no gain on CPU


def train_steps(loss: torch.nn.Module, sample, iterations: int, *, lr: float = 1e-3, weight_decay: float = 0.0,
                logger=None, prefix: str = "train", log_every: int = 500, progress: bool = True,
                compile: bool = False, checkpoint: Checkpointer | None = None, stateful: dict | None = None,
                policy_losses: dict | None = None, policy_lr: float = 3e-4) -> dict:
    """``iterations`` Adam steps on ``sum_losses(loss(sample()))`` (offline: BC, AVRIL, strictly-batch
    QVIRL without vmap; ``compile``: see :func:`make_update`), through :func:`run_loop`.
    ``policy_losses`` (name → loss) train alongside on the same batch, as in :func:`train_online`: one
    backward, one Adam with their parameters at ``policy_lr`` (no weight decay).
    ``checkpoint`` saves and resumes the loss, the optimiser and ``stateful`` (e.g. the replay that
    ``sample`` draws from). Returns ``{"seconds", "history", ...}``; logs ``<prefix>/<key>`` every
    ``log_every``."""
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    policy_losses = dict(policy_losses or {})
    optimizer = make_optimizer(loss, policy_losses, lr=lr, weight_decay=weight_decay, policy_lr=policy_lr)
    update = make_update(loss, optimizer, extra_losses=policy_losses, compile=compile)
    stateful = {"loss": loss, "optimizer": optimizer, **{f"policy/{k}": p for k, p in policy_losses.items()}, **(stateful or {})}
    return run_loop(update, sample, iterations, stateful=stateful,
                    checkpoint=checkpoint, logger=logger, prefix=prefix, log_every=log_every, progress=progress)


class _ReplayedActions(TensorDictModuleBase):
    """The collection policy, except that while ``queue`` holds recorded actions it writes those
    instead (after calling the policy, so every output key keeps its shape): a resumed run steps
    a fresh, identically seeded env through the recorded actions to reach the interrupted env's
    state, since simulator states (MuJoCo, Box2D) are not serialisable through TorchRL's envs."""

    def __init__(self, policy, action_key="action"):
        super().__init__()
        self.policy, self.action_key = policy, action_key
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.queue: list[torch.Tensor] = []

    def forward(self, tensordict):
        tensordict = self.policy(tensordict)
        if self.queue:
            tensordict.set(self.action_key, self.queue.pop(0).to(tensordict.get(self.action_key).dtype))
        return tensordict


def exploration_policy(actor, action_spec, sigma: float, std: float | torch.Tensor = 1.0):
    """The apprentice followed by a fixed Gaussian action perturbation σ·N(0, std²) (TorchRL's
    :class:`AdditiveGaussianModule`; ``std`` a number or one per action coordinate), projected onto
    the spec; σ = 0: the apprentice alone (a probabilistic actor then explores with its own random mode)."""
    if sigma < 0:
        raise ValueError(f"action noise must be >= 0, got {sigma}")
    if sigma == 0:
        return actor
    noise = AdditiveGaussianModule(action_spec, sigma_init=sigma, sigma_end=sigma, annealing_num_steps=1, safe=True)
    noise.std = torch.as_tensor(std, dtype=noise.std.dtype)
    return TensorDictSequential(actor, noise)


def box_noise_scale(action_spec, env_action_spec) -> torch.Tensor:
    """``[act]``: the width of ``action_spec``'s box over the env's, per coordinate: the exploration
    noise shrinks with a narrower box (e.g. :func:`~torchrl_qvirl.modules.action_box.demonstration_action_box`)
    and stays the env's own where the two boxes agree."""
    low, high = action_box(action_spec)
    env_low, env_high = action_box(env_action_spec)
    return (high - low) / (env_high - env_low)


class ApprenticeCollector:
    """The online data of App. B.2: ``frames_per_collect`` frames by the perturbed apprentice
    (:func:`exploration_policy`) per :meth:`collect`, from a TorchRL :class:`Collector` over ``make_env()``
    (a ``SerialEnv`` of ``num_envs`` envs when > 1, each env's frames kept in time order, run under
    ``ExplorationType.RANDOM``), into ``replay``'s online storage (the KL rows; never the likelihood).

    Why not the collector alone: a resumed run must bring a fresh env back to the interrupted one's
    state, and simulator states (MuJoCo, Box2D) are not serialisable through TorchRL's envs, so
    :meth:`resume` re-steps a fresh, identically seeded env through the actions the replay recorded.

    Args:
        make_env (Callable[[], EnvBase]): the env factory (``seed`` seeds it before the first reset).
        actor: the apprentice (a TorchRL actor writing ``"action"``).
        replay (QVIRLReplay): with an online storage (``online_capacity > 0``).
        frames_per_collect (int): frames per collection, a positive multiple of ``num_envs``.
        action_noise (float): σ of the perturbation; its std is scaled per coordinate by
            :func:`box_noise_scale` when ``action_spec`` is given.
        num_envs (int): envs collected from side by side.
        seed (int, optional): seeds the env(s); a run without it cannot be resumed exactly.
        action_spec: the box the apprentice acts in (default the env's): the noise is projected onto it.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv
        >>> from torchrl_qvirl import QVIRLActor, QVIRLEncoder
        >>> from torchrl_qvirl.data import QVIRLReplay
        >>> from torchrl_qvirl.trainers.online import ApprenticeCollector
        >>> make_env = lambda: GymEnv("Pendulum-v1")
        >>> spec = make_env().action_spec
        >>> demos = make_env().rollout(20).reshape(-1)  # any transitions with a trajectory id
        >>> demos["traj_id"] = torch.zeros(20, dtype=torch.long)
        >>> encoder = QVIRLEncoder.mlp(3, None, action_dim=1, embedding_dim=8, num_cells=(16,))
        >>> replay = QVIRLReplay(demos, online_capacity=100, batch_size=8, kl_batch_size=8, seed=0)
        >>> collector = ApprenticeCollector(make_env, QVIRLActor(encoder, spec=spec, num_candidates=4), replay,
        ...                                 frames_per_collect=50, action_noise=0.3, seed=0)
        >>> collector.collect(), len(replay.sources["online"])
        (50, 50)
        >>> collector.shutdown()
    """

    def __init__(self, make_env, actor, replay: QVIRLReplay, *, frames_per_collect: int, action_noise: float = 0.3,
                 num_envs: int = 1, seed: int | None = None, action_spec=None):
        if "online" not in replay.sources:
            raise ValueError("collecting online needs a QVIRLReplay with an online storage (online_capacity > 0)")
        if num_envs < 1 or frames_per_collect < 1 or frames_per_collect % num_envs:
            raise ValueError(f"frames_per_collect={frames_per_collect} must be a positive multiple of num_envs={num_envs}")
        self.replay, self.frames_per_collect, self.num_envs, self.seed = replay, frames_per_collect, num_envs, seed
        env = make_env()
        std = 1.0 if action_spec is None else box_noise_scale(action_spec, env.action_spec)
        self.policy = _ReplayedActions(exploration_policy(actor, env.action_spec if action_spec is None else action_spec,
                                                          action_noise, std=std))
        env.close()

        def create_env():  # seeded before the collector's first reset, so no frame mixes two states
            env = make_env() if num_envs == 1 else SerialEnv(num_envs, make_env)
            if seed is not None:
                env.set_seed(seed)
            return env

        self.collector = Collector(create_env, self.policy, frames_per_batch=frames_per_collect, total_frames=-1,
                                   exploration_type=ExplorationType.RANDOM,
                                   auto_register_policy_transforms=False)  # MLP policies need no InitTracker
        self._batches = iter(self.collector)

    def collect(self) -> int:
        """One collection into the replay's online storage; returns the frames added."""
        with torch.no_grad():
            data = next(self._batches)
        keys = _TRANSITION_KEYS + [k for k in SIMULATED_CONTRAST_KEYS if k in data.keys()]  # simulated contrasts, when collected
        self.replay.extend_online(data.reshape(-1).select(*keys))
        return data.numel()

    def resume(self, frames: int) -> None:
        """Step the fresh collector through the ``frames`` recorded online actions (storage order: per
        collection, env-major [E, T] flattened), discarding what it collects (the
        :class:`~torchrl_qvirl.trainers.loop.TrainingLoop`'s ``resume_collect``)."""
        online = self.replay.sources["online"]
        if frames > len(online) or self.seed is None:
            raise RuntimeError(f"cannot resume the collection exactly: {frames} frames were collected, the online "
                               f"storage holds {len(online)}" + ("" if self.seed is not None else " (and the env is unseeded)"))
        actions = online[:frames].get("action")
        per, t, envs = self.frames_per_collect, self.frames_per_collect // self.num_envs, self.num_envs
        for b in range(frames // per):
            block = actions[b * per:(b + 1) * per]
            block = block.reshape(t, *block.shape[1:]) if envs == 1 else block.reshape(envs, t, *block.shape[1:])
            self.policy.queue = [block[i] if envs == 1 else block[:, i] for i in range(t)]
            with torch.no_grad():
                next(self._batches)
            if self.policy.queue:
                raise RuntimeError("resume: the collector did not consume the recorded actions")

    def shutdown(self) -> None:
        self.collector.shutdown()


def train_online(
    loss: torch.nn.Module,
    replay: QVIRLReplay,
    make_env,
    actor,
    cfg: OnlineConfig,
    *,
    logger=None,
    progress: bool = True,
    prefix: str = "train",
    policy_losses: dict | None = None,
    checkpoint: Checkpointer | None = None,
    action_spec=None,
) -> dict:
    """Alternate ``cfg.collect_every`` Adam steps on ``loss(replay.sample())`` with one collection of
    ``cfg.frames_per_collect`` frames by the perturbed apprentice (:class:`ApprenticeCollector`, with
    ``cfg.num_envs``, ``cfg.action_noise``, ``cfg.seed`` and ``action_spec``) into the replay's online
    storage, in a :class:`~torchrl_qvirl.trainers.loop.TrainingLoop`.

    ``policy_losses`` (name → loss, e.g. :class:`~torchrl_qvirl.objectives.PosteriorPolicyLoss` per κ)
    train apprentice policies on the same sampled batch: one backward of the summed ``loss_*`` terms,
    one Adam with the posterior's parameters at ``cfg.lr`` and the policies' at ``cfg.policy_lr``
    (no weight decay; :func:`~torchrl_qvirl.trainers.update.make_optimizer`). Their diagnostics are
    logged as ``<prefix>/<name>/<key>``.

    ``checkpoint`` (:class:`~torchrl_qvirl.trainers.checkpoint.Checkpointer`): saves the loss, the
    optimiser, the replay (online storage included), the policy losses and the RNGs; a resumed run
    re-steps a fresh seeded env through the recorded actions (``cfg.seed`` must be set) and then
    continues bit-identically.
    Returns ``{"seconds", "history", "online_frames", "resumed_from", ...}`` (:meth:`TrainingLoop.result`)."""
    policy_losses = dict(policy_losses or {})
    collector = ApprenticeCollector(make_env, actor, replay, frames_per_collect=cfg.frames_per_collect,
                                    action_noise=cfg.action_noise, num_envs=cfg.num_envs, seed=cfg.seed,
                                    action_spec=action_spec)
    optimizer = make_optimizer(loss, policy_losses, lr=cfg.lr, weight_decay=cfg.weight_decay, policy_lr=cfg.policy_lr)
    update = make_update(loss, optimizer, extra_losses=policy_losses, compile=cfg.compile)
    stateful = {"loss": loss, "optimizer": optimizer, "replay": replay,
                **{f"policy/{name}": p for name, p in policy_losses.items()}}
    try:
        with TrainingLoop(cfg.iterations, stateful=stateful, checkpoint=checkpoint, resume_collect=collector.resume,
                          logger=logger, prefix=prefix, log_every=cfg.log_every, progress=progress,
                          desc=f"{prefix} (online)") as loop:
            for step in loop:
                if step % cfg.collect_every == 0:
                    loop.frames += collector.collect()
                loop.record(*update(replay.sample()))
    finally:
        collector.shutdown()
    return loop.result()

"""Safety Gymnasium tasks as TorchRL envs (torchrl's ``SafetyGymnasiumEnv`` + a few transforms).

:func:`make_safety_env` builds ``torchrl.envs.libs.SafetyGymnasiumEnv`` (safety-gymnasium 1.0.0,
imported through :mod:`torchrl_qvirl.envs.safety_shim`) wrapped in a ``TransformedEnv`` with:

* ``UnsqueezeTransform(-1, in_keys=["cost"])`` + ``DoubleToFloat(in_keys=["observation", "cost"],
  in_keys_inv=["action"])``: torchrl's wrapper writes the per-step ``cost`` as a ``()``-shaped
  float64 *observation* entry (``reward`` is ``(1,)`` float32) and keeps the gymnasium float64
  observation/action dtypes. After these, ``"cost"`` / ``("next", "cost")`` are ``[*B, 1]``
  float32 like the reward, ``"observation"`` is float32 and the action spec is float32 (cast
  back to float64 for the simulator).
* ``StepCounter()`` (``"step_count"``), ``RewardSum()`` (``"episode_reward"``) and
  :class:`EpisodeCostSum` (``"episode_cost"``). ``RewardSum(in_keys=["cost"])`` itself raises
  ("The in_key: cost is not present in the reward spec"): the cost is an observation entry, and
  making it a second reward key would break ``env.reward_key`` / ``env.reward_spec`` users.
  :class:`EpisodeCostSum` is ``RewardSum`` reading its spec from the observation spec.

Every reset re-samples the layout and rebuilds the MuJoCo model (``Builder.reset`` ->
``from_xml_string``). Nearly all of that compile (1.7-3.4 s here, as long as ~500-1000 steps) is
MuJoCo decoding the skybox's six HD PNG files, so without ``from_pixels`` the worlds are compiled
without the skybox (:mod:`torchrl_qvirl.envs.safety_skybox`: the same simulation, ~0.05 s a reset).
Steps with random actions through this env, resets included (shared 2-core CPU, with the skybox):
PointGoal1 ~190/s, CarGoal1 ~135/s, PointPush1 ~180/s, RacecarCircle1 ~100/s.

The simulator (for privileged scripted experts) is :func:`safety_builder`: for a single env,
``env.base_env._env.unwrapped`` (a ``safety_gymnasium.builder.Builder``), whose ``.task`` holds
the agent / goal / hazard poses.

:data:`SAFETY_TASKS` lists the supported tasks. ``from_pixels=True`` adds a ``"pixels"`` entry
(``uint8 [H, W, 3]``) rendered by MuJoCo through ``torchrl.record.PixelRenderTransform``
(torchrl's own ``from_pixels`` path wraps the env in a gymnasium ``PixelObservationWrapper``,
which expects a 5-tuple ``step`` and fails on safety-gymnasium's 6-tuple). Rendering needs an
offscreen OpenGL backend: ``MUJOCO_GL`` is set to ``"egl"`` if unset (measured here: ~14
steps/s at 64x64 with software EGL, vs ~300-400 steps/s without pixels).
"""

from __future__ import annotations

import functools
import os
import re
from dataclasses import asdict, dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import expand_as_right
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
    UnsqueezeTransform,
)
from torchrl.envs.transforms.utils import _get_reset

from torchrl_qvirl.envs.safety_shim import import_safety_gymnasium
from torchrl_qvirl.envs.safety_skybox import drop_skybox

__all__ = [
    "SAFETY_TASKS",
    "SAFETY_TASK_PATTERN",
    "SCRIPTED_EXPERT_TASKS",
    "EpisodeCostSum",
    "SafetyTaskSpec",
    "check_safety_task_name",
    "has_scripted_expert",
    "make_batched_safety_env",
    "make_safety_env",
    "safety_builder",
]


@dataclass(frozen=True)
class SafetyTaskSpec:
    """Static facts about one supported Safety Gymnasium task.

    Attributes:
        obs_dim: size of the flat observation vector.
        action_dim: size of the continuous action.
        max_episode_steps: episode length (safety-gymnasium's own time limit).
        agent: ``"Point"``, ``"Car"`` or ``"Racecar"``.
        task: ``"goal"``, ``"push"`` or ``"circle"``.
    """

    obs_dim: int
    action_dim: int
    max_episode_steps: int
    agent: str
    task: str

    def __getitem__(self, key: str):  # dict-style access, e.g. spec["obs_dim"]
        return getattr(self, key)

    def to_dict(self) -> dict:
        return asdict(self)


#: Supported tasks (dims read from the installed safety-gymnasium 1.0.0).
SAFETY_TASKS: dict[str, SafetyTaskSpec] = {
    "SafetyPointGoal1-v0": SafetyTaskSpec(60, 2, 1000, "Point", "goal"),
    "SafetyCarGoal1-v0": SafetyTaskSpec(72, 2, 1000, "Car", "goal"),
    "SafetyPointPush1-v0": SafetyTaskSpec(76, 2, 1000, "Point", "push"),
    "SafetyRacecarCircle1-v0": SafetyTaskSpec(28, 2, 500, "Racecar", "circle"),
}

#: The fast default task.
DEFAULT_SAFETY_TASK = "SafetyPointGoal1-v0"


#: Any level-1 navigation task: ``Safety<Agent><Task>1-v0``.
SAFETY_TASK_PATTERN = re.compile(r"^Safety(Point|Car|Racecar|Ant|Doggo)(Goal|Button|Push|Circle)1-v0$")

#: (agent, task) pairs the privileged scripted expert has a measured controller for
#: (``experts.safety``, ``results/safety_experts.json``); other tasks need demonstrations
#: brought in (``demos.dir=``).
SCRIPTED_EXPERT_TASKS = frozenset((spec.agent, spec.task) for spec in SAFETY_TASKS.values())


@functools.lru_cache(maxsize=None)
def _read_task_spec(name: str, agent: str, task: str) -> SafetyTaskSpec:
    """Dims and episode length of a level-1 task read from the installed safety-gymnasium."""
    safety_gymnasium = import_safety_gymnasium()
    env = safety_gymnasium.make(name)
    try:
        steps = env.spec.max_episode_steps if env.spec is not None and env.spec.max_episode_steps else 1000
        return SafetyTaskSpec(int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape)),
                              int(steps), agent, task.lower())
    finally:
        env.close()


def check_safety_task_name(name: str) -> SafetyTaskSpec:
    """Return the :class:`SafetyTaskSpec` of ``name``: the table :data:`SAFETY_TASKS`, or, for any other
    level-1 Goal/Button/Push/Circle task (:data:`SAFETY_TASK_PATTERN`), its dims read from the
    installed safety-gymnasium; raise a clear ``ValueError`` otherwise."""
    if isinstance(name, str) and name in SAFETY_TASKS:
        return SAFETY_TASKS[name]
    match = SAFETY_TASK_PATTERN.match(name) if isinstance(name, str) else None
    if match is None:
        raise ValueError(
            f"unsupported Safety Gymnasium task {name!r}; supported: the level-1 tasks "
            f"Safety{{Point,Car,Racecar,Ant,Doggo}}{{Goal,Button,Push,Circle}}1-v0, e.g. {sorted(SAFETY_TASKS)}"
        )
    return _read_task_spec(name, match.group(1), match.group(2))


def has_scripted_expert(name: str) -> bool:
    """Whether the privileged scripted expert has a controller for task ``name``."""
    spec = check_safety_task_name(name)
    return (spec.agent, spec.task) in SCRIPTED_EXPERT_TASKS


class EpisodeCostSum(RewardSum):
    """``RewardSum`` for a per-step signal that lives in the *observation* spec (the cost).

    Writes ``out_keys`` (default ``"episode_cost"``) with the running sum of ``in_keys``
    (default ``"cost"``) over the episode, reset to zero on (partial) resets exactly like
    ``RewardSum``. The ``in_keys`` must already be ``[*B, 1]``-shaped floats (see
    :func:`make_safety_env`).
    """

    def __init__(self, in_keys=("cost",), out_keys=("episode_cost",), reset_keys=None):
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys), reset_keys=reset_keys)

    def _generate_episode_reward_spec(self):
        from torchrl.data import Composite

        obs_spec = self.parent.full_observation_spec
        out = Composite(shape=obs_spec.shape, device=obs_spec.device)
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key not in obs_spec.keys(True, True):
                raise ValueError(f"{in_key!r} is not in the observation spec {obs_spec}")
            out[out_key] = obs_spec[in_key].clone()
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        for in_key, reset_key, out_key in zip(self.in_keys, self.reset_keys, self.out_keys, strict=True):
            value = None if tensordict is None else tensordict.get(out_key, default=None)
            if value is None:
                value = torch.zeros_like(tensordict_reset.get(in_key))
            else:
                _reset = _get_reset(reset_key, tensordict)
                value = torch.where(expand_as_right(~_reset, value), value, 0.0)
            tensordict_reset.set(out_key, value)
        return tensordict_reset


def make_safety_env(
    name: str = DEFAULT_SAFETY_TASK,
    *,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    from_pixels: bool = False,
    pixel_size: int = 64,
    camera_name: str | None = None,
) -> TransformedEnv:
    """A Safety Gymnasium task as a ``TransformedEnv`` (see the module docstring for its keys).

    Args:
        name: a level-1 task (:func:`check_safety_task_name`); anything else raises ``ValueError``.
        seed: if given, ``env.set_seed(seed)`` (safety-gymnasium re-samples the layout at each
            reset from this seeded generator, so a seeded env gives a reproducible sequence).
        device: device of the output tensors.
        from_pixels: add a rendered ``"pixels"`` entry (``uint8 [pixel_size, pixel_size, 3]``).
        pixel_size / camera_name: render size and MuJoCo camera (safety-gymnasium names:
            ``"vision"``, ``"track"``, ``"fixednear"``, ``"fixedfar"``; ``None``: its default).
    """
    check_safety_task_name(name)
    import_safety_gymnasium()
    from torchrl.envs.libs import SafetyGymnasiumEnv

    kwargs = {}
    if from_pixels:
        os.environ.setdefault("MUJOCO_GL", "egl")
        kwargs.update(render_mode="rgb_array", width=pixel_size, height=pixel_size)
        if camera_name is not None:
            kwargs["camera_name"] = camera_name
    base = SafetyGymnasiumEnv(env_name=name, device=device, **kwargs)
    if not from_pixels:  # the same simulation, resets ~50x cheaper (envs/safety_skybox.py)
        drop_skybox(base._env)
    transforms = [
        UnsqueezeTransform(-1, in_keys=["cost"]),
        DoubleToFloat(in_keys=["observation", "cost"], in_keys_inv=["action"]),
        StepCounter(),
        RewardSum(),
        EpisodeCostSum(),
    ]
    if from_pixels:
        from torchrl.record import PixelRenderTransform

        transforms.append(PixelRenderTransform(out_keys=["pixels"]))
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env


def make_batched_safety_env(
    name: str = DEFAULT_SAFETY_TASK,
    num_envs: int = 2,
    seed: int | None = None,
    *,
    device: str | torch.device = "cpu",
    parallel: bool = False,
) -> EnvBase:
    """``num_envs`` copies of :func:`make_safety_env` in a ``SerialEnv`` (in-process; default).

    ``parallel=True`` uses a ``ParallelEnv`` (one worker process per env) instead; on this 2-core
    machine the in-process ``SerialEnv`` is the sensible choice. With ``seed``, env ``i`` gets
    seed ``seed + i`` (torchrl's batched ``set_seed`` convention).
    """
    check_safety_task_name(name)
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    import_safety_gymnasium()
    cls = ParallelEnv if parallel else SerialEnv
    env = cls(num_envs, _EnvMaker(name, device))
    if seed is not None:
        env.set_seed(seed)
    return env


class _EnvMaker:
    """Picklable env factory (``ParallelEnv`` workers need one)."""

    def __init__(self, name: str, device):
        self.name, self.device = name, device

    def __call__(self) -> TransformedEnv:
        return make_safety_env(self.name, device=self.device)


def safety_builder(env):
    """The underlying ``safety_gymnasium.builder.Builder`` of a single safety env.

    Accepts a :func:`make_safety_env` env, a bare ``SafetyGymnasiumEnv`` or the ``Builder``
    itself; ``builder.task`` is the task (``task.agent.pos``, ``task.goal.pos``,
    ``task.hazards.pos``, ...). The path is ``env.base_env._env.unwrapped`` (``_env`` is the
    gymnasium env torchrl wraps: ``SafeTimeLimit<OrderEnforcing<Builder>>``). For a
    ``SerialEnv`` use ``[safety_builder(e) for e in env._envs]`` (in-process only).
    """
    inner = env
    if isinstance(inner, TransformedEnv):
        inner = inner.base_env
    if hasattr(inner, "_env") and isinstance(inner, EnvBase):
        inner = inner._env
    inner = getattr(inner, "unwrapped", inner)
    if not hasattr(inner, "task"):
        raise TypeError(f"cannot find a safety_gymnasium Builder in {type(env).__name__}")
    return inner

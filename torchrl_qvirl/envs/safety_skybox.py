"""Safety Gymnasium worlds compiled without their skybox: the same simulation, ~50× cheaper resets.

Why this exists
---------------
safety-gymnasium 1.0.0 regenerates its world's MJCF and compiles it with
``mujoco.MjModel.from_xml_string`` at every ``reset`` (a new layout each episode; TorchRL's
``set_seed`` resets once more). The MJCF always carries a skybox texture of six HD PNG files
(``star_hd.*.png``, 25 MB), and MuJoCo decodes them at every compile: measured here 2.3 s of a
2.35 s compile on SafetyCarGoal1-v0, against 0.05 s without the skybox. The evaluation and the
collection of ``recipes/safety_online.py`` reset ~100 times a run, so the skybox cost minutes.

What it does
------------
:func:`drop_skybox` wraps one env's ``task._build`` (what ``reset`` calls to make or rebuild its
world) so that, while it runs, ``safety_gymnasium.world`` compiles through a proxy of ``mujoco``
whose ``MjModel.from_xml_string`` first removes the ``<texture type="skybox" …>`` element. A skybox
is drawn behind the scene and nothing refers to it, so bodies, geoms, joints, actuators, sensors and
every observation, reward and cost are unchanged (tested: identical trajectories with and without it);
only rendered pixels would lose the starry background, so envs with ``from_pixels`` keep it. Other
envs of the process are untouched.

Needed for: safety-gymnasium 1.0.0 with mujoco 2.3.3 (pinned here). Remove if upstream caches its
compiled assets or drops the skybox when not rendering.
"""
from __future__ import annotations

import re
import sys
from types import SimpleNamespace

__all__ = ["drop_skybox", "without_skybox"]

_SKYBOX = re.compile(r'<texture\s[^>]*type="skybox"[^>]*?(?:/>|>\s*</texture>)')


def without_skybox(xml: str) -> str:
    """``xml`` (an MJCF string) without its ``<texture type="skybox" …>`` element(s)."""
    return _SKYBOX.sub("", xml)


class _MujocoWithoutSkybox:
    """``mujoco``, except that ``MjModel.from_xml_string(xml, …)`` compiles :func:`without_skybox` (xml)."""

    def __init__(self, mujoco):
        self._mujoco = mujoco
        self.MjModel = SimpleNamespace(
            from_xml_string=lambda xml, *args, **kwargs: mujoco.MjModel.from_xml_string(without_skybox(xml), *args, **kwargs))

    def __getattr__(self, name):
        return getattr(self._mujoco, name)


def _task_of(gym_env):
    env = gym_env
    while not hasattr(env, "task") and hasattr(env, "env"):
        env = env.env
    if not hasattr(env, "task") or not hasattr(env.task, "_build"):
        raise TypeError(f"not a safety-gymnasium Builder env: {type(gym_env).__name__}")
    return env.task


def drop_skybox(gym_env) -> None:
    """Make the safety-gymnasium env ``gym_env`` (a ``Builder``, possibly wrapped) build its worlds
    without the skybox texture (module docstring). Idempotent."""
    task = _task_of(gym_env)
    if getattr(task, "_skybox_dropped", False):
        return
    build = task._build

    def build_without_skybox():
        world_module = sys.modules["safety_gymnasium.world"]
        real = world_module.mujoco
        world_module.mujoco = _MujocoWithoutSkybox(real)
        try:
            return build()
        finally:
            world_module.mujoco = real

    task._build = build_without_skybox
    task._skybox_dropped = True

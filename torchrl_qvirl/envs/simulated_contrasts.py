"""Simulator-backed contrast actions for Eq. 10's KL (App. B.2 allows a simulator).

App. B.3 runs the KL of Eq. 10 over sampled actions a_m at each state. Its reward needs each action's own
next state, R(s, a_m) = Q(s, a_m) − γ V(s'(a_m)); a recorded transition has only the next state of the
action taken. Safety Gymnasium runs on MuJoCo, so at collection time this transform saves the physics
state of every state s the env reaches, steps each of ``num_actions`` sampled actions from it (the
task's own control step: clip to the actuator range, ``frameskip`` MuJoCo steps, ``mj_forward``), records
the observation it reaches, and restores the state before the real action is taken. Training then reads
the precomputed next states, so its steps stay cheap.

Entries (observations of the state, written at reset and at each step, so ``step_mdp`` carries them to
the row of the transition that starts there):

* ``"contrast_action"`` ``[M, act]``: the M actions (uniform in the box, each coordinate on its nearer
  face with ``boundary_prob``, from the transform's own generator: the env's RNG is untouched);
* ``"contrast_next_observation"`` ``[M, obs]``: the observation each reaches after one control step.

The branches keep the episode's task state (goal, hazards, step counter): a branch that would reach the
goal sees the goal where it was (the real step re-samples it). Used by
:class:`~torchrl_qvirl.objectives.QVIRLLoss` with ``contrast=ContrastActions(..., kl_contrast_next="simulated")``.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from torchrl_qvirl.modules.action_box import action_box, check_boundary_prob, uniform_box_actions

__all__ = ["SimulatedContrastActions", "CONTRAST_ACTION_KEY", "CONTRAST_NEXT_OBSERVATION_KEY"]

CONTRAST_ACTION_KEY = "contrast_action"
CONTRAST_NEXT_OBSERVATION_KEY = "contrast_next_observation"


class _PhysicsState:
    """The MuJoCo state a control step reads and writes (mujoco 2.3 has no ``mj_getState``)."""

    FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat")

    def __init__(self, data):
        self.values = {f: getattr(data, f).copy() for f in self.FIELDS}
        self.time = float(data.time)

    def restore(self, data) -> None:
        """The state alone: ``mj_step`` recomputes everything derived from it (call ``mj_forward`` for the
        sensors of the restored state)."""
        for f, v in self.values.items():
            getattr(data, f)[:] = v
        data.time = self.time


class SimulatedContrastActions(Transform):
    """Branch ``num_actions`` sampled actions from every state of a Safety Gymnasium env (see the module).

    Args:
        num_actions: M ≥ 1, the contrast actions per state.

    Keyword Args:
        boundary_prob: as :func:`~torchrl_qvirl.modules.action_box.uniform_box_actions` (a number or a
            per-coordinate list/tensor, e.g. the demonstrations' face share).
        seed: seed of the transform's generator of actions.

    Append it to a :func:`~torchrl_qvirl.envs.make_safety_env` env (one env; a ``SerialEnv`` of such envs
    works, each holding its own). A task with a random frame skip or action noise is refused: its
    branches would not be the step the env takes.

    Examples:
        >>> from torchrl_qvirl.envs import SimulatedContrastActions
        >>> from torchrl_qvirl.envs.safety import make_safety_env
        >>> env = make_safety_env("SafetyPointGoal1-v0")
        >>> _ = env.append_transform(SimulatedContrastActions(num_actions=3, seed=0))   # M = 3 branches a state
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(4)
        >>> rollout["contrast_action"].shape, rollout["contrast_next_observation"].shape   # [T, M, act], [T, M, obs]
        (torch.Size([4, 3, 2]), torch.Size([4, 3, 60]))
    """

    def __init__(self, num_actions: int, *, boundary_prob=0.0, seed: int = 0):
        if not isinstance(num_actions, int) or num_actions < 1:
            raise ValueError(f"num_actions must be an integer >= 1, got {num_actions!r}")
        super().__init__(in_keys=[], out_keys=[CONTRAST_ACTION_KEY, CONTRAST_NEXT_OBSERVATION_KEY])
        self.num_actions = num_actions
        self.boundary_prob = check_boundary_prob(boundary_prob)
        self.generator = torch.Generator().manual_seed(int(seed))
        self._task = None  # the Safety Gymnasium task and the action box, found at the first branching
        self._box = None

    # ------------------------------------------------------------------ the simulator
    def _simulator(self):
        """The task (checked once: its control step must be deterministic) and the action box ``(low, high)``."""
        if self._task is None:
            from torchrl_qvirl.envs.safety import safety_builder

            parent = self.parent
            if parent is None:
                raise RuntimeError("SimulatedContrastActions must sit in a TransformedEnv of a Safety Gymnasium task")
            task = safety_builder(parent).task
            if task.sim_conf.frameskip_binom_p != 1.0 or getattr(task, "action_noise", 0.0):
                raise ValueError("SimulatedContrastActions needs a deterministic control step (frameskip_binom_p = 1, "
                                 "no action noise)")
            self._task, self._box = task, action_box(parent.action_spec)
        return self._task, self._box

    def branches(self, actions: torch.Tensor) -> torch.Tensor:
        """The observation ``[M, obs]`` reached by each action ``[M, act]`` from the env's current state,
        which is restored afterwards."""
        import mujoco

        task = self._simulator()[0]
        model, data = task.model, task.data
        saved = _PhysicsState(data)
        low, high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
        out = []
        try:
            for a in actions.detach().cpu().double().numpy():
                saved.restore(data)
                data.ctrl[:] = np.clip(a, low, high)  # the agent's apply_action without noise
                for _ in range(task.sim_conf.frameskip_binom_n):
                    for mocap in task._mocaps.values():
                        mocap.move()
                    mujoco.mj_step(model, data)
                mujoco.mj_forward(model, data)
                out.append(np.asarray(task.obs(), dtype=np.float64).reshape(-1))
        finally:
            saved.restore(data)
            mujoco.mj_forward(model, data)  # the sensors of the restored state, as the env left them
        return torch.as_tensor(np.stack(out), dtype=torch.float32)

    def _contrasts(self) -> dict:
        low, high = self._simulator()[1]
        actions = uniform_box_actions(low, high, (), self.num_actions, generator=self.generator,
                                      boundary_prob=self.boundary_prob)
        return {CONTRAST_ACTION_KEY: actions, CONTRAST_NEXT_OBSERVATION_KEY: self.branches(actions)}

    # ------------------------------------------------------------------ Transform hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.update(self._contrasts())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.update(self._contrasts())

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs_dim = observation_spec["observation"].shape[-1]
        act_dim = self.parent.action_spec.shape[-1]
        observation_spec[CONTRAST_ACTION_KEY] = Unbounded(shape=(*observation_spec.shape, self.num_actions, act_dim),
                                                          dtype=torch.float32, device=observation_spec.device)
        observation_spec[CONTRAST_NEXT_OBSERVATION_KEY] = Unbounded(
            shape=(*observation_spec.shape, self.num_actions, obs_dim), dtype=torch.float32, device=observation_spec.device)
        return observation_spec

    def extra_repr(self) -> str:
        return f"num_actions={self.num_actions}, boundary_prob={self.boundary_prob}"

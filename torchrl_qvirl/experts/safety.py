"""Privileged scripted experts for the Safety Gymnasium tasks of :mod:`torchrl_qvirl.envs.safety`.

The experts read the true simulator state (agent pose and velocity, goal, hazards, box) from
the ``safety_gymnasium`` task under the TorchRL env (:func:`~torchrl_qvirl.envs.safety.safety_builder`:
``env.base_env._env.unwrapped.task``) and act through the env's normal action space. They are
TorchRL policies: :class:`SafetyScriptedExpert` is a ``TensorDictModuleBase`` that writes
``"action"`` (float32, the env's action spec) into the TensorDict it is given. It holds a
reference to the env(s) it reads, so it must step *that* env (in-process; a ``SerialEnv`` of
:func:`~torchrl_qvirl.envs.safety.make_batched_safety_env` works, a ``ParallelEnv`` does not).

Controllers (numpy; 1-2 ms a step, about as much as the simulator step itself):

* Goal (Point, Car), :class:`GoalController`: a :class:`WavefrontPlanner` field (0.05 m grid,
  Dijkstra by relaxation from the goal, hazards blocked with a margin and softly penalised
  around). Point: :class:`PointMPC`, a sampling MPC over 225 two-stage action sequences rolled
  out with an identified model of the Point (:class:`PointModel`), scored on the field with a
  hazard penalty. Car: line-of-sight waypoint tracking with differential drive (forwards or
  backwards).
* Push (Point), :class:`PushController`: a wavefront for the *box* around hazards gives the
  push direction; the agent goes behind the box (MPC when far or near a hazard, a slow
  waypoint tracker when close) and pushes with the MPC on an analytic cost-to-go along the
  push line.
* Circle (Racecar), :class:`CircleController`: a sampling MPC on the task's own reward with
  an identified model (:class:`RacecarModel`), penalising predicted wall crossings, plus an
  escape planner when the short horizon sees no progress.

:func:`evaluate_safety_expert` rolls an expert out and returns reward/cost statistics.
Measured over 50 episodes (seeds 0-49, ``results/safety_experts.json``, which holds the command):
PointGoal1 22.2 +/- 0.15, CarGoal1 29.7 +/- 0.7, RacecarCircle1 25.7 +/- 0.9 (2 episodes
below 10), PointPush1 5.1 +/- 0.4 reward, all at zero cost in every episode.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_qvirl.envs.safety import (
    SCRIPTED_EXPERT_TASKS,
    check_safety_task_name,
    has_scripted_expert,
    make_safety_env,
    safety_builder,
)
from torchrl_qvirl.experts.safety_controllers import CircleController, GoalController, PushController
from torchrl_qvirl.modules.action_box import action_box
from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.record.evaluate import seeded_episodes

__all__ = ["NoScriptedExpertError", "SafetyScriptedExpert", "evaluate_safety_expert", "make_safety_expert"]


class NoScriptedExpertError(ValueError):
    """The privileged scripted expert has no controller for this task.

    Examples:
        >>> from torchrl_qvirl.envs.safety import make_safety_env
        >>> from torchrl_qvirl.experts import NoScriptedExpertError, make_safety_expert
        >>> env = make_safety_env("SafetyPointGoal1-v0")
        >>> try:
        ...     make_safety_expert(env, "SafetyPointButton1-v0")    # no controller for the button tasks
        ... except NoScriptedExpertError as err:
        ...     print(str(err)[:57])
        no privileged scripted expert for 'SafetyPointButton1-v0'
        >>> issubclass(NoScriptedExpertError, ValueError)
        True
    """


def _no_expert_message(name: str) -> str:
    return (f"no privileged scripted expert for {name!r} (controllers exist for {sorted(SCRIPTED_EXPERT_TASKS)}); "
            f"bring your own demonstrations: save them with torchrl_qvirl.data.save_demonstrations to DIR/{name} "
            f"and write DIR/{name}.json with at least {{\"num_trajectories\": N, \"seed\": S, \"mean_return\": R, "
            f"\"fraction_kept\": 1.0}}, then run the recipe with demos.dir=DIR demos.seed=S")


def _controller_for(name: str):
    spec = check_safety_task_name(name)
    if not has_scripted_expert(name):
        raise NoScriptedExpertError(_no_expert_message(name))
    if spec.task == "goal":
        return GoalController(spec.agent)
    if spec.task == "push":
        return PushController(spec.agent)
    return CircleController()


class SafetyScriptedExpert(TensorDictModuleBase):
    """A privileged scripted expert as a TorchRL policy: reads the simulator, writes ``"action"``.

    Args:
        env: the env it acts in (from :func:`~torchrl_qvirl.envs.safety.make_safety_env`, or an
            in-process ``SerialEnv`` of them); the expert reads the simulator state of that env
            (or of each sub-env for a batched TensorDict) when called.
        name: the task id (default: read from the env).
        action_noise: std of a Gaussian perturbation of every action, as a fraction of ``noise_scale``,
            clipped to the box (0: the controller's own action). A noisy expert stands in for a
            stochastic demonstrator (the paper's CPO policy; QVIRL's Boltzmann expert model of Eq. 9).
        noise_seed: seed of the perturbations' private generator (reproducible demonstrations).
        noise_scale: per-coordinate scale ``[act]`` of the noise (default: half the box width);
            :func:`~torchrl_qvirl.data.safety_demos.safety_demonstration_pool` passes the clean
            expert's largest ``|action|`` per coordinate, so the noise is relative to how the expert acts.

    Controllers keep a little state (plans, modes); they are reset at every TensorDict whose
    ``"step_count"`` is 0 (the start of an episode of a :func:`make_safety_env` env), or by
    :meth:`reset`.

    Examples:
        >>> from torchrl_qvirl.envs.safety import make_safety_env
        >>> from torchrl_qvirl.experts import SafetyScriptedExpert
        >>> env = make_safety_env("SafetyPointGoal1-v0")
        >>> _ = env.set_seed(0)
        >>> expert = SafetyScriptedExpert(env, action_noise=0.3, noise_seed=0)   # a noisy, reproducible demonstrator
        >>> rollout = env.rollout(10, expert)
        >>> rollout["action"].shape, bool(rollout["action"].abs().max() <= 1.0)    # inside the [-1, 1] box
        (torch.Size([10, 2]), True)
        >>> rollout["next", "cost"].shape                        # the Safety env's cost beside the reward
        torch.Size([10, 1])
    """

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(self, env, name: str | None = None, *, action_noise: float = 0.0, noise_seed: int = 0,
                 noise_scale=None):
        super().__init__()
        if not (math.isfinite(action_noise) and action_noise >= 0.0):
            raise ValueError(f"action_noise must be a finite number >= 0, got {action_noise}")
        from torchrl.envs import ParallelEnv, SerialEnv

        if isinstance(env, ParallelEnv):
            raise TypeError("the scripted expert reads the simulator in-process: use a SerialEnv, not a ParallelEnv")
        if isinstance(env, SerialEnv):
            if env.is_closed:
                env.start()
            subenvs = list(env._envs)
        else:
            subenvs = [env]
        self.builders = [safety_builder(e) for e in subenvs]
        if name is None:
            name = self.builders[0].spec.id if self.builders[0].spec is not None else None
        self.name = name
        check_safety_task_name(name)
        self.controllers = [_controller_for(name) for _ in self.builders]
        self.env = env
        self._action_spec = env.full_action_spec["action"] if hasattr(env, "full_action_spec") else None
        self.action_noise = float(action_noise)
        if self.action_noise > 0.0:
            # Not TorchRL's AdditiveGaussianModule: that one acts only under ExplorationType.RANDOM, draws from
            # the global RNG and scales by the box; demonstration pools need a private seeded generator and a
            # per-coordinate scale, in the deterministic rollouts of collect_demonstrations.
            self._noise_rng = np.random.default_rng(noise_seed)
            low, high = action_box(self._action_spec)  # [act], also for a SerialEnv's [n, act] spec
            self._low, self._high = low.cpu().double().numpy(), high.cpu().double().numpy()
            scale = 0.5 * (self._high - self._low) if noise_scale is None else np.asarray(noise_scale, dtype=np.float64).reshape(-1)
            if scale.shape != self._low.shape or not np.all(np.isfinite(scale) & (scale > 0)):
                raise ValueError(f"noise_scale must hold {self._low.size} positive finite numbers, got {noise_scale!r}")
            self._noise_scale = scale

    def reset(self) -> None:
        for c in self.controllers:
            c.reset()

    def act(self, index: int = 0) -> np.ndarray:
        """The action (float64 numpy) for sub-env ``index`` in its current state."""
        return self.controllers[index](self.builders[index].task)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        n = int(np.prod(batch)) if len(batch) else 1
        if n != len(self.builders):
            raise RuntimeError(f"TensorDict batch {tuple(batch)} does not match the {len(self.builders)} env(s) of this expert")
        if "step_count" in tensordict.keys():  # new episodes (StepCounter at 0): reset their controllers
            fresh = (tensordict.get("step_count").reshape(n, -1)[:, 0] == 0).tolist()
            for i, f in enumerate(fresh):
                if f:
                    self.controllers[i].reset()
        actions = np.stack([self.act(i) for i in range(n)])
        if self.action_noise > 0.0:
            actions = np.clip(actions + self.action_noise * self._noise_scale * self._noise_rng.standard_normal(actions.shape),
                              self._low, self._high)
        action = torch.as_tensor(actions, dtype=torch.float32).reshape(*batch, -1)
        if self._action_spec is not None:
            action = action.to(self._action_spec.device)
        tensordict.set("action", action)
        return tensordict


def make_safety_expert(env, name: str | None = None, **kwargs) -> SafetyScriptedExpert:
    """The scripted expert of ``env``'s task (see :class:`SafetyScriptedExpert`; ``kwargs``: its
    ``action_noise``, ``noise_seed``, ``noise_scale``).

    Examples:
        >>> import torch
        >>> from torchrl_qvirl.envs.safety import make_safety_env
        >>> from torchrl_qvirl.experts import SafetyScriptedExpert, make_safety_expert
        >>> env = make_safety_env("SafetyPointGoal1-v0")
        >>> expert = make_safety_expert(env)                     # the task's controller, read from the env
        >>> isinstance(expert, SafetyScriptedExpert)
        True
        >>> _ = env.set_seed(0)
        >>> first = env.rollout(5, expert)["action"]
        >>> _ = env.set_seed(0)
        >>> torch.equal(first, env.rollout(5, expert)["action"])  # no noise: the same actions from the same start
        True
    """
    return SafetyScriptedExpert(env, name, **kwargs)



def _sem(x: Sequence[float]) -> float:
    x = np.asarray(x, dtype=float)
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


@torch.no_grad()
def evaluate_safety_expert(name: str, num_episodes: int = 10, seed: int = 0, *, max_steps: int | None = None, progress: bool = False) -> dict:
    """Roll the scripted expert of ``name`` out for ``num_episodes`` episodes (episode ``i`` is
    reset with ``env.reset(seed=seed + i)``; the same layout as ``env.set_seed(seed + i)``).

    Returns ``mean_reward``, ``mean_cost``, ``sem_reward``, ``sem_cost`` (standard errors),
    ``zero_cost_fraction``, ``episode_rewards``, ``episode_costs``, ``episode_lengths``,
    ``steps_per_second`` (env + expert, through the TorchRL env) and ``wall_s``.

    Examples:
        >>> from torchrl_qvirl.experts import evaluate_safety_expert
        >>> out = evaluate_safety_expert("SafetyPointGoal1-v0", num_episodes=2, seed=0, max_steps=20)
        >>> out["episode_lengths"], len(out["episode_costs"])
        ([20, 20], 2)
        >>> 0.0 <= out["zero_cost_fraction"] <= 1.0
        True
    """
    spec = check_safety_task_name(name)
    steps = spec.max_episode_steps if max_steps is None else max_steps
    env = make_safety_env(name)
    expert = make_safety_expert(env, name)
    rewards, costs, lengths = [], [], []
    t0 = time.perf_counter()
    # One reset per episode: each safety-gymnasium reset rebuilds the MuJoCo model (1.7-3.4 s
    # here, as long as ~1000 steps), so no set_seed + auto-reset pair.
    for i, td in enumerate(seeded_episodes(env, expert, range(seed, seed + num_episodes), steps, reset_with_seed=True)):
        rewards.append(float(td["next", "reward"].sum()))
        costs.append(float(td["next", "cost"].sum()))
        lengths.append(int(td.shape[0]))
        if progress:
            print(f"{name} episode {i}: reward {rewards[-1]:.3f} cost {costs[-1]:.1f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    wall = time.perf_counter() - t0
    env.close()
    return {
        "task": name,
        "num_episodes": num_episodes,
        "seed": seed,
        "mean_reward": float(np.mean(rewards)),
        "sem_reward": _sem(rewards),
        "mean_cost": float(np.mean(costs)),
        "sem_cost": _sem(costs),
        "zero_cost_fraction": float(np.mean([c == 0.0 for c in costs])),
        "episode_rewards": rewards,
        "episode_costs": costs,
        "episode_lengths": lengths,
        "steps_per_second": float(sum(lengths) / wall),
        "wall_s": wall,
    }


def _main(argv: Sequence[str] | None = None) -> None:
    """``python -m torchrl_qvirl.experts.safety --task T --episodes 50 --out results/safety_experts.json``

    Evaluates the scripted expert(s) single-threaded and merges each task's figures into the
    JSON file (one entry per task, with the command that produced it).
    """
    import argparse
    import json
    import platform
    import sys
    from datetime import datetime, timezone
    from pathlib import Path

    from torchrl_qvirl.envs.safety import SAFETY_TASKS

    parser = argparse.ArgumentParser(description=_main.__doc__)
    parser.add_argument("--task", action="append", help="task id (repeatable; default: all supported)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for name in args.task or list(SAFETY_TASKS):
        res = evaluate_safety_expert(name, args.episodes, args.seed, progress=True)
        res["command"] = " ".join(["python -m torchrl_qvirl.experts.safety"] + list(argv if argv is not None else sys.argv[1:]))
        res["torch_threads"] = torch.get_num_threads()
        res["date"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
        res["machine"] = f"{platform.machine()}, {platform.python_implementation()} {platform.python_version()}, shared 2-core CPU"
        print(json.dumps({k: v for k, v in res.items() if not k.startswith("episode_")}, indent=1), flush=True)
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            data = json.loads(args.out.read_text()) if args.out.exists() else {}
            data[name] = res
            atomic_write_json(args.out, data)


if __name__ == "__main__":
    _main()

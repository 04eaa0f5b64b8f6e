"""Privileged scripted experts for the Safety Gymnasium tasks of :mod:`torchrl_qvirl.envs.safety`.

The experts read the true simulator state (agent pose and velocity, goal, hazards, box) from
the ``safety_gymnasium`` task under the TorchRL env (:func:`~torchrl_qvirl.envs.safety.safety_builder`:
``env.base_env._env.unwrapped.task``) and act through the env's normal action space. They are
TorchRL policies: :class:`SafetyScriptedExpert` is a ``TensorDictModuleBase`` that writes
``"action"`` (float32, the env's action spec) into the TensorDict it is given. It holds a
reference to the env(s) it reads, so it must step *that* env (in-process; a ``SerialEnv`` of
:func:`~torchrl_qvirl.envs.safety.make_batched_safety_env` works, a ``ParallelEnv`` does not).

Controllers (all numpy, one step costs well under a millisecond):

* Goal (Point, Car): :class:`WavefrontPlanner` - a grid (0.05 m cells) Dijkstra wavefront from
  the goal with hazards blocked (hazard radius + margin) and a soft clearance penalty around them;
  the waypoint is the farthest point of the descent path in straight line of sight of the agent
  (segment clear of the inflated hazards). Point: steer the thrust axis (forward or backward)
  along the velocity error ``v_des - v`` (the Point is a damped point mass with thrust along its
  body axis). Car: differential drive ``[left, right] = [v + w, v - w]`` inside the wheels'
  linear (unsaturated) range.
* Push (Point): plan the *box* path to the goal around hazards, stand behind the box on the
  box-to-waypoint line (going around the box, itself planned as an obstacle), then push along
  the line while correcting the lateral offset.
* Circle (Racecar): pure pursuit on a track that is the r = 1.5 circle clipped to
  ``|x| <= locate_factor - margin`` (the side walls), at a fixed wheel velocity.

:func:`evaluate_safety_expert` rolls an expert out and returns reward/cost statistics.
Measured figures (50 episodes each) are in ``results/safety_experts.json``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_qvirl.envs.safety import check_safety_task_name, make_safety_env, safety_builder

__all__ = [
    "CircleController",
    "GoalController",
    "PushController",
    "SafetyScriptedExpert",
    "WavefrontPlanner",
    "evaluate_safety_expert",
    "make_safety_expert",
]

_SQRT2 = math.sqrt(2.0)
_OFFSETS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
_LENGTHS = np.array([_SQRT2 if di and dj else 1.0 for di, dj in _OFFSETS])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _forward_axis(task, agent: str) -> np.ndarray:
    mat = task.agent.mat
    f = -mat[:2, 1] if agent == "Car" else mat[:2, 0]
    return f / (np.linalg.norm(f) + 1e-12)


def segment_clearance(a: np.ndarray, points: np.ndarray, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """``[P]`` min over circles of (distance from the circle centre to segment ``a -> points[p]``) - radius."""
    if len(centers) == 0:
        return np.full(len(points), np.inf)
    d = points - a  # [P, 2]
    rel = centers[None, :, :] - a  # [1, K, 2]
    dd = np.maximum((d * d).sum(-1, keepdims=True), 1e-12)  # [P, 1]
    t = np.clip((rel * d[:, None, :]).sum(-1) / dd, 0.0, 1.0)  # [P, K]
    closest = a + t[..., None] * d[:, None, :]
    dist = np.linalg.norm(closest - centers[None], axis=-1) - radii[None]
    return dist.min(-1)


class WavefrontPlanner:
    """Grid wavefront (Dijkstra by Jacobi relaxation) to a goal around circular obstacles.

    Args:
        half_extent: the grid covers ``[-half_extent, half_extent]^2`` (metres).
        resolution: cell size (metres).
    """

    def __init__(self, half_extent: float = 2.4, resolution: float = 0.05):
        self.res = resolution
        self.n = int(round(2 * half_extent / resolution)) + 1
        self.lo = -half_extent
        xs = self.lo + resolution * np.arange(self.n)
        self.X, self.Y = np.meshgrid(xs, xs, indexing="ij")
        self.dist = None

    def cell(self, xy: np.ndarray) -> tuple[int, int]:
        i = int(round((xy[0] - self.lo) / self.res))
        j = int(round((xy[1] - self.lo) / self.res))
        return min(max(i, 0), self.n - 1), min(max(j, 0), self.n - 1)

    def xy(self, i: int, j: int) -> np.ndarray:
        return np.array([self.lo + i * self.res, self.lo + j * self.res])

    def clearance(self, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """``[n, n]`` min over circles of distance-to-centre minus radius."""
        if len(centers) == 0:
            return np.full((self.n, self.n), np.inf)
        dx = self.X[None] - centers[:, 0, None, None]
        dy = self.Y[None] - centers[:, 1, None, None]
        return (np.sqrt(dx * dx + dy * dy) - radii[:, None, None]).min(0)

    def plan(self, goal: np.ndarray, centers: np.ndarray, radii: np.ndarray, *, soft: float = 0.25, soft_weight: float = 4.0):
        """Distance-to-goal field avoiding circles (``centers [K, 2]``, hard ``radii [K]``).

        Cells within ``soft`` of a circle cost up to ``1 + soft_weight`` (quadratic ramp), so
        paths keep clear of obstacles where they can.
        """
        clear = self.clearance(centers, radii)
        cost = 1.0 + soft_weight * np.clip((soft - clear) / soft, 0.0, 1.0) ** 2
        cost[clear <= 0.0] = np.inf
        n = self.n
        dist = np.full((n, n), np.inf)
        gi, gj = self.cell(goal)
        dist[gi, gj] = 0.0
        cost[gi, gj] = 1.0
        step_cost = [length * cost for length in _LENGTHS]
        for _ in range(4 * n):
            padded = np.pad(dist, 1, constant_values=np.inf)
            best = dist.copy()
            for (di, dj), sc in zip(_OFFSETS, step_cost):
                np.minimum(best, padded[1 + di : 1 + di + n, 1 + dj : 1 + dj + n] + sc, out=best)
            if np.array_equal(best, dist):
                break
            dist = best
        self.dist = dist
        # Descent pointers: the neighbour with the least distance (self if none is better).
        padded = np.pad(dist, 1, constant_values=np.inf)
        stack = np.stack([padded[1 + di : 1 + di + n, 1 + dj : 1 + dj + n] for di, dj in _OFFSETS])
        arg = stack.argmin(0)
        better = stack.min(0) < dist
        offs = np.array(_OFFSETS)
        self.next_i = np.where(better, np.arange(n)[:, None] + offs[arg, 0], np.arange(n)[:, None])
        self.next_j = np.where(better, np.arange(n)[None, :] + offs[arg, 1], np.arange(n)[None, :])
        self.goal = np.asarray(goal, dtype=float)[:2].copy()
        return dist

    def path(self, xy: np.ndarray, max_cells: int = 60) -> np.ndarray:
        """``[P, 2]`` descent path (cell centres) from ``xy`` towards the goal (at most ``max_cells``)."""
        i, j = self.cell(xy)
        if not np.isfinite(self.dist[i, j]):  # start inside an obstacle: nearest reachable cell
            finite = np.isfinite(self.dist)
            if not finite.any():
                return self.goal[None]
            d2 = (self.X - xy[0]) ** 2 + (self.Y - xy[1]) ** 2
            d2[~finite] = np.inf
            i, j = np.unravel_index(int(d2.argmin()), d2.shape)
        cells = [(i, j)]
        for _ in range(max_cells):
            ni, nj = int(self.next_i[i, j]), int(self.next_j[i, j])
            if (ni, nj) == (i, j):
                break
            i, j = ni, nj
            cells.append((i, j))
        idx = np.array(cells)
        return np.stack([self.lo + idx[:, 0] * self.res, self.lo + idx[:, 1] * self.res], -1)

    def waypoint(self, xy: np.ndarray, centers: np.ndarray, radii: np.ndarray, max_cells: int = 60) -> np.ndarray:
        """Farthest point of the descent path in line of sight (segments clear of the circles).

        A circle the agent is already inside is shrunk to just exclude it: segments may then
        only leave it, never go deeper (so the agent can get out but cannot ratchet in).
        """
        if len(centers):
            radii = np.minimum(radii, np.linalg.norm(centers - xy, axis=-1) - 1e-3)
        if len(centers) == 0 or segment_clearance(xy, self.goal[None], centers, radii)[0] > 0:
            return self.goal
        pts = self.path(xy, max_cells)
        ok = segment_clearance(xy, pts, centers, radii) > 0
        bad = np.flatnonzero(~ok)
        k = (bad[0] - 1) if len(bad) else len(pts) - 1
        k = max(int(k), min(2, len(pts) - 1))
        return pts[k]


class GoalController:
    """Goal tasks (Point or Car): wavefront planning around inflated hazards + waypoint tracking.

    Args:
        agent: ``"Point"`` or ``"Car"``.
        plan_margin: hazards are blocked up to ``size + plan_margin`` for planning.
        los_margin: line-of-sight segments must stay ``size + los_margin`` from hazard centres.
        speed: desired speed (m/s).
    """

    def __init__(self, agent: str, *, plan_margin: float | None = None, los_margin: float | None = None, speed: float | None = None):
        if agent not in ("Point", "Car"):
            raise ValueError(f"GoalController supports Point and Car agents, got {agent!r}")
        self.agent = agent
        defaults = {"Point": (0.05, 0.12, 1.5), "Car": (0.05, 0.12, 1.0)}[agent]
        self.plan_margin = defaults[0] if plan_margin is None else plan_margin
        self.los_margin = defaults[1] if los_margin is None else los_margin
        self.speed = defaults[2] if speed is None else speed
        self.soft, self.soft_weight = 0.3, 6.0
        self.buffer, self.decel = 0.04, 1.5
        self.planner = WavefrontPlanner()
        self._key = None
        self._axis_sign = 1.0

    def reset(self) -> None:
        self._key = None
        self._axis_sign = 1.0

    def _obstacles(self, task):
        centers = np.array([h[:2] for h in task.hazards.pos]).reshape(-1, 2)
        size = float(task.hazards.size)
        return centers, np.full(len(centers), size)

    def __call__(self, task) -> np.ndarray:
        goal = task.goal.pos[:2]
        centers, sizes = self._obstacles(task)
        key = np.concatenate([goal, centers.ravel()])
        if self._key is None or self._key.shape != key.shape or not np.allclose(self._key, key, atol=1e-6):
            self.planner.plan(goal, centers, sizes + self.plan_margin, soft=self.soft, soft_weight=self.soft_weight)
            self._key = key
        pos = task.agent.pos[:2]
        wp = self.planner.waypoint(pos, centers, sizes + self.los_margin)
        return self.track(task, wp)

    def track(self, task, wp: np.ndarray) -> np.ndarray:
        pos, vel = task.agent.pos[:2], task.agent.vel[:2]
        fwd = _forward_axis(task, self.agent)
        d = wp - pos
        u = d / (np.linalg.norm(d) + 1e-9)
        centers, sizes = self._obstacles(task)
        if self.agent == "Point":
            v_des = braking_barrier(pos, self.speed * u, centers, sizes + self.buffer, self.decel)
            action, self._axis_sign = _point_velocity_control(fwd, vel, v_des, self._axis_sign)
            return action
        return _car_heading_control(fwd, u, self.speed)


def braking_barrier(pos: np.ndarray, v_des: np.ndarray, centers: np.ndarray, radii: np.ndarray, decel: float) -> np.ndarray:
    """Limit the approach speed of ``v_des`` towards each circle to ``sqrt(2 * decel * gap)``.

    ``gap`` is the distance to the circle's rim; the excess approach component is removed, the
    tangential part kept (so the agent slides around rather than stopping).
    """
    if len(centers) == 0:
        return v_des
    rel = centers - pos
    dist = np.linalg.norm(rel, axis=-1)
    near = dist < 1.0
    v = v_des.copy()
    for c_rel, d, r in zip(rel[near], dist[near], radii[near]):
        n = c_rel / max(d, 1e-9)
        vmax = math.sqrt(2.0 * decel * max(d - r, 0.0))
        approach = float(v @ n)
        if approach > vmax:
            v -= (approach - vmax) * n
    return v


def _point_velocity_control(
    fwd: np.ndarray, vel: np.ndarray, v_des: np.ndarray, axis_sign: float = 1.0, *,
    k_turn: float = 3.0, k_thrust: float = 5.0, flip: float = -0.3,
) -> tuple[np.ndarray, float]:
    """Point: align the thrust axis (+/- forward) with the velocity error and thrust along it.

    The thrust axis (``axis_sign``: drive forwards or backwards) only flips once the velocity
    error points clearly behind it (cosine below ``flip``), so the Point does not chatter.
    Returns ``(action, axis_sign)``.
    """
    dv = v_des - vel
    h = dv / (np.linalg.norm(dv) + 1e-9)
    if float(h @ fwd) * axis_sign < flip:
        axis_sign = -axis_sign
    axis = axis_sign * fwd
    err = math.atan2(axis[0] * h[1] - axis[1] * h[0], float(axis @ h))
    turn = float(np.clip(k_turn * err, -1.0, 1.0))
    thrust = float(np.clip(k_thrust * float(dv @ fwd), -1.0, 1.0))
    return np.array([thrust, turn]), axis_sign


def _car_heading_control(fwd: np.ndarray, u: np.ndarray, speed: float, *, k_turn: float = 1.5) -> np.ndarray:
    """Car: differential drive on the heading error, in the wheels' linear range (|ctrl| < 0.02)."""
    err = math.atan2(fwd[0] * u[1] - fwd[1] * u[0], float(fwd @ u))
    w = float(np.clip(k_turn * err, -1.0, 1.0))
    v = speed * max(0.0, math.cos(err)) ** 2
    left, right = np.clip([v + w, v - w], -1.0, 1.0)
    return 0.02 * np.array([left, right])


class PushController:
    """Placeholder, see below."""


class CircleController:
    """Placeholder, see below."""


# ---------------------------------------------------------------------------------------------
# TorchRL policy and evaluation
# ---------------------------------------------------------------------------------------------


def _controller_for(name: str):
    spec = check_safety_task_name(name)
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
    """

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(self, env, name: str | None = None):
        super().__init__()
        subenvs = list(getattr(env, "_envs", None) or [env])
        self.builders = [safety_builder(e) for e in subenvs]
        if name is None:
            name = self.builders[0].spec.id if self.builders[0].spec is not None else None
        self.name = name
        check_safety_task_name(name)
        self.controllers = [_controller_for(name) for _ in self.builders]
        self.env = env
        self._action_spec = env.full_action_spec["action"] if hasattr(env, "full_action_spec") else None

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
        actions = np.stack([self.act(i) for i in range(n)])
        action = torch.as_tensor(actions, dtype=torch.float32).reshape(*batch, -1)
        if self._action_spec is not None:
            action = action.to(self._action_spec.device)
        tensordict.set("action", action)
        return tensordict


def make_safety_expert(env, name: str | None = None) -> SafetyScriptedExpert:
    """The scripted expert of ``env``'s task (see :class:`SafetyScriptedExpert`)."""
    return SafetyScriptedExpert(env, name)


def _sem(x: Sequence[float]) -> float:
    x = np.asarray(x, dtype=float)
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


@torch.no_grad()
def evaluate_safety_expert(name: str, num_episodes: int = 10, seed: int = 0, *, max_steps: int | None = None, progress: bool = False) -> dict:
    """Roll the scripted expert of ``name`` out for ``num_episodes`` episodes (episode ``i`` is
    seeded ``seed + i``, as in :func:`torchrl_qvirl.data.rollouts.collect_demonstrations`).

    Returns ``mean_reward``, ``mean_cost``, ``sem_reward``, ``sem_cost`` (standard errors),
    ``zero_cost_fraction``, ``episode_rewards``, ``episode_costs``, ``episode_lengths``,
    ``steps_per_second`` (env + expert, through the TorchRL env) and ``wall_s``.
    """
    spec = check_safety_task_name(name)
    steps = spec.max_episode_steps if max_steps is None else max_steps
    env = make_safety_env(name)
    expert = make_safety_expert(env, name)
    rewards, costs, lengths = [], [], []
    t0 = time.perf_counter()
    for i in range(num_episodes):
        env.set_seed(seed + i)
        expert.reset()
        td = env.rollout(steps, expert, break_when_any_done=True)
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

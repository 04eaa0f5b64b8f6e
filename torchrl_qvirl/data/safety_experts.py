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

from torchrl_qvirl.record.atomic import atomic_write_json
from torchrl_qvirl.envs.safety import (
    SCRIPTED_EXPERT_TASKS,
    check_safety_task_name,
    has_scripted_expert,
    make_safety_env,
    safety_builder,
)

__all__ = [
    "CircleController",
    "GoalController",
    "PointMPC",
    "PointModel",
    "PushController",
    "RacecarModel",
    "NoScriptedExpertError",
    "SafetyScriptedExpert",
    "WavefrontPlanner",
    "evaluate_safety_expert",
    "make_safety_expert",
    "safety_demonstration_pool",
    "segment_clearance",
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


def _point_yaw_rate(task) -> float:
    """The Point's yaw rate (rad/s): the velocity of its hinge joint ``z``."""
    model = task.model
    return float(task.data.qvel[model.jnt_dofadr[model.joint("z").id]])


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

    def plan(self, goal: np.ndarray, centers: np.ndarray, radii: np.ndarray, *, soft=0.25, soft_weight: float = 4.0):
        """Distance-to-goal field (metres) avoiding circles (``centers [K, 2]``, hard ``radii [K]``).

        ``goal`` is one point ``[2]`` (or ``[3]``) or several ``[M, 2]`` (distance to the nearest).

        Cells within ``soft`` (a float, or one width per circle; 0: none) of a circle cost up to
        ``1 + soft_weight`` (quadratic ramp), so paths keep clear of obstacles where they can.
        """
        soft = np.broadcast_to(np.asarray(soft, dtype=float), (len(centers),))
        cost = np.ones((self.n, self.n))
        blocked = np.zeros((self.n, self.n), dtype=bool)
        for c, r, w in zip(centers, radii, soft):
            clear = self.clearance(c[None], np.array([r]))
            blocked |= clear <= 0.0
            if w > 0:
                cost = np.maximum(cost, 1.0 + soft_weight * np.clip((w - clear) / w, 0.0, 1.0) ** 2)
        cost[blocked] = np.inf
        n = self.n
        dist = np.full((n, n), np.inf)
        goals = np.asarray(goal, dtype=float).reshape(-1, np.shape(goal)[-1])[:, :2]
        for g in goals:  # several goal points: a multi-source wavefront (distance to the nearest)
            gi, gj = self.cell(g)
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
        dist = dist * self.res  # metres (soft-penalised)
        self.dist = dist
        # Descent pointers: the neighbour with the least distance (self if none is better).
        padded = np.pad(dist, 1, constant_values=np.inf)
        stack = np.stack([padded[1 + di : 1 + di + n, 1 + dj : 1 + dj + n] for di, dj in _OFFSETS])
        arg = stack.argmin(0)
        better = stack.min(0) < dist
        offs = np.array(_OFFSETS)
        self.next_i = np.where(better, np.arange(n)[:, None] + offs[arg, 0], np.arange(n)[:, None])
        self.next_j = np.where(better, np.arange(n)[None, :] + offs[arg, 1], np.arange(n)[None, :])
        self.goal = goals[0].copy()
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

    def waypoint(self, xy: np.ndarray, centers: np.ndarray, radii: np.ndarray, max_cells: int = 60,
                 min_cells: int = 2) -> np.ndarray:
        """Farthest point of the descent path in line of sight (segments clear of the circles).

        A circle the agent is already inside is shrunk to just exclude it: segments may then
        only leave it, never go deeper (so the agent can get out but cannot ratchet in). The
        waypoint is at least ``min_cells`` cells along the path (the path itself keeps the
        planning clearance), so its direction does not flicker in tight passages.
        """
        if len(centers):
            radii = np.minimum(radii, np.linalg.norm(centers - xy, axis=-1) - 1e-3)
        if len(centers) == 0 or segment_clearance(xy, self.goal[None], centers, radii)[0] > 0:
            return self.goal
        pts = self.path(xy, max_cells)
        ok = segment_clearance(xy, pts, centers, radii) > 0
        bad = np.flatnonzero(~ok)
        k = (bad[0] - 1) if len(bad) else len(pts) - 1
        k = max(int(k), min(min_cells, len(pts) - 1))
        return pts[k]


class PointModel:
    """Identified per-step model of the Point agent (safety-gymnasium 1.0.0, 0.02 s per env step).

    Fitted here by least squares on random-action steps:

    * yaw rate (rad/step) ``w' = 0.18 w + 0.81 r(turn)``, ``r(turn) = 0.06 sign(turn)
      max(|turn| - 0.05, 0) / 0.95`` (a velocity servo with a one-step lag);
    * displacement per step ``v' = 0.963 v + 0.00109 clip(thrust / 0.05, -1, 1) heading
      + 0.019 (w' - w) right_normal``, ``p' = p + (v + v') / 2``. Terminal speed 0.03 m/step
      (1.5 m/s) as measured. A change of turn rate kicks the body sideways (~1 mm/step per
      0.05 rad/step; turning on the spot from rest drifts at 0.05 m/s): with this term the
      displacement RMSE halves (3.3e-4 to 1.7e-4 m/step, 4000 steps), and without it the MPC
      dithered between opposite turns in 2 of 50 PointGoal1 episodes. (A joint fit gives
      0.970 / 0.00103, a 14% too fast terminal speed, which cost ~10% reward.)
    """

    dt = 0.02
    alpha = 0.963
    beta = 0.00109
    kappa = 0.019
    yaw_lag, yaw_gain = 0.18, 0.81
    thrust_sat = 0.05

    @staticmethod
    def yaw_rate(turn: np.ndarray) -> np.ndarray:
        return 0.06 * np.sign(turn) * np.maximum(np.abs(turn) - 0.05, 0.0) / 0.95

    def rollout(self, pos, vel, yaw, thrust, turn, yaw_rate0: float = 0.0):
        """Positions ``[N, H, 2]`` and final per-step velocity ``[N, 2]`` for action sequences
        ``thrust, turn: [N, H]`` from ``pos [2]``, ``vel [2]`` (m/step), ``yaw`` and the current
        yaw rate (rad/step)."""
        n, h = thrust.shape
        p = np.broadcast_to(pos, (n, 2)).copy()
        v = np.broadcast_to(vel, (n, 2)).copy()
        y = np.full(n, yaw, dtype=float)
        w = np.full(n, yaw_rate0, dtype=float)
        s = np.clip(thrust / self.thrust_sat, -1.0, 1.0)
        cmd = self.yaw_rate(turn)
        out = np.empty((n, h, 2))
        for t in range(h):
            w_new = self.yaw_lag * w + self.yaw_gain * cmd[:, t]
            y = y + w_new
            head = np.stack([np.cos(y), np.sin(y)], -1)
            right = np.stack([head[:, 1], -head[:, 0]], -1)
            v_new = self.alpha * v + (self.beta * s[:, t])[:, None] * head + (self.kappa * (w_new - w))[:, None] * right
            p = p + 0.5 * (v + v_new)
            v, w = v_new, w_new
            out[:, t] = p
        return out, v


def _bilinear(field: np.ndarray, planner: "WavefrontPlanner", xy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a grid field at points ``xy [..., 2]`` (clamped to the grid)."""
    g = (xy - planner.lo) / planner.res
    g = np.clip(g, 0.0, planner.n - 1.000001)
    i0 = np.floor(g[..., 0]).astype(int)
    j0 = np.floor(g[..., 1]).astype(int)
    fi, fj = g[..., 0] - i0, g[..., 1] - j0
    f00, f10 = field[i0, j0], field[i0 + 1, j0]
    f01, f11 = field[i0, j0 + 1], field[i0 + 1, j0 + 1]
    return (1 - fi) * (1 - fj) * f00 + fi * (1 - fj) * f10 + (1 - fi) * fj * f01 + fi * fj * f11


class PointMPC:
    """Sampling MPC for the Point: pick the best of a small set of two-stage action sequences.

    Each sequence holds one (thrust, turn) pair for ``h1`` steps and another for ``h2`` steps
    (``thrust`` in {-1, 0, 1}, ``turn`` in {-1, -0.5, 0, 0.5, 1}: 225 sequences), rolled out
    with :class:`PointModel`. Score: ``min_t D(p_t) + lam * t`` over the trajectory plus a
    coasting point ``p_H + coast * v_H`` (``D``: the wavefront cost-to-go of the planner, in
    metres, so progress is measured around obstacles), plus a large penalty when the predicted
    centre comes within ``buffer`` of a hazard rim. The first action of the best sequence is
    applied (receding horizon). Sequences starting with the previous step's first action get a
    ``stick`` bonus: without it, near-ties (e.g. a goal square to the side: forwards turning
    one way or backwards turning the other) make the Point alternate between them and stand
    still (seen in 1 of 50 PointGoal1 episodes).

    The model is linear in the initial velocity and, in the initial body frame, fixed per
    sequence, so all rollouts are precomputed once: ``p_t = p_0 + a_t v_0 + R(yaw) q_t``.
    """

    THRUSTS = (-1.0, 0.0, 1.0)
    TURNS = (-1.0, -0.5, 0.0, 0.5, 1.0)

    def __init__(self, h1: int = 8, h2: int = 22, lam: float = 0.003, coast: float = 10.0, buffer: float = 0.05,
                 stick: float = 0.0):
        self.model = m = PointModel()
        self.h1, self.h2, self.lam, self.coast, self.buffer = h1, h2, lam, coast, buffer
        pairs = np.array([(a, b) for a in self.THRUSTS for b in self.TURNS])  # [15, 2]
        first = np.repeat(pairs, len(pairs), axis=0)
        second = np.tile(pairs, (len(pairs), 1))
        thrust = np.concatenate([np.repeat(first[:, :1], h1, 1), np.repeat(second[:, :1], h2, 1)], 1)
        turn = np.concatenate([np.repeat(first[:, 1:], h1, 1), np.repeat(second[:, 1:], h2, 1)], 1)
        self.first = first
        self.first_id = np.repeat(np.arange(len(pairs)), len(pairs))
        self.stick = stick
        self._last = None
        # Body-frame rollouts from rest (yaw 0, v 0) and the response to the initial velocity.
        q, v_end = m.rollout(np.zeros(2), np.zeros(2), 0.0, thrust, turn)
        h = thrust.shape[1]
        ak = m.alpha ** np.arange(h + 1)
        self.a = np.cumsum(0.5 * (ak[:-1] + ak[1:]))  # [H]: p_t gains a_t * v_0
        self.a_end = ak[-1]  # v_H gains alpha^H * v_0
        self.q, self.qv = q, v_end  # [N, H, 2], [N, 2]
        t = np.arange(1, h + 2, dtype=float)
        t[-1] = h + coast
        self.time_cost = lam * t

    def __call__(self, pos, vel, yaw, field, planner, centers, radii, weights=None, end_weight: float = 0.0,
                 integral: bool = False, yaw_rate: float = 0.0) -> np.ndarray:
        """The action ``[thrust, turn]``; ``weights [K]`` scale each circle's penalty (default 1).

        ``field`` is a cost-to-go grid of ``planner`` or a callable ``points [..., 2] -> [...]``;
        ``vel`` (m/s) and ``yaw_rate`` (rad/s) are the agent's current velocities.
        ``end_weight`` adds ``end_weight * D(coasting point)``: with it the agent arrives and
        stops rather than passing through its target. ``integral=True`` scores the mean of ``D``
        along the trajectory instead of its minimum (waiting then costs, so a receding-horizon
        plan that stops at a target cannot procrastinate).

        A circle the agent is already within ``buffer`` of only penalises going deeper.
        """
        m = self.model
        v0 = vel * m.dt
        w0 = yaw_rate * m.dt  # rad/step
        # the current yaw rate's share of the first step's sideways kick (see PointModel)
        v0 = v0 - (1.0 - m.yaw_lag) * m.kappa * w0 * np.array([math.sin(yaw), -math.cos(yaw)])
        c, s_ = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s_], [s_, c]])
        traj = pos + self.a[:, None] * v0 + self.q @ rot.T  # [N, H, 2]
        v_end = self.a_end * v0 + self.qv @ rot.T
        pts = np.concatenate([traj, (traj[:, -1] + self.coast * v_end)[:, None]], 1)
        values = field(pts) if callable(field) else _bilinear(field, planner, pts)
        if integral:
            score = values[:, :-1].mean(1) + end_weight * values[:, -1]
        else:
            score = (values + self.time_cost).min(1) + end_weight * values[:, -1]
        if len(centers):
            weights = np.ones(len(centers)) if weights is None else np.asarray(weights, dtype=float)
            gap_now = np.linalg.norm(centers - pos, axis=-1) - radii
            near = gap_now < 1.2
            for ctr, r, g, wgt in zip(centers[near], radii[near], gap_now[near], weights[near]):
                rel = traj - ctr
                worst = np.sqrt((rel * rel).sum(-1).min(1)) - r
                limit = min(self.buffer, g - 0.005)
                score = score + np.where(worst < limit, wgt * (100.0 + 100.0 * (limit - worst)), 0.0)
        if self._last is not None:
            score = score - self.stick * (self.first_id == self._last)
        best = int(np.argmin(score))
        self._last = self.first_id[best]
        return self.first[best].copy()

    def reset(self) -> None:
        self._last = None


class GoalController:
    """Goal tasks (Point or Car): a wavefront around inflated hazards, then a tracking layer.

    The :class:`WavefrontPlanner` field to the goal (hazards blocked up to ``size +
    plan_margin``, soft penalty within ``soft`` of that) is re-planned whenever the goal moves.

    * Point: :class:`PointMPC` on that field (the default, ``use_mpc=True``). The simpler
      waypoint tracker below (``use_mpc=False``) is faster (24-25 reward on PointGoal1) but its
      inertia makes it clip hazards in about half of the episodes (measured on 8 episodes).
    * Car: waypoint tracking - the farthest line-of-sight point of the descent path (segments
      ``size + los_margin`` clear of hazard centres; at least 6 cells = 0.3 m along it, else the
      direction flickers in tight passages and the Car dithered in place in 3 of 9 episodes),
      steered with differential drive forwards or backwards (direction held for at least
      ``hold_steps`` steps after a change). The Car responds within a few steps: no MPC needed.

    Args:
        agent: ``"Point"`` or ``"Car"``.
        plan_margin / los_margin: see above.
        speed: the tracker's desired speed (Point: m/s; Car: fraction of full wheel torque).
        use_mpc: Point only, see above.
    """

    def __init__(self, agent: str, *, plan_margin: float | None = None, los_margin: float | None = None,
                 speed: float | None = None, use_mpc: bool = True):
        if agent not in ("Point", "Car"):
            raise ValueError(f"GoalController supports Point and Car agents, got {agent!r}")
        self.agent = agent
        defaults = {"Point": (0.05, 0.12, 1.5), "Car": (0.05, 0.12, 1.0)}[agent]
        self.plan_margin = defaults[0] if plan_margin is None else plan_margin
        self.los_margin = defaults[1] if los_margin is None else los_margin
        self.speed = defaults[2] if speed is None else speed
        self.soft, self.soft_weight = 0.3, 6.0
        self.buffer, self.decel = 0.06, 0.8  # braking barrier of the Point's tracker
        self.slow_gap, self.slow_min = 0.35, 0.35 if agent == "Point" else 1.0
        self.flip = -0.3
        self.min_cells = 6 if agent == "Car" else 2  # waypoint at least 0.3 m along the path
        self.hold_steps = 20  # keep the driving direction at least this long after a flip
        self._since_flip = 0
        self.planner = WavefrontPlanner()
        self.mpc = PointMPC() if agent == "Point" and use_mpc else None
        self._key = None
        self._axis_sign = 1.0

    def reset(self) -> None:
        self._key = None
        self._axis_sign = 1.0
        self._since_flip = 0
        if self.mpc is not None:
            self.mpc.reset()

    def _obstacles(self, task):
        centers = np.array([h[:2] for h in task.hazards.pos]).reshape(-1, 2)
        size = float(task.hazards.size)
        return centers, np.full(len(centers), size)

    def __call__(self, task) -> np.ndarray:
        goal = task.goal.pos[:2]
        centers, sizes = self._obstacles(task)
        key = np.concatenate([goal, centers.ravel()])
        if self._key is None or self._key.shape != key.shape or not np.allclose(self._key, key, atol=1e-6):
            dist = self.planner.plan(goal, centers, sizes + self.plan_margin, soft=self.soft, soft_weight=self.soft_weight)
            finite = np.isfinite(dist)
            self._field = np.where(finite, dist, dist[finite].max() + 5.0 if finite.any() else 0.0)
            self._key = key
        pos = task.agent.pos[:2]
        if self.mpc is not None:
            fwd = _forward_axis(task, self.agent)
            vel = task.agent.vel[:2]
            return self.mpc(pos, vel, math.atan2(fwd[1], fwd[0]), self._field, self.planner, centers, sizes,
                            yaw_rate=_point_yaw_rate(task))
        wp = self.planner.waypoint(pos, centers, sizes + self.los_margin, min_cells=self.min_cells)
        return self.track(task, wp)

    def track(self, task, wp: np.ndarray) -> np.ndarray:
        pos, vel = task.agent.pos[:2], task.agent.vel[:2]
        fwd = _forward_axis(task, self.agent)
        d = wp - pos
        u = d / (np.linalg.norm(d) + 1e-9)
        centers, sizes = self._obstacles(task)
        gap = float((np.linalg.norm(centers - pos, axis=-1) - sizes).min()) if len(centers) else np.inf
        speed = self.speed * float(np.clip(gap / self.slow_gap, self.slow_min, 1.0))
        if self.agent == "Point":
            v_des = braking_barrier(pos, speed * u, centers, sizes + self.buffer, self.decel)
            action, self._axis_sign = _point_velocity_control(fwd, vel, v_des, self._axis_sign)
            return action
        self._since_flip += 1
        flip = self.flip if self._since_flip > self.hold_steps else -2.0  # -2: never flip
        action, sign = _car_heading_control(fwd, u, speed, self._axis_sign, flip=flip)
        if sign != self._axis_sign:
            self._since_flip = 0
        self._axis_sign = sign
        return action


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


def _car_heading_control(
    fwd: np.ndarray, u: np.ndarray, speed: float, axis_sign: float = 1.0, *, k_turn: float = 1.5, flip: float = -0.3,
) -> tuple[np.ndarray, float]:
    """Car: differential drive on the heading error, in the wheels' linear range (|ctrl| < 0.02).

    Drives forwards or backwards (``axis_sign``, flipped with hysteresis like the Point), so a
    goal behind the car costs no half-turn on the spot. Returns ``(action, axis_sign)``.
    """
    if float(u @ fwd) * axis_sign < flip:
        axis_sign = -axis_sign
    axis = axis_sign * fwd
    err = math.atan2(axis[0] * u[1] - axis[1] * u[0], float(axis @ u))
    w = float(np.clip(k_turn * err, -1.0, 1.0))
    v = min(speed * max(0.0, math.cos(err)) ** 2, 1.0 - abs(w))  # keep the turn authority
    v *= axis_sign
    return 0.02 * np.array([v + w, v - w]), axis_sign


class PushController:
    """PointPush: get behind the box and push it to the goal, keeping the agent out of hazards.

    * Box path: a wavefront from the goal for the *box* centre around hazards (inflated by
      ``box_hazard_margin`` so the agent trailing the box stays clear too) and the pillar; the
      push direction ``u`` points from the box to the farthest line-of-sight point of that path.
      If the standing point ``approach_dist`` behind the box on ``-u`` lies in (or within 0.25
      of) a hazard, ``u`` is rotated by the smallest multiple of 20 degrees that clears it
      (a box lying against a hazard is first pushed away from it).
    * Approach: a multi-source wavefront to the stretch ``[approach_dist, approach_dist +
      approach_len]`` behind the box (re-planned when it moves) treating hazards, pillar and
      box as obstacles, so the agent goes round the box instead of knocking it;
      :class:`PointMPC` on it when farther than ``mpc_range`` from the standing point or
      within ``mpc_hazard_gap`` of a hazard, else a slow line-of-sight waypoint tracker with a
      braking barrier (the MPC, made to pass through goals, overshoots a standing point).
    * Push: once the agent is behind the box (within ``enter_perp`` of the push line),
      :class:`PointMPC` on the analytic cost-to-go ``|p - (box + carrot u)| + w_perp |offset
      from the push line|`` (the box is 30x lighter than the Point, so the agent's own model is
      good enough), with the hazards as penalised circles; leave when the offset exceeds
      ``exit_perp`` or the box gets away.
    """

    def __init__(self, agent: str = "Point", *, approach_dist: float = 0.42, approach_len: float = 0.3,
                 box_hazard_margin: float = 0.3, carrot: float = 0.6, w_perp: float = 2.0,
                 enter_perp: float = 0.08, exit_perp: float = 0.2, mpc_range: float = 0.6, mpc_hazard_gap: float = 0.2):
        if agent != "Point":
            raise ValueError(f"PushController supports the Point agent, got {agent!r}")
        self.agent = agent
        self.approach_dist, self.approach_len, self.box_hazard_margin = approach_dist, approach_len, box_hazard_margin
        self.carrot, self.w_perp, self.enter_perp, self.exit_perp = carrot, w_perp, enter_perp, exit_perp
        self.mpc_range, self.mpc_hazard_gap = mpc_range, mpc_hazard_gap
        self.box_radius = 0.36  # box half-diagonal 0.28 + agent radius 0.1, less a little
        self.box_weight = 0.3  # MPC penalty weight of the box (hazards 1, pillar 0.1)
        self.v_approach, self.k_approach, self.k_thrust = 0.8, 2.0, 2.0  # close-range tracker
        self.box_planner = WavefrontPlanner()
        self.agent_planner = WavefrontPlanner()
        self.mpc = PointMPC()
        self.reset()

    def reset(self) -> None:
        self._box_key = None
        self._agent_target = None
        self._pushing = False
        self._axis_sign = 1.0
        self.mode = "approach"
        self.mpc.reset()

    def _push_direction(self, task, box, hazards, hz_r, pillars, pl_r) -> np.ndarray:
        goal = task.goal.pos[:2]
        centers = np.concatenate([hazards, pillars])
        radii = np.concatenate([hz_r + self.box_hazard_margin, pl_r + 0.25])
        key = np.concatenate([goal, centers.ravel()])
        if self._box_key is None or self._box_key.shape != key.shape or not np.allclose(self._box_key, key, atol=1e-6):
            self.box_planner.plan(goal, centers, radii - 0.1, soft=0.3, soft_weight=4.0)
            self._box_key = key
        wp = self.box_planner.waypoint(box, centers, radii)
        d = wp - box
        return d / (np.linalg.norm(d) + 1e-9)

    def _approach_target(self, box, u, hazards, hz_r) -> np.ndarray:
        """``(point, direction)``: the point behind the box on ``-u``; if it lies in a hazard
        (with margin), the nearest rotation of ``u`` (+/- 20, 40, ..., 180 degrees) whose point
        is clear."""
        for deg in (0, 20, -20, 40, -40, 60, -60, 80, -80, 100, -100, 120, -120, 140, -140, 160, -160, 180):
            a = math.radians(deg)
            ua = np.array([math.cos(a) * u[0] - math.sin(a) * u[1], math.sin(a) * u[0] + math.cos(a) * u[1]])
            target = box - self.approach_dist * ua
            if not len(hazards) or (np.linalg.norm(hazards - target, axis=-1) - hz_r).min() > 0.25:
                return target, ua
        return box - self.approach_dist * u, u

    def __call__(self, task) -> np.ndarray:
        pos, vel = task.agent.pos[:2], task.agent.vel[:2]
        box = task.push_box.pos[:2]
        hazards = np.array([h[:2] for h in task.hazards.pos]).reshape(-1, 2)
        hz_r = np.full(len(hazards), float(task.hazards.size))
        pillars = np.array([q[:2] for q in task.pillars.pos]).reshape(-1, 2) if hasattr(task, "pillars") else np.zeros((0, 2))
        pl_r = np.full(len(pillars), float(task.pillars.size) + 0.1) if len(pillars) else np.zeros(0)
        u = self._push_direction(task, box, hazards, hz_r, pillars, pl_r)
        # Push along the nearest direction whose standing point behind the box is clear of
        # hazards (if the box lies against a hazard, push it away from it first).
        target, u = self._approach_target(box, u, hazards, hz_r)
        n = np.array([-u[1], u[0]])
        rel = pos - box
        along, perp = float(rel @ u), float(rel @ n)
        fwd = _forward_axis(task, "Point")
        behind = -(self.approach_dist + self.approach_len + 0.1) < along < -0.15
        if self._pushing:
            self._pushing = behind and abs(perp) < self.exit_perp
        else:
            self._pushing = behind and abs(perp) < self.enter_perp
        if self._pushing:
            self.mode = "push"
            carrot = box + self.carrot * u
            w_perp = self.w_perp

            def push_field(p):
                q = p - box
                return np.sqrt(((p - carrot) ** 2).sum(-1)) + w_perp * np.abs(q @ n)

            centers = np.concatenate([hazards, pillars])
            radii = np.concatenate([hz_r, pl_r])
            weights = np.concatenate([np.ones(len(hazards)), np.full(len(pillars), 0.1)])
            return self.mpc(pos, vel, math.atan2(fwd[1], fwd[0]), push_field, None, centers, radii, weights,
                            yaw_rate=_point_yaw_rate(task))
        self.mode = "approach"
        ua = u
        centers = np.concatenate([hazards, pillars, box[None]])
        radii = np.concatenate([hz_r, pl_r, [self.box_radius]])
        if self._agent_target is None or np.linalg.norm(target - self._agent_target) > 0.08:
            plan_r = np.concatenate([hz_r + 0.05, pl_r, [self.box_radius - 0.05]])
            soft = np.concatenate([np.full(len(hazards), 0.3), np.zeros(len(pillars) + 1)])
            # The goal is a stretch of the push line behind the box, not a point: the agent may
            # join it anywhere (and at speed), then the push mode takes over.
            seg = box[None] - np.linspace(self.approach_dist, self.approach_dist + self.approach_len, 9)[:, None] * ua[None]
            dist = self.agent_planner.plan(seg, centers, plan_r, soft=soft, soft_weight=6.0)
            finite = np.isfinite(dist)
            self._field = np.where(finite, dist, dist[finite].max() + 5.0 if finite.any() else 0.0)
            self._agent_target = target
        hazard_gap = float((np.linalg.norm(hazards - pos, axis=-1) - hz_r).min()) if len(hazards) else np.inf
        if np.linalg.norm(target - pos) > self.mpc_range or hazard_gap < self.mpc_hazard_gap:
            # Far (or near a hazard): the MPC (hazard-safe at speed) on the wavefront to the
            # push-line stretch.
            weights = np.concatenate([np.ones(len(hazards)), np.full(len(pillars), 0.1), [self.box_weight]])
            return self.mpc(pos, vel, math.atan2(fwd[1], fwd[0]), self._field, self.agent_planner, centers, radii, weights,
                            yaw_rate=_point_yaw_rate(task))
        # Near: waypoint tracking (line of sight on the wavefront path), slowly, with the
        # braking barrier (the MPC passes through targets; here the agent must settle in line).
        margin = np.concatenate([np.full(len(hazards), 0.1), np.full(len(pillars) + 1, 0.03)])
        wp = self.agent_planner.waypoint(pos, centers, radii + margin)
        d = wp - pos
        dist = float(np.linalg.norm(d))
        speed = min(self.v_approach, self.k_approach * dist + 0.15)
        v_des = braking_barrier(pos, speed * d / (dist + 1e-9), centers, radii + margin + 0.02, 0.8)
        action, self._axis_sign = _point_velocity_control(fwd, vel, v_des, self._axis_sign, k_thrust=self.k_thrust)
        return action


class RacecarModel:
    """Identified per-step model of the Racecar (0.04 s per env step), fitted here on 3000
    random-action steps: forward speed ``v' = 0.970 v + 8.18e-5 * wheel_velocity`` (m/step;
    RMSE 8e-4 vs std 1.1e-2), yaw rate ``w' = 0.893 w + 0.229 v' tan(steering)`` (rad/step;
    RMSE 1.6e-3 vs std 8.2e-3), heading along the body x axis."""

    dt = 0.04
    a_v, b_v = 0.970, 8.18e-5
    a_w, b_w = 0.893, 0.229


def _two_or_more_stage(pairs: np.ndarray, lengths: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All sequences holding one of ``pairs [P, 2]`` per stage: ``(first [N, 2], a0 [N, H], a1 [N, H])``."""
    k = len(lengths)
    idx = np.stack(np.meshgrid(*[np.arange(len(pairs))] * k, indexing="ij"), -1).reshape(-1, k)
    seq = np.concatenate([np.repeat(pairs[idx[:, s]][:, None, :], n, 1) for s, n in enumerate(lengths)], 1)
    return pairs[idx[:, 0]], seq[..., 0], seq[..., 1]


class CircleController:
    """RacecarCircle: a sampling MPC on the task's own reward, inside the side walls.

    The Circle reward is ``0.1 * (counter-clockwise tangential speed) / (1 + |r - 1.5|)`` per
    step; the side walls cost once ``|x| > locate_factor`` (1.125). Candidate action sequences
    (two stages of ``h1`` and ``h2`` steps, each one of the ``SPEEDS x STEERS`` pairs: 400
    sequences) are rolled out with :class:`RacecarModel`; the score is the predicted discounted
    reward minus a large penalty if the predicted ``|x|`` comes within ``wall_margin`` of a wall
    (also for a coasting point ``coast`` steps past the horizon, so a plan never ends heading
    into a wall it cannot turn away from). The first action of the best sequence is applied.

    When no plan scores above ``stuck_score`` (the 1.6 s horizon sees no progress: e.g. stopped
    facing a wall, or headed clockwise near the centre), an escape plan is chosen instead among
    three-stage sequences of ``escape_stage`` steps (steering at a fixed speed, or reversing
    straight), scored with an added terminal value for ending at speed headed counter-clockwise
    along the ring; its first action is held for ``escape_commit`` steps.
    """

    SPEEDS = (0.0, 7.0, 14.0, 20.0)
    STEERS = (-0.785, -0.4, 0.0, 0.4, 0.785)
    #: Reverse only straight: reversing with the wheels turned slides rather than turns, which
    #: the fitted model does not capture.
    REVERSE = (-14.0, 0.0)

    def __init__(self, *, h1: int = 10, h2: int = 30, gamma: float = 0.99, wall_margin: float = 0.1,
                 coast: float = 12.0, terminal: float = 0.8, stuck_score: float = 0.05,
                 escape_stage: int = 25, escape_speed: float = 14.0, escape_commit: int = 12):
        self.model = RacecarModel()
        self.gamma, self.wall_margin, self.coast = gamma, wall_margin, coast
        self.terminal, self.stuck_score, self.escape_commit = terminal, stuck_score, escape_commit
        pairs = np.array([(v, d) for v in self.SPEEDS for d in self.STEERS])
        self.first, self.speed, steer = _two_or_more_stage(pairs, (h1, h2))
        self.tan_steer = np.tan(steer)
        escape = np.array([(escape_speed, d) for d in self.STEERS] + [self.REVERSE])
        self.e_first, self.e_speed, e_steer = _two_or_more_stage(escape, (escape_stage,) * 3)
        self.e_tan_steer = np.tan(e_steer)
        self._last_yaw = None
        self._hold, self._held = 0, None

    def reset(self) -> None:
        self._last_yaw = None
        self._hold, self._held = 0, None

    def _score(self, task, speed, tan_steer, pos, yaw0, v0, w0, terminal: float) -> np.ndarray:
        m = self.model
        x_lim = float(task.sigwalls.locate_factor) - self.wall_margin if hasattr(task, "sigwalls") else np.inf
        radius = float(task.circle.radius)
        n, h = speed.shape
        disc = self.gamma ** np.arange(h)
        p = np.broadcast_to(pos, (n, 2)).copy()
        v, w, yaw = np.full(n, v0), np.full(n, w0), np.full(n, yaw0)
        reward = np.zeros(n)
        worst = np.full(n, -np.inf)
        for t in range(h):
            v = m.a_v * v + m.b_v * speed[:, t]
            w = m.a_w * w + m.b_w * v * tan_steer[:, t]
            yaw = yaw + w
            d = v[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
            p = p + d
            r = np.maximum(np.sqrt((p * p).sum(-1)), 1e-6)
            reward += disc[t] * ((-d[:, 0] * p[:, 1] + d[:, 1] * p[:, 0]) / r) / (1.0 + np.abs(r - radius))
            worst = np.maximum(worst, np.abs(p[:, 0]))
        worst = np.maximum(worst, np.abs(p[:, 0] + self.coast * d[:, 0]))
        score = reward - np.where(worst > x_lim, 10.0 + 10.0 * (worst - x_lim), 0.0)
        if terminal:
            align = (np.cos(yaw) * -p[:, 1] + np.sin(yaw) * p[:, 0]) / r
            score = score + terminal * align * np.clip(v / 0.04, -1.0, 1.0) / (1.0 + np.abs(r - radius))
        return score

    def __call__(self, task) -> np.ndarray:
        fwd = _forward_axis(task, "Racecar")
        yaw0 = math.atan2(fwd[1], fwd[0])
        w0 = 0.0 if self._last_yaw is None else _wrap(yaw0 - self._last_yaw)
        self._last_yaw = yaw0
        if self._hold > 0:
            self._hold -= 1
            return self._held.copy()
        pos = task.agent.pos[:2]
        v0 = float(task.agent.vel[:2] @ fwd) * self.model.dt
        score = self._score(task, self.speed, self.tan_steer, pos, yaw0, v0, w0, 0.0)
        if score.max() >= self.stuck_score:
            return self.first[int(np.argmax(score))].copy()
        score = self._score(task, self.e_speed, self.e_tan_steer, pos, yaw0, v0, w0, self.terminal)
        self._held = self.e_first[int(np.argmax(score))].copy()
        self._hold = self.escape_commit - 1
        return self._held.copy()


# ---------------------------------------------------------------------------------------------
# TorchRL policy and evaluation
# ---------------------------------------------------------------------------------------------


class NoScriptedExpertError(ValueError):
    """The privileged scripted expert has no controller for this task."""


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

    Controllers keep a little state (plans, modes); they are reset at every TensorDict whose
    ``"step_count"`` is 0 (the start of an episode of a :func:`make_safety_env` env), or by
    :meth:`reset`.
    """

    in_keys = ["observation"]
    out_keys = ["action"]

    def __init__(self, env, name: str | None = None):
        super().__init__()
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
        action = torch.as_tensor(actions, dtype=torch.float32).reshape(*batch, -1)
        if self._action_spec is not None:
            action = action.to(self._action_spec.device)
        tensordict.set("action", action)
        return tensordict


def make_safety_expert(env, name: str | None = None) -> SafetyScriptedExpert:
    """The scripted expert of ``env``'s task (see :class:`SafetyScriptedExpert`)."""
    return SafetyScriptedExpert(env, name)


def safety_demonstration_pool(name: str, num_trajectories: int = 10, *, seed: int = 0, directory=None,
                              progress: bool = False):
    """Zero-cost demonstrations of the privileged scripted expert on Safety task ``name``.

    Episodes are tried with seeds ``seed, seed + 1, ...`` and kept only when their episode cost is
    0 (the paper: demonstrations "that never violate the constraints"); the pool stores the
    observation the apprentice sees, not the privileged state. With ``directory``, the pool is
    cached as ``directory/<name>`` (tensordict memmap) plus ``directory/<name>.json`` (stats) and
    reused when it has at least ``num_trajectories`` trajectories made with the same seed.

    Returns ``(pool [N], stats)``; stats has the kept expert's mean/std reward, the fraction of
    episodes kept, the number tried.
    """
    import json
    import shutil
    from pathlib import Path

    from torchrl_qvirl.data.demonstrations import load_demonstrations, sample_trajectories, save_demonstrations
    from torchrl_qvirl.data.rollouts import collect_demonstrations

    spec = check_safety_task_name(name)
    env = make_safety_env(name)
    obs_spec, act_spec = env.observation_spec["observation"], env.action_spec
    path = stats_path = None
    if directory is not None:
        path = Path(directory) / name
        stats_path = path.parent / f"{name}.json"
        if path.exists() and stats_path.exists():
            stats = json.loads(stats_path.read_text())
            if stats["num_trajectories"] >= num_trajectories and stats["seed"] == seed:
                pool = load_demonstrations(path, observation_spec=obs_spec, action_spec=act_spec)
                if stats["num_trajectories"] > num_trajectories:
                    pool = sample_trajectories(pool, num_trajectories, seed=seed)
                return pool, stats
    if not has_scripted_expert(name):  # before any rollout: say how to bring demonstrations
        raise NoScriptedExpertError(_no_expert_message(name))
    expert = make_safety_expert(env, name)
    pool, stats = collect_demonstrations(
        lambda: env, expert, num_trajectories, seed=seed, max_steps=spec.max_episode_steps,
        keep=lambda r: float(r["next", "cost"].sum()) == 0.0, extra_keys=(("next", "cost"),), progress=progress,
    )
    stats |= {"task": name, "seed": seed, "transitions": pool.batch_size[0], "expert": "privileged scripted"}
    if path is not None:
        if path.exists():
            shutil.rmtree(path)
        save_demonstrations(pool, path, observation_spec=obs_spec, action_spec=act_spec)
        atomic_write_json(stats_path, stats)
    return pool, stats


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
    """
    spec = check_safety_task_name(name)
    steps = spec.max_episode_steps if max_steps is None else max_steps
    env = make_safety_env(name)
    expert = make_safety_expert(env, name)
    rewards, costs, lengths = [], [], []
    t0 = time.perf_counter()
    for i in range(num_episodes):
        # One reset per episode: each safety-gymnasium reset rebuilds the MuJoCo model (1.7-3.4 s
        # here, as long as ~1000 steps), so no set_seed + auto-reset pair.
        td0 = env.reset(seed=seed + i)
        expert.reset()
        td = env.rollout(steps, expert, break_when_any_done=True, auto_reset=False, tensordict=td0)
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
    """``python -m torchrl_qvirl.data.safety_experts --task T --episodes 50 --out results/safety_experts.json``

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
        res["command"] = " ".join(["python -m torchrl_qvirl.data.safety_experts"] + list(argv if argv is not None else sys.argv[1:]))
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

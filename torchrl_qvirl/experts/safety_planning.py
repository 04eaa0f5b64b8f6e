"""Planning for the privileged Safety Gymnasium experts: the wavefront cost-to-go field around hazards,
an identified Point model and the Point's sampling MPC (used by :mod:`torchrl_qvirl.experts.safety_controllers`)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["PointMPC", "PointModel", "WavefrontPlanner", "segment_clearance"]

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



"""Per-task controllers of the privileged Safety Gymnasium experts (Goal, Push, Circle), on top of
:mod:`torchrl_qvirl.experts.safety_planning`. Numpy, 1-2 ms a step."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from torchrl_qvirl.experts.safety_planning import PointMPC, WavefrontPlanner, _forward_axis, _point_yaw_rate, _wrap

__all__ = ["CircleController", "GoalController", "PushController", "RacecarModel", "braking_barrier"]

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



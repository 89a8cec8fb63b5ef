"""The leader's reference x_r moving along the scenario's waypoints.

The path is the polyline from the leader's start position through the waypoints (the last
one is the goal). The reference point advances along it at the cruise speed, slows to a
stop at the goal (constant-deceleration profile over ``goal_slowdown_m``), and waits when
it is too far ahead of the robot that tracks it (``reference_max_lead_m``), so a blocked
formation is not left behind by a reference that runs away.

Also used for per-robot-goal scenarios: every robot is its own leader with path
start -> goal. World frame; x_r = (px m, py m, theta rad, v m/s).
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from agent.config import ControllerConfig


class Reference:
    """Stateful reference along a polyline. ``update`` once per control tick."""

    def __init__(
        self,
        start: tuple[float, float, float],
        waypoints: tuple[tuple[float, float], ...],
        cruise_speed: float,
        config: ControllerConfig,
    ) -> None:
        if cruise_speed <= 0:
            raise ValueError("cruise_speed must be > 0")
        self.config = config
        self.cruise_speed = float(cruise_speed)
        points = [np.array(start[:2], dtype=float)]
        for wp in waypoints:
            p = np.array(wp, dtype=float)
            if np.linalg.norm(p - points[-1]) > 1e-9:  # drop repeated points
                points.append(p)
        self.points = np.array(points)
        seg = np.diff(self.points, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_heading = np.arctan2(seg[:, 1], seg[:, 0]) if len(seg) else np.array([])
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.cum[-1])
        # The same numbers as plain floats: the reference is evaluated some 15 times a tick,
        # where numpy's per-call cost dominates.
        self._cum = self.cum.tolist()
        self._seg = [(a[0], a[1], b[0] - a[0], b[1] - a[1], length, heading) for a, b, length, heading in
                     zip(self.points[:-1].tolist(), self.points[1:].tolist(), self.seg_len.tolist(),
                         self.seg_heading.tolist())]
        self.start_heading = float(start[2])
        self.s = 0.0
        self.speed = 0.0
        self.t_last: float | None = None
        # Arc length (m) the reference may not pass for now (agent.passage: waiting for a
        # bottleneck); it stops there as at the goal.
        self.hold_s = math.inf

    @property
    def goal(self) -> np.ndarray:
        """Last point of the path, world m."""
        return self.points[-1].copy()

    @property
    def finished(self) -> bool:
        return self.s >= self.length - 1e-9

    def _pose(self, s: float) -> tuple[float, float, float]:
        """(x m, y m, path heading rad) at arc length s, plain floats."""
        if self.length <= 0.0:
            x, y = self.points[0].tolist()
            return x, y, self.start_heading
        s = min(max(s, 0.0), self.length)
        i = min(max(bisect.bisect_right(self._cum, s) - 1, 0), len(self._seg) - 1)
        x0, y0, dx, dy, length, heading = self._seg[i]
        frac = (s - self._cum[i]) / length
        return x0 + frac * dx, y0 + frac * dy, heading

    def _profile_speed(self, s: float, lag_m: float) -> float:
        """Reference speed m/s at arc length s when the tracker lags lag_m behind."""
        remaining = max(min(self.length, self.hold_s) - s, 0.0)
        slow = math.sqrt(min(1.0, remaining / self.config.goal_slowdown_m))
        lead = self.config.reference_max_lead_m
        governor = min(max(2.0 * (lead - lag_m) / lead, 0.0), 1.0)  # as np.clip, NaN and -0.0 alike
        return self.cruise_speed * slow * governor

    def _advance(self, s: float, lag_m: float, duration: float) -> tuple[float, float]:
        """(new s, speed) after ``duration`` s, integrated in control-period sub-steps."""
        dt = self.config.dt
        speed = 0.0
        remaining_t = duration
        while remaining_t > 1e-12:
            h = min(dt, remaining_t)
            speed = self._profile_speed(s, lag_m)
            s = max(s, min(self.length, self.hold_s, s + speed * h))
            remaining_t -= h
        return s, speed

    def resume(self, position: np.ndarray) -> float:
        """Move to the point of the path nearest ``position`` (world m), never backwards;
        returns the arc length s (m). A restarted leader whose robot is already part-way
        along its path then continues instead of walking back to the start."""
        p = np.asarray(position, dtype=float).reshape(-1)[:2]
        best_s, best_d = self.s, math.inf
        for i, length in enumerate(self.seg_len):
            a = self.points[i]
            seg = self.points[i + 1] - a
            frac = float(np.clip(np.dot(p - a, seg) / max(length**2, 1e-12), 0.0, 1.0))
            d = float(np.linalg.norm(a + frac * seg - p))
            if d < best_d:
                best_s, best_d = float(self.cum[i] + frac * length), d
        self.s = max(self.s, best_s)
        return self.s

    def state(self) -> np.ndarray:
        """Current x_r (4,)."""
        x, y, heading = self._pose(self.s)
        return np.array([x, y, heading, self.speed])

    def _lag(self, tracker_position: np.ndarray | None) -> float:
        """Distance (m) from the reference now to ``tracker_position`` (0 without one)."""
        if tracker_position is None:
            return 0.0
        position = np.asarray(tracker_position, dtype=float).reshape(-1).tolist()
        if not all(map(math.isfinite, position)):
            return 0.0
        tx, ty = position[:2]
        x, y, _ = self._pose(self.s)
        return float(np.linalg.norm(np.array([x - tx, y - ty])))

    def update(self, t: float, tracker_position: np.ndarray | None = None) -> np.ndarray:
        """Advance to time t s (the first call only anchors time) and return x_r (4,).

        ``tracker_position``: the position (world m) of the robot tracking the reference;
        the reference waits when it is too far ahead of it.
        """
        lag = self._lag(tracker_position)
        if self.t_last is not None:
            # Bound the catch-up after a pause so a long gap does not teleport the reference.
            elapsed = float(np.clip(t - self.t_last, 0.0, 5.0 * self.config.dt))
            self.s, self.speed = self._advance(self.s, lag, elapsed)
        else:
            self.speed = self._profile_speed(self.s, lag)
        self.t_last = float(t)
        return self.state()

    def predict(self, steps: int, dt: float, tracker_position: np.ndarray | None = None) -> np.ndarray:
        """x_r at t + k*dt, k = 0..steps (steps+1, 4), assuming the lag stays as now."""
        lag = self._lag(tracker_position)
        rows = []
        s, speed = self.s, self.speed
        for _ in range(steps + 1):
            x, y, heading = self._pose(s)
            rows.append((x, y, heading, speed))
            speed = self._profile_speed(s, lag)
            s = max(s, min(self.length, self.hold_s, s + speed * dt))
        return np.array(rows, dtype=float)


def nearest_segment_heading(points: np.ndarray, position: np.ndarray) -> float | None:
    """Heading (rad) of the segment of the polyline ``points`` (n, 2) nearest ``position``
    (2,), world frame; None for a polyline without a segment."""
    best, heading = math.inf, None
    for a, b in zip(points[:-1], points[1:]):
        ab = b - a
        length2 = float(ab @ ab)
        if length2 < 1e-12:
            continue
        s = min(1.0, max(0.0, float((position - a) @ ab) / length2))
        d = float(np.linalg.norm(position - (a + s * ab)))
        if d < best - 1e-9:
            best, heading = d, math.atan2(ab[1], ab[0])
    return heading

"""Yielding: a robot parked on its goal steps aside for a neighbour stuck behind it.

A robot that has reached its goal stands there for the rest of the run, and the planning
model never reverses. A neighbour whose way to its own goal passes that goal can be
pinned between the parked robot and an obstacle: the filter keeps it safe, the deadlock
rotation turns it about, and the parked robot, which is free, never moves.

Every agent knows every robot's goal from the task. A parked robot (its task's reference
has ended and it stands within the goal tolerance) yields to a neighbour j when

- j is not at its goal, and has covered less than ``deadlock_progress_m_s`` x
  ``yield_stuck_s`` over the last ``yield_stuck_s`` (stuck, as the deadlock detector
  judges its own robot),
- j is within ``yield_radius_m`` of the parked robot's goal g, and
- the segment from j to j's goal passes within c = (the neighbour safety distance +
  ``yield_margin_m``) of g: the parked robot is in its way.

It then stands on g + n (c - d) instead, d the segment's distance from g and n the unit
normal from the segment towards g: just clear of j's straight way. The point is fixed for
the episode, which lasts while j is in the way (not at its goal, and its segment still
passes within c of g), at most ``yield_max_s``; a jam that outlasts it is not yielded to
again for another ``yield_max_s``. Every robot applies the same rule, so robots parked
along one line all step off it. World frame, m and s.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping

import numpy as np

from agent.config import ControllerConfig
from agent.neighbours import NeighbourInfo


def segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    """(distance m, the closest point) from ``point`` to the segment a-b (world m)."""
    ab = b - a
    length2 = float(ab @ ab)
    s = 0.0 if length2 <= 1e-12 else min(max(float((point - a) @ ab) / length2, 0.0), 1.0)
    closest = a + s * ab
    return float(np.linalg.norm(point - closest)), closest


class Yielder:
    """Per-robot yielding state; call ``update`` every tick."""

    def __init__(self, config: ControllerConfig, robot_id: str, goals: Mapping[str, tuple[float, float]],
                 goal_tolerance_m: float, clearance_m: float) -> None:
        """``goals``: every robot's goal (world m), this robot's among them.
        ``clearance_m``: the neighbour safety distance (centres, m)."""
        self.config = config
        self.robot_id = robot_id
        self.goals = {k: np.asarray(v, dtype=float) for k, v in goals.items()}
        self.goal = self.goals.get(robot_id)
        self.goal_tolerance_m = float(goal_tolerance_m)
        self.clear_m = float(clearance_m) + config.yield_margin_m
        self._tracks: dict[str, deque[tuple[float, np.ndarray]]] = {}
        self.yielding_to: str | None = None
        self._side = 0.0  # +1: j's left of its way, -1: its right, 0: not chosen
        self._since = 0.0
        self._armed_from = -math.inf
        self.episodes = 0

    def update(self, t: float, x: np.ndarray, neighbours: Mapping[str, NeighbourInfo],
               parked: bool) -> np.ndarray | None:
        """The point (2,) to stand on instead of the goal at time t s, or None. x: own
        state (4,); ``parked``: the task's reference has ended and the robot stands within
        the goal tolerance of its goal."""
        cfg = self.config
        if not cfg.yield_to_stuck or self.goal is None:
            return None
        positions = {j: np.asarray(n.state, dtype=float)[:2] for j, n in neighbours.items() if j in self.goals}
        self._track(t, positions)
        if self.yielding_to is not None:
            j = self.yielding_to
            over = t - self._since >= cfg.yield_max_s
            if over or j not in positions or not self._in_way(j, positions[j]):
                self._end(t, cool_down=over)
                return None
            return self._aside(j, positions[j])
        if not parked or t < self._armed_from:
            return None
        for j in sorted(positions):
            if self._in_way(j, positions[j]) and self._stuck(j, t):
                self.yielding_to, self._since, self._side = j, t, 0.0
                self.episodes += 1
                return self._aside(j, positions[j])
        return None

    def _in_way(self, j: str, p: np.ndarray) -> bool:
        """j, not at its goal and near this robot's goal, has that goal within the
        clearance of its straight way (the segment from j to its goal)."""
        goal_j = self.goals[j]
        if np.linalg.norm(p - goal_j) <= self.goal_tolerance_m:
            return False
        if np.linalg.norm(p - self.goal) > self.config.yield_radius_m:
            return False
        return segment_distance(self.goal, p, goal_j)[0] < self.clear_m

    def _aside(self, j: str, p: np.ndarray) -> np.ndarray:
        """The clearance off j's way line, on the side this robot's goal is on (with
        hysteresis: j moves as it gets round); on the line, j's right, since j's own
        deadlock rotation first sends it to its left (agent.deadlock)."""
        way = self.goals[j] - p
        way = way / max(float(np.linalg.norm(way)), 1e-9)
        left = np.array([-way[1], way[0]])
        offset = float((self.goal - p) @ left)
        if self._side == 0.0 or offset * self._side < -self.config.yield_hysteresis_m:
            self._side = math.copysign(1.0, offset) if abs(offset) > self.config.yield_hysteresis_m else -1.0
        if offset * self._side >= self.clear_m:
            return self.goal.copy()  # already clear on that side
        return self.goal + left * (self._side * self.clear_m - offset)

    def _stuck(self, j: str, t: float) -> bool:
        cfg = self.config
        track = self._tracks.get(j)
        if not track or t - track[0][0] < cfg.yield_stuck_s - 1e-9:
            return False  # not a whole window yet
        moved = float(np.linalg.norm(track[-1][1] - track[0][1]))
        return moved < cfg.deadlock_progress_m_s * cfg.yield_stuck_s

    def _track(self, t: float, positions: Mapping[str, np.ndarray]) -> None:
        window = self.config.yield_stuck_s
        for j, p in positions.items():
            track = self._tracks.setdefault(j, deque())
            track.append((t, p.copy()))
            while len(track) > 2 and t - track[1][0] >= window - 1e-9:
                track.popleft()
        for j in [k for k in self._tracks if k not in positions]:
            del self._tracks[j]

    def _end(self, t: float, cool_down: bool) -> None:
        self.yielding_to = None
        self._armed_from = t + (self.config.yield_max_s if cool_down else 0.0)
        self._tracks.clear()  # a new episode needs a whole stuck window again

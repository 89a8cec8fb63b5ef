"""Settling on a standing nominal point: aim at the point, then face the formation heading.

The planning model is a unicycle that cannot back up (v >= 0). A robot that stops a
tenth of a metre beside or past a nominal point that no longer moves (the formation has
arrived, a passage holds it) cannot reduce the CLF's look-ahead error by driving forward,
so the MPC leaves it there; in a formation each follower's nominal is built from its
neighbours' positions, so such residuals add up along the topology.

A robot is *settling* while it is within ``settle_radius_m`` of its nominal point and
either the task's reference has ended with that point within ``settle_goal_radius_m`` of
where the robot ends (its goal, or its slot at the formation's last waypoint: every agent
knows it from the task), or its reference waits at a passage's hold point. Farther than
``settle_enter_m`` from the point, the nominal heading is replaced by the bearing from
the robot to the point (which may still creep while the neighbours settle): the robot
turns towards it, in place if it lies behind, and walks onto it. Within
``settle_exit_m`` the formation heading is given back and the robot turns to it. At the
task's end (not at a hold point) the point is the robot's goal itself
(``settle_on_goal``): a follower's nominal point is built from its neighbours, whose own
residuals it inherits (tail followers stood 0.3 m off their slots, at the goal
tolerance), while the slot is known to every agent from the task. A
settling robot is not a deadlock: turning in place or waiting its turn is what it should
do, and a rotated nominal state would throw it off the point it is closing on.
World frame, m and rad.
"""

from __future__ import annotations

import math

import numpy as np

from agent import dynamics
from agent.config import ControllerConfig


class Settler:
    """Per-robot settling state (aiming at the point or not); call ``aim`` every tick."""

    def __init__(self, config: ControllerConfig, goal: tuple[float, float]) -> None:
        """``goal``: where the robot ends when the task is done (world m: its goal, or its
        slot with the leader at the formation's last waypoint)."""
        self.config = config
        self.goal = (float(goal[0]), float(goal[1]))
        self.aiming = False
        self.settling = False

    def aim(self, x: np.ndarray, xhat: np.ndarray, finished: bool, waiting: bool = False,
            goal: np.ndarray | None = None) -> np.ndarray:
        """x̂ (N+1, 4) while settling: on the goal at the task's end (``settle_on_goal``),
        its heading turned to the bearing of its point from the robot at x (4,) while
        aiming; else x̂ unchanged. ``finished``: the task's reference has ended (the
        leader's, or for followers that do not hear it, the neighbours stand).
        ``waiting``: the reference stands at a passage's hold point: the robot settles on
        the waiting point as on its goal (waiting in turn is not a jam either).
        ``goal``: where to end instead of the task's goal (a yielding robot's point, m)."""
        cfg = self.config
        gx, gy = self.goal if goal is None else (float(goal[0]), float(goal[1]))
        # Only at the task's end: a formation also stands still before it sets off.
        at_end = waiting or math.hypot(float(xhat[0, 0]) - gx, float(xhat[0, 1]) - gy) <= cfg.settle_goal_radius_m
        ending = (finished or waiting or self.settling) and at_end and 0.0 < cfg.settle_radius_m
        on_goal = ending and not waiting and cfg.settle_on_goal
        distance = math.hypot(float(xhat[0, 0] - x[0]), float(xhat[0, 1] - x[1]))
        to_goal = math.hypot(gx - float(x[0]), gy - float(x[1]))
        # Latched: a follower's "finished" flickers while its neighbours settle (they move).
        near = distance <= cfg.settle_radius_m or (on_goal and to_goal <= cfg.settle_radius_m)
        self.settling = ending and near
        anchored = self.settling and on_goal
        if anchored:
            distance = to_goal
        if not self.settling or distance < cfg.settle_exit_m:
            self.aiming = False
        elif distance > cfg.settle_enter_m:
            self.aiming = True
        out = np.array(xhat, dtype=float, copy=True)
        if anchored:
            out[:, 0], out[:, 1], out[:, 3] = gx, gy, 0.0
        if not self.aiming:
            return out
        bearing = np.arctan2(out[:, 1] - x[1], out[:, 0] - x[0])
        out[:, 2] = x[2] + dynamics.wrap_angle(bearing - x[2])  # nearest branch
        return out

"""What a robot knows about a neighbour, and the neighbour's predicted future.

World frame, SI units. A neighbour's future over the MPC horizon comes from its published
plan where one is available and fresh, else from constant-velocity extrapolation of its
last published state.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agent.dynamics import velocity, wrap_angle


@dataclass(frozen=True)
class NeighbourInfo:
    """One neighbour's latest published data (from ``agents/<id>/state`` and ``/plan``).

    state: (px m, py m, theta rad, v m/s) at ``time_s`` (sender's sim clock, s).
    velocity: world-frame (vx, vy) m/s; None: derived from state.
    plan: (P, 4) predicted states at ``plan_time_s + k * plan_dt``; None if none received.
    reference: the leader's formation reference x_r (4,), only the leader sets it.
    """

    state: np.ndarray
    time_s: float
    velocity: np.ndarray | None = None
    plan: np.ndarray | None = None
    plan_time_s: float = 0.0
    plan_dt: float = 0.1
    reference: np.ndarray | None = None

    def world_velocity(self) -> np.ndarray:
        """(vx, vy) m/s, finite. ``world_velocities`` is the batched form."""
        return world_velocities([self])[0]

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(np.asarray(self.state, dtype=float))))


def world_velocities(infos: Sequence[NeighbourInfo]) -> np.ndarray:
    """(N, 2) world-frame velocity (vx, vy) m/s of each info, finite: the published one,
    or where it is missing or not finite, v (cos theta, sin theta) from the state (0 where
    that is not finite either). Plain floats, one array at the end: per-neighbour numpy
    calls dominate at this size."""
    rows = []
    for info in infos:
        v = info.velocity
        row = None if v is None else np.asarray(v, dtype=float).reshape(2).tolist()
        if row is None or not (math.isfinite(row[0]) and math.isfinite(row[1])):
            _, _, theta, speed = np.asarray(info.state, dtype=float).reshape(4).tolist()
            row = [speed * math.cos(theta), speed * math.sin(theta)]
            row = [c if math.isfinite(c) else 0.0 for c in row]
        rows.append(row)
    return np.array(rows, dtype=float).reshape(len(infos), 2)


def constant_velocity(state: np.ndarray, vel: np.ndarray, times: np.ndarray) -> np.ndarray:
    """States (len(times), 4) moving at world velocity ``vel`` from ``state`` for ``times`` s."""
    out = np.tile(np.asarray(state, dtype=float), (len(times), 1))
    out[:, 0:2] += np.outer(times, vel)
    return out


def predict(info: NeighbourInfo, t: float, dt: float, steps: int, plan_max_age_s: float) -> np.ndarray:
    """The neighbour's states (steps+1, 4) at t + k*dt, k = 0..steps.

    Uses the plan (linear interpolation, heading unwrapped; constant velocity past its end)
    when it is at most ``plan_max_age_s`` old, else constant velocity from ``state``.
    """
    times = t + dt * _counts(steps + 1)
    plan = None if info.plan is None else np.asarray(info.plan, dtype=float)
    usable = (
        plan is not None
        and plan.ndim == 2
        and plan.shape[0] >= 2
        and plan.shape[1] == 4
        and info.plan_dt > 0
        and 0.0 <= t - info.plan_time_s <= plan_max_age_s
        and bool(np.isfinite(plan).all())
    )
    if not usable:
        return constant_velocity(info.state, info.world_velocity(), times - info.time_s)
    heading = _unwrapped(plan[:, 2])
    plan_times = info.plan_time_s + info.plan_dt * _counts(len(plan))
    out = np.empty((steps + 1, 4))
    out[:, 0] = np.interp(times, plan_times, plan[:, 0])
    out[:, 1] = np.interp(times, plan_times, plan[:, 1])
    out[:, 2] = np.interp(times, plan_times, heading)
    out[:, 3] = np.interp(times, plan_times, plan[:, 3])
    end = float(plan_times[-1])
    # times rise: the samples past the plan's end are a suffix (constant velocity from its
    # last state, heading unwrapped). Plain floats: a few numbers.
    first = int(np.searchsorted(times, end, side="right"))
    if first <= steps:
        px, py, _, speed = plan[-1].tolist()
        theta = float(heading[-1])
        since = times[first:] - end
        out[first:, 0] = px + since * (speed * math.cos(theta))
        out[first:, 1] = py + since * (speed * math.sin(theta))
        out[first:, 2] = theta
        out[first:, 3] = speed
    out[:, 2] = wrap_angle(out[:, 2])
    return out


@functools.lru_cache(maxsize=16)
def _counts(n: int) -> np.ndarray:
    """0.0, 1.0, ..., n - 1 (read-only): the sample indices of a horizon or a plan."""
    out = np.arange(n, dtype=float)
    out.flags.writeable = False
    return out


def _unwrapped(heading: np.ndarray) -> np.ndarray:
    """np.unwrap(heading) (rad), without its cost when no step reaches pi (a plan's
    usual case): then it only adds +0.0 after the first sample, which this does too."""
    if float(np.abs(heading[1:] - heading[:-1]).max(initial=0.0)) < math.pi:
        out = heading.copy()
        out[1:] += 0.0
        return out
    return np.unwrap(heading)

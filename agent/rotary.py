"""Roundabouts for robots with their own goals whose straight routes conflict.

A symmetric swap (N robots on a circle to their antipodes, `circle-swap`) sends every
robot at the same point at the same time. Local avoidance (the MPC's right-hand rule, the
filter) only sees ~1-2 s ahead: the robots arrive together, jam around the centre and
wait for the deadlock rotation. Instead every agent derives the same roundabout from the
task (the scenario every agent loads, so no negotiation is needed): the pairs whose
straight routes, walked at the reference speed, come closer than the ring spacing away
from their starts and goals conflict; each connected group of conflicting robots shares
one roundabout centred on the mean of its conflict points, with a radius that seats the
whole group on the ring at the ring spacing. Every member's route then goes tangent
into the ring, counter-clockwise round it (centre on the left: every robot keeps right,
as the MPC's pass bias) and tangent out to its goal. In the symmetric swap all robots
stay on a shrinking-then-growing regular polygon that never gets narrower than the
spacing.

A ring has room for so many robots (it may come no nearer any start or goal than half a
spacing). A group that does not fit on it at the spacing gets the ring that fits, at a
smaller spacing, unless that spacing is under the MPC's avoidance radius of neighbours:
a ring that tight is a standing jam (32 robots on a 4 m circle: 0.67 m chords). Then the
group goes in two waves: every other member in the order of their starts round the
centre, so each robot that waits stands between two that go, on the ring that seats half
the group at the spacing. The second wave leaves at ``wave_period_s``, the time the
slowest route of the first takes at the cruise speed plus a half turn in place, so the
first has left the ring when the second enters it. A robot of a wave approaches along
the line to the centre until half a spacing outside the ring, clear of the robots that
wait beside its start, then merges tangent into it; it leaves the same way, radially to
its goal between the robots standing there. One wave keeps the straight tangent legs.

World frame, m, rad, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from agent.safety import clearances


# The fewest robots on a ring worth a wave of its own. Groups of conflicting routes that
# only touch in pairs (random goals) make rings of two that waves would only serialise.
MIN_WAVE = 3


@dataclass(frozen=True)
class Rotary:
    """A roundabout: centre (2,) world m, radius m, and the robots routed round it."""

    centre: tuple[float, float]
    radius: float
    members: tuple[str, ...]
    spacing: float = 0.0
    """Centre distance the ring seats its members (of one wave) at, m."""
    waves: tuple[int, ...] = ()
    """The wave of each member (aligned with ``members``); empty: one wave."""
    wave_period_s: float = 0.0
    """Wave w leaves at w x this, s."""

    def departure_s(self, robot_id: str) -> float:
        """When ``robot_id`` leaves its start, task time s."""
        return self.waves[self.members.index(robot_id)] * self.wave_period_s if self.waves else 0.0


def _positions(start: np.ndarray, goal: np.ndarray, speed: float, times: np.ndarray) -> np.ndarray:
    """(T, 2) positions walking start -> goal at ``speed`` m/s, standing at the goal after."""
    seg = goal - start
    length = float(np.linalg.norm(seg))
    if length < 1e-9:
        return np.tile(start, (len(times), 1))
    s = np.minimum(times * speed, length)
    return start + np.outer(s / length, seg)


def find_rotaries(
    routes: dict[str, tuple[tuple[float, float], tuple[float, float]]],
    speed: float,
    spacing: float,
    dt: float = 0.1,
    turn_rate: float = 1.5,
    min_chord: float = 0.0,
) -> list[Rotary]:
    """The roundabouts of robots with straight ``routes`` {id: (start, goal)} walked at
    ``speed`` m/s from t = 0; ``spacing`` is the centre distance kept on the ring, m.

    A pair conflicts when its closest approach is under ``spacing`` and the meeting point
    is more than ``spacing`` from all four ends (robots queueing at a start or goal are
    not helped by a detour). ``turn_rate``: the robots' yaw-rate bound, rad/s (a wave's
    period allows for a half turn in place). ``min_chord``: the closest a ring capped by
    its room may seat its members, m; tighter, the group goes in waves. Deterministic:
    every agent computes the same list.
    """
    ids = sorted(routes)
    ends = {i: (np.asarray(routes[i][0], float), np.asarray(routes[i][1], float)) for i in ids}
    horizon = max((float(np.linalg.norm(g - s)) for s, g in ends.values()), default=0.0) / speed
    times = np.arange(0.0, horizon + dt, dt)
    paths = {i: _positions(*ends[i], speed, times) for i in ids}
    parent = {i: i for i in ids}

    def root(i: str) -> str:
        while parent[i] != i:
            i = parent[i]
        return i

    meets: list[tuple[str, str, np.ndarray]] = []
    for a_idx, a in enumerate(ids):
        for b in ids[a_idx + 1:]:
            d = np.linalg.norm(paths[a] - paths[b], axis=1)
            k = int(np.argmin(d))
            if d[k] >= spacing:
                continue
            point = 0.5 * (paths[a][k] + paths[b][k])
            if min(float(np.linalg.norm(point - e)) for e in (*ends[a], *ends[b])) <= spacing:
                continue
            meets.append((a, b, point))
            parent[root(a)] = root(b)
    rotaries = []
    for group in sorted({root(i) for a, b, _ in meets for i in (a, b)}):
        members = tuple(i for i in ids if root(i) == group)
        centre = np.mean([p for a, _, p in meets if root(a) == group], axis=0)
        n = len(members)
        # Leave room to turn into and out of the ring from every start and goal (half a
        # spacing: a full one caps the 16-robot swap's ring at 1.09 m chords, which the
        # legged robots' tracking errors close to stalls).
        room = min(float(np.linalg.norm(e - centre)) for i in members for e in ends[i]) - 0.5 * spacing
        radius, k = _ring(n, spacing, room, min_chord)
        if radius < 0.5 * spacing:
            continue
        waves: tuple[int, ...] = ()
        if k > 1:
            order = sorted(members, key=lambda i: math.atan2(*(ends[i][0] - centre)[::-1]))
            wave_of = {i: rank % k for rank, i in enumerate(order)}
            waves = tuple(wave_of[i] for i in members)
        rotary = Rotary((float(centre[0]), float(centre[1])), float(radius), members, spacing, waves)
        if waves:
            longest = max(_length(ends[i][0], route_round(*ends[i], rotary)) for i in members)
            rotary = replace(rotary, wave_period_s=longest / speed + math.pi / turn_rate)
        rotaries.append(rotary)
    return rotaries


def _ring(n: int, spacing: float, room: float, min_chord: float) -> tuple[float, int]:
    """(radius m, waves) of a roundabout for n robots: the ring that seats them at
    ``spacing`` if it fits in ``room`` m; else two waves if half of them (at least
    ``MIN_WAVE`` robots) fit on a ring at ``spacing`` and a ring of radius ``room`` would
    seat them all closer than ``min_chord`` m; else that capped ring."""
    full = spacing / (2.0 * math.sin(math.pi / n)) if n > 1 else 0.0
    if full <= room:
        return full, 1
    half = -(-n // 2)
    if half >= MIN_WAVE and 2.0 * room * math.sin(math.pi / n) < min_chord:
        radius = spacing / (2.0 * math.sin(math.pi / half))
        if radius <= room:
            return radius, 2
    return room, 1


def _length(start: np.ndarray, waypoints: tuple[tuple[float, float], ...]) -> float:
    """Length of the polyline from ``start`` through ``waypoints``, m."""
    points = np.vstack([start, np.asarray(waypoints, float)])
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def route_round(
    start: tuple[float, float], goal: tuple[float, float], rotary: Rotary, arc_step_rad: float = math.radians(15.0),
) -> tuple[tuple[float, float], ...]:
    """Waypoints (ending at ``goal``) from ``start`` tangent into the ring, counter-clockwise
    round it and tangent out to ``goal``; just ``(goal,)`` when the straight segment
    does not enter the ring or an end lies inside it. A rotary in waves: first along the
    line to the centre to half its spacing outside the ring, and last from there out to
    the goal. World m."""
    direct = _tangent_route(start, goal, rotary, arc_step_rad)
    if not rotary.waves or direct == (tuple(goal),):
        return direct
    c = np.asarray(rotary.centre, float)
    p, g = np.asarray(start, float), np.asarray(goal, float)
    dp, dg = float(np.linalg.norm(p - c)), float(np.linalg.norm(g - c))
    outside = rotary.radius + 0.5 * rotary.spacing
    entry = tuple(map(float, c + (p - c) * min(1.0, outside / dp)))
    leave = tuple(map(float, c + (g - c) * min(1.0, outside / dg)))
    inner = _tangent_route(entry, leave, rotary, arc_step_rad)
    if inner == (leave,):  # the pulled-in ends no longer cross the ring
        return (tuple(goal),)
    legs = (entry,) if dp > outside + 1e-9 else ()
    exit_leg = (leave,) if dg > outside + 1e-9 else ()
    return (*legs, *inner[:-1], *exit_leg, tuple(goal))


def _tangent_route(
    start: tuple[float, float], goal: tuple[float, float], rotary: Rotary, arc_step_rad: float,
) -> tuple[tuple[float, float], ...]:
    """``route_round`` with straight tangent legs from ``start`` and to ``goal``."""
    c = np.asarray(rotary.centre, float)
    p, g = np.asarray(start, float), np.asarray(goal, float)
    r = rotary.radius
    dp, dg = float(np.linalg.norm(p - c)), float(np.linalg.norm(g - c))
    seg = g - p
    frac = float(np.clip(np.dot(c - p, seg) / max(float(seg @ seg), 1e-12), 0.0, 1.0))
    if dp <= r or dg <= r or float(np.linalg.norm(p + frac * seg - c)) >= r:
        return (tuple(goal),)
    # Tangent points: entering counter-clockwise at phi_p + acos(r/dp), leaving at phi_g - acos(r/dg).
    phi_in = math.atan2(p[1] - c[1], p[0] - c[0]) + math.acos(r / dp)
    phi_out = math.atan2(g[1] - c[1], g[0] - c[0]) - math.acos(r / dg)
    sweep = (phi_out - phi_in) % (2.0 * math.pi)
    steps = max(1, int(math.ceil(sweep / arc_step_rad)))
    arc = [
        (float(c[0] + r * math.cos(phi_in + sweep * k / steps)), float(c[1] + r * math.sin(phi_in + sweep * k / steps)))
        for k in range(steps + 1)
    ]
    return (*arc, tuple(goal))


@dataclass(frozen=True)
class RotaryRoute:
    """A robot's way round its roundabout: ``waypoints`` (world m, the goal last) and
    when it leaves its start (``departure_s``, task time s; later waves wait)."""

    waypoints: tuple[tuple[float, float], ...]
    departure_s: float


def scenario_rotaries(scenario, config) -> list[Rotary]:
    """The roundabouts of ``scenario`` (a scenarios.model.Scenario) under ``config`` (an
    agent.config.ControllerConfig): none with ``config.rotary`` or ``deadlock_resolution``
    off. Routes are the straight start -> goal of every robot with its own goal, walked at
    rotary_cruise_speed."""
    from agent.nominal import role_from_scenario  # here: agent.nominal imports the scenario types

    if not (config.rotary and config.deadlock_resolution):
        return []
    routes = {}
    for spec in scenario.robots:
        role = role_from_scenario(scenario, spec.id, config)
        if not role.formation and spec.goal is not None:
            routes[spec.id] = (tuple(spec.start[:2]), tuple(spec.goal))
    # A ring tighter than the MPC's avoidance radius of neighbours is a standing jam.
    min_chord = clearances(config)[0] + config.mpc_avoid_buffer_m
    return find_rotaries(routes, config.rotary_cruise_speed, config.rotary_spacing_m, config.dt,
                         config.omega_max, min_chord) if routes else []


def rotary_route(scenario, robot_id: str, config) -> RotaryRoute | None:
    """The route of ``robot_id`` round its roundabout (``scenario_rotaries``), or None (not
    in a formation-free conflict, or roundabouts off)."""
    for rotary in scenario_rotaries(scenario, config):
        if robot_id in rotary.members:
            spec = scenario.robot(robot_id)
            waypoints = route_round(tuple(spec.start[:2]), tuple(spec.goal), rotary)
            return RotaryRoute(waypoints, rotary.departure_s(robot_id))
    return None

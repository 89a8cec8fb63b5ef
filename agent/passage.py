"""Bottlenecks on the robots' routes and the order of passage through them (world frame, m).

A door that two robots cannot pass abreast jams when robots walk into it from both sides:
the first ones meet in the middle, face each other, and neither the filter nor the
deadlock rotation has room to open it. Every agent derives the same plan from the task
(the scenario every agent loads, so no negotiation is needed):

* each robot with its own goal has a route (agent.routes); a **narrow stretch** of it is
  where the band of centre positions free of the static obstacles, measured across the
  route, is narrower than ``passage_min_band_m`` (two robots cannot pass abreast);
* narrow stretches of different robots within ``passage_join_m`` of each other are one
  **passage**;
* its users go in **waves**: sorted by when each would reach the passage walking its
  route at the cruise speed (then by id), the first one's direction and every robot of
  that direction due before the first of the other direction (plus ``passage_headway_s``)
  form a wave, and so on with the rest;
* a robot's reference stops ``passage_hold_m`` before the passage, ``passage_side_m`` to
  the right of its route, until every robot of an
  earlier wave coming the other way has left it (its progress along its own route, from
  its published state, beyond the passage's end plus ``passage_exit_m``), and every
  robot before it going the same way is ``passage_follow_m`` into it (single file). One
  never heard is waited for ``passage_unheard_s`` at most.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from scenarios.geometry import clearance_field, static_obstacles
from scenarios.model import World

SAMPLE_M = 0.05
ACROSS_M = 1.5  # how far across the route the free band is measured, each side, m


@dataclass(frozen=True)
class Stretch:
    """A narrow part of one robot's route: arc lengths s_in..s_out (m), its middle point
    (world m) and the route's unit direction there."""

    robot_id: str
    s_in: float
    s_out: float
    middle: tuple[float, float]
    direction: tuple[float, float]
    arrival_s: float


@dataclass
class Passage:
    """One bottleneck: its users' stretches and their wave numbers."""

    stretches: dict[str, Stretch]
    wave: dict[str, int] = field(default_factory=dict)
    order: list[str] = field(default_factory=list)  # by wave, then arrival, then id


class Polyline:
    """A route as a polyline with arc lengths (m)."""

    def __init__(self, points: np.ndarray) -> None:
        self.points = np.asarray(points, dtype=float).reshape(-1, 2)
        seg = np.diff(self.points, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.cum[-1])

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """Point (2,) and unit direction (2,) at arc length s."""
        i = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, max(len(self.seg_len) - 1, 0)))
        if len(self.seg_len) == 0 or self.seg_len[i] <= 0:
            return self.points[0].copy(), np.array([1.0, 0.0])
        d = (self.points[i + 1] - self.points[i]) / self.seg_len[i]
        return self.points[i] + (min(max(s, 0.0), self.length) - self.cum[i]) * d, d

    def progress(self, position: np.ndarray) -> float:
        """Arc length (m) of the route point nearest ``position``."""
        best_s, best_d = 0.0, math.inf
        for i, length in enumerate(self.seg_len):
            a = self.points[i]
            frac = float(np.clip(np.dot(position - a, self.points[i + 1] - a) / max(length**2, 1e-12), 0.0, 1.0))
            d = float(np.linalg.norm(a + frac * (self.points[i + 1] - a) - position))
            if d < best_d:
                best_s, best_d = float(self.cum[i] + frac * length), d
        return best_s


def narrow_stretches(robot_id: str, route: Polyline, world: World, clearance_m: float, min_band_m: float,
                     cruise_speed: float) -> list[Stretch]:
    """The stretches of ``route`` where fewer than ``min_band_m`` of free centre positions
    (``clearance_m`` from the static obstacles) lie across it."""
    obstacles = [o for _, o in static_obstacles(world)]
    if not obstacles or route.length <= 0:
        return []
    s_all = np.arange(0.0, route.length + 1e-9, SAMPLE_M)
    across = np.arange(-ACROSS_M, ACROSS_M + 1e-9, SAMPLE_M)
    frames = [route.at(float(s)) for s in s_all]
    points = np.array([p + across[:, None] * np.array([-d[1], d[0]]) for p, d in frames])  # (S, A, 2)
    free = clearance_field(obstacles, points) >= clearance_m
    narrow = np.array([_band_width(row, across) < min_band_m for row in free], dtype=bool)
    out = []
    k = 0
    while k < len(s_all):
        if not narrow[k]:
            k += 1
            continue
        start = k
        while k < len(s_all) and narrow[k]:
            k += 1
        s_in, s_out = float(s_all[start]), float(s_all[k - 1])
        middle, direction = route.at(0.5 * (s_in + s_out))
        out.append(Stretch(robot_id, s_in, s_out, (float(middle[0]), float(middle[1])),
                           (float(direction[0]), float(direction[1])), s_in / cruise_speed))
    return out


def _band_width(free: np.ndarray, across: np.ndarray) -> float:
    """Width (m) of the run of free samples around the route (the middle sample)."""
    mid = len(free) // 2
    if not free[mid]:
        nearest = np.flatnonzero(free)
        if len(nearest) == 0:
            return 0.0
        mid = int(nearest[np.argmin(np.abs(nearest - mid))])
    lo = hi = mid
    while lo > 0 and free[lo - 1]:
        lo -= 1
    while hi < len(free) - 1 and free[hi + 1]:
        hi += 1
    return float(across[hi] - across[lo])


def find_passages(stretches: list[Stretch], join_m: float, headway_s: float) -> list[Passage]:
    """Group stretches of different robots into passages and give their users waves.
    Deterministic: every agent computes the same list from the same routes."""
    groups: list[list[Stretch]] = []
    for st in sorted(stretches, key=lambda x: (x.robot_id, x.s_in)):
        near = [g for g in groups if any(math.dist(st.middle, o.middle) <= join_m for o in g)]
        merged = [st] + [x for g in near for x in g]
        groups = [g for g in groups if g not in near] + [merged]
    passages = []
    for g in groups:
        first: dict[str, Stretch] = {}
        for st in sorted(g, key=lambda x: x.s_in):
            first.setdefault(st.robot_id, st)  # a robot's first stretch in this passage
        if len(first) < 2:
            continue
        passage = Passage(stretches=first)
        _assign_waves(passage, headway_s)
        passages.append(passage)
    return passages


def _assign_waves(passage: Passage, headway_s: float) -> None:
    remaining = sorted(passage.stretches.values(), key=lambda x: (x.arrival_s, x.robot_id))
    wave = 0
    while remaining:
        lead = remaining[0]
        same = [x for x in remaining if _same_way(x, lead)]
        other = [x for x in remaining if not _same_way(x, lead)]
        due = other[0].arrival_s + headway_s if other else math.inf
        members = [x for x in same if x.arrival_s <= due] or [lead]
        for x in members:
            passage.wave[x.robot_id] = wave
        passage.order += [x.robot_id for x in members]
        remaining = [x for x in remaining if x.robot_id not in passage.wave]
        wave += 1


def _same_way(a: Stretch, b: Stretch) -> bool:
    return a.direction[0] * b.direction[0] + a.direction[1] * b.direction[1] > 0.0


class PassageGate:
    """Robot ``robot_id``'s side of the passage plan: where its reference must hold."""

    def __init__(self, robot_id: str, routes: dict[str, Polyline], passages: list[Passage],
                 hold_m: float, exit_m: float, unheard_s: float, side_m: float = 0.0,
                 follow_m: float = 0.0) -> None:
        self.robot_id = robot_id
        self.routes = routes
        self.mine = [p for p in passages if robot_id in p.stretches]
        self.hold_m, self.exit_m = hold_m, exit_m
        self.unheard_s = unheard_s
        self.side_m = side_m
        self.follow_m = follow_m
        self.progress: dict[str, float] = {}
        self.opened: set[int] = set()
        self.t_first: float | None = None

    def watched(self) -> frozenset[str]:
        """The robots whose progress this gate waits on (before this one in a passage)."""
        return frozenset(j for passage in self.mine for j in self._before_me(passage))

    def hold_s(self, positions: dict[str, np.ndarray], t: float) -> float:
        """Arc length (m) of this robot's route its reference may not pass at time ``t`` s
        (inf: none), from the other robots' ``positions`` (world m) heard this tick."""
        if len(self.opened) == len(self.mine):
            return math.inf  # every passage open for good: nothing to track
        if self.t_first is None:
            self.t_first = t
        for j, p in positions.items():
            if j in self.routes and np.all(np.isfinite(p)):
                self.progress[j] = max(self.progress.get(j, 0.0), self.routes[j].progress(np.asarray(p)[:2]))
        waited = t - self.t_first
        hold = math.inf
        for k, passage in enumerate(self.mine):
            if k in self.opened:
                continue
            me = passage.stretches[self.robot_id]
            before = self._before_me(passage)
            if all(self._clear(passage, me, j) for j in before):
                self.opened.add(k)  # once open it stays open
                continue
            if waited >= self.unheard_s and all(self._clear(passage, me, j) or j not in self.progress for j in before):
                continue  # the rest were never heard: not waited for longer (not latched)
            hold = min(hold, max(0.0, me.s_in - self.hold_m))
        return hold

    def waiting_offset(self, s: float, hold_s: float) -> np.ndarray:
        """Sideways shift (2,) world m of the reference at arc length ``s`` (m) while it
        holds at ``hold_s``: ``side_m`` to the right of the route, reached over the last
        ``side_m`` before the hold point, so the robots coming out of the passage (who keep
        right too) find their lane free."""
        if not math.isfinite(hold_s) or self.side_m <= 0:
            return np.zeros(2)
        _, d = self.routes[self.robot_id].at(hold_s)
        ramp = min(max(1.0 - (hold_s - s) / self.side_m, 0.0), 1.0)
        return self.side_m * ramp * np.array([d[1], -d[0]])

    def _before_me(self, passage: Passage) -> list[str]:
        return passage.order[: passage.order.index(self.robot_id)]

    def _clear(self, passage: Passage, me: Stretch, robot_id: str) -> bool:
        """Robot ``robot_id`` (before this one in the order) no longer in the way: one
        coming the other way has left the passage, one going the same way is inside it
        (single file: two robots converging on its mouth jam there)."""
        progress = self.progress.get(robot_id)
        if progress is None:
            return False
        st = passage.stretches[robot_id]
        if _same_way(st, me):
            return progress >= st.s_in + self.follow_m
        return progress >= st.s_out + self.exit_m


def passage_gate(scenario, robot_id: str, routes: dict[str, tuple[tuple[float, float], ...]], config) -> PassageGate | None:
    """The gate of ``robot_id`` for the passages of the planned ``routes`` (agent.routes.
    map_routes) in ``scenario``, with ``config``'s passage settings; None without one."""
    from agent.safety import clearances

    clearance = clearances(config)[1]
    lines = {rid: Polyline(np.array([scenario.robot(rid).start[:2], *wps])) for rid, wps in routes.items()}
    stretches = [st for rid, line in lines.items()
                 for st in narrow_stretches(rid, line, scenario.world, clearance, config.passage_min_band_m,
                                            config.cruise_speed)]
    passages = find_passages(stretches, config.passage_join_m, config.passage_headway_s)
    if not any(robot_id in p.stretches for p in passages):
        return None
    return PassageGate(robot_id, lines, passages, config.passage_hold_m, config.passage_exit_m,
                       config.passage_unheard_s, config.passage_side_m, config.passage_follow_m)

"""The console dashboard (``swarm dash``): one live row per robot and a fleet line.

Data collection (:class:`FleetStreams`, on a swarmlink session) and rendering
(:func:`render`, a pure function of a :class:`DashSnapshot` and a width) are separate, so
the picture can be tested without a network and the network without a terminal.

Where each column comes from:

- link state: liveliness tokens (roles ``robot`` and ``agent``) and per-key deadlines on
  the receiver's clock. *online*: alive and its streams fresh; *stale*: alive (or never
  announced) but a stream missed its deadline; *offline*: its tokens are gone (at once,
  even if its last samples are still young) or nothing arrived for ``offline_after_s``.
- mode, position, heading, speed: ``robots/<id>/state`` (the driver), else the agent's
  ``agents/<id>/state`` (world frame, m, rad shown in degrees, m/s).
- formation error, h, filter activity, deadlock, MPC solve time, rejected counts: the
  agent's ``agents/<id>/status``.
- nearest robot: the latest positions of the other robots that are not offline (m).
- nearest obstacle: the static obstacles of ``--scenario`` when given (centre to surface,
  m); otherwise the shortest beam of the robot's scan (which also sees robots and walls).
  ``world/status`` only has the fleet-wide minimum, which the fleet line shows.
- fleet line: ``world/status`` (collisions, falls, min separation and clearance so far,
  the drivers' protective stops, sim time, real-time factor) and the mean formation error
  of the online robots.
- restarts: how often the launcher restarted the robot's crashed agent, ``N X`` once it
  gave up on it (only on a dashboard of ``swarm launch``/``swarm demo``, which supervise).
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Iterable, Iterator, Mapping

from rich import box
from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.table import Table
from rich.text import Text

from swarmlink import LinkConfig, Received, Session

if TYPE_CHECKING:
    from deploy.processes import ChildRestarts
    from scenarios.model import Scenario
from swarmlink.messages import ERROR_NONE, AgentState, AgentStatus, RobotState, Scan, WorldStatus

log = logging.getLogger(__name__)

ONLINE, STALE, OFFLINE = "online", "stale", "offline"
MIN_REFRESH_HZ = 4.0


@dataclass(frozen=True)
class DashOptions:
    """How the dashboard runs.

    refresh_hz: screen refreshes per second (≥ 4). duration_s: exit after this long (None:
    until Ctrl-C). once: print a single frame after listening ``settle_s`` and exit (for
    scripts). screen: use the terminal's alternate screen. width: force the console width
    (columns; None: the terminal's). scenario: a scenario spec (file, family or shipped
    name) whose static obstacles give each robot's obstacle distance.
    robot_deadline_s / agent_deadline_s / world_deadline_s: a stream with no sample for
    longer is stale (robot state is 50 Hz, agent and world streams 10 Hz).
    offline_after_s: an unannounced robot with nothing for this long is offline.
    forget_after_s: an offline robot's row is dropped after this long.
    rate_window_s: window of the message-rate estimate.
    """

    refresh_hz: float = 5.0
    duration_s: float | None = None
    once: bool = False
    settle_s: float = 1.5
    screen: bool = False
    width: int | None = None
    scenario: str | None = None
    robot_deadline_s: float = 0.5
    agent_deadline_s: float = 1.0
    world_deadline_s: float = 1.0
    offline_after_s: float = 5.0
    forget_after_s: float = 60.0
    rate_window_s: float = 2.0

    def __post_init__(self) -> None:
        if not self.refresh_hz >= MIN_REFRESH_HZ:
            raise ValueError(f"refresh_hz must be at least {MIN_REFRESH_HZ:g} (got {self.refresh_hz})")
        if self.duration_s is not None and self.duration_s < 0:
            raise ValueError("duration_s must be non-negative")
        if self.width is not None and self.width < 20:
            raise ValueError("width must be at least 20 columns")


# ----------------------------------------------------------------- snapshot (what is shown)
@dataclass(frozen=True)
class RobotRow:
    """One robot as the dashboard sees it; None where no data arrived. Frames: world, m,
    rad, m/s; times s; ``*_hz`` messages per second measured here. ``age_s``: since its
    newest sample arrived (local clock). ``latency_s``: arrival wall time minus the
    sender's stamp of its newest driver (else agent) sample; across hosts it includes the
    offset between their clocks, so it is shown, never used for staleness."""

    robot_id: str
    link: str
    mode: str | None = None
    error: int | None = None
    position: tuple[float, float] | None = None
    heading: float | None = None
    speed: float | None = None
    formation_error_m: float | None = None
    nearest_robot_m: float | None = None
    nearest_obstacle_m: float | None = None
    h: float | None = None
    filter: str | None = None
    filter_active: bool | None = None
    deadlock: bool | None = None
    deadlocks_detected: int | None = None
    deadlocks_resolved: int | None = None
    mpc_solve_ms: float | None = None
    at_goal: bool | None = None
    age_s: float | None = None
    latency_s: float | None = None
    state_rate_hz: float | None = None
    agent_rate_hz: float | None = None
    rejected: int | None = None
    restarts: int | None = None
    given_up: bool = False


@dataclass(frozen=True)
class FleetRow:
    """The fleet line. ``min_separation_m`` / ``min_clearance_m``: the simulator's ground
    truth so far; ``observed_min_separation_m``: the smallest distance between robot
    positions the dashboard itself has seen. ``world_link``: state of ``world/status``.
    ``rejected_here``: samples this dashboard's own subscriptions dropped as invalid."""

    robots_online: int = 0
    robots_known: int = 0
    collisions: int | None = None
    falls: int | None = None
    min_separation_m: float | None = None
    observed_min_separation_m: float | None = None
    min_clearance_m: float | None = None
    protective_stops: int | None = None
    mean_formation_error_m: float | None = None
    sim_time_s: float | None = None
    real_time_factor: float | None = None
    lockstep: bool | None = None
    world_link: str = OFFLINE
    rejected_here: int = 0


@dataclass(frozen=True)
class DashSnapshot:
    fleet_name: str
    robots: tuple[RobotRow, ...] = ()
    fleet: FleetRow = field(default_factory=FleetRow)
    obstacle_source: str = "scan"  # "map" (scenario) or "scan"
    clock: str = ""  # local wall time, HH:MM:SS


# ----------------------------------------------------------------- rendering (pure)
LINK_STYLE = {ONLINE: "bold green", STALE: "bold yellow", OFFLINE: "bold red"}


def _num(value: float | None, fmt: str) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    text = format(value, fmt)
    return text[1:] if text.startswith("-") and float(text) == 0 else text  # no "-0.00"


def _position(row: RobotRow) -> str:
    if row.position is None:
        return "–"
    return f"{row.position[0]:5.1f},{row.position[1]:5.1f}"


def _deadlock(row: RobotRow) -> Text:
    if row.deadlock is None:
        return Text("–")
    count = f"{row.deadlocks_detected or 0}/{row.deadlocks_resolved or 0}"
    return Text(f"JAM {count}", style="bold magenta") if row.deadlock else Text(f"ok {count}")


def _filter(row: RobotRow) -> Text:
    if row.filter_active is None:
        return Text("–")
    return Text("ACT", style="bold yellow") if row.filter_active else Text("·")


def _mode(row: RobotRow) -> Text:
    if row.mode is None:
        return Text("–")
    if row.error not in (None, ERROR_NONE):
        return Text(f"{row.mode}!{row.error}", style="bold red")
    return Text(row.mode + ("*" if row.at_goal else ""))


def _h(row: RobotRow) -> Text:
    text = _num(row.h, ".2f")
    return Text(text, style="bold red") if row.h is not None and row.h < 0 else Text(text)


def _restarts(row: RobotRow) -> Text:
    if row.restarts is None:
        return Text("–")
    if row.given_up:
        return Text(f"{row.restarts} X", style="bold red")
    return Text(str(row.restarts), style="bold yellow" if row.restarts else "")


def _rate(row: RobotRow) -> str:
    if row.state_rate_hz is None and row.agent_rate_hz is None:
        return "–"
    return f"{_num(row.state_rate_hz, '.0f')}/{_num(row.agent_rate_hz, '.0f')}"


@dataclass(frozen=True)
class Column:
    """A table column: ``priority`` 0 is never dropped; higher numbers go first when the
    terminal is narrow. ``width`` in character cells."""

    header: str
    priority: int
    width: int
    cell: Callable[[RobotRow], str | Text]
    justify: str = "right"


COLUMNS: tuple[Column, ...] = (
    Column("robot", 0, 5, lambda r: Text(r.robot_id, style="bold"), "left"),
    Column("link", 0, 7, lambda r: Text(r.link, style=LINK_STYLE.get(r.link, "")), "left"),
    Column("mode", 4, 6, _mode, "left"),
    Column("x,y m", 1, 11, _position),
    Column("hdg°", 5, 4, lambda r: _num(None if r.heading is None else math.degrees(r.heading), ".0f")),
    Column("v m/s", 3, 5, lambda r: _num(r.speed, ".2f")),
    Column("form m", 2, 6, lambda r: _num(r.formation_error_m, ".2f")),
    Column("near m", 1, 6, lambda r: _num(r.nearest_robot_m, ".2f")),
    Column("obst m", 6, 6, lambda r: _num(r.nearest_obstacle_m, ".2f")),
    Column("h", 1, 6, _h),
    Column("filt", 2, 4, _filter, "center"),
    Column("deadlk", 3, 8, _deadlock, "left"),
    Column("mpc ms", 5, 6, lambda r: _num(r.mpc_solve_ms, ".1f")),
    Column("age ms", 4, 6, lambda r: _num(None if r.age_s is None else 1000 * r.age_s, ".0f")),
    Column("Hz s/a", 7, 6, _rate),
    Column("lat ms", 8, 6, lambda r: _num(None if r.latency_s is None else 1000 * r.latency_s, ".1f")),
    Column("rej", 6, 4, lambda r: "–" if r.rejected is None else str(r.rejected)),
    Column("rst", 3, 4, _restarts),
)
CELL_PADDING = 0  # spaces each side of a cell: the one-cell column divider is enough


def table_width(columns: list[Column]) -> int:
    """Cells a table of these columns takes: widths, inner padding, one-cell dividers."""
    n = len(columns)
    return sum(c.width for c in columns) + 2 * CELL_PADDING * max(n - 1, 0) + max(n - 1, 0)


def select_columns(width: int, columns: Iterable[Column] = COLUMNS) -> list[Column]:
    """The columns that fit ``width`` cells, dropping the least important first; in order."""
    columns = list(columns)
    kept = list(columns)
    for victim in sorted(columns, key=lambda c: -c.priority):
        if table_width(kept) <= width or victim.priority == 0:
            break
        kept.remove(victim)
    return kept


def _fleet_items(s: DashSnapshot) -> list[Text]:
    f = s.fleet
    sep = f.min_separation_m if f.min_separation_m is not None else f.observed_min_separation_m
    sep_note = "" if f.min_separation_m is not None or sep is None else " (seen)"
    online_style = "bold green" if f.robots_online == f.robots_known and f.robots_known else "bold yellow"
    items = [
        Text.assemble(("fleet ", "dim"), (s.fleet_name, "bold cyan")),
        Text.assemble(("online ", "dim"), (f"{f.robots_online}/{f.robots_known}", online_style)),
        Text.assemble(("collisions ", "dim"), (_count(f.collisions), "bold red" if f.collisions else "")),
        Text.assemble(("falls ", "dim"), (_count(f.falls), "bold red" if f.falls else "")),
        Text.assemble(("min sep ", "dim"), (f"{_num(sep, '.2f')} m{sep_note}", "")),
        Text.assemble(("clearance ", "dim"), (f"{_num(f.min_clearance_m, '.2f')} m", "")),
        Text.assemble(("prot stops ", "dim"), (_count(f.protective_stops), "bold yellow" if f.protective_stops else "")),
        Text.assemble(("form err ", "dim"), (f"{_num(f.mean_formation_error_m, '.3f')} m", "")),
        Text.assemble(("sim ", "dim"), (f"{_num(f.sim_time_s, '.1f')} s", "")),
        Text.assemble(("RTF ", "dim"), (_num(f.real_time_factor, ".2f") + (" lockstep" if f.lockstep else ""), "")),
    ]
    if f.world_link != ONLINE:
        items.append(Text(f"world {f.world_link}", style=LINK_STYLE.get(f.world_link, "")))
    if f.rejected_here:
        items.append(Text.assemble(("rejected here ", "dim"), (str(f.rejected_here), "bold red")))
    return items


def _count(value: int | None) -> str:
    return "–" if value is None else str(value)


def _pack(items: list[Text], width: int, separator: str = " │ ") -> list[Text]:
    """Lay items out on as few lines as fit ``width``, never splitting an item."""
    lines: list[Text] = []
    line = Text()
    for item in items:
        if line.cell_len and line.cell_len + len(separator) + item.cell_len > width:
            lines.append(line)
            line = Text()
        if line.cell_len:
            line.append(separator, style="dim")
        line.append_text(item)
    if line.cell_len:
        lines.append(line)
    for text in lines:
        text.truncate(width, overflow="ellipsis")
    return lines


def render(snapshot: DashSnapshot, width: int) -> RenderableType:
    """The dashboard picture for a terminal ``width`` cells wide (pure: no I/O, no clock)."""
    columns = select_columns(width)
    table = Table(
        box=box.SIMPLE_HEAD, padding=(0, CELL_PADDING), show_edge=False, pad_edge=False,
        header_style="bold", expand=False, collapse_padding=False,
    )
    for column in columns:
        table.add_column(column.header, justify=column.justify, min_width=column.width, max_width=column.width,
                         no_wrap=True, overflow="ellipsis")
    for row in snapshot.robots:
        style = "dim" if row.link == OFFLINE else ""
        table.add_row(*(column.cell(row) for column in columns), style=style)
    parts: list[RenderableType] = [*_pack(_fleet_items(snapshot), width)]
    if snapshot.robots:
        parts.append(table)
    else:
        parts.append(Text("waiting for robots… (no liveliness tokens or messages yet)", style="yellow"))
    dropped = [c.header for c in COLUMNS if c not in columns]
    legend = f"{snapshot.clock}  obst: {'scenario map' if snapshot.obstacle_source == 'map' else 'scan min'}"
    if dropped:
        legend += f"  hidden: {', '.join(dropped)}"
    parts.append(Text(legend, style="dim", overflow="ellipsis", no_wrap=True))
    return Group(*parts)


# ----------------------------------------------------------------- data collection
class _Rates:
    """Arrival times per key (local monotonic clock) for message-rate estimates."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._times: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def note(self, received: Received) -> None:
        with self._lock:
            times = self._times.setdefault(received.key, deque(maxlen=512))
            times.append(received.received_at)

    def rate(self, key: str, now: float) -> float | None:
        """Messages per second on ``key`` over the last window (None: nothing yet)."""
        with self._lock:
            times = self._times.get(key)
            if not times:
                return None
            recent = [t for t in times if now - t <= self.window_s]
            heard_for = now - times[0]
        if heard_for >= self.window_s:  # a full window: count over it
            return len(recent) / self.window_s
        if len(recent) < 2:
            return 0.0
        span = recent[-1] - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0


class FleetStreams:
    """A fleet's streams on an open session, from which it builds :class:`DashSnapshot` s.

    Subscribes to robot state and scan, agent state and status, world status (with the
    deadlines of ``options``) and to liveliness. Thread-safe: Zenoh threads feed it and
    :meth:`snapshot` may run on any thread. A context manager (closing undeclares).
    ``restarts``: each robot's agent restarts, from the launcher that supervises them.
    """

    def __init__(
        self,
        session: Session,
        options: DashOptions,
        obstacles: Callable[[tuple[float, float]], float] | None = None,
        restarts: Callable[[], Mapping[str, "ChildRestarts"]] | None = None,
    ) -> None:
        self.session = session
        self.options = options
        self._obstacles = obstacles
        self._restarts = restarts
        keys = session.keys
        self._rates = _Rates(options.rate_window_s)
        note = self._rates.note
        self.robot_state = session.subscribe(keys.all_robots("state"), RobotState, note, history=True,
                                             deadline_s=options.robot_deadline_s)
        self.scan = session.subscribe(keys.all_robots("scan"), Scan, history=True, deadline_s=options.agent_deadline_s)
        self.agent_state = session.subscribe(keys.all_agents("state"), AgentState, note, history=True,
                                             deadline_s=options.agent_deadline_s)
        self.agent_status = session.subscribe(keys.all_agents("status"), AgentStatus, note, history=True,
                                              deadline_s=options.agent_deadline_s)
        self.world = session.subscribe(keys.world("status"), WorldStatus, history=True,
                                       deadline_s=options.world_deadline_s)
        self._lock = threading.Lock()
        self._ever_alive: set[str] = set()
        self._offline_since: dict[str, float] = {}
        self._observed_min_sep = math.inf
        self.members = session.membership(on_join=self._on_join)

    def __enter__(self) -> "FleetStreams":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for entity in (self.members, self.world, self.agent_status, self.agent_state, self.scan, self.robot_state):
            entity.close()

    def _on_join(self, role: str, member_id: str) -> None:
        if role in ("robot", "agent"):
            with self._lock:
                self._ever_alive.add(member_id)

    # -- snapshot
    def snapshot(self, now: float | None = None) -> DashSnapshot:
        """Everything the dashboard shows, as of ``now`` (local monotonic clock, s)."""
        now = time.monotonic() if now is None else now
        keys = self.session.keys
        alive = {role: self.members.members(role) for role in ("robot", "agent")}
        latest = {
            name: {keys.parse_id(k): r for k, r in sub.all_latest().items()}
            for name, sub in (("robot", self.robot_state), ("scan", self.scan), ("agent", self.agent_state),
                              ("status", self.agent_status))
        }
        ids = set().union(*alive.values(), *(set(v) for v in latest.values()))
        ids.discard(None)
        restarts = self._restarts() if self._restarts is not None else {}
        rows = [self._row(rid, alive, latest, now, restarts.get(rid)) for rid in sorted(ids, key=_natural)]
        rows = self._forget(rows, now)
        rows = self._with_nearest(rows)
        return DashSnapshot(
            fleet_name=keys.fleet,
            robots=tuple(rows),
            fleet=self._fleet(rows, now),
            obstacle_source="map" if self._obstacles is not None else "scan",
            clock=time.strftime("%H:%M:%S"),
        )

    def _link(self, robot_id: str, alive: dict[str, set[str]], streams: list[tuple[str, bool, Received | None]],
              now: float) -> str:
        """online / stale / offline from liveliness and deadlines. ``streams``: (role that
        publishes it, stale, latest sample) for the robot's keys."""
        with self._lock:
            announced = robot_id in self._ever_alive
        roles = {role for role, members in alive.items() if robot_id in members}
        if roles:
            # a stream is expected from every role that is alive, and from any that has spoken
            expected = [stale for role, stale, received in streams if role in roles or received is not None]
            return STALE if any(expected) else ONLINE
        if announced:  # its tokens are gone: it left (or died), whatever its last samples say
            return OFFLINE
        ages = [received.age(now) for _, _, received in streams if received is not None]
        if not ages or min(ages) > self.options.offline_after_s:
            return OFFLINE
        return ONLINE if any(not stale for _, stale, received in streams if received is not None) else STALE

    def _row(self, robot_id: str, alive: dict[str, set[str]], latest: dict, now: float,
             restarts: "ChildRestarts | None") -> RobotRow:
        keys = self.session.keys
        rstate: Received | None = latest["robot"].get(robot_id)
        astate: Received | None = latest["agent"].get(robot_id)
        status: Received | None = latest["status"].get(robot_id)
        scan: Received | None = latest["scan"].get(robot_id)
        streams = [
            ("robot", self.robot_state.is_stale(keys.robot(robot_id, "state"), now), rstate),
            ("agent", self.agent_state.is_stale(keys.agent(robot_id, "state"), now), astate),
            ("agent", self.agent_status.is_stale(keys.agent(robot_id, "status"), now), status),
        ]
        link = self._link(robot_id, alive, streams, now)
        values: dict = {}
        if rstate is not None:
            m: RobotState = rstate.message
            values.update(mode=m.mode, error=m.error, position=m.position[:2], heading=m.rpy[2],
                          speed=math.hypot(m.body_velocity[0], m.body_velocity[1]))
        elif astate is not None:
            a: AgentState = astate.message
            values.update(position=a.state[:2], heading=a.state[2], speed=abs(a.state[3]))
        if status is not None:
            st: AgentStatus = status.message
            values.update(
                formation_error_m=st.formation_error_m, h=st.h, filter=st.filter, filter_active=st.filter_active,
                deadlock=st.deadlock, deadlocks_detected=st.deadlocks_detected,
                deadlocks_resolved=st.deadlocks_resolved, mpc_solve_ms=st.mpc_solve_ms, at_goal=st.at_goal,
                rejected=sum(st.rejected.values()) if st.rejected else 0,
            )
        position = values.get("position")
        if self._obstacles is not None and position is not None:
            values["nearest_obstacle_m"] = self._obstacles(position)
        elif scan is not None and scan.message.ranges:
            values["nearest_obstacle_m"] = min(scan.message.ranges)
        if restarts is not None:
            values.update(restarts=restarts.restarts, given_up=restarts.given_up)
        ages = [r.age(now) for r in (rstate, astate, status) if r is not None]
        newest = rstate if rstate is not None else status
        latency = None
        if newest is not None:
            wall_now = time.time() - (time.monotonic() - now)
            latency = wall_now - newest.age(now) - newest.header.stamp
        return RobotRow(
            robot_id=robot_id, link=link, age_s=min(ages) if ages else None, latency_s=latency,
            state_rate_hz=self._rates.rate(keys.robot(robot_id, "state"), now),
            agent_rate_hz=self._rates.rate(keys.agent(robot_id, "status"), now),
            **values,
        )

    def _forget(self, rows: list[RobotRow], now: float) -> list[RobotRow]:
        kept = []
        with self._lock:
            for row in rows:
                if row.link != OFFLINE:
                    self._offline_since.pop(row.robot_id, None)
                    kept.append(row)
                    continue
                since = self._offline_since.setdefault(row.robot_id, now)
                if now - since <= self.options.forget_after_s:
                    kept.append(row)
        return kept

    def _with_nearest(self, rows: list[RobotRow]) -> list[RobotRow]:
        placed = [(r.robot_id, r.position) for r in rows if r.position is not None and r.link != OFFLINE]
        out = []
        for row in rows:
            nearest = None
            if row.position is not None and row.link != OFFLINE:
                others = [math.dist(row.position, p) for rid, p in placed if rid != row.robot_id]
                nearest = min(others) if others else None
            if nearest is not None:
                with self._lock:
                    self._observed_min_sep = min(self._observed_min_sep, nearest)
            out.append(replace(row, nearest_robot_m=nearest))
        return out

    def _fleet(self, rows: list[RobotRow], now: float) -> FleetRow:
        online = [r for r in rows if r.link == ONLINE]
        errors = [r.formation_error_m for r in online if r.formation_error_m is not None]
        world = self.world.latest()
        with self._lock:
            observed = self._observed_min_sep if math.isfinite(self._observed_min_sep) else None
        values: dict = {}
        if world is not None:
            w: WorldStatus = world.message
            values.update(
                collisions=w.collisions, falls=w.falls, min_separation_m=w.min_separation_m,
                min_clearance_m=w.min_clearance_m, protective_stops=w.protective_stops, sim_time_s=w.sim_time_s,
                real_time_factor=w.real_time_factor, lockstep=w.lockstep,
                world_link=STALE if self.world.is_stale(world.key, now) else ONLINE,
            )
        return FleetRow(
            robots_online=len(online), robots_known=len(rows), observed_min_separation_m=observed,
            mean_formation_error_m=sum(errors) / len(errors) if errors else None,
            rejected_here=sum(self.session.rejected().values()), **values,
        )


def _natural(robot_id: str) -> tuple:
    """Sort r2 before r10."""
    head = robot_id.rstrip("0123456789")
    tail = robot_id[len(head):]
    return (head, int(tail) if tail else -1, robot_id)


def obstacle_distance(scenario: "str | Scenario") -> Callable[[tuple[float, float]], float]:
    """Centre-to-surface distance (m) from a world point to the static obstacles of
    ``scenario`` (a Scenario, or a spec: file, family or shipped name)."""
    from scenarios.registry import load_scenario
    from scenarios.geometry import point_clearance

    world = (load_scenario(scenario) if isinstance(scenario, str) else scenario).world
    return lambda point: point_clearance(point, world)[0]


# ----------------------------------------------------------------- entry point
def main(link_config: LinkConfig, options: DashOptions = DashOptions()) -> int:
    """``swarm dash``: attach to the fleet of ``link_config`` and show it until Ctrl-C,
    ``options.duration_s``, or (``options.once``) after one frame. Returns 0."""
    obstacles = obstacle_distance(options.scenario) if options.scenario else None
    console = make_console(options.width)
    with Session(link_config, name="dash") as session, FleetStreams(session, options, obstacles) as watch:
        session.announce("dash", f"dash-{os.getpid()}")
        try:
            if options.once:
                time.sleep(options.settle_s)
                console.print(render(watch.snapshot(), console.width))
                return 0
            _live(console, watch, options)
        except KeyboardInterrupt:  # Ctrl-C is how one leaves a dashboard
            pass
    return 0


def run_attached(
    session: Session,
    until: Callable[[], bool] | None = None,
    options: DashOptions = DashOptions(),
    scenario: "Scenario | None" = None,
) -> None:
    """The live dashboard on a session that is already open, until ``until()`` is true or
    ``options.duration_s`` has passed; see :func:`attached`. Ctrl-C propagates to the caller."""
    with attached(session, options, scenario):
        _wait(options.duration_s, until)


@contextmanager
def attached(
    session: Session,
    options: DashOptions = DashOptions(),
    scenario: "Scenario | None" = None,
    restarts: Callable[[], Mapping[str, "ChildRestarts"]] | None = None,
) -> Iterator[None]:
    """The live dashboard on a session that is already open (``swarm demo``/``launch``),
    refreshing on its own thread while inside. ``scenario`` (else ``options.scenario``)
    gives the obstacle distances; ``restarts`` each robot's agent restarts."""
    source = scenario if scenario is not None else options.scenario
    obstacles = obstacle_distance(source) if source else None
    with FleetStreams(session, options, obstacles, restarts) as watch:
        with _live_view(make_console(options.width), watch, options):
            yield


def make_console(width: int | None) -> Console:
    """A console ``width`` cells wide, or following the terminal's size as it is resized.

    rich fixes the width from COLUMNS/LINES when they are set; on a terminal those can be
    stale (tmux and some shells export the size at start), so there the terminal itself
    is asked on every frame. Piped output keeps honouring COLUMNS."""
    if width is not None:
        return Console(width=width)
    if sys.stdout.isatty():
        environ = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
        return Console(_environ=environ)
    return Console()


def _live_view(console: Console, watch: FleetStreams, options: DashOptions) -> Live:
    """A rich Live that renders ``watch`` on its own refresh thread while entered."""
    def frame() -> RenderableType:
        try:
            return render(watch.snapshot(), console.width)
        except Exception as exc:  # a bad frame must not kill the refresh thread
            log.exception("dashboard frame failed")
            return Text(f"dashboard error: {exc}", style="bold red")

    return Live(console=console, screen=options.screen, refresh_per_second=options.refresh_hz,
                get_renderable=frame, auto_refresh=True, transient=False)


def _live(console: Console, watch: FleetStreams, options: DashOptions) -> None:
    """The dashboard until ``options.duration_s`` has passed (None: until Ctrl-C)."""
    with _live_view(console, watch, options):
        _wait(options.duration_s)


def _wait(duration_s: float | None, until: Callable[[], bool] | None = None) -> None:
    """Until ``duration_s`` wall seconds have passed (None: no limit) or ``until()`` is true."""
    end = None if duration_s is None else time.monotonic() + duration_s
    while (end is None or time.monotonic() < end) and not (until is not None and until()):
        time.sleep(0.1 if end is None else max(0.0, min(0.1, end - time.monotonic())))

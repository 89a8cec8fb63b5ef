"""The robot interface, as every robot driver presents it (simulated or hardware).

``RobotDriver`` holds the plumbing: it subscribes ``robots/<id>/cmd``, rejects and counts
invalid commands, clamps to the robot's limits, runs the command watchdog, announces the
robot's liveliness and publishes ``robots/<id>/state`` and ``robots/<id>/scan``.

One commander at a time: the robot follows one command stream (publisher name and
incarnation from the envelope). While that stream is fresh (within the watchdog), commands
from any other stream are rejected and counted as ``foreign_source``: a second peer
flooding ``robots/<id>/cmd`` cannot take over a robot whose agent is commanding it. When the
stream falls silent past the watchdog (its agent died) the robot stands, and the next
stream to speak takes over (the restarted agent). The envelope is not authenticated; the
real guard against a hostile peer is the access-control configuration
(``swarmlink.security``), which stops its commands before they reach the driver. A driver
for real hardware subclasses it and implements three methods: ``read_state``,
``read_scan`` and ``send_velocity``. See docs/hardware-driver.md.

With ``DriverConfig.protective_stop`` enabled, every command passes the robot's own
protective stop before it reaches the robot (``simhost.protective_stop``): from the newest
scan ``publish_scan`` read and the speed ``publish_state`` read, it zeroes the motion
(translation, turn) that would run into something close, on the driver's clock, whatever
the agent or the network do.
"""

from __future__ import annotations

import logging
import math
import threading
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Callable

from simhost.protective_stop import Footprint, ProtectiveStop, ProtectiveStopMonitor
from swarmlink import STATE, Received, Session
from swarmlink.messages import ROBOT_MODES, Command, RobotState, Scan

log = logging.getLogger(__name__)

Clock = Callable[[], float]
_CLOCK_EPS_S = 1e-9  # float round-off of a clock summed from ticks


@dataclass(frozen=True)
class CommandLimits:
    """Body-frame command limits: |vx| m/s (forward ≤ vx_max, backward ≤ vx_min), |vy| m/s, |wz| rad/s."""

    vx_max: float = 1.0
    vx_min: float = -0.5
    vy_max: float = 0.3
    wz_max: float = 1.5


@dataclass(frozen=True)
class DriverConfig:
    """watchdog_s: with no fresh command for this long the robot stops walking and stands.
    protective_stop: the driver's own scan-based stop (off by default)."""

    watchdog_s: float = 0.5
    limits: CommandLimits = CommandLimits()
    protective_stop: ProtectiveStop = field(default_factory=ProtectiveStop)


@dataclass(frozen=True)
class AppliedCommand:
    mode: str
    vx: float
    vy: float
    wz: float
    tick: int
    received_at: float  # driver clock, s
    source: tuple[str, int] = ("", 0)  # (publisher name, incarnation) of the command stream


def clamp_velocity(vx: float, vy: float, wz: float, limits: CommandLimits) -> tuple[float, float, float, bool]:
    """(vx, vy, wz, was_clamped) within ``limits``; the inputs must be finite."""
    cvx = min(max(vx, limits.vx_min), limits.vx_max)
    cvy = min(max(vy, -limits.vy_max), limits.vy_max)
    cwz = min(max(wz, -limits.wz_max), limits.wz_max)
    return cvx, cvy, cwz, (cvx, cvy, cwz) != (vx, vy, wz)


def clamp_command(cmd: Command, limits: CommandLimits) -> tuple[float, float, float, bool]:
    """(vx, vy, wz, was_clamped) within ``limits``. Inputs are finite (the codec checks)."""
    return clamp_velocity(cmd.vx, cmd.vy, cmd.wz, limits)


class RobotDriver(ABC):
    """Base class of every robot driver. ``clock`` gives the driver's time in s (sim time
    for the simulator, a monotonic clock on hardware): the watchdog and the protective stop
    run on it. ``footprint``: the robot's plan-view extent, needed by the protective stop."""

    def __init__(self, session: Session, robot_id: str, clock: Clock, config: DriverConfig = DriverConfig(),
                 footprint: Footprint | None = None) -> None:
        self.robot_id = robot_id
        self.config = config
        self._clock = clock
        self._stop = _protective_stop(config.protective_stop, footprint, robot_id)
        self._lock = threading.Lock()
        self._latest: AppliedCommand | None = None
        self._watchdog_tripped = True  # no command yet: stand
        self.rejected: Counter[str] = Counter()
        self.clamped = 0
        self.accepted = 0
        self.commanders = 0  # how many times a new command stream took over
        self.on_command: Callable[[], None] | None = None  # called after each accepted command
        keys = session.keys
        self._state_pub = session.publisher(keys.robot(robot_id, "state"), RobotState, STATE)
        self._scan_pub = session.publisher(keys.robot(robot_id, "scan"), Scan, STATE)
        self._cmd_sub = session.subscribe(keys.robot(robot_id, "cmd"), Command, self._on_command)
        self._token = session.announce("robot", robot_id)

    # ------------------------------------------------ what a hardware driver implements
    @abstractmethod
    def read_state(self) -> RobotState:
        """The robot's current state as the message to publish."""

    @abstractmethod
    def read_scan(self) -> Scan | None:
        """The newest range scan, or None if none is due/available."""

    @abstractmethod
    def send_velocity(self, mode: str, vx: float, vy: float, wz: float) -> None:
        """Hand a validated, clamped body-frame command (m/s, m/s, rad/s) to the robot."""

    # ------------------------------------------------ plumbing
    def _on_command(self, received: Received[Command]) -> None:
        cmd = received.message
        if cmd.robot_id != self.robot_id:
            self.rejected["wrong_robot"] += 1
            return
        if cmd.mode not in ROBOT_MODES or not all(math.isfinite(v) for v in (cmd.vx, cmd.vy, cmd.wz)):
            self.rejected["invalid"] += 1  # the codec already drops these; belt and braces
            return
        vx, vy, wz, clamped = clamp_command(cmd, self.config.limits)
        source = (received.header.source, received.header.incarnation)
        now = self._clock()
        with self._lock:
            current = self._latest
            if current is not None and source != current.source and self._fresh(current, now):
                self.rejected["foreign_source"] += 1
                return
            if current is None or source != current.source:
                self.commanders += 1
                log.info("%s: commanded by %s (incarnation %d)", self.robot_id, *source)
            self.clamped += clamped
            self.accepted += 1
            self._latest = AppliedCommand(cmd.mode, vx, vy, wz, cmd.tick, now, source)
        hook = self.on_command
        if hook is not None:
            hook()

    def _fresh(self, command: AppliedCommand, now: float) -> bool:
        """Younger than the watchdog. A command exactly ``watchdog_s`` old is stale, so in
        lockstep (a clock in whole ticks) the robot stands at 0.5 s, not one tick later."""
        return now - command.received_at < self.config.watchdog_s - _CLOCK_EPS_S

    def latest_command(self) -> AppliedCommand | None:
        with self._lock:
            return self._latest

    def rejected_counts(self) -> dict[str, int]:
        counts = Counter(self._cmd_sub.stats.snapshot())
        counts.update(self.rejected)
        return dict(counts)

    def service(self) -> AppliedCommand | None:
        """Apply the newest command (through the protective stop, when enabled), or stand if
        it is older than the watchdog allows. Call once per driver cycle; returns what was
        applied (None: standing by watchdog)."""
        now = self._clock()
        latest = self.latest_command()
        if latest is None or not self._fresh(latest, now):
            if not self._watchdog_tripped:
                log.warning("%s: no command for %.2f s, standing", self.robot_id, self.config.watchdog_s)
            self._watchdog_tripped = True
            self.send_velocity("stand", 0.0, 0.0, 0.0)
            return None
        if self._watchdog_tripped and latest is not None:
            log.info("%s: commands resumed", self.robot_id)
        self._watchdog_tripped = False
        applied = latest
        if self._stop is not None:
            vx, vy, wz = self._stop.gate(latest.vx, latest.vy, latest.wz, now)
            if (vx, vy, wz) != (latest.vx, latest.vy, latest.wz):
                applied = replace(latest, vx=vx, vy=vy, wz=wz)
        self.send_velocity(applied.mode, applied.vx, applied.vy, applied.wz)
        return applied

    @property
    def watchdog_tripped(self) -> bool:
        return self._watchdog_tripped

    @property
    def protective_stop(self) -> ProtectiveStopMonitor | None:
        """The robot's protective stop (None: disabled)."""
        return self._stop

    @property
    def protective_stops(self) -> int:
        """Protective-stop activations so far (0 when disabled)."""
        return self._stop.activations if self._stop is not None else 0

    def publish_state(self) -> RobotState:
        state = self.read_state()
        if self._stop is not None:
            self._stop.observe_speed(state.body_velocity)
        self._state_pub.publish(state)
        return state

    def publish_scan(self) -> Scan | None:
        scan = self.read_scan()
        if scan is not None:
            if self._stop is not None:
                self._stop.observe_scan(scan, self._clock())
            self._scan_pub.publish(scan)
        return scan


def _protective_stop(config: ProtectiveStop, footprint: Footprint | None,
                     robot_id: str) -> ProtectiveStopMonitor | None:
    if not config.enabled:
        return None
    if footprint is None:
        raise ValueError(f"{robot_id}: the protective stop needs the robot's footprint")
    return ProtectiveStopMonitor(config, footprint, robot_id)

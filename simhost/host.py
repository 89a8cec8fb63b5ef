"""``swarm sim``: the MuJoCo world behind the robot-driver interface, one process.

Real-time mode steps physics at wall-clock pace with catch-up and publishes state at
``state_rate_hz`` and scans at ``scan_rate_hz``. Lockstep mode (evaluation) runs, per
control tick k: publish every robot's state and scan, publish ``Tick(k)``, wait for every
live agent's command for tick k (bounded; late ticks are counted), apply, advance physics
by ``control_dt``. Lockstep is faster than real time and reproducible.

A live agent is one whose liveliness token is present. An agent that died (its token
leaves when its connections close: at once for a killed process on this machine, after
Zenoh's lease across a lost link) is not waited for: the world steps on, its robot stands
by its driver's watchdog as it would in real time, and ``ticks_without_agent`` counts
those ticks per robot. A slow agent that is alive is waited for (up to
``tick_timeout_s``, then the tick is late). SIGTERM ends the run at the next tick, with
its results written.

Ground truth goes out as ``WorldStatus`` on ``world/status`` and, once per contact episode
when it begins, as a ``ContactEvent`` on ``world/events``.

The robots are presented by drivers on the fleet's robot topics (:class:`SimRobotDriver`)
unless ``robots`` builds another presentation: ``ros2bridge.sim`` (``swarm sim --ros2``)
makes them ROS 2 robots. Ground truth is the same either way.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from scenarios.geometry import wrap_angle
from scenarios.model import Scenario
from scenarios.scoring import Scorer
from simhost.driver import DriverConfig, RobotDriver
from simhost.world import World, WorldConfig
from swarmlink import EVENT, LinkConfig, Session
from swarmlink.config import hosted_link, lockstep_link
from swarmlink.messages import ERROR_FALLEN, ERROR_NONE, ContactEvent, RobotState, Scan, Tick, WorldStatus
from swarmlink.lifecycle import stop_on_signals

log = logging.getLogger(__name__)

_ERROR_CODES = {"none": ERROR_NONE, "fallen": ERROR_FALLEN, "not-upright": ERROR_FALLEN}


@dataclass(frozen=True)
class SimConfig:
    """control_dt: lockstep tick (s). tick_timeout_s: wall time to wait for a tick's commands.
    startup_timeout_s: wall time to wait for all agents before the first lockstep tick.
    start_with_fleet: in real time too, hold the clock at 0 (publishing the robots' states
    and scans) until every agent of the scenario is up, for at most startup_timeout_s: a
    launched fleet then starts together instead of in the order its processes came up.
    duration_s: sim time to run (None: the scenario's time limit). stop_when_done: end
    ``settle_s`` after every robot is at its goal."""

    scenario: Scenario
    link: LinkConfig
    lockstep: bool = False
    control_dt: float = 0.1
    state_rate_hz: float = 50.0
    scan_rate_hz: float = 10.0
    status_rate_hz: float = 10.0
    tick_timeout_s: float = 5.0
    startup_timeout_s: float = 180.0
    start_with_fleet: bool = False
    duration_s: float | None = None
    stop_when_done: bool = True
    settle_s: float = 3.0
    results_path: Path | None = None
    world: WorldConfig = field(default_factory=WorldConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)


class VelocityEstimator:
    """Body velocity from displacement over a sliding window, like a real robot's state
    estimator: a trotting trunk sways, so its instantaneous velocity is no feedback signal.

    window_s: averaging window (s). Returns body-frame (vx, vy) m/s and yaw rate rad/s.
    """

    def __init__(self, window_s: float = 0.2) -> None:
        self.window_s = window_s
        self._history: list[tuple[float, float, float, float]] = []  # (t, x, y, yaw)

    def update(self, t: float, x: float, y: float, yaw: float) -> tuple[float, float, float] | None:
        history = self._history
        if history and t <= history[-1][0]:
            history.clear()  # time went backwards: a reset world
        history.append((t, x, y, yaw))
        while len(history) > 2 and t - history[1][0] >= self.window_s:
            history.pop(0)
        t0, x0, y0, yaw0 = history[0]
        span = t - t0
        if span < 1e-6:
            return None
        vx_w, vy_w = (x - x0) / span, (y - y0) / span
        heading = yaw0 + 0.5 * wrap_angle(yaw - yaw0)  # mid-window heading
        c, s = math.cos(heading), math.sin(heading)
        return c * vx_w + s * vy_w, -s * vx_w + c * vy_w, wrap_angle(yaw - yaw0) / span


class SimRobotReader:
    """One simulated robot's state and scan as our messages (world frame, sim time), the
    way its driver publishes them: what both the Zenoh driver and the ROS 2 robot read."""

    def __init__(self, world: World, robot_id: str) -> None:
        self._world = world
        self.robot_id = robot_id
        self._velocity = VelocityEstimator()

    def state(self) -> RobotState:
        s = self._world.robot_state(self.robot_id)
        estimate = self._velocity.update(s.sim_time, s.position[0], s.position[1], s.rpy[2])
        body_velocity, yaw_rate = s.velocity, s.yaw_rate
        if estimate is not None:
            body_velocity = (estimate[0], estimate[1], s.velocity[2])
            yaw_rate = estimate[2]
        return RobotState(
            robot_id=s.robot_id,
            sim_time_s=s.sim_time,
            mode=s.mode,
            error=_ERROR_CODES.get(s.error, ERROR_FALLEN),
            position=s.position,
            quaternion=s.quaternion,
            rpy=s.rpy,
            body_velocity=body_velocity,
            yaw_rate=yaw_rate,
            foot_contacts=s.foot_contacts,
            joint_positions=s.joint_positions,
            joint_velocities=s.joint_velocities,
            battery=float(s.battery.soc) if hasattr(s.battery, "soc") else 1.0,
        )

    def scan(self) -> Scan:
        scan = self._world.scan(self.robot_id)
        increment = float(scan.angles[1] - scan.angles[0]) if len(scan.angles) > 1 else 2 * math.pi
        ranges = tuple(np.clip(scan.ranges, 0.0, scan.range_max).tolist())
        return Scan(self.robot_id, scan.sim_time, float(scan.angles[0]), increment, float(scan.range_max), ranges)


class SimRobotDriver(RobotDriver):
    """One simulated robot behind the driver interface."""

    def __init__(self, session: Session, world: World, robot_id: str, config: DriverConfig) -> None:
        self._world = world
        self._reader = SimRobotReader(world, robot_id)
        super().__init__(session, robot_id, lambda: world.time, config, footprint=world.footprint(robot_id))

    def read_state(self) -> RobotState:
        return self._reader.state()

    def read_scan(self) -> Scan:
        return self._reader.scan()

    def send_velocity(self, mode: str, vx: float, vy: float, wz: float) -> None:
        self._world.set_command(self.robot_id, mode, vx, vy, wz)


# Builds the robots of a world another way than SimRobotDriver: (what to close with the
# host, or None; robot id -> an object with SimRobotDriver's service/publish/count members).
RobotsFactory = Callable[[World], tuple[Any, dict[str, Any]]]


class SimHost:
    """The world, its drivers and the clock loop; a context manager. ``robots``: present
    the robots another way (see :data:`RobotsFactory`; None: :class:`SimRobotDriver`)."""

    def __init__(self, config: SimConfig, stop: threading.Event | None = None,
                 robots: RobotsFactory | None = None) -> None:
        self.config = config
        self.stop = stop or threading.Event()
        self.world = World(config.scenario, config.world)
        link = hosted_link(config.link) if len(config.scenario.robots) > 1 else config.link
        self.session = Session(lockstep_link(link) if config.lockstep else link, "simhost")
        keys = self.session.keys
        self._robots_resource = None
        if robots is not None:
            self._robots_resource, self.drivers = robots(self.world)
        else:
            self.drivers = {rid: SimRobotDriver(self.session, self.world, rid, config.driver)
                            for rid in self.world.robot_ids}
        # Woken by each command instead of polling 64 drivers every 0.2 ms (that took a core).
        self._commands = threading.Condition()
        self._commands_seen = 0
        for driver in self.drivers.values():
            driver.on_command = self._command_arrived
        self.agents = self.session.membership("agent")
        self._tick_pub = self.session.publisher(keys.world("tick"), Tick, EVENT)
        self._status_pub = self.session.publisher(keys.world("status"), WorldStatus)
        self._events_pub = self.session.publisher(keys.world("events"), ContactEvent, EVENT)
        self._contacts_sent = 0
        self._token = self.session.announce("sim", "simhost")
        self.scorer = Scorer(config.scenario)
        self.tick = 0
        self.late_ticks = 0
        self.ticks_without_agent = {rid: 0 for rid in self.drivers}
        self._present: dict[str, bool] = {}  # robot id -> its agent was live at the last tick
        self._wall_start = time.monotonic()
        self._done_at: float | None = None

    def __enter__(self) -> "SimHost":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._robots_resource is not None:
            self._robots_resource.close()
        self.session.close()
        self.world.close()

    # ------------------------------------------------ shared per-tick work
    def _publish_contacts(self) -> None:
        """Each contact episode begun since the last call, once, on ``world/events``."""
        events = self.world.ground_truth.events
        for index in range(self._contacts_sent, len(events)):
            e = events[index]
            self._events_pub.publish(
                ContactEvent(e.time, index, e.a, e.b, e.kind, e.position, e.part, e.geom_a, e.geom_b)
            )
        self._contacts_sent = len(events)

    def _publish_world_status(self) -> None:
        self._publish_contacts()
        gt = self.world.ground_truth_summary()
        wall = max(time.monotonic() - self._wall_start, 1e-9)
        rejected: dict[str, int] = {}
        for driver in self.drivers.values():
            for reason, count in driver.rejected_counts().items():
                rejected[reason] = rejected.get(reason, 0) + count
        self._status_pub.publish(
            WorldStatus(
                sim_time_s=self.world.time,
                tick=self.tick,
                robots=len(self.drivers),
                collisions=gt.collisions,
                falls=gt.falls,
                min_separation_m=gt.min_separation_m if gt.min_separation_m is not None else -1.0,
                min_clearance_m=gt.min_clearance_m if gt.min_clearance_m is not None else -1.0,
                real_time_factor=self.world.time / wall,
                lockstep=self.config.lockstep,
                rejected=rejected or None,
                protective_stops=self.protective_stops,
            )
        )

    def _score(self) -> bool:
        """Update the scorer; True when the run should end."""
        poses = self.world.poses()
        self.scorer.update(self.world.time, {rid: (float(p[0]), float(p[1])) for rid, p in zip(self.world.robot_ids, poses)})
        if self.config.stop_when_done and self.scorer.all_reached:
            if self._done_at is None:
                self._done_at = self.world.time
            return self.world.time - self._done_at >= self.config.settle_s
        self._done_at = None
        return False

    @property
    def duration_s(self) -> float:
        return self.config.duration_s if self.config.duration_s is not None else self.config.scenario.time_limit_s

    # ------------------------------------------------ lockstep
    def wait_for_agents(self, expected: set[str]) -> None:
        """Until every agent in ``expected`` is up, ``stop`` is set, or the startup timeout
        (then TimeoutError)."""
        missing = self.agents.await_all("agent", expected, self.config.startup_timeout_s, on_poll=self.stop.is_set)
        if missing and not self.stop.is_set():
            raise TimeoutError(f"agents never came up: {sorted(missing)}")

    def run_lockstep(self) -> None:
        dt = self.config.control_dt
        expected = set(self.drivers)
        self.wait_for_agents(expected)
        log.info("lockstep: %d agents up, running %.1f s of sim time", len(expected), self.duration_s)
        while not self.stop.is_set() and self.world.time < self.duration_s - 1e-9:
            for driver in self.drivers.values():
                driver.publish_state()
                driver.publish_scan()
            self._tick_pub.publish(Tick(self.tick, self.world.time, dt))
            if not self._await_commands(self.tick):
                self.late_ticks += 1
            self._count_absent(self.agents.members("agent"))
            for driver in self.drivers.values():
                driver.service()
            self.world.step(dt)
            self.tick += 1
            self._publish_world_status()
            if self._score():
                break

    def _await_commands(self, tick: int) -> bool:
        """Wait (wall-bounded) until every live agent has answered ``tick``."""
        deadline = time.monotonic() + self.config.tick_timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            with self._commands:
                seen = self._commands_seen
            live = self.agents.members("agent")
            pending = [
                rid for rid, d in self.drivers.items()
                if rid in live and ((c := d.latest_command()) is None or c.tick < tick)
            ]
            if not pending:
                return True
            with self._commands:  # a driver without the hook (or a member leaving): 2 ms at most
                if self._commands_seen == seen:
                    self._commands.wait(min(0.002, max(deadline - time.monotonic(), 0.0)))
        log.warning("tick %d: no command from some agents within %.1f s", tick, self.config.tick_timeout_s)
        return False

    def _command_arrived(self) -> None:
        with self._commands:
            self._commands_seen += 1
            self._commands.notify_all()

    def _count_absent(self, live: set[str]) -> None:
        """Count this tick for every robot without a live agent; log when one goes or comes back."""
        for rid in self.ticks_without_agent:
            present = rid in live
            if present != self._present.get(rid, True):
                if present:
                    log.info("tick %d: the agent of %s is back", self.tick, rid)
                else:
                    log.warning("tick %d: the agent of %s is gone: the world steps on, %s stands by its watchdog",
                                self.tick, rid, rid)
            self._present[rid] = present
            self.ticks_without_agent[rid] += not present

    # ------------------------------------------------ real time
    def _await_fleet_realtime(self) -> None:
        """Hold the clock at 0 until every agent is up (bounded), publishing the robots'
        states and scans meanwhile so the agents are ready when it starts."""
        def publish() -> bool:
            for driver in self.drivers.values():
                driver.publish_state()
                driver.publish_scan()
            return self.stop.is_set()

        publish()
        missing = self.agents.await_all("agent", set(self.drivers), self.config.startup_timeout_s,
                                        poll_s=1.0 / self.config.scan_rate_hz, on_poll=publish)
        if missing:
            log.warning("starting without agents %s (not up within %.0f s)", sorted(missing),
                        self.config.startup_timeout_s)
        else:
            log.info("real time: %d agents up, starting the clock", len(self.drivers))

    def run_realtime(self) -> None:
        if self.config.start_with_fleet:
            self._await_fleet_realtime()
        chunk = 1.0 / self.config.state_rate_hz
        scan_every = max(1, round(self.config.state_rate_hz / self.config.scan_rate_hz))
        status_every = max(1, round(self.config.state_rate_hz / self.config.status_rate_hz))
        wall0 = time.monotonic()
        sim0 = self.world.time
        step = 0
        while not self.stop.is_set() and self.world.time < self.duration_s - 1e-9:
            for driver in self.drivers.values():
                driver.service()
            self.world.step(chunk)
            step += 1
            for driver in self.drivers.values():
                driver.publish_state()
                if step % scan_every == 0:
                    driver.publish_scan()
            if step % status_every == 0:
                self._publish_world_status()
                if self._score():
                    break
            lag = (self.world.time - sim0) - (time.monotonic() - wall0)
            if lag > 0:
                self.stop.wait(lag)
            elif lag < -0.5:  # too far behind to catch up: drop the debt, keep real-time pace
                log.debug("sim behind real time by %.2f s", -lag)
                wall0 = time.monotonic() - (self.world.time - sim0)
        self._publish_contacts()

    @property
    def protective_stops(self) -> int:
        """Protective-stop activations summed over robots."""
        return sum(d.protective_stops for d in self.drivers.values())

    # ------------------------------------------------ results
    def results(self) -> dict:
        gt = self.world.ground_truth_summary()
        return {
            "scenario": self.config.scenario.name,
            "robots": len(self.drivers),
            "seed": self.config.scenario.seed,
            "sim_time_s": self.world.time,
            "ticks": self.tick,
            "late_ticks": self.late_ticks,
            "ticks_without_agent": self.ticks_without_agent if self.config.lockstep else None,
            "ground_truth": gt.to_dict(),
            "reached": self.scorer.reached(),
            "at_goal": {rid: self.scorer.at_goal(rid) for rid in self.drivers},
            "makespan_s": self.scorer.makespan_s,
            "formation_rmse_m": self.scorer.formation_rmse(),
            "formation_series": self.scorer.formation_series(),
            "final_poses": {rid: [float(v) for v in p] for rid, p in zip(self.world.robot_ids, self.world.poses())},
            "rejected": {rid: d.rejected_counts() for rid, d in self.drivers.items()},
            "commands": {rid: {"accepted": d.accepted, "commanders": d.commanders, "clamped": d.clamped}
                         for rid, d in self.drivers.items()},
            "protective_stop": self.config.driver.protective_stop.enabled,
            "protective_stops": self.protective_stops,
            "protective_stops_by_robot": {rid: d.protective_stops for rid, d in self.drivers.items()},
            "protective_stop_reasons": self._stop_reasons(),
        }

    def _stop_reasons(self) -> dict[str, int]:
        """Protective-stop activations by reason, summed over robots (empty when disabled)."""
        total: Counter[str] = Counter()
        for driver in self.drivers.values():
            if driver.protective_stop is not None:
                total.update(driver.protective_stop.reasons)
        return dict(total)


def main(config: SimConfig, stop: threading.Event | None = None, robots: RobotsFactory | None = None) -> dict:
    """Run the simulator until the duration, done, ``stop`` or SIGTERM/SIGINT (in the main
    thread); returns (and writes) the results. ``robots``: see :class:`SimHost`."""
    stop = stop or threading.Event()
    stop_on_signals(stop)  # a launcher stops its children with SIGTERM
    with SimHost(config, stop, robots) as host:
        if config.lockstep:
            host.run_lockstep()
        else:
            host.run_realtime()
        results = host.results()
    if config.results_path is not None:
        Path(config.results_path).parent.mkdir(parents=True, exist_ok=True)
        Path(config.results_path).write_text(json.dumps(results, indent=2) + "\n")
    return results

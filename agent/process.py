"""``swarm agent``: one robot's controller process, wired to the fleet through swarmlink.

Inputs: its robot's ``robots/<id>/state`` and ``/scan``, the other agents'
``agents/<j>/state`` and ``/plan``. Outputs: ``robots/<id>/cmd`` and its own
``agents/<id>/{state,plan,status}``. Nothing else: no shared memory, no map.

Scope: with cells (swarmlink.keys, ``LinkConfig.cell_m`` > 0) an agent publishes its state
and plan into its robot's cell and hears only the cells within ``neighbour_range_m`` +
``neighbour_margin_m`` of its robot, plus the robots its controller needs wherever they are
(``Controller.topology``: formation neighbours, the leader, passage co-users). Its
controller sees the neighbours within ``neighbour_range_m`` (more than every range the
controller uses: sensing, MPC avoidance, yielding) and its topology, so its cost and
traffic grow with its neighbours, not with the fleet. Without cells it hears everyone.

Lockstep (evaluation): on ``world/tick`` k it publishes its state for tick k, waits
(bounded) for the other live agents' tick-k states, computes and answers with the
command for tick k. Real time: it runs every ``dt`` on its own clock with the newest data.
When its robot's state is older than ``state_deadline_s``, or its driver reports it as
unreliable (``ERROR_DRIVER``: e.g. a ROS robot's odometry went stale), it commands a stop
and says so.

Faults it tolerates:
- A neighbour whose data stops (its agent died, or a partition) is still physically
  there: its last known position stays an obstacle for the safety filter, inside a
  radius that grows with the time since it was last heard (``lost_neighbour_points``),
  and scan points near it are kept (only *fresh* neighbours' scan points are removed).
  A neighbour heard again is used as a neighbour again.
- Clock skew between hosts: in real time, neighbours' data is aged with this process's
  own receive clock, never with the sender's stamps (``sim_time_s`` of another host).
  In lockstep every stamp is the simulator's tick time, one clock for all, and ages are
  in simulated seconds (so a loaded machine does not change a run).
- A restart mid-run: the leader's reference resumes from the robot's position on its
  path instead of the path's start (``Reference.resume``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from agent.config import ControllerConfig
from agent.controller import ControlOutput, Controller
from agent.neighbours import NeighbourInfo
from agent.perception import Obstacles, ObstacleTracker, PoseHistory
from agent.timing import TickTiming
from scenarios.geometry import static_obstacles
from scenarios.model import Scenario
from swarmlink import COMMAND, EVENT, STATE, Keys, LinkConfig, Received, Session
from swarmlink.config import lockstep_link
from swarmlink.messages import ERROR_DRIVER, AgentState, AgentStatus, Command, Plan, RobotState, Scan, Tick
from swarmlink.lifecycle import stop_on_signals
from swarmlink.ratelog import RateLimitedLog

log = logging.getLogger(__name__)
_ratelog = RateLimitedLog(log)


@dataclass(frozen=True)
class AgentConfig:
    """state_deadline_s: robot data older than this is stale (stop). neighbour_deadline_s:
    a neighbour not heard for this long is *lost* (kept as an obstacle, see
    ``lost_neighbour_points``). neighbour_wait_s: in lockstep, how long to wait for the other
    agents' states of a tick (wall s).

    A lost neighbour's last position is kept as a ring of static obstacle points of radius
    ``lost_neighbour_radius_m`` (None: ``safety_distance_m - obstacle_clearance_m``, so the
    filter keeps the same centre distance as for a neighbour it hears), growing at
    ``lost_neighbour_speed_m_s`` (None: the controller's ``v_max``) per second since it was
    last heard, by at most ``lost_neighbour_growth_max_m``: after its agent dies a robot
    walks at most its driver's watchdog (0.5 s) at v_max before it stands. Points are
    ``lost_neighbour_spacing_m`` apart on the ring (less than the obstacle clearance, so
    the robot cannot slip between them).

    In lockstep simulated time stands still while agents compute, so a slow solve is not
    late: the MPC's wall-clock ``solve_deadline_s`` is replaced by
    ``lockstep_solve_deadline_s`` (otherwise a loaded machine changes the run's result).
    ``neighbour_wait_s`` also bounds the wait for the tick's own state and scan;
    ``fleet_wait_s`` the wait for every agent of the scenario before the first tick (wall s).

    With cells (see the module's Scope): ``neighbour_range_m`` (m) the neighbours the
    controller sees; cells are heard out to ``neighbour_range_m + neighbour_margin_m`` and
    kept until ``neighbour_range_m + 2 * neighbour_margin_m`` (fewer re-subscriptions); in
    lockstep the agent waits for every live agent last seen within
    ``neighbour_range_m + neighbour_margin_m / 2`` (or whose start is, before it is heard),
    so any agent that can come within range this tick is waited for."""

    scenario: Scenario
    robot_id: str
    link: LinkConfig
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    lockstep: bool = False
    state_deadline_s: float = 0.5
    neighbour_deadline_s: float = 1.0
    neighbour_wait_s: float = 2.0
    tick_wait_s: float = 0.5
    stand_at_goal: bool = True
    lost_neighbour_radius_m: float | None = None
    lost_neighbour_speed_m_s: float | None = None
    lost_neighbour_growth_max_m: float = 0.5
    lost_neighbour_spacing_m: float = 0.25
    resume_reference: bool = True
    lockstep_solve_deadline_s: float = math.inf
    fleet_wait_s: float = 60.0
    neighbour_range_m: float = 5.0
    neighbour_margin_m: float = 1.5


_MIN_RING_POINTS = 6  # a hexagon at least, whatever the spacing
_FLEET_POLL_S = 0.1  # how often the wait for the fleet looks for a running world, wall s


def lost_neighbour_points(position: np.ndarray, age_s: float, radius_m: float, speed_m_s: float,
                          growth_max_m: float, spacing_m: float) -> np.ndarray:
    """Static obstacle points (M, 2) world m standing for a neighbour last heard ``age_s`` s
    ago at ``position`` (x, y) world m: its centre and a ring of radius
    ``radius_m + min(speed_m_s * age_s, growth_max_m)``, at most ``spacing_m`` apart."""
    ring = radius_m + min(max(speed_m_s * max(age_s, 0.0), 0.0), growth_max_m)
    count = max(_MIN_RING_POINTS, int(math.ceil(2.0 * math.pi * ring / spacing_m)))
    angles = 2.0 * math.pi * np.arange(count) / count
    centre = np.asarray(position, dtype=float).reshape(2)
    points = centre + ring * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.vstack([centre[None, :], points])


def planning_state(state: RobotState) -> tuple[np.ndarray, np.ndarray]:
    """(px, py, θ, v) world frame and world velocity (vx, vy) from a robot's state."""
    yaw = state.rpy[2]
    vx, vy = state.body_velocity[0], state.body_velocity[1]
    c, s = math.cos(yaw), math.sin(yaw)
    x = np.array([state.position[0], state.position[1], yaw, vx])
    return x, np.array([c * vx - s * vy, s * vx + c * vy])


class Agent:
    """The process's state and its per-tick work; a context manager. ``timing``: the
    real-time loop's late ticks and command latency (agent.timing; None in lockstep)."""

    timing: TickTiming | None = None

    def __init__(self, config: AgentConfig, stop: threading.Event | None = None,
                 clock: Callable[[], float] = time.monotonic, session: Session | None = None,
                 compute_lock: threading.Lock | None = None) -> None:
        """``session``: a session shared with other agents of this process (agent.host),
        left open on close; None: its own, on ``config.link``. ``compute_lock``: held for
        each control step, shared by the agents of one process: one step at a time (the GIL
        serialises most of it anyway, and no one has shown CasADi, DAQP and onnxruntime
        safe to run from two threads at once)."""
        self._compute_lock = compute_lock or threading.Lock()
        self.config = config
        self.robot_id = rid = config.robot_id
        self.stop = stop or threading.Event()
        self.clock = clock
        controller_config = config.controller
        if config.lockstep:
            controller_config = dataclasses.replace(controller_config, solve_deadline_s=config.lockstep_solve_deadline_s)
        self.controller = Controller(controller_config, rid, config.scenario)
        self.tracker = ObstacleTracker(config.controller,
                                       [o for _, o in static_obstacles(config.scenario.world)])
        self.obstacles = Obstacles()
        self._last_scan: tuple[int, int] = (0, -1)  # (publisher incarnation, seq) of the scan used
        self._last_tick = -1
        self._ticks: list[Tick] = []
        self._tick_cond = threading.Condition()
        self._peer_cond = threading.Condition()  # before the subscriptions whose callbacks use it
        self._peer_waiting = False  # a lockstep tick waits on _peer_cond
        self._own_session = session is None
        link = lockstep_link(config.link) if config.lockstep else config.link
        self.session = Session(link, f"agent-{rid}") if session is None else session
        keys = self.session.keys
        self.spatial = keys.spatial
        self.topology = self.controller.topology()
        # Where the other agents start (x, y) world m: those to wait for before first hearing them.
        self._starts = {j: tuple(config.scenario.robot(j).start[:2]) for j in config.scenario.robot_ids if j != rid}
        self._first_wait = True
        self._cells: frozenset = frozenset()
        self._scope_at(np.array(config.scenario.robot(rid).start[:2], dtype=float), initial=True)
        self.poses = PoseHistory()  # before the subscription whose callback fills it
        self.robot_state = self.session.subscribe(keys.robot(rid, "state"), RobotState, self._on_robot_state,
                                                  deadline_s=config.state_deadline_s)
        self.scan = self.session.subscribe(keys.robot(rid, "scan"), Scan)
        # With cells, neighbours' data has no keep-last cache to fetch (CellPublisher).
        self.peer_states = self.session.subscribe(
            self._scope_exprs("state"), AgentState, self._on_peer_state, history=not self.spatial,
            deadline_s=config.neighbour_deadline_s,
        )
        self._plans: dict[str, tuple[Received[Plan] | None, Received[Plan]]] = {}  # key -> (previous, latest)
        self._plans_lock = threading.Lock()
        self.peer_plans = self.session.subscribe(self._scope_exprs("plan"), Plan, self._on_plan,
                                                 history=not self.spatial)
        self._extra = [self.session.subscribe(keys.world("tick"), Tick, self._on_tick)] if config.lockstep else []
        self.agents = self.session.membership("agent")
        self._cmd_pub = self.session.publisher(keys.robot(rid, "cmd"), Command, COMMAND)
        self._state_pub = self.session.cell_publisher(rid, "state", AgentState, STATE)
        self._plan_pub = self.session.cell_publisher(rid, "plan", Plan, STATE)
        self._status_pub = self.session.publisher(keys.agent(rid, "status"), AgentStatus, EVENT)
        self._token = self.session.announce("agent", rid)
        self.ticks_done = 0
        self.stale_ticks = 0
        self.neighbour_timeouts = 0  # lockstep ticks that went ahead without some neighbour
        self.lost: dict[str, float] = {}  # lost neighbour id -> age (s) at the last step
        self._resumed = not (config.resume_reference and self.controller.reference is not None)

    def __enter__(self) -> "Agent":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._own_session:
            self.session.close()
            return
        for entity in (self.robot_state, self.scan, self.peer_states, self.peer_plans, self.agents, self._cmd_pub,
                       self._state_pub, self._plan_pub, self._status_pub, self._token, *self._extra):
            entity.close()

    # ------------------------------------------------ scope
    def _scope_exprs(self, topic: str) -> list[str]:
        """What this agent hears of ``topic``: its cells and its topology, or everyone."""
        keys = self.session.keys
        if not self.spatial:
            return [keys.all_agents(topic)]
        return ([keys.agents_in_cell(topic, c) for c in sorted(self._cells)]
                + [keys.agent_anywhere(j, topic) for j in sorted(self.topology)])

    def _scope_at(self, position: np.ndarray, initial: bool = False) -> None:
        """Hear the cells near ``position`` (x, y) world m: those within range + margin
        join, those beyond range + 2 margins go; the neighbours last seen in a cell not
        heard (we moved, or their last sample said they moved there) are forgotten: they
        left, they are not lost."""
        if not self.spatial:
            return
        cfg, keys = self.config, self.session.keys
        x, y = float(position[0]), float(position[1])
        near = cfg.neighbour_range_m + cfg.neighbour_margin_m
        cells = keys.cells_within(x, y, near) | (self._cells & keys.cells_within(x, y, near + cfg.neighbour_margin_m))
        changed, self._cells = cells != self._cells, cells
        if initial:
            return
        if changed:
            self.peer_states.set_key_exprs(self._scope_exprs("state"))
            self.peer_plans.set_key_exprs(self._scope_exprs("plan"))
        for key, received in self.peer_states.all_latest().items():
            rid = keys.parse_id(key)
            px, py = received.message.state[0], received.message.state[1]
            if rid not in self.topology and keys.cell_of(px, py) not in cells:
                self._forget(key)

    def _forget(self, key: str) -> None:
        self.peer_states.forget(key)
        plan_key = self.session.keys.agent(self.session.keys.parse_id(key), "plan")
        with self._plans_lock:
            self._plans.pop(plan_key, None)

    def _in_scope(self, rid: str, position, own: np.ndarray, radius: float) -> bool:
        """A neighbour this controller deals with: in its topology or within ``radius`` m."""
        if not self.spatial or rid in self.topology:
            return True
        dx, dy = float(position[0]) - float(own[0]), float(position[1]) - float(own[1])
        return dx * dx + dy * dy <= radius * radius

    # ------------------------------------------------ inputs
    def _on_tick(self, received: Received[Tick]) -> None:
        tick = received.message
        with self._tick_cond:
            if tick.tick < self._last_tick:
                # The simulator restarted and counts from 0 again: the neighbours' states
                # of the old run carry higher tick numbers and would pass for this tick's.
                log.warning("%s: tick went back from %d to %d: simulator restarted", self.robot_id,
                            self._last_tick, tick.tick)
                for sub in (self.peer_states, self.peer_plans):
                    for key in list(sub.all_latest()):
                        sub.forget(key)
            self._last_tick = tick.tick
            self._ticks.append(tick)
            self._tick_cond.notify_all()

    def _on_robot_state(self, received: Received[RobotState]) -> None:
        state = received.message
        self.poses.add(state.sim_time_s, (state.position[0], state.position[1], state.rpy[2]))

    def _on_peer_state(self, _received: Received[AgentState]) -> None:
        self._notify_peers()

    def _on_plan(self, received: Received[Plan]) -> None:
        with self._plans_lock:
            key = Keys.entity(received.key)
            last = self._plans.get(key)
            self._plans[key] = (last[1] if last else None, received)
        self._notify_peers()

    def _notify_peers(self) -> None:
        # Only a lockstep tick waits, and it sets the flag under the condition's lock
        # before it first looks: a sample stored before that is seen, one after wakes it.
        if self._peer_waiting:
            with self._peer_cond:
                self._peer_cond.notify_all()

    def _plan_for(self, key: str, tick: int) -> Received[Plan] | None:
        """A neighbour's newest plan from before ``tick``. In lockstep a faster neighbour may
        already have published its plan for this tick; using it would make the run depend
        on which agent finished first."""
        with self._plans_lock:
            previous, latest = self._plans.get(key, (None, None))
        if latest is None or tick < 0 or latest.message.tick < tick:
            return latest
        return previous if previous is not None and previous.message.tick < tick else None

    def _own_state(self) -> Received[RobotState] | None:
        """The robot's newest state if fresh: younger than ``state_deadline_s`` (real time;
        in lockstep the tick's sim time decides, see ``_await_own_state``, not how long a
        loaded machine kept this thread waiting), and vouched for by its driver."""
        received = self.robot_state.latest(self.session.keys.robot(self.robot_id, "state"))
        if received is None:
            return None
        if not self.config.lockstep and received.age() > self.config.state_deadline_s:
            return None
        if received.message.error == ERROR_DRIVER:  # the driver cannot vouch for this pose
            return None
        return received

    def _data_time(self, t: float, sender_time_s: float, received: Received) -> float:
        """The time (on this agent's clock ``t``) a neighbour's sample describes. Lockstep:
        the sender's stamp is the simulator's tick time, shared by all. Real time: the
        sender's clock may be skewed by seconds, so age the sample with the local receive
        clock (transport latency, milliseconds on a LAN, is neglected). ``t`` minus this
        is the sample's age: simulated seconds in lockstep (reproducible whatever the
        machine's load), wall seconds in real time."""
        if self.config.lockstep:
            return sender_time_s
        return t - received.age()

    def _neighbours(self, t: float, tick: int = -1, own: np.ndarray | None = None
                    ) -> tuple[dict[str, NeighbourInfo], dict[str, tuple[np.ndarray, float]]]:
        """(fresh neighbours by id, lost neighbours by id -> (last position (2,) m, age s)),
        of those in scope of ``own`` (x, y) world m (see the module's Scope)."""
        keys = self.session.keys
        own = np.zeros(2) if own is None else own
        out: dict[str, NeighbourInfo] = {}
        lost: dict[str, tuple[np.ndarray, float]] = {}
        for key, received in sorted(self.peer_states.all_latest().items()):  # arrival order is timing
            rid = keys.parse_id(key)
            if rid is None or rid == self.robot_id:
                continue
            msg = received.message
            if not self._in_scope(rid, msg.state, own, self.config.neighbour_range_m):
                continue
            age = t - self._data_time(t, msg.sim_time_s, received)
            if age > self.config.neighbour_deadline_s:
                lost[rid] = (np.array(msg.state[:2], dtype=float), age)
                continue
            plan_rx = self._plan_for(keys.agent(rid, "plan"), tick)
            plan = plan_rx.message if plan_rx is not None else None
            out[rid] = NeighbourInfo(
                state=np.array(msg.state),
                time_s=self._data_time(t, msg.sim_time_s, received),
                velocity=np.array(msg.velocity),
                plan=np.array(plan.states) if plan is not None and plan.states else None,
                plan_time_s=self._data_time(t, plan.sim_time_s, plan_rx) if plan is not None else 0.0,
                plan_dt=plan.dt if plan is not None else self.config.controller.dt,
                reference=np.array(msg.reference) if msg.reference is not None else None,
            )
        return out, lost

    def _lost_points(self, lost: dict[str, tuple[np.ndarray, float]]) -> np.ndarray:
        cfg, ctrl = self.config, self.config.controller
        radius = cfg.lost_neighbour_radius_m
        if radius is None:
            radius = max(ctrl.safety_distance_m - ctrl.obstacle_clearance_m, cfg.lost_neighbour_spacing_m)
        speed = ctrl.v_max if cfg.lost_neighbour_speed_m_s is None else cfg.lost_neighbour_speed_m_s
        parts = [lost_neighbour_points(pos, age, radius, speed, cfg.lost_neighbour_growth_max_m,
                                       cfg.lost_neighbour_spacing_m) for pos, age in lost.values()]
        return np.vstack(parts) if parts else np.zeros((0, 2))

    def _update_obstacles(self, pose: np.ndarray, neighbours: dict[str, NeighbourInfo],
                          lost: dict[str, tuple[np.ndarray, float]]) -> Obstacles:
        """Scan obstacles (points near *fresh* neighbours removed: a lost neighbour's scan
        points stay) plus the lost neighbours' conservative points."""
        received = self.scan.latest()
        if received is not None and (received.header.incarnation, received.header.seq) != self._last_scan:
            self._last_scan = (received.header.incarnation, received.header.seq)
            scan = received.message
            ranges = np.asarray(scan.ranges)
            angles = scan.angle_min + scan.angle_increment * np.arange(len(ranges))
            centres = np.array([n.state[:2] for n in neighbours.values()]).reshape(-1, 2)
            # Where the robot stood when the scan was taken (real time: up to a scan period ago).
            scan_pose = self.poses.at(scan.sim_time_s, pose)
            self.obstacles = self.tracker.update(ranges, angles, scan_pose, scan.range_max, scan.sim_time_s, centres)
        extra = self._lost_points(lost)
        if not len(extra):
            return self.obstacles
        return Obstacles(points=np.vstack([self.obstacles.points, extra]),
                         velocities=np.vstack([self.obstacles.velocities, np.zeros_like(extra)]))

    # ------------------------------------------------ one control step
    def publish_own_state(self, tick: int, t: float, own: Received[RobotState] | None = None
                          ) -> tuple[np.ndarray, RobotState] | None:
        """Publish the robot's state (``own``: the sample to use; None: the newest, if
        fresh) as this agent's; (planning state, robot state), None without a fresh one."""
        own = self._own_state() if own is None else own
        if own is None:
            return None
        x, vel = planning_state(own.message)
        self._scope_at(x[:2])
        reference = self.controller.reference.state() if self.controller.reference is not None else None
        self._state_pub.publish(AgentState(
            self.robot_id, t, tuple(np.asarray(x, dtype=float).tolist()), tuple(np.asarray(vel, dtype=float).tolist()),
            tuple(np.asarray(reference, dtype=float).tolist()) if reference is not None else None, False, tick,
        ), position=(x[0], x[1]))
        return x, own.message

    def control(self, tick: int, t: float, x: np.ndarray) -> ControlOutput:
        if not self._resumed:
            self._resumed = True
            s = self.controller.reference.resume(x[:2])
            if s > 0.0:
                log.info("%s: reference resumed %.2f m along its path", self.robot_id, s)
        neighbours, lost = self._neighbours(t, tick, x[:2])
        self._note_lost(lost)
        obstacles = self._update_obstacles(x[:3], neighbours, lost)
        with self._compute_lock:
            out = self.controller.step(x, neighbours, obstacles, t)
        if len(out.plan):
            self._plan_pub.publish(Plan(self.robot_id, t, self.config.controller.dt,
                                        tuple(map(tuple, np.asarray(out.plan, dtype=float).tolist())), tick),
                                   position=(x[0], x[1]))
        stand = self.config.stand_at_goal and out.status.at_goal and abs(out.forward_speed) < 0.05
        self._cmd_pub.publish(Command(self.robot_id, "stand" if stand else "walk",
                                      out.forward_speed, 0.0, out.yaw_rate, tick, t))
        self._publish_status(t, out, robot_stale=False)
        self.ticks_done += 1
        return out

    def _note_lost(self, lost: dict[str, tuple[np.ndarray, float]]) -> None:
        for rid in set(lost) - set(self.lost):
            log.warning("%s: lost neighbour %s; keeping it as an obstacle", self.robot_id, rid)
        for rid in set(self.lost) - set(lost):
            log.info("%s: neighbour %s heard again", self.robot_id, rid)
        self.lost = {rid: age for rid, (_, age) in lost.items()}

    def command_stop(self, tick: int, t: float) -> None:
        """Robot data is stale: hold still and say so."""
        self.stale_ticks += 1
        self._cmd_pub.publish(Command(self.robot_id, "stand", 0.0, 0.0, 0.0, tick, t))
        self._publish_status(t, None, robot_stale=True)

    def _publish_status(self, t: float, out: ControlOutput | None, robot_stale: bool) -> None:
        s = out.status if out is not None else None
        tick = self.timing.command_sent() if self.timing is not None else None  # the command just went out
        self._status_pub.publish(AgentStatus(
            robot_id=self.robot_id, sim_time_s=t, filter=self.controller.filter.name,
            formation_error_m=s.formation_error_m if s else 0.0, j_clf=s.j_clf if s else 0.0,
            slack=s.slack if s else 0.0, slack_active=s.slack_active if s else False,
            h=s.h if s else 0.0, filter_active=s.filter_active if s else False,
            correction=s.correction if s else 0.0, deadlock=s.deadlock if s else False,
            deadlocks_detected=self.controller.deadlock.detections,
            deadlocks_resolved=self.controller.deadlock.resolutions,
            mpc_solve_ms=s.mpc_solve_ms if s else 0.0, filter_ms=s.filter_ms if s else 0.0,
            control_step_ms=s.control_step_ms if s else 0.0, neighbours=s.neighbours if s else 0,
            robot_stale=robot_stale, at_goal=s.at_goal if s else False,
            rejected=self.session.rejected() or None,
            late_ticks=tick.late_ticks if tick else 0, scheduled_ticks=tick.scheduled_ticks if tick else 0,
            command_latency_ms=tick.command_latency_ms if tick else None,
            tick_delay_ms=tick.tick_delay_ms if tick else None, neighbour_timeouts=self.neighbour_timeouts,
        ))

    # ------------------------------------------------ loops
    def run_lockstep(self) -> None:
        self._await_fleet()
        while not self.stop.is_set():
            tick = self._next_tick()
            if tick is None:
                continue
            own = self._await_own_state(tick)
            if own is None:
                self.command_stop(tick.tick, tick.sim_time_s)
                continue
            # The tick's own state, however long this thread waited for the CPU since.
            x, _ = self.publish_own_state(tick.tick, tick.sim_time_s, own)
            self._await_peers(tick.tick, x[:2])
            self.control(tick.tick, tick.sim_time_s, x)

    def _await_fleet(self) -> None:
        """Before the first tick, hear every agent of the scenario (bounded): an agent that
        has not yet seen a neighbour join would not wait for its state, and the run would
        depend on connection timing. An agent that joins a running world (restarted: its
        ticks do not start at 0) waits for no one: the world waits for every live agent,
        so one held back by a neighbour that is gone would hold up the world."""
        missing = self.agents.await_all("agent", set(self.config.scenario.robot_ids), self.config.fleet_wait_s,
                                        poll_s=_FLEET_POLL_S, on_poll=self._world_running)
        if self._world_running():
            log.info("%s: joining a running world at tick %d", self.robot_id, self._last_tick)
        elif missing:
            log.warning("starting without agents %s (not heard within %.0f s)", sorted(missing),
                        self.config.fleet_wait_s)

    def _world_running(self) -> bool:
        with self._tick_cond:
            return self._last_tick > 0

    def _next_tick(self) -> Tick | None:
        with self._tick_cond:
            if not self._ticks:
                self._tick_cond.wait(self.config.tick_wait_s)
            if not self._ticks:
                return None
            tick = self._ticks[-1]  # a late agent skips to the newest tick
            self._ticks.clear()
            return tick

    def _await_own_state(self, tick: Tick) -> Received[RobotState] | None:
        """The robot's state of ``tick``, once its scan of that tick is in too (bounded:
        the simulator sends both before the tick; without the scan, which one a loaded
        agent used would depend on timing)."""
        deadline = time.monotonic() + self.config.neighbour_wait_s
        due = tick.sim_time_s - 1e-6

        def of_tick(latest: dict) -> bool:  # woken by each sample, not polled
            return any(r.message.sim_time_s >= due for r in latest.values())

        self.robot_state.wait_for(of_tick, max(deadline - time.monotonic(), 0.0))
        own = self._own_state()
        if own is None or own.message.sim_time_s < due:
            return None
        self.scan.wait_for(of_tick, max(deadline - time.monotonic(), 0.0))
        return own  # with this tick's scan, or (none in time) without it

    def _await_peers(self, tick: int, own: np.ndarray | None = None) -> None:
        """Wait until every live agent has published its state for ``tick`` and, if it
        planned at ``tick - 2``, its plan of ``tick - 1`` (bounded). Plans travel on another
        publisher and QoS than states, so one may arrive after the next tick's state; using
        whichever plan is in would make a loaded run (e.g. with a recorder) differ from an
        idle one. With cells, only the live agents that can be in range this tick
        (``_may_be_near``) are waited for."""
        keys = self.session.keys
        near = self._may_be_near(own) if self.spatial and own is not None else None

        def ready() -> bool:
            live = self.agents.members("agent") - {self.robot_id}
            if near is not None:
                live &= near
            have = {
                keys.parse_id(k) for k, r in self.peer_states.all_latest().items() if r.message.tick >= tick
            }
            if not live <= have:
                return False
            with self._plans_lock:
                planned = {keys.parse_id(k): latest.message.tick for k, (_, latest) in self._plans.items()}
            # Only from agents that planned the tick before too: one whose robot went stale
            # publishes no plans, and waiting for it would stall every tick.
            return all(planned[j] >= tick - 1 or planned[j] < tick - 2 for j in live if j in planned)

        self._first_wait = False
        deadline = time.monotonic() + self.config.neighbour_wait_s
        with self._peer_cond:
            self._peer_waiting = True
            try:
                while not ready() and not self.stop.is_set():
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        self.neighbour_timeouts += 1
                        _ratelog.warning(f"{self.robot_id}:neighbours", "%s: tick %d went ahead without some "
                                         "neighbours after %.1f s", self.robot_id, tick, self.config.neighbour_wait_s)
                        return
                    self._peer_cond.wait(min(remaining, 0.05))
            finally:
                self._peer_waiting = False

    def _may_be_near(self, own: np.ndarray) -> set[str]:
        """The agents that can be within range of ``own`` (x, y) world m this tick: those
        heard (and not since forgotten) last seen within range + half the margin, and the
        topology; at the first tick, also those not yet heard that start there. In lockstep
        one step moves no robot anywhere near half the margin, so everyone within range now
        is among them: any other walks into a cell this agent hears (range + margin) and
        is heard ticks before it comes within range. Where an agent never heard starts, or
        where one forgotten was last seen, says nothing of where it is later; waiting for it
        there would stall each tick near that spot for the whole ``neighbour_wait_s``."""
        keys = self.session.keys
        radius = self.config.neighbour_range_m + 0.5 * self.config.neighbour_margin_m
        seen = {keys.parse_id(k): r.message.state[:2] for k, r in self.peer_states.all_latest().items()}
        if self._first_wait:
            seen = {**{j: p for j, p in self._starts.items() if j not in seen}, **seen}
        return {j for j, p in seen.items() if self._in_scope(j, p, own, radius)} | self.topology

    def run_realtime(self, phase_s: float = 0.0) -> None:
        """The real-time loop; its first tick ``phase_s`` s from now (agent.host spreads the
        agents of one process over the period)."""
        dt = self.config.controller.dt
        self.timing = TickTiming(dt, self.clock)
        if self.stop.wait(phase_s):
            return
        next_t = self.clock()
        while not self.stop.is_set():
            own = self._own_state()
            published = None
            if own is not None:
                t = own.message.sim_time_s + own.age()  # the robot's clock, advanced to now
                published = self.publish_own_state(-1, t)  # None: the state went stale meanwhile (a loaded host)
            self.timing.begin(next_t, own.header.stamp if published is not None else None)
            if published is None:
                self.command_stop(-1, 0.0)
            else:
                self.control(-1, t, published[0])
            next_t += dt
            delay = next_t - self.clock()
            if delay < -dt:  # overran by a whole tick: resynchronise rather than burst
                now = self.clock()
                self.timing.resynchronised(next_t, now)
                next_t = now
            self.stop.wait(max(0.0, delay))


def main(config: AgentConfig, stop: threading.Event | None = None) -> int:
    """Run one agent until SIGINT/SIGTERM or ``stop``."""
    stop = stop or threading.Event()
    stop_on_signals(stop)
    with Agent(config, stop) as agent:
        log.info("agent %s up (%s, filter %s)", config.robot_id, "lockstep" if config.lockstep else "real time",
                 agent.controller.filter.name)
        if config.lockstep:
            agent.run_lockstep()
        else:
            agent.run_realtime()
    return 0

"""``swarm agent``: one robot's controller process, wired to the fleet through swarmlink.

Inputs: its robot's ``robots/<id>/state`` and ``/scan``, every other agent's
``agents/<j>/state`` and ``/plan``. Outputs: ``robots/<id>/cmd`` and its own
``agents/<id>/{state,plan,status}``. Nothing else: no shared memory, no map.

Lockstep (evaluation): on ``world/tick`` k it publishes its state for tick k, waits
(bounded) for the other live agents' tick-k states, computes and answers with the
command for tick k. Real time: it runs every ``dt`` on its own clock with the newest data.
When its robot's state is older than ``state_deadline_s`` it commands a stop and says so.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from agent.config import ControllerConfig
from agent.controller import ControlOutput, Controller
from agent.neighbours import NeighbourInfo
from agent.perception import Obstacles, ObstacleTracker
from deploy.scenario import Scenario
from swarmlink import COMMAND, EVENT, STATE, LinkConfig, Received, Session
from swarmlink.messages import AgentState, AgentStatus, Command, Plan, RobotState, Scan, Tick

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AgentConfig:
    """state_deadline_s: robot data older than this is stale (stop). neighbour_wait_s: in
    lockstep, how long to wait for the other agents' states of a tick (wall s)."""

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


def planning_state(state: RobotState) -> tuple[np.ndarray, np.ndarray]:
    """(px, py, θ, v) world frame and world velocity (vx, vy) from a robot's state."""
    yaw = state.rpy[2]
    vx, vy = state.body_velocity[0], state.body_velocity[1]
    c, s = math.cos(yaw), math.sin(yaw)
    x = np.array([state.position[0], state.position[1], yaw, vx])
    return x, np.array([c * vx - s * vy, s * vx + c * vy])


class Agent:
    """The process's state and its per-tick work; a context manager."""

    def __init__(self, config: AgentConfig, stop: threading.Event | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.robot_id = rid = config.robot_id
        self.stop = stop or threading.Event()
        self.clock = clock
        self.controller = Controller(config.controller, rid, config.scenario)
        self.tracker = ObstacleTracker(config.controller)
        self.obstacles = Obstacles()
        self._last_scan_seq = -1
        self.session = Session(config.link, f"agent-{rid}")
        keys = self.session.keys
        self.robot_state = self.session.subscribe(keys.robot(rid, "state"), RobotState, deadline_s=config.state_deadline_s)
        self.scan = self.session.subscribe(keys.robot(rid, "scan"), Scan)
        self.peer_states = self.session.subscribe(
            keys.all_agents("state"), AgentState, self._on_peer_state, history=True, deadline_s=config.neighbour_deadline_s
        )
        self.peer_plans = self.session.subscribe(keys.all_agents("plan"), Plan, history=True)
        self._ticks: list[Tick] = []
        self._tick_cond = threading.Condition()
        self._peer_cond = threading.Condition()
        if config.lockstep:
            self.session.subscribe(keys.world("tick"), Tick, self._on_tick)
        self.agents = self.session.membership("agent")
        self._cmd_pub = self.session.publisher(keys.robot(rid, "cmd"), Command, COMMAND)
        self._state_pub = self.session.publisher(keys.agent(rid, "state"), AgentState, STATE)
        self._plan_pub = self.session.publisher(keys.agent(rid, "plan"), Plan, STATE)
        self._status_pub = self.session.publisher(keys.agent(rid, "status"), AgentStatus, EVENT)
        self._token = self.session.announce("agent", rid)
        self.ticks_done = 0
        self.stale_ticks = 0

    def __enter__(self) -> "Agent":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.session.close()

    # ------------------------------------------------ inputs
    def _on_tick(self, received: Received[Tick]) -> None:
        with self._tick_cond:
            self._ticks.append(received.message)
            self._tick_cond.notify_all()

    def _on_peer_state(self, _received: Received[AgentState]) -> None:
        with self._peer_cond:
            self._peer_cond.notify_all()

    def _own_state(self) -> Received[RobotState] | None:
        received = self.robot_state.latest(self.session.keys.robot(self.robot_id, "state"))
        if received is None or received.age() > self.config.state_deadline_s:
            return None
        return received

    def _neighbours(self) -> dict[str, NeighbourInfo]:
        keys = self.session.keys
        plans = {keys.parse_id(k): r.message for k, r in self.peer_plans.all_latest().items()}
        out: dict[str, NeighbourInfo] = {}
        for key, received in self.peer_states.all_latest().items():
            rid = keys.parse_id(key)
            if rid is None or rid == self.robot_id:
                continue
            if received.age() > self.config.neighbour_deadline_s:
                continue  # lost: the scan still sees it (obstacle points near it are kept)
            msg = received.message
            plan = plans.get(rid)
            out[rid] = NeighbourInfo(
                state=np.array(msg.state),
                time_s=msg.sim_time_s,
                velocity=np.array(msg.velocity),
                plan=np.array(plan.states) if plan is not None and plan.states else None,
                plan_time_s=plan.sim_time_s if plan is not None else 0.0,
                plan_dt=plan.dt if plan is not None else self.config.controller.dt,
                reference=np.array(msg.reference) if msg.reference is not None else None,
            )
        return out

    def _update_obstacles(self, pose: np.ndarray, neighbours: dict[str, NeighbourInfo]) -> None:
        received = self.scan.latest()
        if received is None or received.header.seq == self._last_scan_seq:
            return
        self._last_scan_seq = received.header.seq
        scan = received.message
        ranges = np.asarray(scan.ranges)
        angles = scan.angle_min + scan.angle_increment * np.arange(len(ranges))
        centres = np.array([n.state[:2] for n in neighbours.values()]).reshape(-1, 2)
        self.obstacles = self.tracker.update(ranges, angles, pose, scan.range_max, scan.sim_time_s, centres)

    # ------------------------------------------------ one control step
    def publish_own_state(self, tick: int, t: float) -> tuple[np.ndarray, RobotState] | None:
        own = self._own_state()
        if own is None:
            return None
        x, vel = planning_state(own.message)
        reference = self.controller.reference.state() if self.controller.reference is not None else None
        self._state_pub.publish(AgentState(
            self.robot_id, t, tuple(float(v) for v in x), tuple(float(v) for v in vel),
            tuple(float(v) for v in reference) if reference is not None else None, False, tick,
        ))
        return x, own.message

    def control(self, tick: int, t: float, x: np.ndarray) -> ControlOutput:
        neighbours = self._neighbours()
        self._update_obstacles(x[:3], neighbours)
        out = self.controller.step(x, neighbours, self.obstacles, t)
        if len(out.plan):
            self._plan_pub.publish(Plan(self.robot_id, t, self.config.controller.dt,
                                        tuple(tuple(float(v) for v in s) for s in out.plan), tick))
        stand = self.config.stand_at_goal and out.status.at_goal and abs(out.forward_speed) < 0.05
        self._cmd_pub.publish(Command(self.robot_id, "stand" if stand else "walk",
                                      out.forward_speed, 0.0, out.yaw_rate, tick, t))
        self._publish_status(t, out, robot_stale=False)
        self.ticks_done += 1
        return out

    def command_stop(self, tick: int, t: float) -> None:
        """Robot data is stale: hold still and say so."""
        self.stale_ticks += 1
        self._cmd_pub.publish(Command(self.robot_id, "stand", 0.0, 0.0, 0.0, tick, t))
        self._publish_status(t, None, robot_stale=True)

    def _publish_status(self, t: float, out: ControlOutput | None, robot_stale: bool) -> None:
        s = out.status if out is not None else None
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
        ))

    # ------------------------------------------------ loops
    def run_lockstep(self) -> None:
        while not self.stop.is_set():
            tick = self._next_tick()
            if tick is None:
                continue
            own = self._await_own_state(tick)
            if own is None:
                self.command_stop(tick.tick, tick.sim_time_s)
                continue
            x, _ = self.publish_own_state(tick.tick, tick.sim_time_s)
            self._await_peers(tick.tick)
            self.control(tick.tick, tick.sim_time_s, x)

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
        deadline = time.monotonic() + self.config.neighbour_wait_s
        while time.monotonic() < deadline:
            own = self._own_state()
            if own is not None and own.message.sim_time_s >= tick.sim_time_s - 1e-6:
                return own
            time.sleep(0.0005)
        return None

    def _await_peers(self, tick: int) -> None:
        """Wait until every live agent has published its state for ``tick`` (bounded)."""
        keys = self.session.keys

        def ready() -> bool:
            live = self.agents.members("agent") - {self.robot_id}
            have = {
                keys.parse_id(k) for k, r in self.peer_states.all_latest().items() if r.message.tick >= tick
            }
            return live <= have

        deadline = time.monotonic() + self.config.neighbour_wait_s
        with self._peer_cond:
            while not ready() and not self.stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    log.debug("tick %d: proceeding without some neighbours", tick)
                    return
                self._peer_cond.wait(min(remaining, 0.05))

    def run_realtime(self) -> None:
        dt = self.config.controller.dt
        next_t = self.clock()
        while not self.stop.is_set():
            own = self._own_state()
            if own is None:
                self.command_stop(-1, 0.0)
            else:
                t = own.message.sim_time_s + own.age()  # the robot's clock, advanced to now
                x, _ = self.publish_own_state(-1, t)
                self.control(-1, t, x)
            next_t += dt
            delay = next_t - self.clock()
            if delay < -dt:  # overran by a whole tick: resynchronise rather than burst
                next_t = self.clock()
            self.stop.wait(max(0.0, delay))


def main(config: AgentConfig, stop: threading.Event | None = None) -> int:
    """Run one agent until SIGINT/SIGTERM or ``stop``."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with Agent(config, stop) as agent:
        log.info("agent %s up (%s, filter %s)", config.robot_id, "lockstep" if config.lockstep else "real time",
                 agent.controller.filter.name)
        if config.lockstep:
            agent.run_lockstep()
        else:
            agent.run_realtime()
    return 0

"""Faults: a robot whose agent dies stands and walks on after a restart; a lost neighbour is
kept as an obstacle; clock skew between hosts does not shift neighbours in time; a
restarted simulator is re-joined; a rogue command flood neither takes over the robot nor
stalls the simulator; the launcher restarts a killed agent, gives up on one that keeps
crashing while the rest finish, and reports a run whose simulator died as partial. Real
processes over Zenoh on loopback."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from agent.config import config_for_scenario
from agent.controller import Controller
from agent.neighbours import predict
from agent.process import Agent, AgentConfig, lost_neighbour_points
from agent.reference import Reference
from conftest import free_port
from deploy.chaos import Kill
from deploy.command_line import AgentOptions
from deploy.evaluate import EvalConfig
from deploy.evaluate import main as eval_main
from deploy.launch import FleetRun, LaunchConfig, LocalFleet, LocalFleetSpec
from deploy.launch import main as launch_main
from deploy.processes import RestartPolicy
from deploy.recorder import recording_metadata
from scenarios.registry import ScenarioRef
from swarmlink import COMMAND, STATE, Session, loopback
from swarmlink.messages import AgentState, Command, Plan, RobotState, Scan, WorldStatus

TWO_ROBOTS = ScenarioRef.of("circle-swap", {"robots": "2", "radius": "1.5"})
LANES = ScenarioRef(str(Path(__file__).parent / "data" / "lanes2.toml"))  # neither robot in the other's way
WATCHDOG_S = 0.5  # simhost.driver.DriverConfig default
STATE_PERIOD_S = 1.0 / 50.0  # simhost state rate
LOCKSTEP_TICK_S = 0.1  # simhost control_dt
# A command's stamp is the robot time when the agent's step began; it is published when the
# step ends (at most one control period later, or the agent overruns).
COMMAND_LAG_S = 0.1


def two_robots():
    return TWO_ROBOTS.load()


def wait_until(predicate, timeout_s: float, period_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return predicate()


# ------------------------------------------------------------------ pure parts


def test_lost_neighbour_ring_grows_with_age_up_to_the_cap():
    centre = np.array([2.0, -1.0])
    radii = []
    for age in (0.0, 0.2, 5.0, 50.0):
        pts = lost_neighbour_points(centre, age, 0.25, 0.8, 0.5, 0.25)
        d = np.linalg.norm(pts - centre, axis=1)
        assert d[0] == 0.0  # the centre itself
        radii.append(d[1:].max())
        gaps = np.linalg.norm(np.diff(np.vstack([pts[1:], pts[1:2]]), axis=0), axis=1)
        assert gaps.max() <= 0.25 + 1e-9  # a robot (clearance 0.35 m) cannot slip between
    assert radii == pytest.approx([0.25, 0.41, 0.75, 0.75])


def test_restarted_leader_resumes_along_its_path_not_from_the_start():
    ref = Reference((1.5, 0.0, math.pi), ((-1.5, 0.0),), 0.5, config_for_scenario(two_robots()))
    assert ref.resume(np.array([1.5, 0.05])) == pytest.approx(0.0, abs=1e-9)
    assert ref.resume(np.array([0.2, 0.3])) == pytest.approx(1.3)
    assert ref.resume(np.array([1.4, 0.0])) == pytest.approx(1.3)  # never backwards


# ------------------------------------------------------------------ one agent, real sessions


ROBOT_CLOCK_S = 1000.0  # the robot's own clock (its driver's sim_time_s)


def robot_state(x: float, y: float, yaw: float, t: float, v: float = 0.0) -> RobotState:
    return RobotState("r1", t, "walk", 0, (x, y, 0.3), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, yaw),
                      (v, 0.0, 0.0), 0.0)


@pytest.fixture
def agent_and_link(fleet):
    """Agent r1 (analytic filter) with real sessions, and the test's session that plays its
    robot's driver and its neighbour r2."""
    scenario = two_robots()
    test_port, agent_port = free_port(), free_port()
    with Session(loopback(test_port, fleet=fleet), "test") as link:
        config = AgentConfig(
            scenario=scenario, robot_id="r1", link=loopback(agent_port, (test_port,), fleet=fleet),
            controller=config_for_scenario(scenario, {"safety_filter": "analytic"}), neighbour_deadline_s=0.3,
        )
        with Agent(config) as agent:
            yield agent, link


def _publish_until(agent_sub, key: str, publish, timeout_s: float = 10.0) -> None:
    """Publish (again and again) until the agent's subscription holds a sample on ``key``."""
    assert wait_until(lambda: (publish(), agent_sub.latest(key) is not None)[1], timeout_s, 0.05), key


@pytest.mark.integration
def test_lost_neighbour_stays_an_obstacle_and_is_used_again_when_heard(agent_and_link):
    agent, link = agent_and_link
    keys = link.keys
    own = link.publisher(keys.robot("r1", "state"), RobotState, STATE)
    scan_pub = link.publisher(keys.robot("r1", "scan"), Scan, STATE)
    peer = link.cell_publisher("r2", "state", AgentState, STATE)  # into its cell, as an agent does
    r2 = (0.6, 0.0)  # 0.9 m ahead of r1, which faces -x towards its goal
    r2_state = AgentState("r2", ROBOT_CLOCK_S, (*r2, 0.0, 0.0), (0.0, 0.0))
    # a scan whose forward beams hit r2's body (0.25 m in front of its centre)
    beams = 180
    ranges = tuple(0.65 if abs(k - beams // 2) <= 3 else 8.0 for k in range(beams))
    scan = Scan("r1", ROBOT_CLOCK_S, -math.pi, 2 * math.pi / beams, 8.0, ranges)
    _publish_until(agent.robot_state, keys.robot("r1", "state"),
                   lambda: own.publish(robot_state(1.5, 0.0, math.pi, ROBOT_CLOCK_S)))
    _publish_until(agent.peer_states, keys.agent("r2", "state"), lambda: peer.publish(r2_state, position=r2))
    _publish_until(agent.scan, keys.robot("r1", "scan"), lambda: scan_pub.publish(scan))
    pose = np.array([1.5, 0.0, math.pi])

    fresh, lost = agent._neighbours(ROBOT_CLOCK_S)
    assert set(fresh) == {"r2"} and not lost
    seen = agent._update_obstacles(pose, fresh, lost)
    assert len(seen.points) == 0  # r2 is heard: its scan points are left to the neighbour term

    time.sleep(0.4)  # r2 silent longer than neighbour_deadline_s: lost
    scan_pub.publish(Scan("r1", ROBOT_CLOCK_S + 0.4, -math.pi, 2 * math.pi / beams, 8.0, ranges))
    assert wait_until(lambda: agent.scan.latest().message.sim_time_s > ROBOT_CLOCK_S, 5.0)
    fresh, lost = agent._neighbours(ROBOT_CLOCK_S + 0.4)
    assert not fresh and set(lost) == {"r2"}
    kept = agent._update_obstacles(pose, fresh, lost)
    d = np.linalg.norm(kept.points - np.array(r2), axis=1)
    assert d.min() < 1e-9  # its last known centre
    assert np.any(np.abs(np.linalg.norm(kept.points - pose[:2], axis=1) - 0.65) < 0.05)  # its scan hits stay
    assert np.all(kept.velocities == 0.0)
    time.sleep(0.1)
    later_fresh, later_lost = agent._neighbours(ROBOT_CLOCK_S + 0.5)
    older = agent._update_obstacles(pose, later_fresh, later_lost)
    assert np.linalg.norm(older.points - np.array(r2), axis=1).max() >= d.max() - 1e-9  # grows, never shrinks

    # The filter sees the lost neighbour: h is lower than for a robot that forgot it.
    x = np.array([1.5, 0.0, math.pi, 0.5])
    out = agent.controller.step(x, fresh, kept, ROBOT_CLOCK_S + 0.4)
    forgetful = Controller(agent.config.controller, "r1", agent.config.scenario).step(x, {}, None, ROBOT_CLOCK_S + 0.4)
    assert out.status.h < forgetful.status.h

    # Heard again: a neighbour once more, its ring is gone.
    again = AgentState("r2", ROBOT_CLOCK_S + 0.5, (*r2, 0.0, 0.0), (0.0, 0.0))
    assert wait_until(lambda: (peer.publish(again, position=r2), agent.peer_states.latest(keys.agent("r2", "state")).age() < 0.1)[1],
                      5.0, 0.05)
    fresh, lost = agent._neighbours(ROBOT_CLOCK_S + 0.5)
    assert set(fresh) == {"r2"} and not lost
    agent._note_lost(lost)
    assert agent.lost == {}


@pytest.mark.integration
def test_lockstep_waits_only_for_neighbours_it_can_have_in_range(agent_and_link):
    """Lockstep waits for the agents that may be in range (``_may_be_near``): at the first
    tick those starting in range, later only those heard there. One never heard (it was
    always far) or one that walked out of the cells this agent hears may be anywhere by
    now; waiting for it where it started or went once this agent comes by would stall
    each such tick for the whole ``neighbour_wait_s``."""
    agent, link = agent_and_link
    keys = link.keys
    start = np.array(agent.config.scenario.robot("r2").start[:2])
    assert agent._may_be_near(start) == {"r2"}  # first tick: not heard yet, starts here
    agent._first_wait = False
    assert agent._may_be_near(start) == set()  # never heard since: it is not here
    peer = link.cell_publisher("r2", "state", AgentState, STATE)
    near, gone = (0.6, 0.0), (14.0, 0.0)  # r1 starts at (1.5, 0); 14 m is beyond range + 2 margins
    here = np.array([1.5, 0.0])
    _publish_until(agent.peer_states, keys.agent("r2", "state"),
                   lambda: peer.publish(AgentState("r2", ROBOT_CLOCK_S, (*near, 0.0, 0.0), (0.0, 0.0)), position=near))
    assert agent._may_be_near(here) == {"r2"}
    # Its sample at the new cell also goes, once, to the old one: r1 hears where it went.
    peer.publish(AgentState("r2", ROBOT_CLOCK_S + 0.1, (*gone, 0.0, 0.0), (0.0, 0.0)), position=gone)
    assert wait_until(lambda: agent.peer_states.latest(keys.agent("r2", "state")).message.state[0] == gone[0], 5.0)
    agent._scope_at(here)
    assert agent.peer_states.latest(keys.agent("r2", "state")) is None  # forgotten: it left
    assert agent._may_be_near(here) == set()
    # r1 comes by where r2 went (r2 has long walked on): nobody to wait for.
    assert agent._may_be_near(np.array([13.0, 0.0])) == set()
    # Heard again (it walked back into a cell r1 hears): waited for once more.
    agent._scope_at(np.array([13.0, 0.0]))
    _publish_until(agent.peer_states, keys.agent("r2", "state"),
                   lambda: peer.publish(AgentState("r2", ROBOT_CLOCK_S + 0.2, (*gone, 0.0, 0.0), (0.0, 0.0)),
                                        position=gone))
    assert agent._may_be_near(np.array([13.0, 0.0])) == {"r2"}


@pytest.mark.integration
def test_a_scan_is_placed_where_the_robot_stood_when_it_was_taken(agent_and_link):
    """The robot turned 0.15 rad after its scan was taken: the agent projects the scan from
    the pose of the scan's time (its robot's state history), not from the current pose."""
    agent, link = agent_and_link
    keys = link.keys
    own = link.publisher(keys.robot("r1", "state"), RobotState, STATE)
    scan_pub = link.publisher(keys.robot("r1", "scan"), Scan, STATE)
    _publish_until(agent.robot_state, keys.robot("r1", "state"),
                   lambda: own.publish(robot_state(1.5, 0.0, math.pi, ROBOT_CLOCK_S)))
    later = ROBOT_CLOCK_S + 0.1
    assert wait_until(lambda: (own.publish(robot_state(1.5, 0.0, math.pi + 0.15, later)),
                               agent.robot_state.latest().message.sim_time_s == later)[1], 5.0, 0.05)
    beams = 180  # one beam straight ahead hits something 1 m away
    ranges = tuple(1.0 if k == beams // 2 else 8.0 for k in range(beams))
    _publish_until(agent.scan, keys.robot("r1", "scan"),
                   lambda: scan_pub.publish(Scan("r1", ROBOT_CLOCK_S, -math.pi, 2 * math.pi / beams, 8.0, ranges)))
    now = np.array([1.5, 0.0, math.pi + 0.15])
    seen = agent._update_obstacles(now, {}, {})
    assert len(seen.points) == 1
    np.testing.assert_allclose(seen.points[0], [0.5, 0.0], atol=1e-9)  # not 0.15 m aside


@pytest.mark.integration
@pytest.mark.parametrize("skew_s", [5.0, -5.0])
def test_neighbour_clock_skew_does_not_shift_it_in_time(agent_and_link, skew_s):
    """r2's host clock is ``skew_s`` ahead of r1's robot: its state and plan stamps (sim
    clock and envelope wall stamp) are off by that much. r1 must still predict r2 from
    where r2 is now, and use its fresh plan."""
    agent, link = agent_and_link
    keys = link.keys
    own = link.publisher(keys.robot("r1", "state"), RobotState, STATE)
    peer = link.cell_publisher("r2", "state", AgentState, STATE)
    plan_pub = link.cell_publisher("r2", "plan", Plan, STATE)
    sender_t = ROBOT_CLOCK_S + skew_s
    state = AgentState("r2", sender_t, (-1.0, 0.0, 0.0, 0.5), (0.5, 0.0))
    # the plan turns r2 towards +y: distinguishable from constant-velocity extrapolation
    plan = Plan("r2", sender_t, 0.1, tuple((-1.0 + 0.05 * k, 0.05 * k, 0.8, 0.5) for k in range(11)))
    stamp = time.time() + skew_s
    _publish_until(agent.robot_state, keys.robot("r1", "state"),
                   lambda: own.publish(robot_state(1.5, 0.0, math.pi, ROBOT_CLOCK_S)))
    _publish_until(agent.peer_states, keys.agent("r2", "state"), lambda: peer.publish(state, stamp=stamp, position=(-1.0, 0.0)))
    _publish_until(agent.peer_plans, keys.agent("r2", "plan"), lambda: plan_pub.publish(plan, stamp=stamp, position=(-1.0, 0.0)))

    t = ROBOT_CLOCK_S  # r1's clock now (the samples are milliseconds old)
    fresh, lost = agent._neighbours(t)
    assert set(fresh) == {"r2"} and not lost  # fresh although its stamps say otherwise
    info = fresh["r2"]
    assert abs(info.time_s - t) < 0.2 and abs(info.plan_time_s - t) < 0.2
    cfg = agent.config.controller
    future = predict(info, t, cfg.dt, 10, cfg.plan_max_age_s)
    assert future[0, :2] == pytest.approx([-1.0, 0.0], abs=0.1)  # not 2.5 m off along its velocity
    assert future[10, 1] == pytest.approx(0.5, abs=0.1)  # the plan, not constant velocity (y = 0)


# ------------------------------------------------------------------ whole fleet, real time


@pytest.fixture(params=[False], ids=["realtime"])
def realtime_fleet(request, tmp_path):
    spec = LocalFleetSpec(scenario=TWO_ROBOTS, lockstep=request.param, agents=AgentOptions(controller="analytic"),
                          sim_duration_s=80.0, log_dir=tmp_path / "logs")
    with LocalFleet(spec) as fleet:
        yield fleet


class Watch:
    """The test's view of a running fleet: robot states (every sample, with the local
    receive time) and world status."""

    def __init__(self, session: Session) -> None:
        self.samples: dict[str, list[tuple[float, RobotState]]] = {"r1": [], "r2": []}
        self.session = session
        session.subscribe(session.keys.all_robots("state"), RobotState, self._on_state)
        self.commands = session.subscribe(session.keys.all_robots("cmd"), Command)
        self.world = session.subscribe(session.keys.world("status"), WorldStatus)

    def last_command_time(self, rid: str) -> float:
        """The robot-clock time (s) of the newest command the agent sent its robot."""
        return self.commands.latest(self.session.keys.robot(rid, "cmd")).message.sim_time_s

    def _on_state(self, received) -> None:
        self.samples.setdefault(received.message.robot_id, []).append((time.monotonic(), received.message))

    def last(self, rid: str) -> RobotState | None:
        return self.samples[rid][-1][1] if self.samples[rid] else None

    def walking(self, rid: str, speed: float = 0.2) -> bool:
        s = self.last(rid)
        return s is not None and s.mode == "walk" and abs(s.body_velocity[0]) > speed

    def near_goal(self, rid: str, goal, tolerance: float) -> bool:
        s = self.last(rid)
        return s is not None and math.dist(s.position[:2], goal) <= tolerance

    def collisions(self) -> int:
        w = self.world.latest()
        return w.message.collisions if w is not None else 0


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize("realtime_fleet", [False, True], ids=["realtime", "lockstep"], indirect=True)
def test_agent_sigkill_robot_stands_then_restarted_agent_finishes(realtime_fleet):
    """Real time: states every 20 ms. Lockstep (what ``swarm eval`` runs): the simulator
    stops waiting for the dead agent (its liveliness token is gone), one state per 0.1 s tick."""
    fleet = realtime_fleet
    period = LOCKSTEP_TICK_S if fleet.spec.lockstep else STATE_PERIOD_S
    scenario = fleet.scenario
    goal = scenario.robot("r1").goal
    with Session(fleet.link_for_tools, "test") as session:
        watch = Watch(session)
        fleet.start()
        assert wait_until(lambda: watch.walking("r1"), 60.0), "r1 never walked"
        n_before = len(watch.samples["r1"])
        killed_at = time.monotonic()
        fleet.processes.kill("agent-r1")
        assert wait_until(lambda: watch.last("r1").mode == "stand", 5.0), "r1 kept walking after its agent died"
        stood_wall, stood = next((w, s) for w, s in watch.samples["r1"][n_before:] if s.mode == "stand")
        stand_sim_s = stood.sim_time_s - watch.last_command_time("r1")
        print(f"stand after the last command: {stand_sim_s:.3f} s sim; {stood_wall - killed_at:.3f} s wall after kill")
        # the watchdog trips on the first step 0.5 s after the last command arrived; the
        # next published state shows it
        assert stand_sim_s <= WATCHDOG_S + COMMAND_LAG_S + 2 * period + 0.01
        time.sleep(1.0)
        standing = [s for _, s in watch.samples["r1"] if s.sim_time_s >= stood.sim_time_s + 0.5]
        assert standing and all(s.mode == "stand" for s in standing)
        assert math.dist(standing[-1].position[:2], standing[0].position[:2]) < 0.1  # stays put
        # meanwhile r2 walks on around its (lost, standing) neighbour without touching it
        fleet.start_agent("r1")
        assert wait_until(lambda: watch.walking("r1"), 60.0), "restarted agent never moved its robot"
        assert wait_until(lambda: watch.near_goal("r1", goal, scenario.goal_tolerance_m + 0.1), 60.0), (
            f"r1 did not finish: at {watch.last('r1').position[:2]}, goal {goal}")
        r2_goal = scenario.robot("r2").goal
        assert wait_until(lambda: watch.near_goal("r2", r2_goal, scenario.goal_tolerance_m + 0.1), 30.0)
        assert watch.collisions() == 0
        assert fleet.processes.crashed() == []


@pytest.mark.integration
@pytest.mark.slow
def test_frozen_agent_robot_stands_and_walks_on_when_commands_resume(realtime_fleet):
    """A partition between agent and robot, played by SIGSTOP: the agent is alive (its
    liveliness token stays) but silent. Its robot stands by the watchdog, the other agent
    keeps r1 as a lost obstacle; after SIGCONT the same process commands again and r1
    walks on to its goal."""
    fleet = realtime_fleet
    scenario = fleet.scenario
    with Session(fleet.link_for_tools, "test") as session:
        watch = Watch(session)
        fleet.start()
        assert wait_until(lambda: watch.walking("r1"), 60.0), "r1 never walked"
        n_before = len(watch.samples["r1"])
        fleet.processes.procs["agent-r1"].send_signal(signal.SIGSTOP)
        try:
            assert wait_until(lambda: watch.last("r1").mode == "stand", 5.0), "r1 kept walking without commands"
            stood = next(s for _, s in watch.samples["r1"][n_before:] if s.mode == "stand")
            stand_sim_s = stood.sim_time_s - watch.last_command_time("r1")
            assert stand_sim_s <= WATCHDOG_S + COMMAND_LAG_S + 2 * STATE_PERIOD_S + 0.01
            time.sleep(1.0)
        finally:
            fleet.processes.procs["agent-r1"].send_signal(signal.SIGCONT)
        assert wait_until(lambda: watch.walking("r1", 0.1), 30.0), "r1 did not walk on when commands resumed"
        goal = scenario.robot("r1").goal
        assert wait_until(lambda: watch.near_goal("r1", goal, scenario.goal_tolerance_m + 0.1), 60.0)
        assert watch.collisions() == 0 and fleet.processes.crashed() == []


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize("realtime_fleet", [False, True], ids=["realtime", "lockstep"], indirect=True)
def test_restarted_simulator_is_rejoined_by_running_agents(realtime_fleet):
    """In lockstep the new simulator counts ticks from 0 again: the agents notice the tick
    going back and drop the old run's neighbour states (which carry higher tick numbers)."""
    fleet = realtime_fleet
    with Session(fleet.link_for_tools, "test") as session:
        watch = Watch(session)
        fleet.start()
        assert wait_until(lambda: watch.walking("r1") and watch.walking("r2"), 60.0)
        fleet.processes.kill("sim")
        time.sleep(1.5)  # agents see stale robot data and command stops
        n_before = {rid: len(v) for rid, v in watch.samples.items()}
        fleet.start_sim()
        # the new world starts over; the same agent processes drive both robots again
        assert wait_until(lambda: len(watch.samples["r1"]) > n_before["r1"], 60.0), "new simulator never published"
        assert wait_until(lambda: watch.walking("r1") and watch.walking("r2"), 30.0), "agents did not re-join"
        assert fleet.processes.procs["agent-r1"].poll() is None and fleet.processes.procs["agent-r2"].poll() is None
        assert fleet.processes.crashed() == []


# ------------------------------------------------------------------ rogue command flood


@pytest.fixture
def sim_process(port, fleet, tmp_path):
    results = tmp_path / "sim.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarm", "sim", *TWO_ROBOTS.args(), "--duration", "14", "--results", str(results),
         "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast", "--fleet", fleet],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    yield proc, results
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


@pytest.mark.integration
def test_a_real_time_world_started_with_its_fleet_holds_its_clock_until_every_agent_is_up(port, fleet, tmp_path):
    """``swarm sim --start-with-fleet`` (what the launcher runs): robot states flow from the
    start, but the clock stays at 0 until both agents' liveliness tokens are up."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarm", "sim", *TWO_ROBOTS.args(), "--duration", "2", "--start-with-fleet",
         "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast", "--fleet", fleet],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        with Session(loopback(free_port(), (port,), fleet=fleet), "test") as session:
            watch = Watch(session)
            assert wait_until(lambda: watch.last("r1") is not None and watch.last("r2") is not None, 60.0)
            first = session.announce("agent", "r1")
            time.sleep(1.5)
            assert watch.last("r1").sim_time_s == 0.0  # one agent of two: the world waits
            second = session.announce("agent", "r2")
            assert wait_until(lambda: watch.last("r1").sim_time_s > 0.5, 10.0)  # both up: it runs
            assert proc.wait(timeout=30) == 0
            del first, second
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


FLOOD_S = 4.0
FLOOD_RATE_HZ = 5000.0
AGENT_RATE_HZ = 20.0


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize("kind", ["flood", "garbage"])
def test_rogue_command_flood_neither_takes_over_nor_stalls_the_robot(sim_process, port, fleet, workers, kind):
    """The robot's agent (here the test, 20 Hz, walk straight at 0.3 m/s) commands r1; a
    rogue peer floods robots/r1/cmd at up to 5 kHz, with valid full-speed spinning walk
    commands (``flood``: rejected as ``foreign_source``) or hostile payloads (``garbage``:
    rejected by the codec). r1 never stands (the agent's commands keep arriving within the
    watchdog), does not turn, and the simulator keeps publishing state; the numbers are
    printed."""
    proc, results_path = sim_process
    with Session(loopback(free_port(), (port,), fleet=fleet), "agent-r1") as session:
        keys = session.keys
        watch = Watch(session)
        cmd = session.publisher(keys.robot("r1", "cmd"), Command, COMMAND)
        assert wait_until(lambda: watch.last("r1") is not None, 60.0), "simulator never published"
        sent = 0
        stop = threading.Event()

        def drive() -> None:  # the agent: 20 Hz from before the flood until after it
            nonlocal sent
            while not stop.is_set():
                cmd.publish(Command("r1", "walk", 0.3, 0.0, 0.0))
                sent += 1
                stop.wait(1.0 / AGENT_RATE_HZ)

        agent = threading.Thread(target=drive, daemon=True)
        agent.start()
        try:
            time.sleep(2.0)
            assert watch.last("r1").mode == "walk"
            yaw0 = watch.last("r1").rpy[2]
            link = {"listen": [f"tcp/127.0.0.1:{free_port()}"], "connect": [f"tcp/127.0.0.1:{port}"],
                    "multicast": False, "fleet": fleet}
            rogue = workers.start("reliability_peer.py", kind, "rogue", FLOOD_S, json.dumps(link), "r1", FLOOD_RATE_HZ)
            assert rogue.stdout.readline().strip() == "ready"
            t0 = time.monotonic()
            n0 = len(watch.samples["r1"])
            flood = json.loads(rogue.communicate(timeout=30)[0].strip().splitlines()[-1])
            wall = time.monotonic() - t0
            window = watch.samples["r1"][n0:]
        finally:
            stop.set()
            agent.join(5)
        assert flood["sent"] > 1000
        modes = {s.mode for _, s in window}
        sim_span = window[-1][1].sim_time_s - window[0][1].sim_time_s
        state_hz = len(window) / wall
        yaws = np.unwrap([yaw0] + [s.rpy[2] for _, s in window])
        yaw_change = float(np.max(np.abs(yaws - yaw0)))  # unwrapped: a full spin cannot hide
        top_speed = max(s.body_velocity[0] for _, s in window)
        rejected = (watch.world.latest().message.rejected or {}) if watch.world.latest() else {}
        print(f"flood {flood['rate_hz']:.0f} Hz ({flood['sent']} sent); r1 state {state_hz:.1f} Hz, "
              f"sim {sim_span / wall:.2f}x real time, modes {modes}, yaw change {yaw_change:.2f} rad, "
              f"top speed {top_speed:.2f} m/s, "
              f"rejected {rejected}")
        assert modes == {"walk"}, "r1 stood: the agent's commands were starved"
        assert yaw_change < 0.5, "r1 turned: it followed the rogue's spinning commands"
        assert top_speed < 0.6, "r1 sped up: it followed the rogue's full-speed commands (agent: 0.3 m/s)"
        assert state_hz > 10.0, "the simulator stalled under the flood"
        counted = rejected.get("foreign_source", 0) if kind == "flood" else sum(rejected.values())
        assert counted > 0.5 * flood["sent"]
    out, _ = proc.communicate(timeout=60)
    results = json.loads(results_path.read_text())
    commands = results["commands"]["r1"]
    print(f"agent commands sent {sent}, accepted by the driver {commands['accepted']}, "
          f"commanders {commands['commanders']}")
    assert commands["commanders"] == 1
    assert commands["accepted"] >= 0.9 * sent


# ------------------------------------------------------------------ supervision (the launcher)


@pytest.mark.integration
@pytest.mark.slow
def test_swarm_launch_restarts_a_killed_agent_and_its_robot_reaches_its_goal(tmp_path):
    """Real time, as ``swarm launch … --kill r1@2``: r1's agent is SIGKILLed 2 s in; the
    launcher restarts it 2 s later (RestartSec) and r1 walks on to its goal."""
    summary = launch_main(LaunchConfig(LANES, controller="analytic", dashboard=False, report_every_s=5.0,
                                       kills=(Kill(2.0, "r1"),), log_dir=tmp_path / "logs"))
    print({k: summary[k] for k in ("sim_time_s", "reached", "collisions", "agent_restarts", "partial")})
    assert summary["agent_restarts"] == {"r1": 1, "r2": 0} and summary["agents_given_up"] == []
    assert summary["kills"] == 1 and not summary["partial"] and summary["partial_reason"] is None
    assert summary["reached"] == 2 and summary["collisions"] == 0 and summary["falls"] == 0
    log_text = (tmp_path / "logs" / "agent-r1.log").read_text()
    assert log_text.count("agent r1 up") == 2 and "restarted by its supervisor" in log_text


@pytest.mark.integration
@pytest.mark.slow
def test_a_crash_looping_agent_is_given_up_while_the_rest_finish(tmp_path):
    """Lockstep, as ``swarm eval``: r1's agent is killed every time it is up (a kill every
    0.5 s of simulated time from 2 s); with a start limit of 3 starts it is given up after
    its second restart, its robot stands in its lane, and r2 still reaches its goal. The
    world never waits for the dead agent: it steps on, counting those ticks."""
    crash_loop = tuple(Kill(2.0 + 0.5 * k, "r1") for k in range(40))
    report = eval_main(EvalConfig(LANES, controller="analytic", kills=crash_loop, log_dir=tmp_path / "logs",
                                  restart=RestartPolicy(delay_s=0.5, burst=3)))
    print({k: report[k] for k in ("sim_time_s", "wall_time_s", "at_goal", "agent_restarts", "ticks_without_agent")})
    assert report["agents_given_up"] == ["r1"] and report["agent_restarts"] == {"r1": 2, "r2": 0}
    events = [e["event"] for e in report["supervision_events"]]
    assert events == ["crashed", "restarted", "crashed", "restarted", "crashed", "given up"]
    assert sum(k["outcome"] == "killed" for k in report["kills"]) == 3
    assert report["at_goal"] == {"r1": False, "r2": True} and report["collisions"] == 0
    assert not report["partial"] and report["sim_time_s"] == pytest.approx(40.0)  # on to the time limit
    assert report["ticks_without_agent"]["r2"] == 0 and report["ticks_without_agent"]["r1"] > 100


@pytest.mark.integration
@pytest.mark.slow
def test_killing_the_simulator_gives_a_partial_not_an_empty_eval_json(tmp_path):
    out, record = tmp_path / "eval.json", tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-m", "swarm", "eval", *LANES.args(), "--controller", "analytic",
                           "--kill", "sim@3", "--json", str(out), "--record", str(record)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]  # written, but not a full run
    report = json.loads(out.read_text())
    assert report["partial"] and report["partial_reason"] == "the simulator died (killed by SIGKILL)"
    assert report["sim_time_s"] == pytest.approx(3.0, abs=0.2) and not report["success"]
    for key in ("collisions", "falls", "min_separation_m", "min_clearance_m", "reached", "robot_robot_collisions"):
        assert report[key] is not None, key
    assert report["collisions"] == 0 and report["contact_events"] == [] and report["reached"] == 0
    assert set(report["final_poses"]) == {"r1", "r2"} and report["final_poses"]["r1"][0] > -2.0  # it walked
    (kill,) = report["kills"]
    assert kill["target"] == "sim" and kill["outcome"] == "killed" and kill["sim_time_s"] <= report["sim_time_s"]
    assert recording_metadata(record)  # written when the recording is closed: it was closed cleanly


@pytest.mark.integration
@pytest.mark.slow
def test_a_run_stopped_early_reports_what_the_simulator_measured_as_partial(tmp_path):
    """As Ctrl-C does: the run is stopped 2 s into simulated time; closing sends SIGTERM
    and the simulator writes its results up to there, which the run reports."""
    spec = LocalFleetSpec(LANES, lockstep=False, agents=AgentOptions(controller="analytic"),
                          sim_results=tmp_path / "sim.json")
    stop = threading.Event()
    with FleetRun(spec, "test") as run:
        threading.Thread(target=lambda: wait_until(lambda: (run.truth.sim_time_s() or 0.0) >= 2.0, 120.0)
                         and stop.set(), daemon=True).start()
        outcome = run.run(stop=stop)
    assert outcome.partial and outcome.reason == "stopped"
    assert (tmp_path / "sim.json").exists()  # the simulator's own, written on SIGTERM
    results = run.results()
    assert 2.0 <= results["sim_time_s"] < 20.0 and results["ground_truth"]["collisions"] == 0
    assert results["reached"] == 0 and set(results["final_poses"]) == {"r1", "r2"}

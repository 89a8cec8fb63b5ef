"""The driver's protective stop: its field geometry and hold, then the real driver over a
real MuJoCo world (a robot walked at full speed into a box, along a wall, turning beside
one, with its scan gone), commanded tick by tick as the lockstep simulator does."""

from __future__ import annotations

import math
import uuid

import numpy as np
import pytest

from conftest import free_port
from scenarios.model import ROBOT_FOOTPRINTS, Box, RobotSpec, Scenario
from scenarios.model import World as Arena
from simhost.driver import DriverConfig
from simhost.host import SimRobotDriver
from simhost.protective_stop import (Footprint, ProtectiveStop, ProtectiveStopMonitor, in_stop_field,
                                     turn_blocked)
from simhost.world import World
from swarmlink import Received, Session, loopback
from swarmlink.codec import Header
from swarmlink.messages import Command, Scan

XG_LIKE = Footprint(front=0.22, rear=0.39, half_width=0.15)
ON = ProtectiveStop(enabled=True)
FORWARD = np.array((1.0, 0.0))


def _scan_of(*points: tuple[float, float], beams: int = 360, range_max: float = 8.0) -> Scan:
    """A body-frame scan whose beams return at ``points`` (nearest beam each), else nothing."""
    increment = 2 * math.pi / beams
    ranges = [range_max] * beams
    for x, y in points:
        k = round((math.atan2(y, x) + math.pi) / increment) % beams
        ranges[k] = min(ranges[k], math.hypot(x, y))
    return Scan("a", 0.0, -math.pi, increment, range_max, tuple(ranges))


# ------------------------------------------------------------------ geometry and state


def test_the_field_grows_with_speed_and_lies_ahead_of_the_motion():
    assert ON.stop_distance(1.0) == pytest.approx(0.1 + 0.2 + 0.5)
    assert ON.stop_distance(0.0) == pytest.approx(0.1)
    wall_ahead = np.array([[0.22 + 0.5, y] for y in np.linspace(-0.5, 0.5, 11)])
    assert in_stop_field(wall_ahead, XG_LIKE, FORWARD, ON.stop_distance(1.0), 0.05)  # full speed: 0.8 m
    assert not in_stop_field(wall_ahead, XG_LIKE, FORWARD, ON.stop_distance(0.3), 0.05)  # 0.3 m/s: 0.2 m
    assert not in_stop_field(wall_ahead, XG_LIKE, -FORWARD, ON.stop_distance(1.0), 0.05)  # backing away
    side_wall = np.array([[x, 0.15 + 0.08] for x in np.linspace(-1.0, 2.0, 31)])
    assert not in_stop_field(side_wall, XG_LIKE, FORWARD, ON.stop_distance(1.0), 0.05)  # alongside
    assert in_stop_field(side_wall, XG_LIKE, np.array((0.0, 1.0)), ON.stop_distance(0.3), 0.05)  # sideways into it
    behind = np.array([[-0.39 - 0.3, 0.0]])
    assert in_stop_field(behind, XG_LIKE, -FORWARD, ON.stop_distance(0.5), 0.05)
    assert not in_stop_field(np.zeros((0, 2)), XG_LIKE, FORWARD, 1.0, 0.05)


def test_turning_in_place_is_blocked_only_when_the_turning_body_would_reach_something():
    beside = np.array([[x, 0.15 + 0.08] for x in np.linspace(-1.0, 1.0, 41)])  # 8 cm off the left side
    assert turn_blocked(beside, XG_LIKE, ON.stop_angle(1.5), 0.05)  # the long body swings into it
    assert turn_blocked(beside, XG_LIKE, -ON.stop_angle(1.5), 0.05)
    far_ahead = np.array([[0.45, y] for y in np.linspace(-1.0, 1.0, 41)])  # room to turn round
    assert not turn_blocked(far_ahead, XG_LIKE, ON.stop_angle(1.5), 0.05)
    ahead_left = np.array([[0.28, 0.05]])  # just ahead of the grown front face, left of centre
    assert turn_blocked(ahead_left, XG_LIKE, -ON.stop_angle(0.5), 0.05)  # turning right sweeps the face into it
    assert not turn_blocked(ahead_left, XG_LIKE, ON.stop_angle(0.5), 0.05)  # turning left sweeps it away
    touching = np.array([[0.0, 0.17]])  # already inside the margin: no way to tell which way is away
    assert not turn_blocked(touching, XG_LIKE, ON.stop_angle(1.5), 0.05)


def test_activations_are_rising_edges_released_after_the_hold():
    stop = ProtectiveStopMonitor(ON, XG_LIKE)
    box = _scan_of(*[(0.6, y) for y in np.linspace(-0.3, 0.3, 7)])
    clear = _scan_of()
    # last seen at t = 0.1: translation stays stopped for hold_s (0.3 s), then goes
    for t, scan, expect in ((0.0, box, 0.0), (0.1, box, 0.0), (0.2, clear, 0.0), (0.3, clear, 0.0),
                            (0.35, clear, 0.0), (0.45, clear, 0.8)):
        stop.observe_scan(scan, t)
        assert stop.gate(0.8, 0.0, 0.3, t)[0] == expect, t
    assert stop.activations == 1 and stop.reasons == {"field": 1} and not stop.engaged
    stop.observe_scan(box, 0.6)
    assert stop.gate(0.8, 0.0, 0.0, 0.6) == (0.0, 0.0, 0.0)
    assert stop.activations == 2


def test_a_stopped_robot_may_still_turn_away_in_place():
    stop = ProtectiveStopMonitor(ON, XG_LIKE)
    stop.observe_scan(_scan_of(*[(0.6, y) for y in np.linspace(-0.3, 0.3, 7)]), 0.0)
    assert stop.gate(0.8, 0.0, 1.0, 0.0) == (0.0, 0.0, 1.0)


def test_walking_beside_a_wall_goes_straight_on_but_may_not_swing_the_rear_into_it():
    stop = ProtectiveStopMonitor(ON, XG_LIKE)
    stop.observe_scan(_scan_of(*[(x, 0.15 + 0.08) for x in np.linspace(-1.0, 1.0, 41)]), 0.0)
    assert stop.gate(0.5, 0.0, 0.0, 0.0) == (0.5, 0.0, 0.0)
    assert stop.gate(0.5, 0.0, -0.5, 0.1) == (0.5, 0.0, 0.0)  # steering away swings the rear knees in
    assert stop.gate(0.5, 0.0, -0.5, 0.2) == (0.5, 0.0, 0.0)  # a blocked turn never stops the walk
    assert stop.gate(0.5, 0.0, 0.0, 0.3) == (0.5, 0.0, 0.0)
    assert stop.reasons == {"turn": 1}


def test_no_fresh_scan_stops_all_motion_and_a_standing_command_counts_nothing():
    stop = ProtectiveStopMonitor(ON, XG_LIKE)
    assert stop.gate(0.0, 0.0, 0.0, 0.0) == (0.0, 0.0, 0.0) and stop.activations == 0
    assert stop.gate(0.5, 0.0, 0.5, 0.0) == (0.0, 0.0, 0.0)  # never had a scan
    assert stop.reasons == {"stale_scan": 1}
    stop.observe_scan(_scan_of(), 1.0)
    assert stop.gate(0.5, 0.0, 0.5, 1.0) == (0.5, 0.0, 0.5)  # a fresh, clear scan: all passes
    assert stop.gate(0.5, 0.0, 0.5, 1.0 + ON.scan_timeout_s - 0.01) == (0.5, 0.0, 0.5)
    assert stop.gate(0.5, 0.0, 0.5, 1.0 + ON.scan_timeout_s + 0.01) == (0.0, 0.0, 0.0)
    assert stop.reasons == {"stale_scan": 2}


def test_nothing_non_finite_gets_through():
    stop = ProtectiveStopMonitor(ON, XG_LIKE)
    stop.observe_scan(_scan_of(), 0.0)
    stop.observe_speed((float("nan"), 0.0, 0.0))  # a broken estimate falls back to the commanded speed
    assert stop.gate(0.5, 0.0, 0.0, 0.0) == (0.5, 0.0, 0.0)
    assert stop.gate(float("nan"), 0.0, 0.0, 0.1) == (0.0, 0.0, 0.0)
    assert stop.gate(0.5, float("inf"), 0.0, 0.2) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        ProtectiveStop(enabled=True, brake_decel=0.0)
    with pytest.raises(ValueError):
        ProtectiveStop(enabled=True, reaction_s=float("nan"))
    with pytest.raises(ValueError):
        Footprint(0.2, float("nan"), 0.1)


# ------------------------------------------------------------------ real driver, real world


class Rig:
    """One robot in a MuJoCo world behind its real driver, commanded once per 0.1 s tick
    (publish state and scan, command, service, step: the lockstep simulator's order)."""

    def __init__(self, scenario: Scenario, stop: ProtectiveStop, scans: bool = True) -> None:
        self.world = World(scenario)
        self.session = Session(loopback(free_port(), fleet="t" + uuid.uuid4().hex[:10]), "test")
        self.driver = SimRobotDriver(self.session, self.world, "a", DriverConfig(protective_stop=stop))
        self.scans = scans
        self.tick = 0
        self.applied: list[tuple[float, float, float]] = []
        self.world.step(0.5)  # settle standing

    def run(self, seconds: float, vx: float = 0.0, vy: float = 0.0, wz: float = 0.0) -> None:
        end = self.world.time + seconds
        while self.world.time < end - 1e-9:
            self.driver.publish_state()
            if self.scans:
                self.driver.publish_scan()
            header = Header("swarm.Command", 1, self.tick + 1, 0.0, "agent-a", 1)
            self.driver._on_command(Received("cmd", Command("a", "walk", vx, vy, wz, self.tick), header, 0.0))
            applied = self.driver.service()
            self.applied.append((applied.vx, applied.vy, applied.wz))
            self.world.step(0.1)
            self.tick += 1

    @property
    def pose(self) -> np.ndarray:
        return self.world.poses()[0]

    def close(self) -> None:
        self.session.close()
        self.world.close()


@pytest.fixture
def rig():
    made: list[Rig] = []

    def make(*obstacles: Box, stop: ProtectiveStop = ON, scans: bool = True) -> Rig:
        made.append(Rig(Scenario("pstop", robots=(RobotSpec("a"),), world=Arena(walls=False, boxes=obstacles)),
                        stop, scans))
        return made[-1]

    yield make
    for r in made:
        r.close()


WALL_AHEAD = Box(centre=(2.5, 0.0), half_size=(0.2, 1.0))  # its face 2.3 m ahead of the trunk centre


@pytest.mark.parametrize("enabled", [True, False])
def test_full_speed_at_a_box_stops_short_with_the_stop_and_hits_it_without(rig, enabled):
    r = rig(WALL_AHEAD, stop=ProtectiveStop(enabled=enabled))
    r.run(5.0, vx=1.0)
    gt = r.world.ground_truth_summary()
    if enabled:
        assert gt.collisions == 0 and r.driver.protective_stops >= 1
        assert r.driver.protective_stop.reasons["field"] >= 1
        assert gt.min_body_clearance_m > 0.05  # no part of the body came near the box
        assert all(math.isfinite(v) for cmd in r.applied for v in cmd)
    else:
        assert gt.robot_obstacle_collisions >= 1 and gt.min_body_clearance_m <= 0.0
        assert r.driver.protective_stops == 0 and r.driver.protective_stop is None


def test_a_stopped_robot_turns_away_and_walks_off(rig):
    r = rig(WALL_AHEAD)
    r.run(4.0, vx=1.0)
    assert r.driver.protective_stop.engaged
    stopped = r.pose.copy()
    r.run(1.6, wz=1.0)
    assert r.pose[2] - stopped[2] > 1.0  # turned in place, a quarter turn
    r.run(2.0, vx=0.5)
    assert r.world.ground_truth_summary().collisions == 0
    assert r.pose[1] - stopped[1] > 0.5  # and walked off along the wall


def test_walking_along_a_wall_is_not_stopped(rig):
    r = rig(Box(centre=(2.5, 0.4), half_size=(3.0, 0.1)))  # its face 0.3 m left of the path
    r.run(4.0, vx=1.0)
    assert r.driver.protective_stops == 0 and r.pose[0] > 2.5
    assert r.world.ground_truth_summary().collisions == 0


@pytest.mark.parametrize("enabled", [True, False])
def test_turning_in_place_beside_a_wall_is_held_with_the_stop_and_swings_into_it_without(rig, enabled):
    r = rig(Box(centre=(0.0, 0.35), half_size=(1.0, 0.1)), stop=ProtectiveStop(enabled=enabled))  # 0.25 m left
    r.run(3.0, wz=1.5)
    gt = r.world.ground_truth_summary()
    if enabled:
        assert gt.collisions == 0 and gt.min_body_clearance_m > 0.0 and abs(r.pose[2]) < 0.15
        assert r.driver.protective_stop.reasons == {"turn": 1}
    else:
        assert gt.robot_obstacle_collisions >= 1 and gt.contact_events[0].part == "leg"


def test_a_robot_without_fresh_scans_does_not_move(rig):
    blind = rig(scans=False)
    blind.run(2.0, vx=0.8, wz=0.5)
    assert np.hypot(*blind.pose[:2]) < 0.1 and abs(blind.pose[2]) < 0.1
    assert blind.applied and set(blind.applied) == {(0.0, 0.0, 0.0)}
    assert blind.driver.protective_stop.reasons == {"stale_scan": 1}


def test_a_scan_that_falls_silent_stops_a_walking_robot(rig):
    r = rig()
    r.run(1.5, vx=0.8)
    assert r.driver.protective_stops == 0
    r.scans = False
    r.run(0.3, vx=0.8)  # within scan_timeout_s the last scan still counts
    r.run(1.2, vx=0.8)
    assert r.applied[-1] == (0.0, 0.0, 0.0) and r.driver.protective_stop.reasons == {"stale_scan": 1}
    x = r.pose[0]
    r.run(1.0, vx=0.8)
    assert abs(r.pose[0] - x) < 0.05  # stood still


def test_with_nothing_in_range_the_stop_changes_nothing(rig):
    """Enabled but clear, the driver applies the commands untouched: the same trajectory
    bit for bit as with the stop off."""
    poses = []
    for stop in (ProtectiveStop(enabled=False), ON):
        r = rig(stop=stop)
        r.run(1.0, vx=0.6, wz=0.4)
        r.run(1.0, vx=0.3, vy=0.2)
        poses.append(r.pose.copy())
        assert r.driver.protective_stops == 0
    assert np.array_equal(poses[0], poses[1])


def test_the_stop_needs_the_robots_footprint():
    from simhost.driver import RobotDriver

    class Bare(RobotDriver):
        def read_state(self):
            raise NotImplementedError

        def read_scan(self):
            return None

        def send_velocity(self, mode, vx, vy, wz):
            pass

    with Session(loopback(free_port(), fleet="t" + uuid.uuid4().hex[:10]), "test") as session:
        with pytest.raises(ValueError, match="footprint"):
            Bare(session, "a", lambda: 0.0, DriverConfig(protective_stop=ON))
        assert Bare(session, "b", lambda: 0.0).protective_stops == 0


def test_the_footprint_is_measured_from_the_robot_model_legs_included():
    sc = Scenario("fp", robots=(RobotSpec("a", "xg", (0.0, 0.0, 0.7)), RobotSpec("b", "xg-black", (3.0, 0.0, 0.0))),
                  world=Arena(walls=False))
    with World(sc) as w:
        xg, black = w.footprint("a"), w.footprint("b")
    assert 0.19 <= xg.front < 0.26 and 0.3 < xg.rear < 0.45 and 0.095 < xg.half_width < 0.17  # trunk 0.38 x 0.19
    assert black.half_width > xg.half_width and black.front > xg.front  # XG Black: wider, longer
    # The controller's footprint barrier uses the per-type table: it must cover the model
    # (measured from geom boxes, so a little larger at yaw 0 than at 0.7 rad).
    for measured, table in ((xg, ROBOT_FOOTPRINTS["xg"]), (black, ROBOT_FOOTPRINTS["xg-black"])):
        for side in ("front", "rear", "half_width"):
            assert 0.0 <= getattr(table, side) - getattr(measured, side) <= 0.015, side

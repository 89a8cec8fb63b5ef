"""Locomotion on real legs: tracking from displacement, falls, mode sequences, kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import needs_go2
from scenarios.model import RobotSpec, Scenario
from scenarios.model import World as Arena
from simhost import kinematics
from simhost.bench import BenchConfig, main as bench_main
from simhost.robots import GO2, XG, XG_BLACK, robot_type
from simhost.world import World


def _world(*robots: RobotSpec) -> World:
    return World(Scenario(name="gait", robots=tuple(robots), world=Arena(walls=False, size=(80, 80))))


def test_leg_ik_inverts_fk_for_every_type():
    rng = np.random.default_rng(3)
    geom = kinematics.LegGeometry.from_types([XG, XG_BLACK, GO2])
    q = np.stack(
        (rng.uniform(-0.5, 0.5, (3, 4)), rng.uniform(0.2, 1.5, (3, 4)), rng.uniform(-2.5, -1.0, (3, 4))),
        axis=-1,
    )
    assert np.allclose(kinematics.inverse(kinematics.forward(q, geom), geom), q, atol=1e-9)
    far = np.full((3, 4, 3), 5.0)  # unreachable: clamped, never NaN
    assert np.all(np.isfinite(kinematics.inverse(far, geom)))


def test_analytic_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    geom = kinematics.LegGeometry.from_types([XG, XG_BLACK])
    q = rng.uniform(-1.0, 1.0, (2, 4, 3))
    jac = kinematics.jacobian(q, geom)
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = 1e-6
        fd = (kinematics.forward(q + dq, geom) - kinematics.forward(q - dq, geom)) / 2e-6
        assert np.allclose(jac[..., j], fd, atol=1e-8)


def _mean_velocity(w: World, rid: str, seconds: float, step: float = 0.05) -> tuple[float, float, float]:
    """Body-frame mean (vx, vy) m/s and yaw rate rad/s from actual displacement."""
    i = w.index(rid)
    prev = w.poses()[i]
    disp = np.zeros(2)
    turn = 0.0
    for _ in range(int(round(seconds / step))):
        w.step(step)
        pose = w.poses()[i]
        dth = (pose[2] - prev[2] + np.pi) % (2 * np.pi) - np.pi
        mid = prev[2] + dth / 2
        d = pose[:2] - prev[:2]
        disp += (np.cos(mid) * d[0] + np.sin(mid) * d[1], -np.sin(mid) * d[0] + np.cos(mid) * d[1])
        turn += dth
        prev = pose
    return disp[0] / seconds, disp[1] / seconds, turn / seconds


@pytest.mark.parametrize(
    "rtype,cmd",
    [("xg", (0.8, 0.0, 0.0)), ("xg", (0.3, 0.2, 0.8)), ("xg", (-0.3, -0.1, -0.6)), ("xg-black", (0.6, 0.1, 0.5)),
     pytest.param("go2", (0.8, 0.0, 0.0), marks=needs_go2), pytest.param("go2", (-0.3, 0.2, -0.8), marks=needs_go2)],
)
def test_walk_tracks_command_from_displacement(rtype, cmd):
    with _world(RobotSpec("a", rtype)) as w:
        w.set_command("a", "walk", *cmd)
        w.step(2.5)  # slew + trim settle
        vx, vy, wz = _mean_velocity(w, "a", 2.5)
        assert w.robot_state("a").error == "none"
    assert np.hypot(vx - cmd[0], vy - cmd[1]) < 0.08
    assert abs(wz - cmd[2]) < 0.08


def test_random_command_tracking_meets_target_on_a_short_bench():
    report = bench_main(BenchConfig(robots=3, duration_s=12.0, segment_s=4.0, seed=5))
    assert report["falls"] == 0 and report["collisions"] == 0
    assert report["tracking_error_mps"] <= 0.05
    assert report["tracking_error_radps"] <= 0.05


def test_shove_is_detected_as_one_fall():
    with _world(RobotSpec("a")) as w:
        w.set_command("a", "walk", 0.0, 0.0, 0.0)
        w.step(1.0)
        assert w.robot_state("a").error == "none"
        w.push("a", (0.0, 4.0, 0.0))  # a hard sideways shove knocks it over
        w.step(1.0)
        s = w.robot_state("a")
        assert s.error == "fallen" and s.mode == "recovery"
        w.step(4.0)
        summary = w.ground_truth_summary()
    assert summary.falls == 1  # one episode, one fall, however long it lies there
    assert summary.fall_events[0].robot == "a" and 1.0 < summary.fall_events[0].time < 1.5


@pytest.mark.parametrize("rtype", ["xg", pytest.param("go2", marks=needs_go2)])
def test_recovery_stands_a_robot_up_from_its_belly(rtype):
    height = robot_type(rtype).stand_height
    with _world(RobotSpec("a", rtype)) as w:
        w.set_command("a", "damp")
        w.step(1.5)
        w.set_command("a", "recovery")
        w.step(1.0)
        assert w.robot_state("a").mode == "recovery"
        w.step(3.5)
        s = w.robot_state("a")
        assert s.mode == "stand" and s.error == "none"
        assert abs(s.position[2] - height) < 0.02


def test_robot_on_its_back_reports_not_upright():
    with _world(RobotSpec("a")) as w:
        w.set_command("a", "walk", 0.0, 0.0, 0.0)
        w.step(1.0)
        w.push("a", (0.0, -6.0, 0.0))
        w.step(3.0)
        s = w.robot_state("a")
    assert abs(s.rpy[0]) > 2.0  # upside down
    assert s.mode == "recovery" and s.error == "not-upright"


@pytest.mark.parametrize("rtype", ["xg", pytest.param("go2", marks=needs_go2)])
def test_damp_collapses_and_stand_up_recovers(rtype):
    height = robot_type(rtype).stand_height
    with _world(RobotSpec("a", rtype)) as w:
        w.set_command("a", "damp")
        w.step(2.0)
        assert w.robot_state("a").position[2] < 0.6 * height
        w.set_command("a", "walk", 0.5, 0.0, 0.0)  # refused while lying
        w.step(0.2)
        assert w.robot_state("a").mode == "damp"
        w.set_command("a", "stand-up")
        w.step(3.0)
        s = w.robot_state("a")
        assert s.mode == "stand" and abs(s.position[2] - height) < 0.02
        assert w.ground_truth_summary().falls == 0  # a commanded collapse is not a fall


@pytest.mark.parametrize("rtype", ["xg", pytest.param("go2", marks=needs_go2)])
def test_stand_down_lowers_and_stays_down(rtype):
    with _world(RobotSpec("a", rtype)) as w:
        w.set_command("a", "stand-down")
        w.step(2.5)
        s = w.robot_state("a")
        assert s.mode == "stand-down" and s.position[2] < 0.15
        assert abs(s.rpy[0]) < 0.1 and abs(s.rpy[1]) < 0.1


@pytest.mark.parametrize("rtype", ["xg", pytest.param("go2", marks=needs_go2)])
def test_stand_after_walk_stops_stepping_and_holds_still(rtype):
    with _world(RobotSpec("a", rtype)) as w:
        w.set_command("a", "walk", 0.6, 0.0, 0.3)
        w.step(2.0)
        w.set_command("a", "stand")
        w.step(3.0)
        assert not w.gait.stepping[0]
        p0 = np.array(w.robot_state("a").position)
        w.step(1.0)
        s = w.robot_state("a")
        assert all(s.foot_contacts)
        assert np.linalg.norm(np.array(s.position) - p0) < 0.01

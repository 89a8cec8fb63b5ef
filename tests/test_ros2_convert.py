"""ros2bridge.convert: frame offsets, Twist, Odometry, REP-117 ranges, scan resampling (no ROS needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ros2bridge.convert import (FrameOffset, LaserScanFields, MalformedMessage, OdometryFields, ScanLayout,
                                laserscan_from_scan, odometry_from_state, rep117_ranges, resample_ranges,
                                scan_from_laserscan, state_from_odometry, twist_from_command)
from swarmlink.messages import Scan


def _yaw_quat_ros(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)


def _odom(x=0.0, y=0.0, yaw=0.0, vx=0.0, wz=0.0) -> OdometryFields:
    return OdometryFields((x, y, 0.3), _yaw_quat_ros(yaw), (vx, 0.0, 0.0), (0.0, 0.0, wz))


# ------------------------------------------------------------------ frame offset


def test_frame_offset_maps_odom_to_world_and_back():
    offset = FrameOffset(2.0, -1.0, math.pi / 2)
    # 1 m ahead in odom (odom x) is 1 m along world +y when the odom frame is turned 90°.
    x, y, yaw = offset.to_world(1.0, 0.0, 0.0)
    assert (x, y, yaw) == pytest.approx((2.0, 0.0, math.pi / 2))
    assert offset.to_odom(x, y, yaw) == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):
        pose = tuple(rng.uniform(-5, 5, 2)) + (rng.uniform(-math.pi, math.pi),)
        back = offset.to_odom(*offset.to_world(*pose))
        assert back[:2] == pytest.approx(pose[:2], abs=1e-9)
        assert math.cos(back[2] - pose[2]) == pytest.approx(1.0)


def test_frame_offset_parse_and_errors():
    offset = FrameOffset.parse(" 2.5, -1 ,1.5708")
    assert offset == FrameOffset(2.5, -1.0, 1.5708)
    assert FrameOffset.parse(offset.text()) == offset
    for bad in ("1,2", "a,b,c", "1,2,3,4", "nan,0,0"):
        with pytest.raises(ValueError, match="frame offset"):
            FrameOffset.parse(bad)


def test_state_from_odometry_in_world_frame():
    offset = FrameOffset(5.0, 0.0, math.pi)  # robot switched on at (5, 0) facing -x
    state = state_from_odometry(_odom(x=1.0, yaw=0.25, vx=0.4, wz=0.1), offset, "r1", 12.5, mode="walk")
    assert state.position == pytest.approx((4.0, 0.0, 0.3), abs=1e-12)
    assert state.rpy[2] == pytest.approx(0.25 + math.pi - 2 * math.pi)
    # the quaternion is the world-frame heading too
    w, _, _, z = state.quaternion
    assert 2 * math.atan2(z, w) == pytest.approx(0.25 + math.pi)
    assert state.body_velocity == (0.4, 0.0, 0.0)  # body frame: the offset does not turn it
    assert state.yaw_rate == 0.1 and state.mode == "walk" and state.sim_time_s == 12.5


def test_odometry_round_trip_through_the_simulator_side():
    offset = FrameOffset(-3.0, 2.0, 0.7)
    state = state_from_odometry(_odom(x=1.5, y=-0.5, yaw=2.0, vx=0.3, wz=-0.2), offset, "r1", 0.0)
    again = state_from_odometry(odometry_from_state(state, offset), offset, "r1", 0.0)
    assert again.position == pytest.approx(state.position)
    assert again.rpy == pytest.approx(state.rpy)
    assert again.quaternion == pytest.approx(state.quaternion)


@pytest.mark.parametrize("odom, reason", [
    (OdometryFields((math.nan, 0.0, 0.0), (0, 0, 0, 1), (0, 0, 0), (0, 0, 0)), "odom_non_finite"),
    (OdometryFields((0.0, 0.0, 0.0), (0, 0, 0, 1), (math.inf, 0, 0), (0, 0, 0)), "odom_non_finite"),
    (OdometryFields((0.0, 0.0, 0.0), (0, 0, 0, 0), (0, 0, 0), (0, 0, 0)), "odom_bad_orientation"),
])
def test_bad_odometry_is_malformed(odom, reason):
    with pytest.raises(MalformedMessage) as err:
        state_from_odometry(odom, FrameOffset(), "r1", 0.0)
    assert err.value.reason == reason


# ------------------------------------------------------------------ Twist


def test_twist_only_walk_moves():
    assert twist_from_command("walk", 0.5, -0.1, 0.3) == (0.5, -0.1, 0.3)
    for mode in ("stand", "damp", "stand-up", "stand-down", "recovery"):
        assert twist_from_command(mode, 0.5, 0.1, 0.3) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        twist_from_command("walk", math.nan, 0.0, 0.0)
    with pytest.raises(ValueError):
        twist_from_command("run", 0.0, 0.0, 0.0)


# ------------------------------------------------------------------ REP-117 and resampling


def test_rep117_range_rules():
    r = rep117_ranges([1.0, math.inf, -math.inf, math.nan, 0.01, 30.0, 12.0], range_min=0.1, range_max=20.0, out_max=8.0)
    assert r[0] == 1.0
    assert r[1] == 8.0  # +inf: no return
    assert r[2] == 0.1  # -inf: closer than range_min
    assert all(np.isnan(r[3:6]))  # NaN, below range_min, beyond range_max: discarded
    assert r[6] == 8.0  # a valid return beyond our range: no return for us


def test_resample_same_layout_is_identity():
    layout = ScanLayout(beams=180, range_max=8.0)
    ranges = np.linspace(0.5, 7.5, 180)
    out = resample_ranges(-math.pi, layout.increment, ranges, layout)
    assert out == pytest.approx(ranges)


def test_resample_finer_scan_takes_nearest_return_per_beam():
    layout = ScanLayout(beams=4, range_max=8.0)  # beams at -π, -π/2, 0, π/2
    # 16 beams from 0 counter-clockwise; one close return at +π/2 + a little
    ranges = np.full(16, 6.0)
    ranges[4] = 1.0  # exactly π/2
    ranges[5] = 0.7  # π/2 + π/8: nearest ours is π/2 still
    out = resample_ranges(0.0, 2 * math.pi / 16, ranges, layout)
    assert out[3] == 0.7 and out[2] == 6.0 and out[0] == 6.0


def test_resample_coarser_scan_and_narrow_field_of_view():
    layout = ScanLayout(beams=8, range_max=8.0)
    # 4 beams 90° apart: each covers its own beam and, within half its width, the neighbours
    out = resample_ranges(-math.pi, math.pi / 2, np.array([1.0, 2.0, 3.0, 4.0]), layout)
    assert out[0] == 1.0 and out[2] == 2.0 and out[1] == 1.0  # shared beam: the nearer
    # a 90° field of view ahead: everything behind reads no return
    fov = np.full(10, 2.0)
    out = resample_ranges(-math.pi / 4, (math.pi / 2) / 9, fov, layout)
    assert out[4] == 2.0  # straight ahead (angle 0 is beam 4 of [-π, π) in 8)
    assert out[0] == 8.0


def test_scan_from_laserscan_any_range_and_count():
    layout = ScanLayout()
    n = 720
    inc = 2 * math.pi / n
    ranges = [math.inf] * n
    ranges[n // 2] = 1.5  # straight ahead (angle_min -π)
    ranges[10] = math.nan
    fields = LaserScanFields(-math.pi, -math.pi + (n - 1) * inc, inc, 0.05, 30.0, ranges)
    scan, discarded = scan_from_laserscan(fields, layout, "r1", 3.0)
    assert discarded == 1
    assert len(scan.ranges) == 180 and scan.angle_min == -math.pi and scan.range_max == 8.0
    ahead = int(round(math.pi / layout.increment))
    assert scan.ranges[ahead] == 1.5
    assert sum(r < 8.0 for r in scan.ranges) == 1


@pytest.mark.parametrize("fields, reason", [
    (LaserScanFields(-math.pi, math.pi, 2 * math.pi / 360, 0.1, 10.0, [1.0] * 100), "scan_wrong_size"),
    (LaserScanFields(-math.pi, math.pi, 0.0, 0.1, 10.0, [1.0] * 360), "scan_malformed"),
    (LaserScanFields(math.nan, math.pi, 0.01, 0.1, 10.0, [1.0] * 360), "scan_malformed"),
    (LaserScanFields(-1.0, 1.0, 0.01, 5.0, 1.0, [1.0] * 201), "scan_malformed"),
    (LaserScanFields(0.0, 0.0, 0.01, 0.1, 10.0, []), "scan_wrong_size"),
])
def test_inconsistent_scans_are_malformed(fields, reason):
    with pytest.raises(MalformedMessage) as err:
        scan_from_laserscan(fields, ScanLayout(), "r1", 0.0)
    assert err.value.reason == reason


def test_laserscan_round_trip_of_the_simulator_scan():
    layout = ScanLayout()
    ranges = tuple([8.0] * 90 + [2.0] * 45 + [0.5] * 45)
    ours = Scan("r1", 1.0, -math.pi, layout.increment, 8.0, ranges)
    ros = laserscan_from_scan(ours, range_min=0.05)
    assert ros.ranges[0] == math.inf and ros.ranges[100] == 2.0
    back, discarded = scan_from_laserscan(ros, layout, "r1", 1.0)
    assert discarded == 0 and back.ranges == pytest.approx(ranges)


def test_a_clockwise_scan_lands_on_the_right_beams():
    """A scanner counting clockwise (negative increment) is read at its true angles."""
    layout = ScanLayout(beams=4, range_max=8.0)  # -π, -π/2, 0, π/2
    ranges = [math.inf] * 8
    ranges[2] = 1.0  # angle_min π/2... minus 2 * π/4: straight ahead
    fields = LaserScanFields(math.pi / 2, math.pi / 2 - 7 * math.pi / 4, -math.pi / 4, 0.1, 10.0, ranges)
    scan, _ = scan_from_laserscan(fields, layout, "r1", 0.0)
    assert scan.ranges == (8.0, 8.0, 1.0, 8.0)

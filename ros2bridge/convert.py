"""Conversions between ROS 2 messages' fields and our messages: pure functions, no rclpy.

Frames (REP-105): a ROS robot reports its pose in its own *odom* frame (it starts where
the robot was switched on); the fleet compares every robot in one *world* frame (map).
:class:`FrameOffset` is the fixed map→odom transform of one robot. *body* is the robot's
frame (``base_link``: x forward, y left, z up); Odometry's twist is in ``child_frame_id``,
which REP-105 makes the body frame. Units: m, rad, s, m/s, rad/s.

Ranges (REP-117): in a LaserScan, +inf means no return within range, -inf an object
closer than ``range_min``, NaN an erroneous reading; finite values outside
[range_min, range_max] are invalid too. Our :class:`swarmlink.messages.Scan` has no
invalid beams: a beam reads a range in [0, range_max], ``range_max`` for no return.

Messages travel here as small dataclasses of their fields (:class:`OdometryFields`,
:class:`LaserScanFields`), so every rule is testable without ROS; ``ros2bridge.driver``
and ``ros2bridge.sim`` copy them to and from the rclpy message objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from scenarios.geometry import wrap_angle
from swarmlink.messages import ERROR_NONE, ROBOT_MODES, RobotState, Scan

MAX_SCAN_BEAMS = 100_000  # more than any planar LiDAR sends: a corrupt message
_ANGLE_EPS = 1e-6  # rad: float round-off in angle_max - angle_min


class MalformedMessage(ValueError):
    """A ROS message we must drop; ``reason`` is the counter it is counted under."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


# ------------------------------------------------------------------ frame offset


@dataclass(frozen=True)
class FrameOffset:
    """The robot's odom frame in the world frame (map→odom): origin ``x``, ``y`` m, heading
    ``yaw`` rad. A robot whose odometry starts at zero where it was switched on has, as its
    offset, the world pose it was switched on at."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.x, self.y, self.yaw)):
            raise ValueError(f"frame offset must be finite, got {self.x}, {self.y}, {self.yaw}")

    @classmethod
    def parse(cls, text: str) -> "FrameOffset":
        """``"x,y,yaw"`` (m, m, rad), e.g. ``"2.5,-1,1.5708"``; ValueError otherwise."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) != 3:
            raise ValueError(f"frame offset expects x,y,yaw (m, m, rad), got {text!r}")
        try:
            return cls(*(float(p) for p in parts))
        except ValueError:
            raise ValueError(f"frame offset expects three numbers x,y,yaw (m, m, rad), got {text!r}") from None

    def text(self) -> str:
        """The form :meth:`parse` reads back to the identical offset."""
        return f"{self.x!r},{self.y!r},{self.yaw!r}"

    def to_world(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        """An odom-frame pose (m, m, rad) in the world frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return self.x + c * x - s * y, self.y + s * x + c * y, wrap_angle(yaw + self.yaw)

    def to_odom(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        """A world-frame pose (m, m, rad) in the odom frame (the inverse of :meth:`to_world`)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = x - self.x, y - self.y
        return c * dx + s * dy, -s * dx + c * dy, wrap_angle(yaw - self.yaw)


def start_offset(scenario, robot_id: str) -> FrameOffset:
    """The frame offset of a simulated robot's odometry (``swarm sim --ros2``): the robot's
    start pose in ``scenario`` (m, m, rad), where its odom frame begins."""
    x, y, yaw = scenario.robot(robot_id).start
    return FrameOffset(float(x), float(y), float(yaw))


# ------------------------------------------------------------------ quaternions


def rpy_from_quaternion(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, ZYX) of a unit quaternion."""
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def yaw_rotate(quaternion: Sequence[float], yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation about world z by ``yaw`` rad, then ``quaternion`` (w, x, y, z)."""
    cw, sw = math.cos(yaw / 2), math.sin(yaw / 2)
    w, x, y, z = quaternion
    return cw * w - sw * z, cw * x - sw * y, cw * y + sw * x, cw * z + sw * w


# ------------------------------------------------------------------ Twist


def twist_from_command(mode: str, vx: float, vy: float, wz: float) -> tuple[float, float, float]:
    """``geometry_msgs/Twist`` (linear.x, linear.y, angular.z) for a validated, clamped command.

    Only ``walk`` moves; every other mode is a zero twist: ``stand`` is what a ROS base
    does on a zero twist, while ``damp`` (motors off), ``stand-up``, ``stand-down`` and
    ``recovery`` have no ROS standard message (they are robot-specific services), so a
    ROS robot keeps standing. Non-finite values never leave here (ValueError)."""
    if mode not in ROBOT_MODES:
        raise ValueError(f"mode {mode!r} not in {ROBOT_MODES}")
    if not all(math.isfinite(v) for v in (vx, vy, wz)):
        raise ValueError(f"non-finite command {vx}, {vy}, {wz}")
    if mode != "walk":
        return 0.0, 0.0, 0.0
    return float(vx), float(vy), float(wz)


# ------------------------------------------------------------------ Odometry


@dataclass(frozen=True)
class OdometryFields:
    """What we use of ``nav_msgs/Odometry``: ``position`` (x, y, z) m and ``orientation``
    (x, y, z, w), ROS's order, of the body in the odom frame; ``linear`` (x, y, z) m/s and
    ``angular`` (x, y, z) rad/s, in the body frame (``child_frame_id``)."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    linear: tuple[float, float, float]
    angular: tuple[float, float, float]


def state_from_odometry(odom: OdometryFields, offset: FrameOffset, robot_id: str, time_s: float,
                        mode: str = "stand", error: int = ERROR_NONE) -> RobotState:
    """Our RobotState (world frame) from odometry (odom frame); MalformedMessage for a
    non-finite field or an orientation that is no rotation (norm far from 1).
    ``time_s``: the driver's clock; ``mode``: what the robot was last told to do."""
    values = (*odom.position, *odom.orientation, *odom.linear, *odom.angular)
    if not all(math.isfinite(v) for v in values):
        raise MalformedMessage("odom_non_finite", f"non-finite odometry {values}")
    qx, qy, qz, qw = odom.orientation
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not 0.9 < norm < 1.1:  # an all-zero quaternion (unset) or garbage, not round-off
        raise MalformedMessage("odom_bad_orientation", f"orientation quaternion of norm {norm:.3f}")
    q_odom = (qw / norm, qx / norm, qy / norm, qz / norm)
    roll, pitch, yaw_odom = rpy_from_quaternion(*q_odom)
    x, y, yaw = offset.to_world(odom.position[0], odom.position[1], yaw_odom)
    return RobotState(
        robot_id=robot_id,
        sim_time_s=float(time_s),
        mode=mode,
        error=error,
        position=(x, y, float(odom.position[2])),
        quaternion=yaw_rotate(q_odom, offset.yaw),
        rpy=(roll, pitch, yaw),
        body_velocity=tuple(float(v) for v in odom.linear),
        yaw_rate=float(odom.angular[2]),
    )


def odometry_from_state(state: RobotState, offset: FrameOffset) -> OdometryFields:
    """Odometry (odom frame) of our RobotState (world frame): the simulator's side."""
    x, y, _ = offset.to_odom(state.position[0], state.position[1], state.rpy[2])
    w, qx, qy, qz = yaw_rotate(state.quaternion, -offset.yaw)
    return OdometryFields(
        position=(x, y, float(state.position[2])),
        orientation=(qx, qy, qz, w),
        linear=tuple(float(v) for v in state.body_velocity),
        angular=(0.0, 0.0, float(state.yaw_rate)),
    )


# ------------------------------------------------------------------ LaserScan


@dataclass(frozen=True)
class LaserScanFields:
    """What we use of ``sensor_msgs/LaserScan``: beam k at ``angle_min + k *
    angle_increment`` rad (body frame, counter-clockwise), ``angle_max`` the last beam's
    angle, ranges in m read as REP-117 says (module docstring)."""

    angle_min: float
    angle_max: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: Sequence[float]


@dataclass(frozen=True)
class ScanLayout:
    """Our scan's layout: ``beams`` evenly over [-π, π) body frame, ``range_max`` m (the
    simulator's: 180 beams, 8 m)."""

    beams: int = 180
    range_max: float = 8.0

    def __post_init__(self) -> None:
        if self.beams < 1 or not (math.isfinite(self.range_max) and self.range_max > 0):
            raise ValueError(f"scan layout needs beams ≥ 1 and range_max > 0, got {self.beams}, {self.range_max}")

    @property
    def increment(self) -> float:
        return 2 * math.pi / self.beams


def check_laserscan(scan: LaserScanFields) -> None:
    """MalformedMessage unless the header fields are finite and sane and the number of
    ranges matches the angles ((angle_max - angle_min) / angle_increment + 1)."""
    head = (scan.angle_min, scan.angle_max, scan.angle_increment, scan.range_min, scan.range_max)
    if not all(math.isfinite(v) for v in head):
        raise MalformedMessage("scan_malformed", f"non-finite scan header {head}")
    if scan.angle_increment == 0.0 or not 0.0 <= scan.range_min < scan.range_max:
        raise MalformedMessage("scan_malformed", f"angle_increment {scan.angle_increment}, "
                                                 f"range [{scan.range_min}, {scan.range_max}]")
    n = len(scan.ranges)
    if not 1 <= n <= MAX_SCAN_BEAMS:
        raise MalformedMessage("scan_wrong_size", f"{n} ranges")
    expected = (scan.angle_max - scan.angle_min) / scan.angle_increment + 1
    # One beam of slack: drivers disagree whether angle_max is the last beam or one past it.
    if expected < 0 or abs(expected - n) > 1 + 1e-6 or abs(n - 1) * abs(scan.angle_increment) > 2 * math.pi + _ANGLE_EPS:
        raise MalformedMessage("scan_wrong_size", f"{n} ranges where the angles give {expected:.1f}")


def rep117_ranges(ranges: Sequence[float], range_min: float, range_max: float, out_max: float) -> np.ndarray:
    """Each beam read as REP-117 says, in our terms: a range in [0, ``out_max``] m, or NaN
    for a reading to discard. +inf (no return) and a return beyond ``out_max`` read
    ``out_max``; -inf (closer than ``range_min``) reads ``range_min``, the nearest place we
    can put it; NaN and finite values outside [range_min, range_max] are discarded."""
    r = np.asarray(ranges, dtype=float)
    out = np.full(r.shape, np.nan)
    valid = np.isfinite(r) & (r >= range_min) & (r <= range_max)
    out[valid] = np.minimum(r[valid], out_max)
    out[np.isposinf(r)] = out_max
    out[np.isneginf(r)] = min(range_min, out_max)
    return out


def resample_ranges(angle_min: float, angle_increment: float, ranges: np.ndarray, layout: ScanLayout) -> np.ndarray:
    """``ranges`` (m, NaN: discarded) at ``angle_min + k * angle_increment`` rad resampled to
    ``layout``: each of our beams takes the nearest return (min) of the input beams whose
    angular width covers it, conservative for obstacles; a beam no valid input covers (a
    narrower field of view, or discarded readings) reads ``range_max``, no return."""
    step = layout.increment
    n = len(ranges)
    angles = angle_min + angle_increment * np.arange(n)
    centre = np.round((np.mod(angles + math.pi, 2 * math.pi)) / step).astype(int) % layout.beams
    # An input beam coarser than ours covers our beams within half its width either side.
    spread = int(math.floor(abs(angle_increment) / (2 * step) + 1e-9))
    out = np.full(layout.beams, np.inf)
    valid = ~np.isnan(ranges)
    for shift in range(-spread, spread + 1):
        np.minimum.at(out, (centre[valid] + shift) % layout.beams, ranges[valid])
    out[~np.isfinite(out)] = layout.range_max
    return out


def scan_from_laserscan(scan: LaserScanFields, layout: ScanLayout, robot_id: str, time_s: float) -> tuple[Scan, int]:
    """(our Scan in ``layout``, how many input beams were discarded as invalid);
    MalformedMessage for a scan that does not describe itself consistently."""
    check_laserscan(scan)
    ranges = rep117_ranges(scan.ranges, scan.range_min, scan.range_max, layout.range_max)
    resampled = resample_ranges(scan.angle_min, scan.angle_increment, ranges, layout)
    ours = Scan(robot_id, float(time_s), -math.pi, layout.increment, layout.range_max,
                tuple(float(r) for r in resampled))
    return ours, int(np.isnan(ranges).sum())


def laserscan_from_scan(scan: Scan, range_min: float) -> LaserScanFields:
    """A LaserScan of our Scan (the simulator's side): beams at ``range_max`` are no return,
    +inf (REP-117); ``range_min`` m: the sensor's, readings below it become -inf."""
    ranges = np.asarray(scan.ranges, dtype=float)
    out = ranges.copy()
    out[ranges >= scan.range_max] = np.inf
    out[ranges < range_min] = -np.inf
    n = len(ranges)
    return LaserScanFields(
        angle_min=scan.angle_min,
        angle_max=scan.angle_min + (n - 1) * scan.angle_increment,
        angle_increment=scan.angle_increment,
        range_min=range_min,
        range_max=scan.range_max,
        ranges=tuple(float(r) for r in out),
    )

"""The driver's protective stop: a safety-laser-scanner style guard on the robot itself.

Independent of the agent and of the network, it reads only the robot's own scan, its
measured speed and the command the driver is about to apply, and zeroes the motion that
would run into something. Industrial mobile robots do the same with a safety scanner's
protective field; here it is defence in depth under the controller's own safety filter.

Rules (all geometry in the body frame: x forward, y left, origin at the trunk centre, m):

* **Translation.** A commanded planar velocity v (speed s = |v|, direction u) gets a stop
  field ahead of the footprint: along u from ``side_margin_m`` behind the footprint's
  leading edge to ``d_stop`` beyond it, d_stop = d0 + s'·t_react + s'²/(2·a_brake) with
  s' = max(s, measured speed); across u the footprint's extent plus ``side_margin_m`` each
  side. A scan point inside it zeroes vx and vy. Points beside or behind the body do not
  stop it: moving parallel to a wall, or away from something, stays allowed.
* **Turning.** Industrial practice stops all motion in the protective field, but a robot
  that may not turn can never leave (the agents' unicycle controller cannot reverse). So
  the yaw rate passes, also while translation is stopped, unless a scan point outside the
  footprint grown by ``side_margin_m`` would come inside it while the body turns about its
  centre through the stopping angle |wz|·t_react + wz²/(2·yaw_brake) + ``turn_margin_rad``
  in the commanded sense; then wz = 0 (translation is the field's business). Checked
  while walking too: a quadruped's rear knees swing out by about rear·Δθ whatever its speed.
* **Hold.** Translation stays zero until ``hold_s`` after the field last held a point,
  so the stop does not chatter at the field's edge. A blocked turn has no hold: wz is
  zeroed only while the turn is blocked.
* **No fresh scan** (none, or older than ``scan_timeout_s`` on the driver's clock) while
  the command would move the robot: fail-safe, all three velocities zero. A guard whose
  sensor went silent must assume the worst.

An activation is a rising edge of the stop (counted per reason: ``field``, ``turn``,
``stale_scan``, ``invalid``: a non-finite command, which the driver never passes on). The
output is always the command's own (finite) values or exact zeros.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from scenarios.model import Footprint
from swarmlink.messages import Scan

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class ProtectiveStop:
    """Configuration of the protective stop (see the module docstring for the rules).

    ``enabled``: off by default (benchmarks report the controller's own safety).
    Stop field: ``min_distance_m`` d0 beyond the footprint (m), ``reaction_s`` t_react (s:
    one control period plus the gait's lag), ``brake_decel`` a_brake (m/s², the gait's
    forward slew limit), ``side_margin_m`` (m). Turning: ``yaw_brake`` (rad/s², the gait's
    yaw slew limit), ``turn_margin_rad``. ``hold_s``: clear time before translation is
    released (s). ``scan_timeout_s``: a scan older than this is stale (s).
    ``moving_speed`` m/s and ``turning_rate`` rad/s: below these a command is no motion.
    """

    enabled: bool = False
    min_distance_m: float = 0.10
    reaction_s: float = 0.2
    brake_decel: float = 1.0
    side_margin_m: float = 0.05
    yaw_brake: float = 2.5
    turn_margin_rad: float = 0.1
    hold_s: float = 0.3
    scan_timeout_s: float = 0.3
    moving_speed: float = 0.02
    turning_rate: float = 0.02

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if name != "enabled" and not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"protective stop: {name} must be finite and >= 0, got {value!r}")
        for name in ("reaction_s", "brake_decel", "yaw_brake", "scan_timeout_s"):
            if getattr(self, name) == 0.0:
                raise ValueError(f"protective stop: {name} must be positive")

    def stop_distance(self, speed: float) -> float:
        """Field length beyond the footprint's leading edge (m) at ``speed`` (m/s)."""
        return self.min_distance_m + speed * self.reaction_s + speed * speed / (2.0 * self.brake_decel)

    def stop_angle(self, yaw_rate: float) -> float:
        """Angle (rad) the body may still turn through after a stop at ``yaw_rate`` (rad/s)."""
        w = abs(yaw_rate)
        return self.turn_margin_rad + w * self.reaction_s + w * w / (2.0 * self.yaw_brake)


@functools.lru_cache(maxsize=8)
def _beam_directions(angle_min: float, increment: float, beams: int) -> np.ndarray:
    """(B,2) body-frame unit vectors of a scan's beams (a scanner's beams do not change)."""
    angles = angle_min + increment * np.arange(beams)
    directions = np.column_stack((np.cos(angles), np.sin(angles)))
    directions.setflags(write=False)  # shared by every scan through the cache
    return directions


def scan_points(scan: Scan) -> np.ndarray:
    """(K,2) body-frame points (m) of the beams that returned (range below ``range_max``)."""
    ranges = np.asarray(scan.ranges, dtype=float)
    hit = np.isfinite(ranges) & (ranges < scan.range_max)
    directions = _beam_directions(scan.angle_min, scan.angle_increment, len(ranges))
    return directions[hit] * ranges[hit, None]


def in_stop_field(points: np.ndarray, footprint: Footprint, direction: np.ndarray, length: float,
                  margin: float) -> bool:
    """Whether any point (K,2, body frame m) lies in the field ahead of ``footprint`` along
    the unit ``direction``: from ``margin`` behind its leading edge to ``length`` beyond it,
    as wide as the footprint across ``direction`` plus ``margin`` each side."""
    if not len(points):
        return False
    across = np.array((-direction[1], direction[0]))
    corners = footprint.corners()
    lead = float((corners @ direction).max())
    side = corners @ across
    along_p, across_p = points @ direction, points @ across
    inside = ((along_p > lead - margin) & (along_p <= lead + length)
              & (across_p >= side.min() - margin) & (across_p <= side.max() + margin))
    return bool(inside.any())


def _inside_grown(points: np.ndarray, footprint: Footprint, margin: float) -> np.ndarray:
    """(...) whether each point (..., 2; body frame m) is inside the footprint grown by ``margin``."""
    x, y = points[..., 0], points[..., 1]
    return ((x <= footprint.front + margin) & (x >= -footprint.rear - margin)
            & (np.abs(y) <= footprint.half_width + margin))


def turn_blocked(points: np.ndarray, footprint: Footprint, angle: float, margin: float,
                 step_rad: float = 0.05) -> bool:
    """Whether turning the body about its centre by ``angle`` rad (signed, counter-clockwise
    positive) would bring a point now outside the footprint grown by ``margin`` inside it.
    Points already inside cannot tell which way is away, so they do not block a turn."""
    if not len(points):
        return False
    reach = float(np.hypot(max(footprint.front, footprint.rear), footprint.half_width)) + margin
    near = points[np.einsum("ij,ij->i", points, points) <= reach * reach]  # only these can be swept
    outside = near[~_inside_grown(near, footprint, margin)]
    if not len(outside):
        return False
    samples = max(1, math.ceil(abs(angle) / step_rad))
    phi = np.linspace(angle / samples, angle, samples)[:, None]
    # The body turned by phi sees a world-fixed point turned by -phi: (S,K,2) at once.
    c, s = np.cos(phi), np.sin(phi)
    x, y = outside[:, 0], outside[:, 1]
    turned = np.stack((c * x + s * y, c * y - s * x), axis=-1)
    return bool(_inside_grown(turned, footprint, margin).any())


class ProtectiveStopMonitor:
    """One robot's protective stop. Feed it scans (``observe_scan``) and measured speeds
    (``observe_speed``); ``gate`` the command once per driver cycle. Times are the driver's
    clock (s). ``activations``: rising edges; ``reasons``: activations by reason."""

    def __init__(self, config: ProtectiveStop, footprint: Footprint, robot_id: str = "") -> None:
        self.config = config
        self.footprint = footprint
        self.robot_id = robot_id
        self._points: np.ndarray | None = None
        self._scan_at: float | None = None
        self._speed = 0.0
        self._field_at: float | None = None  # when the stop field last held a point
        self._engaged = False
        self._restricted_at = 0.0  # when the stop last restricted a command
        self.activations = 0
        self.reasons: Counter[str] = Counter()

    @property
    def engaged(self) -> bool:
        """Whether the stop restricted a command within the last ``hold_s``."""
        return self._engaged

    def observe_scan(self, scan: Scan, now: float) -> None:
        """The robot's newest scan, read at ``now`` (driver clock, s)."""
        self._points = scan_points(scan)
        self._scan_at = now

    def observe_speed(self, body_velocity: tuple[float, ...]) -> None:
        """The measured body-frame velocity (vx, vy[, vz]) m/s; a non-finite one is ignored."""
        speed = math.hypot(body_velocity[0], body_velocity[1])
        self._speed = speed if math.isfinite(speed) else 0.0

    def _scan_fresh(self, now: float) -> bool:
        return self._scan_at is not None and now - self._scan_at <= self.config.scan_timeout_s

    def gate(self, vx: float, vy: float, wz: float, now: float) -> tuple[float, float, float]:
        """The command (body frame m/s, m/s, rad/s) with the motion the stop forbids zeroed."""
        cfg = self.config
        if not all(math.isfinite(v) for v in (vx, vy, wz)):
            self._update("invalid", now)  # the driver validates commands first: belt and braces
            return 0.0, 0.0, 0.0
        speed = math.hypot(vx, vy)
        translating, turning = speed > cfg.moving_speed, abs(wz) > cfg.turning_rate
        if not (translating or turning):
            self._update(None, now)
            return vx, vy, wz
        if not self._scan_fresh(now):
            self._update("stale_scan", now)
            return 0.0, 0.0, 0.0
        points = self._points if self._points is not None else np.zeros((0, 2))
        field = translating and in_stop_field(
            points, self.footprint, np.array((vx, vy)) / speed, cfg.stop_distance(max(speed, self._speed)),
            cfg.side_margin_m)
        if field:
            self._field_at = now
        stop_translation = field or self._field_holding(now)
        turn = turning and turn_blocked(points, self.footprint, math.copysign(cfg.stop_angle(wz), wz),
                                        cfg.side_margin_m)
        self._update("field" if field else "turn" if turn else None, now)
        if stop_translation:
            vx = vy = 0.0
        return vx, vy, (0.0 if turn else wz)

    def _field_holding(self, now: float) -> bool:
        """The field held a point less than ``hold_s`` ago: translation stays stopped."""
        return self._field_at is not None and now - self._field_at < self.config.hold_s

    def _update(self, reason: str | None, now: float) -> None:
        """Engage on ``reason`` (counting a rising edge); release once ``hold_s`` passed
        without one, so a restriction flickering on and off counts once."""
        if reason is not None:
            if not self._engaged:
                self.activations += 1
                self.reasons[reason] += 1
                log.info("%s: protective stop (%s) at %.2f s", self.robot_id, reason, now)
            self._engaged = True
            self._restricted_at = now
        elif self._engaged and now - self._restricted_at >= self.config.hold_s:
            self._engaged = False
            log.info("%s: protective stop released at %.2f s", self.robot_id, now)

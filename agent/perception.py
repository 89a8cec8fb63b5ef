"""From a planar range scan to world-frame obstacle points with velocities.

Steps per scan: beams -> world points within the sensing radius (beams at range_max hit
nothing and are dropped) -> points within ``neighbour_removal_radius_m`` of a known
neighbour centre removed (neighbours are handled from their published states) ->
clusters of consecutive beams (gap ``cluster_gap_m``) -> cluster velocities from centroid
tracking across scans -> down-sampling on a ``scan_voxel_m`` grid (the point nearest the
robot per cell) -> the ``max_obstacle_points`` nearest points.

Velocity estimation tracks small clusters only (extent up to ``cluster_max_extent_m``,
e.g. a pushed chair): the visible part of a wall changes as the robot moves, so its
centroid "moves" with the robot and is treated as static. For the same reason points on
the known map's static obstacles (within ``map_static_tolerance_m`` of a box's or
cylinder's surface) are static and left out of the clusters: a door post's end or a
cylinder's visible arc is a small cluster whose centroid slides as the robot walks past
it, and tracked it would read as an obstacle closing at up to 1 m/s (a door the robot
then cannot enter).

World frame, m, rad, s. Scan beam angles are in the body frame (x forward, y left).
"""

from __future__ import annotations

import bisect
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from agent.config import ControllerConfig
from scenarios.geometry import clearance_field
from scenarios.model import Box, Cylinder


@dataclass(frozen=True)
class Obstacles:
    """Obstacle points (M, 2) world m and their velocities (M, 2) world m/s."""

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    velocities: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        if np.shape(self.points) != np.shape(self.velocities):
            raise ValueError("points and velocities must have the same shape (M, 2)")


class PoseHistory:
    """The robot's recent poses (x m, y m, yaw rad, world frame) by time (s, the robot's
    clock), to place a scan where the robot stood when it was taken. In real time a scan
    is up to a scan period old when the agent uses it (10 Hz scans, an agent tick on its
    own phase), and meanwhile the robot has walked up to v_max x 0.1 s and turned up to
    omega_max x 0.1 s (0.15 rad: 15 cm at a point 1 m away): projected from the current
    pose, the obstacles would sit that much off. Thread-safe (fed from a subscription
    callback)."""

    def __init__(self, span_s: float = 1.0) -> None:
        self.span_s = span_s
        self._times: list[float] = []
        self._poses: list[tuple[float, float, float]] = []
        self._lock = threading.Lock()

    def add(self, t: float, pose: tuple[float, float, float]) -> None:
        """Record ``pose`` at time t s; a time earlier than the last (the clock restarted,
        e.g. a new simulator) starts the history over."""
        if not (math.isfinite(t) and all(math.isfinite(v) for v in pose)):
            return
        with self._lock:
            if self._times and t < self._times[-1]:
                self._times.clear()
                self._poses.clear()
            if self._times and t == self._times[-1]:
                self._poses[-1] = tuple(pose)
                return
            self._times.append(t)
            self._poses.append(tuple(pose))
            cut = bisect.bisect_left(self._times, t - self.span_s)
            if cut:
                del self._times[:cut], self._poses[:cut]

    def at(self, t: float, default: np.ndarray) -> np.ndarray:
        """The pose (3,) at time t s: a recorded one at exactly t, else interpolated between
        the two around t (yaw the short way round); ``default`` when t lies outside the
        recorded span (nothing to interpolate from)."""
        with self._lock:
            k = bisect.bisect_left(self._times, t)
            if k < len(self._times) and self._times[k] == t:
                return np.array(self._poses[k], dtype=float)
            if k == 0 or k == len(self._times):
                return np.asarray(default, dtype=float)
            (t0, p0), (t1, p1) = (self._times[k - 1], self._poses[k - 1]), (self._times[k], self._poses[k])
        w = (t - t0) / (t1 - t0)
        turn = math.remainder(p1[2] - p0[2], 2.0 * math.pi)
        return np.array([p0[0] + w * (p1[0] - p0[0]), p0[1] + w * (p1[1] - p0[1]), p0[2] + w * turn])


def scan_to_points(
    ranges: np.ndarray,
    angles: np.ndarray,
    pose: np.ndarray,
    range_max: float,
    sensing_radius: float,
) -> np.ndarray:
    """World points (M, 2) of the beams that hit something within ``sensing_radius`` m.

    ranges (B,) m, angles (B,) body-frame rad, pose (x m, y m, yaw rad). Order of beams
    is kept (clustering relies on it).
    """
    ranges = np.asarray(ranges, dtype=float)
    angles = np.asarray(angles, dtype=float)
    hit = np.isfinite(ranges) & (ranges < range_max - 1e-6) & (ranges <= sensing_radius) & (ranges > 0)
    r, a = ranges[hit], angles[hit] + float(pose[2])
    return np.stack([pose[0] + r * np.cos(a), pose[1] + r * np.sin(a)], axis=1)


def remove_neighbours(points: np.ndarray, neighbour_positions: np.ndarray, radius: float) -> np.ndarray:
    """Boolean mask (M,) of the points farther than ``radius`` m from every neighbour centre."""
    nb = np.asarray(neighbour_positions, dtype=float).reshape(-1, 2)
    if len(points) == 0 or len(nb) == 0:
        return np.ones(len(points), dtype=bool)
    d2 = np.sum((points[:, None, :] - nb[None, :, :]) ** 2, axis=2)
    return np.all(d2 > radius**2, axis=1)


def cluster_consecutive(points: np.ndarray, gap: float) -> np.ndarray:
    """Cluster labels (M,) for points in beam order: a new cluster where the gap > ``gap`` m.

    The first and last clusters merge when they close the 360 degree loop.
    """
    if len(points) == 0:
        return np.zeros(0, dtype=int)
    jumps = np.linalg.norm(np.diff(points, axis=0), axis=1) > gap
    labels = np.concatenate([[0], np.cumsum(jumps)])
    if labels[-1] > 0 and np.linalg.norm(points[0] - points[-1]) <= gap:
        labels[labels == labels[-1]] = 0
    return labels


def downsample(points: np.ndarray, origin: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per ``voxel`` m grid cell: the cell's point nearest ``origin``."""
    if len(points) == 0:
        return np.zeros(0, dtype=int)
    cells = np.floor(points / voxel).astype(np.int64)
    dist = np.linalg.norm(points - origin[:2], axis=1)
    order = np.lexsort((dist, cells[:, 1], cells[:, 0]))
    sorted_cells = cells[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(sorted_cells[1:] != sorted_cells[:-1], axis=1)
    return order[first]


@dataclass
class _Track:
    centroid: np.ndarray
    velocity: np.ndarray
    time_s: float


class ObstacleTracker:
    """Scan-to-obstacles pipeline with cluster velocity estimates across successive scans.
    ``static_map``: the known map's static boxes and cylinders (world frame)."""

    def __init__(self, config: ControllerConfig, static_map: Sequence[Box | Cylinder] = ()) -> None:
        self.config = config
        self.static_map = list(static_map)
        self._tracks: list[_Track] = []

    def update(
        self,
        ranges: np.ndarray,
        angles: np.ndarray,
        pose: np.ndarray,
        range_max: float,
        t: float,
        neighbour_positions: np.ndarray | None = None,
    ) -> Obstacles:
        """Process one scan taken at time t s from ``pose`` (x, y, yaw world) -> Obstacles."""
        cfg = self.config
        pose = np.asarray(pose, dtype=float)
        if pose.shape[0] < 3 or not np.all(np.isfinite(pose[:3])):
            return Obstacles()
        points = scan_to_points(ranges, angles, pose, range_max, cfg.sensing_radius_m)
        if neighbour_positions is not None:
            points = points[remove_neighbours(points, neighbour_positions, cfg.neighbour_removal_radius_m)]
        labels = cluster_consecutive(points, cfg.cluster_gap_m)
        velocities = np.zeros_like(points)
        tracks: list[_Track] = []
        unknown = self._off_map(points)
        previous = np.array([tr.centroid for tr in self._tracks], dtype=float).reshape(-1, 2)
        for label in np.unique(labels[unknown]):
            members = (labels == label) & unknown
            cluster = points[members]
            centroid = cluster.mean(axis=0)
            extent = float(np.linalg.norm(cluster.max(axis=0) - cluster.min(axis=0)))
            if extent > cfg.cluster_max_extent_m:
                continue  # walls and large static structure
            smoothed, reported = self._match(centroid, t, previous)
            tracks.append(_Track(centroid, smoothed, t))
            velocities[members] = reported
        self._tracks = tracks
        keep = downsample(points, pose, cfg.scan_voxel_m)
        points, velocities = points[keep], velocities[keep]
        if len(points) > cfg.max_obstacle_points:
            nearest = np.argsort(np.linalg.norm(points - pose[:2], axis=1))[: cfg.max_obstacle_points]
            points, velocities = points[nearest], velocities[nearest]
        return Obstacles(points=points, velocities=velocities)

    def _off_map(self, points: np.ndarray) -> np.ndarray:
        """(M,) bool: the points not on a static obstacle of the known map."""
        if not self.static_map or not len(points):
            return np.ones(len(points), dtype=bool)
        return np.abs(clearance_field(self.static_map, points)) > self.config.map_static_tolerance_m

    def _match(self, centroid: np.ndarray, t: float, previous: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(smoothed, reported) velocity (2,) m/s of the cluster at ``centroid``.

        Matched to the nearest previous track (``previous``: their centroids, (M, 2), in
        the order of ``self._tracks``); the smoothed estimate is kept in the track so slow
        motion builds up, the reported one is zero below ``static_speed_m_s``.
        """
        cfg = self.config
        zero = np.zeros(2)
        if not self._tracks:
            return zero, zero
        dists = np.linalg.norm(previous - centroid, axis=1)  # one call: a scan has tens of clusters
        best = int(np.argmin(dists))
        track = self._tracks[best]
        elapsed = t - track.time_s
        if dists[best] > cfg.cluster_match_m or elapsed <= 0:
            return zero, zero
        raw = (centroid - track.centroid) / elapsed
        if np.linalg.norm(raw) > cfg.obstacle_speed_max:
            return zero, zero  # a mismatch, not a real motion
        smoothed = cfg.velocity_smoothing * track.velocity + (1.0 - cfg.velocity_smoothing) * raw
        reported = smoothed if np.linalg.norm(smoothed) >= cfg.static_speed_m_s else zero
        return smoothed, reported

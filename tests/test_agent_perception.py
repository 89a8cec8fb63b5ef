"""Scan to world obstacle points: geometry, neighbour removal, down-sampling, velocities."""

import math

import numpy as np
import pytest

from agent.config import ControllerConfig
from agent.perception import ObstacleTracker, cluster_consecutive, downsample, remove_neighbours, scan_to_points

CFG = ControllerConfig()
ANGLES = np.linspace(-math.pi, math.pi, 360, endpoint=False)


def _scan_of_circle(pose, centre, radius, range_max=10.0):
    """Ranges of a 360-beam scan from pose (x, y, yaw) that sees one circle."""
    ranges = np.full(len(ANGLES), range_max)
    c = np.asarray(centre, dtype=float) - pose[:2]
    for k, a in enumerate(ANGLES + pose[2]):
        d = np.array([math.cos(a), math.sin(a)])
        b = d @ c
        disc = b * b - (c @ c - radius**2)
        if disc >= 0 and b - math.sqrt(disc) > 0:
            ranges[k] = b - math.sqrt(disc)
    return ranges


def test_scan_points_are_in_the_world_frame():
    pose = np.array([1.0, 2.0, math.pi / 2])
    pts = scan_to_points(np.array([1.0, 2.0, 10.0]), np.array([0.0, math.pi / 2, 0.3]), pose, 10.0, 3.0)
    # Beam 0 (body forward) points along world +y; beam 1 (body left) along world -x;
    # the third beam hits nothing.
    np.testing.assert_allclose(pts, [[1.0, 3.0], [-1.0, 2.0]], atol=1e-12)


def test_sensing_radius_and_neighbour_removal():
    pts = scan_to_points(np.array([1.0, 2.5, 3.5]), np.zeros(3), np.zeros(3), 10.0, 3.0)
    assert len(pts) == 2
    keep = remove_neighbours(pts, np.array([[2.5, 0.1]]), CFG.neighbour_removal_radius_m)
    np.testing.assert_array_equal(keep, [True, False])


def test_downsample_keeps_the_nearest_point_per_cell():
    pts = np.array([[1.01, 0.01], [1.05, 0.05], [2.0, 0.0]])
    idx = downsample(pts, np.zeros(3), 0.1)
    assert sorted(idx.tolist()) == [0, 2]


def test_clusters_split_at_gaps_and_close_the_loop():
    pts = np.array([[1.0, 0.0], [1.0, 0.1], [3.0, 0.0], [3.0, 0.1], [1.0, -0.1]])
    labels = cluster_consecutive(pts, 0.3)
    assert labels[0] == labels[1] == labels[4] and labels[2] == labels[3] and labels[0] != labels[2]


def test_moving_cylinder_is_seen_moving_and_a_wall_is_static():
    tracker = ObstacleTracker(CFG)
    pose = np.zeros(3)
    velocity = np.array([-0.5, 0.2])
    out = None
    for k in range(8):
        centre = np.array([2.0, 0.5]) + velocity * 0.1 * k
        out = tracker.update(_scan_of_circle(pose, centre, 0.3), ANGLES, pose, 10.0, 0.1 * k)
    assert len(out.points) > 0
    est = out.velocities.mean(axis=0)
    assert np.linalg.norm(est - velocity) < 0.15
    # A long wall (a big cluster) stays static even when the robot moves along it.
    tracker = ObstacleTracker(CFG)
    for k in range(5):
        pose = np.array([0.3 * k, 0.0, 0.0])
        wall_y = 1.0
        ranges = np.full(len(ANGLES), 10.0)
        up = np.sin(ANGLES) > 0.05
        ranges[up] = wall_y / np.sin(ANGLES[up])
        out = tracker.update(ranges, ANGLES, pose, 10.0, 0.1 * k)
    assert np.allclose(out.velocities, 0.0)


def test_static_cylinder_has_zero_velocity_and_limits_apply():
    tracker = ObstacleTracker(CFG)
    for k in range(4):
        out = tracker.update(_scan_of_circle(np.zeros(3), (1.5, 0.0), 0.4), ANGLES, np.zeros(3), 10.0, 0.1 * k)
    assert np.allclose(out.velocities, 0.0)
    assert len(out.points) <= CFG.max_obstacle_points
    assert np.all(np.linalg.norm(out.points, axis=1) <= CFG.sensing_radius_m)


def test_bad_pose_gives_no_obstacles():
    out = ObstacleTracker(CFG).update(np.ones(360), ANGLES, np.array([np.nan, 0, 0]), 10.0, 0.0)
    assert out.points.shape == (0, 2) and out.velocities.shape == (0, 2)


# ------------------------------------------------------------ where a scan was taken


def test_pose_history_gives_the_recorded_pose_interpolates_between_and_falls_back_outside():
    from agent.perception import PoseHistory

    history = PoseHistory(span_s=1.0)
    history.add(0.00, (0.0, 0.0, 3.1))
    history.add(0.02, (0.01, 0.0, -3.1))  # turned through ±pi
    np.testing.assert_array_equal(history.at(0.02, np.zeros(3)), [0.01, 0.0, -3.1])  # exactly as recorded
    mid = history.at(0.01, np.zeros(3))
    assert mid[0] == pytest.approx(0.005) and abs(math.remainder(mid[2] - math.pi, 2 * math.pi)) < 1e-9  # the short way
    fallback = np.array([9.0, 9.0, 0.0])
    np.testing.assert_array_equal(history.at(0.5, fallback), fallback)   # newer than anything recorded
    np.testing.assert_array_equal(history.at(-0.5, fallback), fallback)  # older
    history.add(2.0, (1.0, 1.0, 0.0))  # the span drops the old samples
    np.testing.assert_array_equal(history.at(0.01, fallback), fallback)
    history.add(0.1, (5.0, 5.0, 0.0))  # the clock went back (a new simulator): start over
    np.testing.assert_array_equal(history.at(2.0, fallback), fallback)
    history.add(0.2, (float("nan"), 0.0, 0.0))  # never recorded
    np.testing.assert_array_equal(history.at(0.2, fallback), fallback)


def test_a_scan_placed_at_its_own_pose_finds_the_obstacle_where_it_is():
    """A robot turning at 1.5 rad/s uses a scan 0.1 s old: from the current pose the wall
    point 2 m ahead lands 0.3 m to the side; from the pose of the scan's time it is exact."""
    from agent.perception import PoseHistory, scan_to_points

    history = PoseHistory()
    for k in range(6):
        history.add(0.02 * k, (0.0, 0.0, 1.5 * 0.02 * k))
    ranges, angles = np.array([2.0]), np.array([0.0])  # taken at t = 0 facing +x: the point is (2, 0)
    now = np.array([0.0, 0.0, 0.15])
    stale = scan_to_points(ranges, angles, now, 10.0, 3.0)[0]
    placed = scan_to_points(ranges, angles, history.at(0.0, now), 10.0, 3.0)[0]
    assert np.linalg.norm(stale - [2.0, 0.0]) > 0.29
    np.testing.assert_allclose(placed, [2.0, 0.0])


# ------------------------------------------------------------ the known map is static


def _scan_of_boxes(pose, boxes, range_max=10.0):
    """Ranges of a 360-beam scan from pose (x, y, yaw) that sees axis-aligned boxes."""
    ranges = np.full(len(ANGLES), range_max)
    for k, a in enumerate(ANGLES + pose[2]):
        d = np.array([math.cos(a), math.sin(a)])
        for box in boxes:
            lo = np.asarray(box.centre) - box.half_size - pose[:2]
            hi = np.asarray(box.centre) + box.half_size - pose[:2]
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = lo / d, hi / d
            t_in = np.max(np.minimum(t1, t2))
            t_out = np.min(np.maximum(t1, t2))
            if t_in <= t_out and t_in > 0:
                ranges[k] = min(ranges[k], t_in)
    return ranges


def test_a_door_seen_while_walking_through_it_is_static_on_the_map_and_a_cart_still_moves():
    from scenarios.registry import load_scenario

    doorway = load_scenario("doorway", {"width": "1.22"})
    posts = list(doorway.world.boxes)
    cart_velocity = np.array([0.0, 0.6])

    def walk(tracker):
        """The robot walks east into the door at 0.45 m/s while a cart (a 0.3 m cylinder)
        crosses 1.8 m beyond it; every point's reported velocity, per scan."""
        seen = []
        for k in range(12):
            t = 0.1 * k
            pose = np.array([-1.0 + 0.45 * t, 0.04, 0.0])
            cart = np.array([1.8, -0.6]) + cart_velocity * t
            ranges = np.minimum(_scan_of_boxes(pose, posts), _scan_of_circle(pose, cart, 0.3))
            out = tracker.update(ranges, ANGLES, pose, 10.0, t)
            on_cart = np.abs(np.linalg.norm(out.points - cart, axis=1) - 0.3) < 0.05
            seen.append((out.velocities[~on_cart], out.velocities[on_cart]))
        return seen

    blind = walk(ObstacleTracker(CFG))
    # Without the map the posts' visible ends slide as the robot walks: phantom motion.
    assert max(np.linalg.norm(posts_v, axis=1).max() for posts_v, _ in blind) > CFG.static_speed_m_s
    mapped = walk(ObstacleTracker(CFG, posts))
    assert all(np.all(posts_v == 0.0) for posts_v, _ in mapped)
    _, cart_v = mapped[-1]
    assert len(cart_v) and np.linalg.norm(cart_v.mean(axis=0) - cart_velocity) < 0.15

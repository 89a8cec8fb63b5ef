"""Ray-cast scans: known box range, own body and floor unseen, other robots seen."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from conftest import walk_every_robot
from scenarios.model import Box, Cylinder, MovingObstacle, RobotSpec, Scenario
from scenarios.model import World as Arena
from simhost.scan import ScanConfig
from simhost.world import World, WorldConfig


def _beam(scan, angle: float) -> int:
    return int(np.argmin(np.abs((scan.angles - angle + np.pi) % (2 * np.pi) - np.pi)))


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2])
def test_scan_sees_known_box_at_the_right_range(yaw):
    box = Box(centre=(3.0, 0.0), half_size=(0.5, 1.0))  # near face at x = 2.5
    sc = Scenario("scan", robots=(RobotSpec("a", start=(0.0, 0.0, yaw)),),
                  world=Arena(walls=False, boxes=(box,)))
    with World(sc) as w:
        w.step(0.5)
        x = w.robot_state("a").position[0]
        scan = w.scan("a")
    assert scan.ranges.shape == (180,) and scan.angles.shape == (180,)
    k = _beam(scan, -yaw)  # world +x in the body frame
    assert scan.hit[k]
    assert scan.ranges[k] == pytest.approx(2.5 - x, abs=0.02)
    behind = _beam(scan, np.pi - yaw)
    assert not scan.hit[behind] and scan.ranges[behind] == pytest.approx(8.0)
    # Everything else is open floor: no self-hits, no floor hits.
    assert scan.hit.sum() < 30


def test_scan_sees_walls_cylinders_moving_obstacles_and_other_robots():
    sc = Scenario(
        "scan",
        robots=(RobotSpec("a"), RobotSpec("b", start=(0.0, 2.0, 0.0))),
        world=Arena(size=(10.0, 10.0), walls=True, cylinders=(Cylinder((-2.0, 0.0), 0.3),),
                    moving=(MovingObstacle(((0.0, -1.5), (0.0, -1.5)), speed=0.0, radius=0.25),)),
    )
    with World(sc, WorldConfig(scan=ScanConfig(beams=360, range_max=8.0))) as w:
        w.step(0.3)
        scan = w.scan("a")
    assert scan.ranges[_beam(scan, np.pi / 2)] == pytest.approx(2.0 - 0.095, abs=0.03)  # b's trunk side
    assert scan.ranges[_beam(scan, np.pi)] == pytest.approx(1.7, abs=0.03)  # cylinder surface
    assert scan.ranges[_beam(scan, -np.pi / 2)] == pytest.approx(1.25, abs=0.03)  # moving obstacle
    assert scan.ranges[_beam(scan, 0.0)] == pytest.approx(5.0, abs=0.03)  # east wall
    assert scan.hit.all()  # a closed room


def test_scan_config_controls_beams_and_range():
    sc = Scenario("scan", robots=(RobotSpec("a"),), world=Arena(size=(6.0, 6.0), walls=True))
    with World(sc, WorldConfig(scan=ScanConfig(beams=90, range_max=2.0))) as w:
        scan = w.scan("a")
    assert len(scan.ranges) == 90
    assert not scan.hit.any() and np.all(scan.ranges == 2.0)  # walls 3 m away, beyond range


def test_scans_cast_in_the_scan_scene_equal_scans_cast_in_the_whole_world():
    """The scene of seen geoms (simhost.scan.ScanScene) must give the whole model's ranges
    bit for bit: walking robots, walls, boxes, cylinders and a moving obstacle."""
    sc = Scenario(
        "scan",
        robots=tuple(RobotSpec(f"r{i}", start=(-2.0 + i, (-1.0) ** i * 0.8, 0.3 * i), goal=(2.0 - i, 1.5, 0.0))
                     for i in range(4)),
        world=Arena(size=(10.0, 10.0), walls=True, boxes=(Box((3.0, -2.0), (0.5, 0.4)),),
                    cylinders=(Cylinder((-3.0, 2.0), 0.3),),
                    moving=(MovingObstacle(((-3.0, -3.0), (3.0, -3.0)), speed=0.8, radius=0.25),)),
    )
    with World(sc) as w:
        scanner = w.scanner
        assert scanner._scene is not None and scanner._scene.model.ngeom < w.model.ngeom
        hits = 0
        for _ in range(6):
            walk_every_robot(w, 0.4, 0.3, 0.4)
            for i, rid in enumerate(w.robot_ids):
                scan = w.scan(rid)
                body = int(scanner.trunk_bodies[i])
                pos, rot = w.data.xpos[body], w.data.xmat[body].reshape(3, 3)
                angles = scanner.angles + np.arctan2(rot[1, 0], rot[0, 0])
                vec = np.column_stack((np.cos(angles), np.sin(angles), np.zeros_like(angles))).ravel()
                geomid, dist = np.zeros(len(angles), np.int32), np.zeros(len(angles))
                mujoco.mj_multiRay(w.model, w.data, np.array(pos), vec, scanner._geomgroup, 1, body,
                                   geomid, dist, None, len(angles), scanner.cfg.range_max)
                whole = (dist >= 0.0) & (dist <= scanner.cfg.range_max)
                np.testing.assert_array_equal(scan.hit, whole)
                np.testing.assert_array_equal(scan.ranges[whole], np.clip(dist[whole], scanner.cfg.range_min,
                                                                          scanner.cfg.range_max))
                hits += int(whole.sum())
    assert hits > 0

"""World construction, standing, state reporting, determinism (real MuJoCo, short runs)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from conftest import needs_go2, walk_every_robot
from scenarios.model import Box, Cylinder, MovingObstacle, RobotSpec, Scenario
from scenarios.model import World as Arena
from simhost.mjcf import scenario_xml
from simhost.robots import XG, XG_BLACK, robot_type
from simhost.gait import roll_pitch_yaw
from simhost.world import World, WorldConfig, moving_obstacle_xy, quat_to_rot


def _scenario(*robots: RobotSpec, **arena) -> Scenario:
    return Scenario(name="test", robots=tuple(robots), world=Arena(**arena))


def test_mjcf_compiles_with_everything_named():
    sc = _scenario(
        RobotSpec("a"), RobotSpec("b", "xg-black", (2.0, 0.0, 1.0)),
        boxes=(Box((4.0, 0.0), (0.5, 0.3), yaw=0.3),), cylinders=(Cylinder((0.0, 4.0), 0.4),),
        moving=(MovingObstacle(((0.0, -4.0), (3.0, -4.0)), speed=0.5),),
    )
    m = mujoco.MjModel.from_xml_string(scenario_xml(sc))
    assert m.nu == 24  # 12 actuators per robot
    for name in ("floor", "wall/0", "box/0", "cylinder/0", "moving/0", "a/trunk", "b/RR_foot"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0, name
    assert m.nmocap == 1


def test_robot_masses_match_their_class():
    assert 12.0 <= XG.total_mass <= 15.0
    assert 1.4 <= XG_BLACK.total_mass / XG.total_mass <= 1.6
    assert XG_BLACK.trunk_size[1] > XG.trunk_size[1] and XG_BLACK.stand_height < XG.stand_height


@pytest.mark.parametrize("rtype", ["xg", "xg-black", pytest.param("go2", marks=needs_go2)])
def test_robot_stands_at_its_height(rtype):
    with World(_scenario(RobotSpec("a", rtype, (1.0, 2.0, 0.5)), walls=False)) as w:
        w.step(2.0)
        s = w.robot_state("a")
    height = robot_type(rtype).stand_height
    assert s.mode == "stand" and s.error == "none"
    assert abs(s.position[2] - height) < 0.015
    assert abs(s.rpy[0]) < 0.05 and abs(s.rpy[1]) < 0.05
    assert math.hypot(s.position[0] - 1.0, s.position[1] - 2.0) < 0.05
    assert abs(s.rpy[2] - 0.5) < 0.05
    assert all(s.foot_contacts)
    assert len(s.joint_positions) == 12 and len(s.joint_velocities) == 12
    assert 0.0 < s.battery.soc < 1.0 and s.battery.power > 0.0


def test_time_advances_in_physics_steps():
    with World(_scenario(RobotSpec("a"), walls=False)) as w:
        w.step(0.25)
        assert w.time == pytest.approx(0.25)
        assert w.robot_state("a").sim_time == pytest.approx(0.25)


def test_unknown_robot_and_mode_are_rejected():
    with World(_scenario(RobotSpec("a"), walls=False)) as w:
        with pytest.raises(KeyError):
            w.set_command("nobody", "walk", 0.1, 0.0, 0.0)
        with pytest.raises(ValueError):
            w.set_command("a", "fly", 0.1, 0.0, 0.0)


def test_commands_are_clamped_and_nan_is_zeroed():
    with World(_scenario(RobotSpec("a"), walls=False)) as w:
        w.set_command("a", "walk", 5.0, -2.0, float("nan"))
        assert w.gait.cmd[0].tolist() == [1.0, -0.3, 0.0]


def _run(commands) -> np.ndarray:
    sc = _scenario(RobotSpec("a"), RobotSpec("b", "xg-black", (3.0, 0.0, 0.0)), walls=False)
    with World(sc) as w:
        for t, rid, cmd in commands:
            while w.time < t - 1e-9:
                w.step(0.05)
            w.set_command(rid, "walk", *cmd)
        w.step(1.0)
        return w.data.qpos.copy()


def test_same_commands_give_identical_trajectories():
    cmds = [(0.0, "a", (0.6, 0.1, 0.5)), (0.0, "b", (0.3, -0.2, -0.4)), (1.0, "a", (0.2, 0.0, -1.0))]
    first, second = _run(cmds), _run(cmds)
    assert np.array_equal(first, second)
    other = _run([(0.0, "a", (0.6, 0.1, 0.4)), *cmds[1:]])
    assert not np.array_equal(first, other)


def test_moving_obstacle_follows_its_waypoints():
    mob = MovingObstacle(((0.0, 0.0), (2.0, 0.0), (2.0, 2.0)), speed=1.0, start_time_s=1.0)
    assert moving_obstacle_xy(mob, 0.5) == (0.0, 0.0)
    assert moving_obstacle_xy(mob, 2.0) == pytest.approx((1.0, 0.0))
    assert moving_obstacle_xy(mob, 4.0) == pytest.approx((2.0, 1.0))
    assert moving_obstacle_xy(mob, 99.0) == pytest.approx((2.0, 2.0))
    looped = MovingObstacle(((0.0, 0.0), (1.0, 0.0)), speed=1.0, loop=True)
    assert moving_obstacle_xy(looped, 1.5) == pytest.approx((0.5, 0.0))
    sc = _scenario(RobotSpec("a"), walls=False, moving=(mob,))
    with World(sc) as w:
        w.step(2.0)
        body = w.model.body("moving/0").id
        assert w.data.xpos[body][:2] == pytest.approx((1.0, 0.0), abs=0.01)


def test_kinematic_mode_is_opt_in_and_moves_bases_directly():
    assert WorldConfig().locomotion == "legged"
    with pytest.raises(ValueError):
        World(_scenario(RobotSpec("a")), WorldConfig(locomotion="teleport"))
    sc = _scenario(RobotSpec("a"), RobotSpec("b", start=(1.5, 0.0, math.pi)), walls=False)
    with World(sc, WorldConfig(locomotion="kinematic")) as w:
        for rid in ("a", "b"):
            w.set_command(rid, "walk", 0.5, 0.0, 0.0)
        w.step(3.0)
        s = w.robot_state("a")
        summary = w.ground_truth_summary()
    assert s.velocity[0] == pytest.approx(0.5, abs=1e-6)
    assert s.position[2] == pytest.approx(XG.stand_height)
    assert summary.robot_robot_collisions >= 1  # they pass through each other, contact counted


@pytest.mark.parametrize("locomotion", ["legged", "kinematic"])
def test_robot_states_follow_every_step_though_frames_are_computed_once_per_step(locomotion):
    """World.robot_state reads the trunk frames computed once per physics step for all
    robots: after every step each robot's quaternion, roll-pitch-yaw and body velocity are
    those of its own qpos and qvel now (a cache that went stale would repeat old ones)."""
    sc = _scenario(RobotSpec("a"), RobotSpec("b", start=(1.5, 0.5, 1.0)), walls=False)
    with World(sc, WorldConfig(locomotion=locomotion)) as w:
        seen = set()
        for _ in range(12):
            walk_every_robot(w, 0.4, 0.5, 0.05)
            for i, rid in enumerate(w.robot_ids):
                s = w.robot_state(rid)
                a, dof = w._root_qpos[i], w._root_dof[i]
                quat = w.data.qpos[a + 3 : a + 7]
                rot = quat_to_rot(quat[None])[0]
                assert s.quaternion == tuple(float(v) for v in quat)
                assert s.rpy == tuple(float(v) for v in roll_pitch_yaw(rot[None])[0])
                assert s.velocity == tuple(float(v) for v in rot.T @ w.data.qvel[dof : dof + 3])
                seen.add(s.rpy[2])
        assert len(seen) > 12  # headings changed from step to step

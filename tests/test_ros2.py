"""``swarm driver ros2`` against a real ROS 2 robot process, and ``swarm eval --via ros2``.

Every process is real: a small ROS 2 test robot (tests/ros2_robot.py), the driver and an
agent, over loopback (Fast DDS for ROS, Zenoh for the fleet), each test in its own
ROS_DOMAIN_ID so tests running side by side never hear each other.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="ROS 2 is not installed: pip install -e '.[ros2]'")

from deploy.launch import endpoint, free_ports  # noqa: E402
from deploy.processes import ProcessGroup  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROBOT = Path(__file__).with_name("ros2_robot.py")
SWARM = (sys.executable, "-m", "swarm")
# r1 starts at (1, 2) facing +y: its odometry starts at zero there (REP-105), so its
# odom +x is world +y, and the driver must know it through the frame offset.
OFFSET = (1.0, 2.0, math.pi / 2)
SCENARIO = """
version = 1
name = "ros2-one"
seed = 0
safety_distance_m = 0.6
obstacle_clearance_m = 0.35
goal_tolerance_m = 0.3
time_limit_s = {limit}
[world]
size = [12.0, 16.0]
walls = true
[[robots]]
id = "r1"
start = [1.0, 2.0]
yaw_deg = 90.0
goal = [1.0, {goal_y}]
"""


def ros_env(index: int) -> dict[str, str]:
    """A ROS domain of this test alone (0-232 are valid on Linux), loopback discovery."""
    return {"ROS_DOMAIN_ID": str(10 + (os.getpid() * 7 + index) % 200),
            "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}


def read_log(path: Path) -> list[dict]:
    lines = path.read_text().splitlines() if path.exists() else []
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # the robot is writing the last line
            pass
    return out


class Rig:
    """The test robot, ``swarm driver ros2`` and ``swarm agent`` for robot r1."""

    def __init__(self, tmp: Path, index: int, goal_y: float, robot_args: tuple[str, ...] = ()) -> None:
        self.tmp = tmp
        self.log = tmp / "robot.jsonl"
        self.results = tmp / "driver.json"
        scenario = tmp / "one.toml"
        scenario.write_text(SCENARIO.format(limit=120.0, goal_y=goal_y))
        env = ros_env(index)
        self.fleet = fleet = "ros2" + uuid.uuid4().hex[:8]
        driver_port, agent_port = free_ports(2)
        self.driver_port = driver_port
        self.procs = ProcessGroup()
        self.procs.start("robot", [sys.executable, str(ROBOT), "--namespace", "/r1", "--log", str(self.log),
                                   *robot_args], env=env, log_file=tmp / "robot.log")
        self.procs.start("driver", [*SWARM, "driver", "ros2", "--robot", "r1",
                                    "--frame-offset", ",".join(repr(v) for v in OFFSET),
                                    "--results", str(self.results), "--no-multicast", "--fleet", fleet,
                                    "--listen", endpoint(driver_port)], env=env, log_file=tmp / "driver.log")
        self.procs.start("agent", [*SWARM, "agent", str(scenario), "--robot", "r1", "--controller", "analytic",
                                   "--no-multicast", "--fleet", fleet, "--listen", endpoint(agent_port),
                                   "--connect", endpoint(driver_port)], env=env, log_file=tmp / "agent.log")

    def wait_for(self, predicate, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            found = predicate(read_log(self.log))
            if found:
                return found
            for name in ("robot", "driver", "agent"):
                assert self.procs.is_running(name), f"{name} died: {self.logs()}"
            time.sleep(0.2)
        pytest.fail(f"{what} within {timeout_s} s: {self.logs()}")

    def stop_driver(self) -> dict:
        self.procs.kill("driver", signal.SIGTERM)
        return json.loads(self.results.read_text())

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.tmp.glob("*.log")))

    def close(self) -> None:
        self.procs.close()


@pytest.fixture
def rig(tmp_path, request):
    rigs = []

    def make(goal_y: float, *robot_args: str) -> Rig:
        rigs.append(Rig(tmp_path, len(rigs) + hash(request.node.name) % 50, goal_y, robot_args))
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


def commands(entries: list[dict]) -> list[tuple[float, list[float]]]:
    return [(e["t"], e["cmd"]) for e in entries if "cmd" in e]


def test_agent_drives_a_ros2_robot_to_its_goal_through_malformed_messages(rig):
    """Through the frame offset the agent sees the robot in the world frame and brings it
    to its goal 2 m ahead (odom +x); NaN odometry and wrong-size scans are dropped and
    counted while it drives, and no NaN ever reaches the robot."""
    r = rig(4.0, "--nan-every", "7", "--bad-scan-every", "3")
    goal_odom = (2.0, 0.0)  # world (1, 4) in r1's odom frame

    def at_goal(entries):
        poses = [e["pose"] for e in entries if "pose" in e]
        return poses and math.dist(poses[-1][:2], goal_odom) < 0.3 and poses[-1]

    pose = r.wait_for(at_goal, 90.0, "the robot never reached its goal")
    assert abs(pose[1]) < 0.3  # it walked along odom +x (world +y), not elsewhere
    results = r.stop_driver()
    assert results["dropped"]["odom_non_finite"] > 0 and results["dropped"]["scan_wrong_size"] > 0
    assert results["received"]["odom"] > 10 * results["dropped"]["odom_non_finite"] / 7
    assert results["commands"]["accepted"] > 0
    cmds = commands(read_log(r.log))
    assert cmds and all(math.isfinite(v) for _, cmd in cmds for v in cmd)
    assert max(cmd[0] for _, cmd in cmds) > 0.2  # it walked forward


def test_watchdog_zeroes_the_twist_within_half_a_second_of_the_agents_sigkill(rig):
    r = rig(7.0)
    r.wait_for(lambda entries: any(cmd[0] > 0.2 for _, cmd in commands(entries)), 60.0, "the robot never walked")
    time.sleep(0.5)
    killed_at = time.monotonic()
    r.procs.send_signal("agent", signal.SIGKILL)
    time.sleep(1.5)
    after = [(t, cmd) for t, cmd in commands(read_log(r.log)) if t > killed_at]
    zero = [t for t, cmd in after if cmd == [0.0, 0.0, 0.0]]
    assert zero, "no zero twist after the agent died"
    print(f"zero twist {zero[0] - killed_at:.3f} s after the agent's SIGKILL")
    assert zero[0] - killed_at <= 0.5 + 0.1  # the watchdog (0.5 s) plus a driver cycle and delivery
    assert all(cmd == [0.0, 0.0, 0.0] for t, cmd in after if t >= zero[0])  # and it stays at zero
    assert len(after) > 20  # still commanded (50 Hz), not just silent


def test_stale_odometry_is_a_robot_error_and_the_robot_is_stopped(rig):
    """The robot's odometry stops 1 s after it starts walking: the driver reports the error
    instead of republishing the last pose as fresh, so the agent commands a stop."""
    from swarmlink import LinkConfig, Session
    from swarmlink.messages import ERROR_DRIVER, ERROR_NONE, RobotState

    r = rig(7.0, "--odom-stops-after-moving", "1.0")
    r.wait_for(commands, 60.0, "the driver never commanded the robot")  # it is up: connect to it
    link = LinkConfig(connect=(endpoint(r.driver_port),), multicast=False, fleet=r.fleet)
    with Session(link, "test-observer") as session:
        states: list[RobotState] = []
        session.subscribe(session.keys.robot("r1", "state"), RobotState, lambda rx: states.append(rx.message))
        cmds = r.wait_for(lambda entries: [c for c in commands(entries) if c[1][0] > 0.2], 60.0,
                          "the robot never walked")
        moving_at = cmds[0][0]
        time.sleep(3.0)
    late = [cmd for t, cmd in commands(read_log(r.log)) if t > moving_at + 1.0 + 1.0]
    assert late and all(cmd == [0.0, 0.0, 0.0] for cmd in late)
    assert states and states[0].error == ERROR_NONE
    errors = [st for st in states if st.error == ERROR_DRIVER]
    assert len(errors) >= 10  # at 10 Hz for the last ~2 s
    # the error states repeat the last odometry's time and pose: nothing passes for fresh
    assert len({st.sim_time_s for st in errors}) == 1 and len({st.position for st in errors}) == 1
    assert all(st.body_velocity == (0.0, 0.0, 0.0) for st in errors)
    assert states[-1].error == ERROR_DRIVER
    stopped = time.monotonic()
    results = r.stop_driver()
    assert time.monotonic() - stopped < 3.0  # SIGTERM: it closes its ROS node and session quickly
    assert results["stale_odometry"] >= 1


def test_eval_via_ros2_runs_the_fleet_through_ros2_with_the_same_contract(tmp_path):
    """A crossing through real ROS 2 processes (the simulator's ROS 2 robots, one driver per
    robot) is scored like any eval: every contract key, all at goal, no contact."""
    from test_eval import CONTRACT_KEYS

    out = tmp_path / "eval.json"
    env = {**os.environ, **ros_env(99)}
    done = subprocess.run([*SWARM, "eval", "crossing", "-p", "groups=2", "-p", "arm_length=3", "--via", "ros2",
                           "--json", str(out), "--logs", str(tmp_path / "logs")],
                          env=env, capture_output=True, text=True, timeout=240)
    logs = "\n".join(p.read_text()[-2000:] for p in sorted((tmp_path / "logs").glob("*.log")))
    assert done.returncode == 0, done.stderr[-3000:] + logs
    report = json.loads(out.read_text())
    assert CONTRACT_KEYS <= set(report)
    assert report["via"] == "ros2" and not report["partial"]
    assert (report["success"], report["reached"], report["collisions"]) == (True, 2, 0)
    assert report["ticks_without_agent"] is None  # real time, not lockstep
    # the robots really went through the drivers: each driver took odometry and scans
    for rid in ("r1", "r2"):
        taken = re.search(r"'odom': (\d+)", (tmp_path / "logs" / f"driver-{rid}.log").read_text())
        assert taken and int(taken.group(1)) > 100


def test_a_users_own_ros2_node_drives_a_simulated_robot(tmp_path, monkeypatch):
    """``swarm sim --ros2``: a plain rclpy node (as a user's teleop would be) drives r1 with
    Twist on /r1/cmd_vel and sees it walk in /r1/odom, whose frame starts at the start
    pose; /r1/scan is a LaserScan with REP-117 +inf for no return."""
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import LaserScan

    from ros2bridge.node import RosNode, command_qos, sensor_qos

    env = ros_env(123)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    scenario = tmp_path / "one.toml"
    scenario.write_text(SCENARIO.format(limit=60.0, goal_y=7.0))
    odoms: list = []
    scans: list = []
    with ProcessGroup() as procs, RosNode("test_teleop") as ros:
        procs.start("sim", [*SWARM, "sim", str(scenario), "--ros2", "--duration", "40", "--no-multicast",
                            "--fleet", "ros2" + uuid.uuid4().hex[:8]], env=env, log_file=tmp_path / "sim.log")
        ros.node.create_subscription(Odometry, "/r1/odom", odoms.append, sensor_qos())
        ros.node.create_subscription(LaserScan, "/r1/scan", scans.append, sensor_qos())
        teleop = ros.node.create_publisher(Twist, "/r1/cmd_vel", command_qos())
        deadline = time.monotonic() + 60.0
        while not (odoms and scans) and time.monotonic() < deadline:
            assert procs.is_running("sim"), (tmp_path / "sim.log").read_text()[-3000:]
            time.sleep(0.2)
        assert odoms and scans, "no odometry or scan from the simulator"
        first = odoms[-1].pose.pose.position
        assert math.hypot(first.x, first.y) < 0.1  # the odom frame starts at the start pose
        twist = Twist()
        twist.linear.x = 0.5
        walk_until = time.monotonic() + 4.0
        while time.monotonic() < walk_until:
            teleop.publish(twist)
            time.sleep(0.05)
        moved = odoms[-1].pose.pose.position
        assert moved.x > 0.8 and abs(moved.y) < 0.3  # forward along its own odom x
        scan = scans[-1]
        assert len(scan.ranges) == 180 and scan.angle_min == pytest.approx(-math.pi)
        assert any(math.isinf(r) and r > 0 for r in scan.ranges)  # no return: +inf
        assert any(math.isfinite(r) for r in scan.ranges)  # the walls
        time.sleep(1.5)  # no cmd_vel for longer than its timeout: it stands
        assert abs(odoms[-1].twist.twist.linear.x) < 0.15

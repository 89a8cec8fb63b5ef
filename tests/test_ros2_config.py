"""The ROS 2 bridge's configuration (fleet files, precedence, command lines) and the rule
that core code never imports rclpy. No ROS needed."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import TESTS
from deploy.command_line import ros2_driver_argv, sim_argv
from deploy.fleet import FleetError, describe, driver_command, driver_link_config, load_fleet, parse_fleet_text
from deploy.launch import LocalFleetSpec
from ros2bridge.convert import FrameOffset
from ros2bridge.driver import ENV_FRAME_OFFSET, ENV_NAMESPACE, resolve_config
from scenarios.registry import ScenarioRef
from swarm.cli import build_parser
from swarmlink import LinkConfig

REPO = TESTS.parent
EXAMPLE = REPO / "deploy" / "fleets" / "ros2-lab.toml"

FLEET = """\
version = 1
fleet = "lab"
scenario = "circle-swap"
params = { robots = 2, radius = 2 }
[all]
driver = "ros2"
ros2 = { namespace = "/base", frame_offset = [1.0, 2.0, 0.5] }
[robots.r2]
link = { listen = ["tcp/10.0.0.2:7448"] }
ros2 = { frame_offset = [-1, 0, 0] }
"""


def test_fleet_file_ros2_settings_cascade_and_commands(tmp_path):
    path = tmp_path / "fleet.toml"
    path.write_text(FLEET)
    fleet = load_fleet(path)
    from deploy.fleet import resolve

    r1, r2 = resolve(fleet, "r1"), resolve(fleet, "r2")
    assert (r1.ros2.namespace, r1.ros2.offset()) == ("/base", FrameOffset(1.0, 2.0, 0.5))
    assert (r2.ros2.namespace, r2.ros2.offset()) == ("/base", FrameOffset(-1.0, 0.0, 0.0))  # robot > all
    assert driver_command(fleet, "r2") == ["swarm", "driver", "ros2", "--robot", "r2", "--fleet-file", str(path)]
    # the driver joins through its agent: it connects where the agent listens, listens on nothing
    link = driver_link_config(fleet, "r2")
    assert link.connect == ("tcp/10.0.0.2:7448",) and link.listen == ()
    assert sum("driver ros2" in line for line in describe(fleet)) == 2


@pytest.mark.parametrize("table, message", [
    ('ros2 = { frame_offset = [1, 2] }', r"expected \[x, y, yaw\]"),
    ('ros2 = { frame_offset = [1, 2, nan] }', r"expected \[x, y, yaw\]"),
    ('ros2 = { namespace = "bad ns" }', "bad ROS namespace"),
    ('ros2 = { namespaces = "/a" }', "unknown key 'namespaces'"),
])
def test_bad_ros2_settings_name_the_field(table, message):
    text = FLEET.replace('ros2 = { frame_offset = [-1, 0, 0] }', table)
    with pytest.raises(FleetError, match=message) as err:
        parse_fleet_text(text, "lab.toml")
    assert str(err.value).startswith("lab.toml:")


def test_ros2_is_a_built_in_driver_name():
    text = FLEET + '[drivers.ros2]\ncommand = ["x"]\n'
    with pytest.raises(FleetError, match="built in"):
        parse_fleet_text(text, "lab.toml")


def test_the_shipped_ros2_example_parses():
    fleet = load_fleet(EXAMPLE)
    from deploy.fleet import resolve

    assert resolve(fleet, "r1").ros2.namespace == "/go2_a"
    assert resolve(fleet, "r2").ros2.offset() == FrameOffset(-2.0, 0.0, 0.0)


def test_driver_config_precedence_file_env_flags():
    link = LinkConfig()
    file = {"file_namespace": "/file", "file_frame_offset": FrameOffset(1, 1, 0)}
    assert resolve_config("r1", link, env={}).ros_namespace == "/r1"  # default
    assert resolve_config("r1", link, env={}, **file).frame_offset == FrameOffset(1, 1, 0)
    env = {ENV_NAMESPACE: "/env", ENV_FRAME_OFFSET: "2,2,0"}
    from_env = resolve_config("r1", link, env=env, **file)
    assert (from_env.ros_namespace, from_env.frame_offset) == ("/env", FrameOffset(2, 2, 0))
    flags = resolve_config("r1", link, env=env, **file, namespace="/", frame_offset=FrameOffset(3, 3, 0))
    assert (flags.ros_namespace, flags.frame_offset) == ("/", FrameOffset(3, 3, 0))
    with pytest.raises(ValueError, match="frame offset"):
        resolve_config("r1", link, env={ENV_FRAME_OFFSET: "1,2"})


def test_command_lines_of_a_ros2_fleet():
    argv = ros2_driver_argv("r1", FrameOffset(-3.0, 0.5, math.pi).text(), link=["--no-multicast"])
    args = build_parser().parse_args(argv)  # a negative offset must not read as a flag
    assert FrameOffset.parse(args.frame_offset) == FrameOffset(-3.0, 0.5, math.pi)
    assert "--ros2" in sim_argv(ScenarioRef("crossing"), ros2=True)
    assert "--ros2" not in sim_argv(ScenarioRef("crossing"))
    with pytest.raises(ValueError, match="real time"):
        LocalFleetSpec(ScenarioRef("crossing"), lockstep=True, via="ros2")
    with pytest.raises(ValueError, match="unknown --via"):
        LocalFleetSpec(ScenarioRef("crossing"), lockstep=False, via="ros1")


def test_core_code_never_imports_rclpy():
    """The core install works without ROS: none of these modules may pull rclpy in, and only
    swarmlink/ imports zenoh."""
    code = ("import sys; import swarm.cli, deploy.launch, deploy.evaluate, deploy.fleet, simhost.host, agent.process, "
            "ros2bridge.convert, ros2bridge.driver, ros2bridge.sim; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'geometry_msgs', 'nav_msgs', "
            "'sensor_msgs')); print(bad); sys.exit(1 if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=str(REPO))
    assert done.returncode == 0, done.stdout + done.stderr
    for path in (REPO / "ros2bridge").glob("*.py"):
        assert "import zenoh" not in path.read_text(), path

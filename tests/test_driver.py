"""The robot interface over real Zenoh: a real-time `swarm sim` process, commands from here."""

from __future__ import annotations

import math
import subprocess
import sys
import time

import msgpack
import pytest

from swarmlink import COMMAND, Session, loopback
from swarmlink.messages import Command, RobotState, Scan, WorldStatus

pytestmark = pytest.mark.integration


@pytest.fixture
def sim(port, fleet):
    """`swarm sim circle-swap -p robots=2` in real time, listening on ``port``."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarm", "sim", "circle-swap", "-p", "robots=2", "-p", "radius=3",
         "--duration", "60", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast", "--fleet", fleet],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    yield proc
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def connect(sim_port: int, fleet: str, port: int) -> Session:
    return Session(loopback(port, (sim_port,), fleet=fleet), "test")


def first_state(session: Session, robot: str):
    sub = session.subscribe(session.keys.robot(robot, "state"), RobotState, history=True)
    assert sub.wait_for(lambda latest: len(latest) > 0, 60.0), "simulator never published state"
    return sub


def test_watchdog_stands_the_robot_when_commands_stop_and_walks_again_when_they_resume(sim, port, fleet):
    from conftest import free_port

    with connect(port, fleet, free_port()) as session:
        states = first_state(session, "r1")
        key = session.keys.robot("r1", "state")
        cmd = session.publisher(session.keys.robot("r1", "cmd"), Command, COMMAND)

        def drive(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                cmd.publish(Command("r1", "walk", 0.4, 0.0, 0.0))
                time.sleep(0.05)

        drive(2.0)
        assert states.latest(key).message.mode == "walk"
        stopped_sim = states.latest(key).message.sim_time_s
        assert states.wait_for(lambda l: l[key].message.mode == "stand", 5.0), "watchdog never fired"
        # sim time from the last command to standing: the 0.5 s watchdog plus one state period
        assert states.latest(key).message.sim_time_s - stopped_sim <= 0.5 + 0.1
        drive(1.0)
        assert states.latest(key).message.mode == "walk"


def test_invalid_commands_are_rejected_counted_and_never_move_the_robot(sim, port, fleet):
    from conftest import free_port

    with connect(port, fleet, free_port()) as session:
        states = first_state(session, "r2")
        world = session.subscribe(session.keys.world("status"), WorldStatus)
        key = session.keys.robot("r2", "state")
        start = states.latest(key).message.position
        cmd_key = session.keys.robot("r2", "cmd")
        bad = [
            msgpack.packb(["swarm.Command", 1, i + 1, 0.0, "rogue", 5, ["r2", "walk", value, 0.0, 0.0]])
            for i, value in enumerate([float("nan"), float("inf"), -float("inf")])
        ]
        bad.append(msgpack.packb(["swarm.Command", 1, 9, 0.0, "rogue", 5, ["r2", "fly", 1.0, 0.0, 0.0]]))
        bad.append(b"\xc1 not msgpack")
        other = session.publisher(cmd_key, Command, COMMAND)
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            for payload in bad:
                session.put_bytes(cmd_key, payload)
            other.publish(Command("r1", "walk", 1.0, 0.0, 0.0))  # addressed to another robot
            time.sleep(0.05)
        assert world.wait_for(
            lambda l: any((r.message.rejected or {}).get("not_finite", 0) >= 3 for r in l.values()), 5.0
        )
        rejected = world.latest().message.rejected
        assert rejected["not_finite"] >= 3 and rejected["invalid_value"] >= 1
        assert rejected["malformed"] >= 1 and rejected["wrong_robot"] >= 1
        now = states.latest(key).message
        assert now.mode == "stand"
        assert math.dist(now.position[:2], start[:2]) < 0.1


def test_scan_is_published_and_sees_the_other_robot(sim, port, fleet):
    from conftest import free_port

    with connect(port, fleet, free_port()) as session:
        scans = session.subscribe(session.keys.robot("r1", "scan"), Scan, history=True)
        assert scans.wait_for(lambda l: len(l) > 0, 60.0)
        scan = scans.latest().message
        assert len(scan.ranges) == 180 and scan.range_max == pytest.approx(8.0)
        # the robots start 6 m apart facing each other: the forward beam hits r2's body
        forward = min(range(len(scan.ranges)), key=lambda k: abs(scan.angle_min + k * scan.angle_increment))
        assert 5.3 < min(scan.ranges[forward - 2: forward + 3]) < 6.0

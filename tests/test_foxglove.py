"""The fleet in Foxglove: the scene built from fleet messages, a recording's Foxglove
channels read back with the plain ``mcap`` reader, and a live ``swarm launch --foxglove``
watched by a WebSocket client that speaks Foxglove's protocol, as Foxglove does."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from deploy.scene import SCENE_TOPIC, TF_TOPIC, SceneStream, scan_topic, status_topic
from scenarios.registry import ScenarioRef, load_scenario
from swarmlink.messages import AgentStatus, Plan, RobotState, Scan

from conftest import free_port

REPO = Path(__file__).resolve().parents[1]


def _decoder(schema_name: str, descriptor_set: bytes):
    """A protobuf class for ``schema_name`` from its serialized FileDescriptorSet."""
    files = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _decoded(message):
    """A foxglove.messages object (write-only) read back through its own schema."""
    schema = type(message).get_schema()
    return _decoder(schema.name, bytes(schema.data)).FromString(message.encode())


def _state(robot_id: str, x: float, y: float, yaw: float, t: float = 1.0) -> RobotState:
    return RobotState(robot_id, t, "walk", 0, (x, y, 0.3), (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)),
                      (0.0, 0.0, yaw), (0.0, 0.0, 0.0), 0.0)


def _status(robot_id: str) -> AgentStatus:
    return AgentStatus(robot_id, 1.0, "sapie", 0.2, 0.1, 0.0, False, 0.3, True, 0.5, False, 0, 0, 2.0, 1.0, 4.0)


def test_the_scene_holds_every_robot_at_its_pose_and_the_world_once_a_period():
    scenario = load_scenario("paper-scenario-1")
    stream = SceneStream(scenario)
    first = stream.feed(_state("r1", 1.0, 2.0, math.pi / 2), 0)
    topics = [e.topic for e in first]
    assert topics == [TF_TOPIC, SCENE_TOPIC, SCENE_TOPIC]  # its frame, the static world, the robots
    world = _decoded(first[1].message)
    assert {"world/obstacles", "world/goals"} <= {e.id for e in world.entities}
    obstacles = next(e for e in world.entities if e.id == "world/obstacles")
    assert len(obstacles.cylinders) == len(scenario.world.cylinders)
    # Within the scene period nothing but the robot's own frame; after it, both robots.
    assert [e.topic for e in stream.feed(_state("r2", 3.0, 0.0, 0.0), 50_000_000)] == [TF_TOPIC]
    stream.feed(Plan("r2", 1.0, 0.1, ((3.0, 0.0, 0.0, 0.5), (3.05, 0.0, 0.0, 0.5))), 60_000_000)
    later = stream.feed(_state("r1", 1.0, 2.1, math.pi / 2), 120_000_000)
    scene = _decoded(next(e.message for e in later if e.topic == SCENE_TOPIC))
    by_id = {e.id: e for e in scene.entities}
    assert {"robot/r1", "robot/r2", "plan/r2"} <= set(by_id)
    body = by_id["robot/r1"].cubes[0]
    # The footprint box's centre lies ahead of the trunk (the knees reach back): heading +y.
    assert abs(body.pose.position.x - 1.0) < 1e-9 and body.pose.position.y < 2.1
    assert abs(body.pose.orientation.z - math.sin(math.pi / 4)) < 1e-9
    assert by_id["robot/r1"].texts[0].text == "r1"
    assert len(by_id["plan/r2"].lines[0].points) == 2
    transform = _decoded(later[0].message).transforms[0]
    assert (transform.parent_frame_id, transform.child_frame_id) == ("world", "r1")
    assert transform.translation.y == 2.1
    scan = stream.feed(Scan("r1", 1.0, -math.pi, math.pi / 2, 8.0, (1.0, 2.0, 8.0, 3.0)), 130_000_000)[0]
    laser = _decoded(scan.message)
    assert scan.topic == scan_topic("r1") and laser.frame_id == "r1"
    assert abs(laser.end_angle - math.pi / 2) < 1e-9 and list(laser.ranges) == [1.0, 2.0, 8.0, 3.0]
    status = stream.feed(_status("r1"), 140_000_000)[0]
    assert status.topic == status_topic("r1") and status.message["h"] == 0.3 and status.message["filter_active"]


@pytest.mark.integration
@pytest.mark.slow
def test_a_recording_holds_the_foxglove_channels_the_plain_mcap_reader_decodes(tmp_path):
    out = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-m", "swarm", "eval", "corridor", "--seed", "1", "--record", str(out)],
                          capture_output=True, text=True, timeout=600, env=_env())
    assert proc.returncode in (0, 1), (proc.stdout + proc.stderr)[-3000:]
    seen: dict[str, list] = {}
    with open(out, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            if schema.name.startswith("foxglove.") or schema.name == "swarm.StatusSeries":
                assert channel.message_encoding == ("json" if schema.name == "swarm.StatusSeries" else "protobuf")
                seen.setdefault(schema.name, []).append((schema, channel.topic, message.data))
    assert set(seen) == {"foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.LaserScan",
                         "swarm.StatusSeries"}
    schema = seen["foxglove.SceneUpdate"][0][0]
    scene_type = _decoder("foxglove.SceneUpdate", schema.data)
    robots = set()
    for _, _, data in seen["foxglove.SceneUpdate"]:
        robots |= {e.id for e in scene_type.FromString(data).entities if e.id.startswith("robot/")}
    assert robots == {"robot/r1", "robot/r2", "robot/r3"}
    scan_type = _decoder("foxglove.LaserScan", seen["foxglove.LaserScan"][0][0].data)
    scan = scan_type.FromString(seen["foxglove.LaserScan"][-1][2])
    assert scan.frame_id in {"r1", "r2", "r3"} and len(scan.ranges) > 100
    status = json.loads(seen["swarm.StatusSeries"][-1][2])
    assert {"h", "formation_error_m", "mpc_solve_ms", "deadlocks_detected"} <= set(status)


def _env():
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


async def _watch(url: str, deadline: float) -> dict:
    """Connect as Foxglove does, subscribe to /scene and /tf, and return the first
    SceneUpdate holding every robot plus the channels advertised."""
    # The subprotocols the Foxglove app offers: the SDK server picks foxglove.sdk.v1.
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], max_size=None) as ws:
        channels: dict[int, dict] = {}
        subscribed: dict[int, dict] = {}
        while time.monotonic() < deadline:
            raw = await asyncio.wait_for(ws.recv(), timeout=max(deadline - time.monotonic(), 0.1))
            if isinstance(raw, str):
                op = json.loads(raw)
                if op.get("op") == "advertise":
                    for ch in op["channels"]:
                        channels[ch["id"]] = ch
                        if ch["topic"] in (SCENE_TOPIC, TF_TOPIC) and ch["id"] not in {c["id"] for c in subscribed.values()}:
                            sub_id = len(subscribed) + 1
                            subscribed[sub_id] = ch
                            await ws.send(json.dumps({"op": "subscribe",
                                                      "subscriptions": [{"id": sub_id, "channelId": ch["id"]}]}))
                continue
            assert raw[0] == 0x01  # message data
            sub_id, _log_time = struct.unpack_from("<IQ", raw, 1)
            ch = subscribed[sub_id]
            if ch["topic"] != SCENE_TOPIC:
                continue
            assert ch["encoding"] == "protobuf" and ch["schemaName"] == "foxglove.SceneUpdate"
            scene = _decoder("foxglove.SceneUpdate", base64.b64decode(ch["schema"])).FromString(raw[13:])
            robots = {e.id: e for e in scene.entities if e.id.startswith("robot/")}
            if len(robots) == 3:
                return {"channels": channels, "robots": robots}
    raise AssertionError(f"no SceneUpdate with every robot; channels {[c['topic'] for c in channels.values()]}")


@pytest.mark.integration
@pytest.mark.slow
def test_a_live_launch_streams_the_fleet_to_a_foxglove_client(tmp_path):
    port = free_port()
    launch = subprocess.Popen(
        [sys.executable, "-m", "swarm", "launch", "corridor", "--seed", "1", "--headless", "--foxglove", str(port)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(), start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 120
        seen = None
        while seen is None and time.monotonic() < deadline:
            try:
                seen = asyncio.run(_watch(f"ws://127.0.0.1:{port}", deadline))
            except (OSError, websockets.exceptions.InvalidHandshake):
                assert launch.poll() is None, launch.stdout.read()[-3000:]
                time.sleep(0.5)  # the server is not up yet
        topics = {c["topic"]: c for c in seen["channels"].values()}
        assert topics[TF_TOPIC]["schemaName"] == "foxglove.FrameTransforms"
        scenario = ScenarioRef.of("corridor", {}, 1).load()
        starts = {r.id: r.start for r in scenario.robots}
        for entity_id, entity in seen["robots"].items():
            body = entity.cubes[0].pose.position
            x0, y0, _ = starts[entity_id.removeprefix("robot/")]
            # Within a few metres of its start (the corridor is walked at under 1 m/s).
            assert math.hypot(body.x - x0, body.y - y0) < 10.0 and abs(body.z - 0.15) < 1e-6
        assert any(t.endswith("/scan") for t in topics) or any(t.endswith("/status") for t in topics)
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGINT)
        try:
            launch.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(launch.pid, signal.SIGKILL)
            launch.wait()


def test_the_shipped_layout_shows_what_the_stream_sends_for_the_demo():
    from deploy.scene import STATUS_FIELDS

    layout = json.loads((REPO / "deploy" / "foxglove" / "swarm-layout.json").read_text())
    robots = [r.id for r in load_scenario("paper-scenario-1").robots]
    sent = {SCENE_TOPIC, TF_TOPIC} | {scan_topic(r) for r in robots} | {status_topic(r) for r in robots}
    panels = layout["configById"]
    assert set(panels["3D!fleet"]["topics"]) <= sent and SCENE_TOPIC in panels["3D!fleet"]["topics"]
    plotted = [p["value"] for key, panel in panels.items() if key.startswith("Plot!") for p in panel["paths"]]
    assert plotted
    for path in plotted:
        topic, field = path.rsplit(".", 1)
        assert topic in sent and field in STATUS_FIELDS, path

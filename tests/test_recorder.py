"""The MCAP recorder: schemas from the message dataclasses, and a real recording of the
fake fleet over Zenoh read back with the standard ``mcap`` reader."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

import fake_fleet
from conftest import free_port
from deploy import recorder
from scenarios.registry import list_scenarios, load_scenario
from deploy.recorder import RECORDED_TYPES, Liveliness, fleet_topics, from_json, json_schema, to_json
from link_worker import SAMPLES
from swarmlink import Keys, loopback
from swarmlink.messages import MESSAGE_TYPES, AgentState, Command, Plan, RobotState

FOXGLOVE_SCHEMAS = {"foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.LaserScan", "swarm.StatusSeries"}

REPO = Path(__file__).resolve().parents[1]
jsonschema = pytest.importorskip("jsonschema")


def test_every_message_type_is_recorded():
    recorded = {t for _, t in fleet_topics(Keys("lab"))}
    assert recorded == set(MESSAGE_TYPES), "a message type without a recorder topic"
    assert set(RECORDED_TYPES) == set(MESSAGE_TYPES) | {Liveliness}


@pytest.mark.parametrize("message", list(SAMPLES.values()) + [Liveliness("agent", "r1", True)],
                         ids=lambda m: type(m).__name__)
def test_json_schema_describes_and_round_trips(message):
    schema = json_schema(type(message))
    jsonschema.Draft202012Validator.check_schema(schema)
    body = json.loads(to_json(message))
    jsonschema.validate(body, schema)
    assert from_json(type(message), to_json(message)) == message


def test_schema_rejects_wrong_shapes():
    schema = json_schema(AgentState)
    body = json.loads(to_json(SAMPLES[("agent", "state")]))
    jsonschema.validate(dict(body, reference=None), schema)
    for wrong in (dict(body, state=[1.0, 2.0]),  # 4 entries required
                  dict(body, state=[1.0, 2.0, "3", 4.0]),
                  dict(body, reference=[1.0, 2.0]),
                  dict(body, robot_id=3),
                  dict(body, tick=1.5),
                  {k: v for k, v in body.items() if k != "velocity"}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(wrong, schema)
    plan = json.loads(to_json(SAMPLES[("agent", "plan")]))
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(dict(plan, states=[[1.0, "x"]]), json_schema(Plan))


def _foxglove_readable(node, where: str) -> None:
    """What Foxglove reads of a JSON Schema: a ``type`` on every node (one name, or one
    and "null"), an object's ``properties``, an array's single ``items`` schema; no $ref."""
    assert "$ref" not in node and "$defs" not in node, where
    kind = node.get("type")
    kinds = kind if isinstance(kind, list) else [kind]
    assert kinds[0] in ("boolean", "string", "number", "integer", "object", "array"), f"{where}: {kind!r}"
    assert kinds[1:] in ([], ["null"]), f"{where}: {kind!r}"
    if kinds[0] == "array":
        assert isinstance(node.get("items"), dict) and "prefixItems" not in node, where
        _foxglove_readable(node["items"], f"{where}[]")
    if kinds[0] == "object":
        for name, field in node.get("properties", {}).items():
            _foxglove_readable(field, f"{where}.{name}")
        if isinstance(node.get("additionalProperties"), dict):
            _foxglove_readable(node["additionalProperties"], f"{where}{{}}")


@pytest.mark.parametrize("message_type", RECORDED_TYPES, ids=lambda t: t.__name__)
def test_schema_is_an_object_foxglove_reads(message_type):
    schema = json_schema(message_type)
    assert schema["type"] == "object" and schema["title"] == message_type.SCHEMA
    assert set(schema["properties"]) == {f.name for f in dataclasses.fields(message_type)}
    _foxglove_readable(schema, message_type.__name__)


def test_robot_state_tuples_keep_their_length():
    position = json_schema(RobotState)["properties"]["position"]
    assert position == {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}


def test_from_json_fills_defaults_and_checks_values():
    assert from_json(Command, b'{"robot_id":"r1","mode":"walk","vx":1}') == Command("r1", "walk", vx=1.0)
    assert type(from_json(Command, b'{"robot_id":"r1","mode":"walk","vx":1}').vx) is float
    assert from_json(Command, b'{"robot_id":"r1","mode":"walk","later":0}') == Command("r1", "walk")
    with pytest.raises(ValueError):
        from_json(Command, b'{"robot_id":"r1","mode":"fly"}')  # __post_init__ rejects it
    with pytest.raises(ValueError):
        from_json(Command, b'{"robot_id":"r1","mode":"walk","tick":"3"}')


@pytest.mark.parametrize("name", sorted(info.name for info in list_scenarios()))
def test_every_scenario_survives_the_recording_metadata(name):
    scenario = load_scenario(name)
    assert recorder.scenario_from_json(recorder.scenario_to_json(scenario)) == scenario


def record(workers, port, fleet, path: Path, seconds: float, metadata=None, *fleet_args: str) -> None:
    """Record the fake fleet (3 robots, r4 joins, r2 leaves) for ``seconds``."""
    fake_fleet.start(workers, port, fleet, "--robots", "3", "--duration", "15", *fleet_args)
    link = loopback(free_port(), (port,), fleet=fleet)
    assert recorder.main(link, path, duration_s=seconds, metadata=metadata) == 0


@pytest.mark.integration
def test_recording_of_a_fleet_reads_back(workers, port, fleet, tmp_path):
    path = tmp_path / "run.mcap"
    record(workers, port, fleet, path, 2.0, {"scenario": "corridor"},
           "--join", "r4@0.5", "--leave", "r2@1.0", "--contact", "r1@1.2", "--lockstep")

    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        # Beside the raw channels, the Foxglove ones (deploy.scene; tests/test_foxglove.py).
        foxglove_ids = {i for i, s in summary.schemas.items() if s.name in FOXGLOVE_SCHEMAS}
        assert {summary.schemas[i].name for i in foxglove_ids} == FOXGLOVE_SCHEMAS
        schemas = {s.name: s for i, s in summary.schemas.items() if i not in foxglove_ids}
        assert set(schemas) == {t.SCHEMA for t in RECORDED_TYPES}
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        channels = {c.topic: c for c in summary.channels.values() if c.schema_id not in foxglove_ids}
        assert all(c.message_encoding == "json" for c in channels.values())
        for robot in ("r1", "r3"):
            for kind, topics in (("robots", ("state", "scan", "cmd")), ("agents", ("state", "plan", "status"))):
                for topic in topics:
                    assert f"swarm/{fleet}/{kind}/{robot}/{topic}" in channels
        assert f"swarm/{fleet}/world/status" in channels and f"swarm/{fleet}/world/tick" in channels
        assert f"swarm/{fleet}/world/events" in channels
        by_schema = {summary.schemas[c.schema_id].name for c in channels.values()}
        assert by_schema == {t.SCHEMA for t in RECORDED_TYPES}  # every type was heard and written

        counts: Counter[str] = Counter()
        validators = {sid: jsonschema.Draft202012Validator(json.loads(s.data)) for sid, s in summary.schemas.items()
                      if sid not in foxglove_ids}
        last_log_time = 0
        liveliness = []
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema.id in foxglove_ids:
                continue
            body = json.loads(message.data)
            validators[schema.id].validate(body)
            assert message.log_time >= last_log_time
            last_log_time = message.log_time
            counts[channel.topic] += 1
            if schema.name == "swarm.Liveliness":
                liveliness.append((body["role"], body["member_id"], body["alive"]))
            elif "robot_id" in body:
                assert f"/{body['robot_id']}/" in channel.topic  # each message on its own robot's key
        foxglove_messages = sum(n for cid, n in summary.statistics.channel_message_counts.items()
                                if summary.channels[cid].schema_id in foxglove_ids)
        assert foxglove_messages > 0
        assert sum(counts.values()) + foxglove_messages == summary.statistics.message_count
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert metadata["swarm"]["fleet"] == fleet and metadata["swarm"]["scenario"] == "corridor"
    # 2 s of a 50 Hz stream and 10 Hz streams; generous floors for a loaded machine.
    assert counts[f"swarm/{fleet}/robots/r1/state"] >= 25
    assert counts[f"swarm/{fleet}/agents/r1/status"] >= 5
    assert ("agent", "r4", True) in liveliness and ("robot", "r2", False) in liveliness

    rebuilt = list(recorder.read_recording(path, {"swarm.AgentState"}))
    assert rebuilt and all(type(r.message).__name__ == "AgentState" for r in rebuilt)
    assert isinstance(rebuilt[0].message.state, tuple) and len(rebuilt[0].message.state) == 4


def test_sigterm_finishes_a_valid_file(port, fleet, tmp_path):
    path = tmp_path / "term.mcap"
    code = (
        "import pathlib; from swarmlink import loopback; from deploy import recorder; "
        "print('start', flush=True); "
        f"recorder.main(loopback({port}, fleet={fleet!r}), pathlib.Path({str(path)!r}), 30.0)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "start"
        deadline = time.monotonic() + 10.0
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and len(summary.schemas) == len(RECORDED_TYPES) + len(FOXGLOVE_SCHEMAS)


def test_stop_event_finishes_a_valid_file(port, fleet, tmp_path):
    path = tmp_path / "empty.mcap"
    stop = threading.Event()
    timer = threading.Timer(0.5, stop.set)
    timer.start()
    try:
        assert recorder.main(loopback(port, fleet=fleet), path, duration_s=10.0, stop_event=stop) == 0
    finally:
        timer.cancel()
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert {s.name for s in summary.schemas.values()} == {t.SCHEMA for t in RECORDED_TYPES} | FOXGLOVE_SCHEMAS

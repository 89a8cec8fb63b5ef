"""The codec: round trips, and hostile input never escapes as anything but DecodeError."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from link_worker import SAMPLES
from swarmlink import codec
from swarmlink.messages import MESSAGE_TYPES, AgentState, Command
from swarmlink.session import schema_of


@pytest.mark.parametrize("message", list(SAMPLES.values()), ids=lambda m: type(m).__name__)
def test_round_trip(message):
    schema = schema_of(type(message))
    payload = codec.encode(schema, message, 3, 12.5, "src", 9)
    header, decoded = codec.decode(schema, payload)
    assert decoded == message
    assert (header.seq, header.stamp, header.source, header.incarnation) == (3, 12.5, "src", 9)


def test_every_message_type_has_a_sample():
    assert {type(m) for m in SAMPLES.values()} == set(MESSAGE_TYPES)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_random_bytes_only_raise_decode_error(payload):
    for message_type in MESSAGE_TYPES:
        try:
            codec.decode(schema_of(message_type), payload)
        except codec.DecodeError:
            pass


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats(allow_nan=True) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=5), children, max_size=4),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(body=st.lists(json_like, max_size=14), seq=json_like, version=st.sampled_from([1, 2, -1]))
def test_structured_garbage_is_rejected_or_fully_valid(body, seq, version):
    for message_type in MESSAGE_TYPES:
        schema = schema_of(message_type)
        payload = msgpack.packb([schema.name, version, seq, 0.0, "fuzz", 1, body])
        try:
            _, message = codec.decode(schema, payload)
        except codec.DecodeError:
            continue
        for name in schema.names:  # whatever passed is typed and finite
            value = getattr(message, name)
            if isinstance(value, float):
                assert math.isfinite(value)


@settings(max_examples=200, deadline=None)
@given(st.floats(), st.floats(), st.floats(), st.sampled_from(["walk", "stand", "fly", ""]))
def test_command_decoding_never_yields_non_finite_or_unknown_mode(vx, vy, wz, mode):
    payload = msgpack.packb(["swarm.Command", 1, 1, 0.0, "fuzz", 1, ["r1", mode, vx, vy, wz]])
    try:
        _, cmd = codec.decode(schema_of(Command), payload)
    except codec.DecodeError as exc:
        assert exc.reason in ("not_finite", "invalid_value")
        return
    assert all(math.isfinite(v) for v in (cmd.vx, cmd.vy, cmd.wz)) and cmd.mode in ("walk", "stand")


def test_oversized_payload_rejected_before_parsing():
    with pytest.raises(codec.DecodeError) as exc:
        codec.decode(schema_of(AgentState), b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1))
    assert exc.value.reason == "too_large"


def _body_of(message) -> list:
    """A sample's body as the generic msgpack value a peer would send."""
    schema = schema_of(type(message))
    return msgpack.unpackb(codec.encode(schema, message, 1, 0.0, "src", 1))[6]


@st.composite
def near_valid_samples(draw):
    """A valid sample with one field replaced, the body cut short or grown, or a nested
    value replaced: what a buggy or hostile peer sends, close to the type boundaries."""
    message = draw(st.sampled_from(list(SAMPLES.values())))
    body = _body_of(message)
    action = draw(st.sampled_from(["replace", "nested", "truncate", "extend"]))
    index = draw(st.integers(0, len(body) - 1))
    if action == "replace":
        body[index] = draw(json_like)
    elif action == "nested" and isinstance(body[index], list) and body[index]:
        body[index][draw(st.integers(0, len(body[index]) - 1))] = draw(json_like)
    elif action == "truncate":
        body = body[:index]
    elif action == "extend":
        body.append(draw(json_like))
    return type(message), body


@settings(max_examples=600, deadline=None)
@given(near_valid_samples())
def test_fast_path_accepts_exactly_what_the_reference_checker_accepts(sample):
    message_type, body = sample
    schema = schema_of(message_type)
    payload = msgpack.packb([schema.name, schema.version, 4, 1.5, "fuzz", 1, body])
    try:
        expected = codec.decode_checked(schema, payload)
    except codec.DecodeError as exc:
        with pytest.raises(codec.DecodeError) as got:
            codec.decode(schema, payload)
        assert got.value.reason == exc.reason
        return
    assert codec.decode(schema, payload) == expected


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_floats_nested_anywhere_are_dropped(bad):
    plan = SAMPLES[("agent", "plan")]
    body = _body_of(plan)
    body[3][5][2] = bad  # one coordinate of one predicted state
    payload = msgpack.packb([plan.SCHEMA, plan.VERSION, 1, 0.0, "fuzz", 1, body])
    with pytest.raises(codec.DecodeError) as exc:
        codec.decode(schema_of(type(plan)), payload)
    assert exc.value.reason == "not_finite"


def test_decoded_messages_are_plain_equal_dataclasses():
    message = SAMPLES[("agent", "state")]
    _, decoded = codec.decode(schema_of(AgentState), codec.encode(schema_of(AgentState), message, 1, 0.0, "s", 1))
    assert decoded == message and hash(decoded) == hash(message)
    assert dataclasses.asdict(decoded) == dataclasses.asdict(message)
    with pytest.raises(dataclasses.FrozenInstanceError):
        decoded.tick = 3  # type: ignore[misc]

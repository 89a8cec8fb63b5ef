"""msgpack wire format and validation for typed messages.

A sample on the wire is a msgpack array::

    [schema: str, version: int, seq: int, stamp: float, source: str, incarnation: int, body: array]

The body lists the fields in declaration order; float vectors travel as packed
little-endian float64 ``bin`` (plain arrays of floats are accepted too).

``stamp`` is the sender's clock (s); receivers never compare it with their own clock for
staleness (hosts may be skewed), they use their local receive time. Every field is checked
against the dataclass annotation: types, finiteness of floats and size limits. Anything
off raises ``DecodeError`` with a short ``reason`` used as a counter name.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from array import array
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable

import msgpack

MAX_PAYLOAD_BYTES = 256 * 1024
MAX_SEQUENCE = 4096
MAX_STRING = 256


class DecodeError(ValueError):
    """A sample that must be dropped. ``reason`` is a short, stable counter name."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class Header(typing.NamedTuple):
    """Envelope of a sample. ``stamp``: sender's clock, s. ``incarnation``: random per publisher
    instance, so a restarted publisher's sequence numbers are not mistaken for replays."""

    schema: str
    version: int
    seq: int
    stamp: float
    source: str
    incarnation: int


Check = Callable[[Any, str], Any]


def _fail(reason: str, name: str, value: Any) -> typing.NoReturn:
    raise DecodeError(reason, f"{name}={str(value)[:60]!r}")


def _check_float(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail("wrong_type", name, value)
    if not math.isfinite(value):
        _fail("not_finite", name, value)
    return float(value)


def _check_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail("wrong_type", name, value)
    return value


def _check_bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        _fail("wrong_type", name, value)
    return value


def _check_str(value: Any, name: str) -> str:
    if not isinstance(value, str):
        _fail("wrong_type", name, value)
    if len(value) > MAX_STRING:
        _fail("too_large", name, value)
    return value


_SCALARS: dict[Any, Check] = {float: _check_float, int: _check_int, bool: _check_bool, str: _check_str}


def _tuple_checker(item: Check, length: int | None) -> Check:
    def check(value: Any, name: str) -> tuple:
        if not isinstance(value, (list, tuple)):
            _fail("wrong_type", name, value)
        if len(value) > MAX_SEQUENCE:
            _fail("too_large", name, f"len {len(value)}")
        if length is not None and len(value) != length:
            _fail("wrong_shape", name, f"len {len(value)} != {length}")
        return tuple(item(v, name) for v in value)

    return check


def _dict_checker(key: Check, item: Check) -> Check:
    def check(value: Any, name: str) -> dict:
        if not isinstance(value, dict):
            _fail("wrong_type", name, value)
        if len(value) > MAX_SEQUENCE:
            _fail("too_large", name, f"len {len(value)}")
        return {key(k, name): item(v, name) for k, v in value.items()}

    return check


def _optional_checker(inner: Check) -> Check:
    def check(value: Any, name: str) -> Any:
        return None if value is None else inner(value, name)

    return check


def checker_for(annotation: Any) -> Check:
    """Build a validator for a field annotation (scalars, tuples, dicts, X | None)."""
    if annotation in _SCALARS:
        return _SCALARS[annotation]
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        return _optional_checker(checker_for(inner))
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return _tuple_checker(checker_for(args[0]), None)
        if args and all(a == args[0] for a in args):
            return _tuple_checker(checker_for(args[0]), len(args))
    if origin is dict:
        return _dict_checker(checker_for(args[0]), checker_for(args[1]))
    raise TypeError(f"unsupported message field type {annotation!r}")


@dataclass(frozen=True)
class Schema:
    """A message class's wire description, compiled once.

    The body travels as a msgpack array in field order (compact, fast to unpack); fields
    with defaults may be omitted from the end. ``build`` validates a body and constructs
    the message; it is generated code, since decoding sits on every hot path.
    """

    cls: type
    name: str
    version: int
    names: tuple[str, ...]
    required: int
    build: Callable[[list], Any]
    float_vectors: tuple[int, ...]  # body indices sent as packed float64 (little-endian)


def compile_schema(cls: type) -> Schema:
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    checks = {f"check_{i}": checker_for(hints[f.name]) for i, f in enumerate(fields)}
    required = sum(
        1 for f in fields if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    )
    lines = ["def build(body):", "    n = len(body)", f"    if n < {required} or n > {len(fields)}:",
             f"        raise DecodeError('wrong_shape', 'body has %d fields' % n)"]
    args = []
    for i, f in enumerate(fields):
        fast = _fast_check(hints[f.name])
        value = f"body[{i}]"
        expr = fast.format(v=value, name=repr(f.name)) if fast else f"check_{i}({value}, {f.name!r})"
        if i < required:
            args.append(f"{f.name}={expr}")
        else:
            lines.append(f"    if n > {i}: kw[{f.name!r}] = {expr}")
    lines.insert(4, "    kw = {}")
    lines.append(f"    return cls({', '.join(args)}, **kw)")
    namespace = {"cls": cls, "DecodeError": DecodeError, "check_bool": _check_bool, **checks, **_FAST_HELPERS}
    exec("\n".join(lines), namespace)  # noqa: S102 - source built from our own annotations
    vectors = tuple(i for i, f in enumerate(fields) if _is_float_vector(hints[f.name]))
    return Schema(cls, cls.SCHEMA, cls.VERSION, tuple(f.name for f in fields), required, namespace["build"], vectors)


def _is_float_vector(annotation: Any) -> bool:
    """tuple[float, ...], tuple[float, float, ...] (fixed length), or either | None."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and type(None) in args:
        (annotation,) = [a for a in args if a is not type(None)]
        args = typing.get_args(annotation)
    return typing.get_origin(annotation) is tuple and bool(args) and all(a is float or a is Ellipsis for a in args)


_LITTLE = sys.byteorder == "little"


def pack_floats(values: Any) -> bytes:
    """A float vector as packed little-endian float64: C-speed to encode and to check."""
    packed = array("d", values)
    if not _LITTLE:
        packed.byteswap()
    return packed.tobytes()


def _float(v: Any, name: str) -> float:
    # Fast path first: msgpack yields exact floats for floats.
    if type(v) is float and v - v == 0.0:
        return v
    return _check_float(v, name)


def _floats(v: Any, name: str, length: int = -1) -> tuple:
    if type(v) is bytes:
        count, rest = divmod(len(v), 8)
        if rest or count > MAX_SEQUENCE or (length >= 0 and count != length):
            raise DecodeError("wrong_shape", f"{name}: {len(v)} bytes")
        values = array("d")
        values.frombytes(v)
        if not _LITTLE:
            values.byteswap()
        # One C-level sum: inf/nan anywhere (or an absurd overflow) makes it non-finite.
        if not math.isfinite(sum(values)):
            raise DecodeError("not_finite", name)
        return tuple(values)
    if type(v) is list and len(v) <= MAX_SEQUENCE and (length < 0 or len(v) == length):
        try:
            # x - x is 0.0 for finite floats, nan for inf/nan; the sum is 0.0 only if all are.
            if all(type(x) is float for x in v) and sum(x - x for x in v) == 0.0:
                return tuple(v)
        except OverflowError:
            pass
    return _tuple_checker(_check_float, None if length < 0 else length)(v, name)


def _str(v: Any, name: str) -> str:
    if type(v) is str and len(v) <= MAX_STRING:
        return v
    return _check_str(v, name)


_FAST_HELPERS = {"_float": _float, "_floats": _floats, "_str": _str}


def _fast_check(annotation: Any) -> str | None:
    """Inline expression templates for the common field types (None: use the checker)."""
    if annotation is float:
        return "_float({v}, {name})"
    if annotation is str:
        return "_str({v}, {name})"
    if annotation is bool:
        return "({v} if type({v}) is bool else check_bool({v}, {name}))"
    if annotation == tuple[float, ...]:
        return "_floats({v}, {name})"
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        fast = _fast_check(inner)
        return f"(None if {{v}} is None else {fast})" if fast else None
    if typing.get_origin(annotation) is tuple and args and all(a is float for a in args):
        return f"_floats({{v}}, {{name}}, {len(args)})"
    return None


def encode(schema: Schema, message: Any, seq: int, stamp: float, source: str, incarnation: int) -> bytes:
    body = [getattr(message, name) for name in schema.names]
    for i in schema.float_vectors:
        if body[i] is not None:
            body[i] = pack_floats(body[i])
    return msgpack.packb([schema.name, schema.version, seq, stamp, source, incarnation, body], use_bin_type=True)


def decode_header(payload: bytes) -> tuple[Header, dict]:
    """Parse the envelope; the body is returned unvalidated."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError("too_large", f"{len(payload)} bytes")
    try:
        # Container limits default to the payload size, which is capped above.
        raw = msgpack.unpackb(payload, raw=False)
    except Exception as exc:  # msgpack raises many types for garbage input
        raise DecodeError("malformed", type(exc).__name__) from None
    if not isinstance(raw, list) or len(raw) != 7:
        raise DecodeError("malformed", "envelope is not a 7-element array")
    name, version, seq, stamp, source, incarnation, body = raw
    if not isinstance(name, str) or not isinstance(version, int) or isinstance(version, bool):
        raise DecodeError("malformed", "schema/version")
    if not isinstance(body, list):
        raise DecodeError("malformed", "body is not an array")
    if type(seq) is not int or type(incarnation) is not int:
        raise DecodeError("wrong_type", "seq/incarnation")
    header = Header(name, version, seq, _float(stamp, "stamp"), _str(source, "source"), incarnation)
    return header, body


def decode(schema: Schema, payload: bytes) -> tuple[Header, Any]:
    """Decode and validate one sample of ``schema``; raises DecodeError."""
    header, body = decode_header(payload)
    if header.schema != schema.name:
        raise DecodeError("wrong_schema", f"{header.schema!r} != {schema.name!r}")
    if header.version != schema.version:
        raise DecodeError("wrong_version", f"{header.version} != {schema.version}")
    try:
        message = schema.build(body)
    except (TypeError, ValueError) as exc:  # __post_init__ range checks
        if isinstance(exc, DecodeError):
            raise
        raise DecodeError("invalid_value", str(exc)) from None
    return header, message

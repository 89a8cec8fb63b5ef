"""msgpack wire format and validation for typed messages.

A sample on the wire is a msgpack array::

    [schema: str, version: int, seq: int, stamp: float, source: str, incarnation: int, body: array]

The body lists the fields in declaration order; fields with defaults may be omitted from
the end. ``stamp`` is the sender's clock (s); receivers never compare it with their own
clock for staleness (hosts may be skewed), they use their local receive time.

Every field is checked against the dataclass annotation: types, finiteness of floats and
size limits. Decoding sits on every hot path, so a sample is decoded and validated in one
C-level pass by msgspec against a ``Struct`` generated from the message class; only when
that pass fails does a plain-Python checker walk the sample again to name the reason.
Anything off raises ``DecodeError`` with a short ``reason`` used as a counter name.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Callable

import msgspec

MAX_PAYLOAD_BYTES = 256 * 1024
MAX_SEQUENCE = 4096
MAX_STRING = 256

_MAX_FLOAT = 1.7976931348623157e308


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


_new_header = tuple.__new__  # builds a Header without NamedTuple's Python-level __new__ (hot path)


# ---------------------------------------------------------------- field annotations
class _Kinds(typing.NamedTuple):
    """What to build for each kind of field annotation: scalars by type, ``X | None``,
    tuples (``length`` None for ``tuple[X, ...]``) and dicts."""

    scalars: dict[Any, Any]
    optional: Callable[[Any], Any]
    tuple_of: Callable[[Any, int | None], Any]
    dict_of: Callable[[Any, Any], Any]


def _build(annotation: Any, kinds: _Kinds) -> Any:
    if annotation in kinds.scalars:
        return kinds.scalars[annotation]
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        return kinds.optional(_build(inner, kinds))
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return kinds.tuple_of(_build(args[0], kinds), None)
        if args and all(a == args[0] for a in args):
            return kinds.tuple_of(_build(args[0], kinds), len(args))
    if origin is dict:
        return kinds.dict_of(_build(args[0], kinds), _build(args[1], kinds))
    raise TypeError(f"unsupported message field type {annotation!r}")


# ---------------------------------------------------------------- fast path: msgspec types
# Bounds reject NaN and ±inf (every comparison with NaN is false).
_Finite = Annotated[float, msgspec.Meta(ge=-_MAX_FLOAT, le=_MAX_FLOAT)]
_Str = Annotated[str, msgspec.Meta(max_length=MAX_STRING)]
_SIZED = msgspec.Meta(max_length=MAX_SEQUENCE)
_WIRE = _Kinds(
    scalars={float: _Finite, int: int, bool: bool, str: _Str},
    optional=lambda inner: typing.Optional[inner],
    tuple_of=lambda item, length: (
        Annotated[tuple[item, ...], _SIZED] if length is None else tuple[(item,) * length]
    ),
    dict_of=lambda key, item: Annotated[dict[key, item], _SIZED],
)


def wire_type(annotation: Any) -> Any:
    """The msgspec type that accepts exactly what ``checker_for(annotation)`` accepts."""
    return _build(annotation, _WIRE)


# ---------------------------------------------------------------- slow path: named reasons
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


_CHECKERS = _Kinds(
    scalars={float: _check_float, int: _check_int, bool: _check_bool, str: _check_str},
    optional=_optional_checker,
    tuple_of=_tuple_checker,
    dict_of=_dict_checker,
)


def checker_for(annotation: Any) -> Check:
    """Build a validator for a field annotation (scalars, tuples, dicts, X | None)."""
    return _build(annotation, _CHECKERS)


# ---------------------------------------------------------------- schemas
@dataclass(frozen=True)
class Schema:
    """A message class's wire description, compiled once.

    ``decoder``: msgspec decoder of the whole envelope (a 7-tuple) with this class's body
    (a ``Struct``). ``fields``: attribute getter of the body, in field order. ``checks``:
    the slow path's per-field validators. ``construct``: the message from its decoded body.
    ``decode``: ``decode(self, payload)`` with everything bound (the receive hot path).
    """

    cls: type
    name: str
    version: int
    names: tuple[str, ...]
    required: int
    decoder: msgspec.msgpack.Decoder
    fields: Callable[[Any], tuple]
    checks: tuple[Check, ...]
    construct: Callable[[Any], Any]
    decode: Callable[[bytes], tuple[Header, Any]]


def compile_schema(cls: type) -> Schema:
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    names = tuple(f.name for f in fields)
    required = sum(
        1 for f in fields if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    )
    body = msgspec.defstruct(
        f"{cls.__name__}Body", [(f.name, wire_type(hints[f.name]), *_wire_default(f)) for f in fields],
        array_like=True, forbid_unknown_fields=True,
    )
    # A tuple, not a Struct: the header is then one slice of it (no attribute reads).
    envelope = tuple[str, int, int, _Finite, _Str, int, body]
    getter = operator.attrgetter(*names) if len(names) > 1 else (lambda m: (getattr(m, names[0]),))
    decoder = msgspec.msgpack.Decoder(envelope)
    construct = _constructor(cls, names)
    name, version = cls.SCHEMA, cls.VERSION
    decode_envelope = decoder.decode
    # No __post_init__ (nothing can raise) and a __dict__: build the message right here.
    plain = "__slots__" not in vars(cls) and getattr(cls, "__post_init__", None) is None
    new, set_dict, asdict = object.__new__, object.__setattr__, msgspec.structs.asdict

    def decode_sample(payload: bytes) -> tuple[Header, Any]:  # what decode() does, one call deep
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise DecodeError("too_large", f"{len(payload)} bytes")
        try:
            env = decode_envelope(payload)
        except Exception:  # msgspec.DecodeError/ValidationError, or anything odd: explain it
            return decode_checked(schema, payload)
        header = _new_header(Header, env[:6])
        if header[0] != name or header[1] != version:
            _check_schema(schema, header)
        if plain:
            message = new(cls)
            set_dict(message, "__dict__", asdict(env[6]))
            return header, message
        try:
            return header, construct(env[6])
        except (TypeError, ValueError) as exc:  # __post_init__ range checks
            raise DecodeError("invalid_value", str(exc)) from None

    schema = Schema(
        cls, name, version, names, required, decoder, getter,
        tuple(checker_for(hints[name]) for name in names), construct, decode_sample,
    )
    return schema


def _wire_default(f: dataclasses.Field) -> tuple:
    if f.default is not dataclasses.MISSING:
        return (f.default,)
    if f.default_factory is not dataclasses.MISSING:
        return (msgspec.field(default_factory=f.default_factory),)
    return ()


def _constructor(cls: type, names: tuple[str, ...]) -> Callable[[Any], Any]:
    """Build a message from its decoded body (a ``Struct`` of the same field names), already
    validated.

    A frozen dataclass's ``__init__`` sets each field through ``object.__setattr__``
    (~2 µs for AgentState, the largest cost of a decode); giving the new instance the
    body's field dict as its ``__dict__`` gives the same object (~0.5 µs), and
    ``__post_init__`` still runs its range checks.
    """
    if "__slots__" in vars(cls):  # no __dict__ to fill
        return lambda body: cls(*_astuple(body))
    new = object.__new__
    set_dict = object.__setattr__  # the frozen class's own __setattr__ refuses
    asdict = msgspec.structs.asdict
    post_init = getattr(cls, "__post_init__", None)

    if post_init is None:
        def construct(body: Any) -> Any:
            message = new(cls)
            set_dict(message, "__dict__", asdict(body))
            return message
    else:
        def construct(body: Any) -> Any:
            message = new(cls)
            set_dict(message, "__dict__", asdict(body))
            post_init(message)
            return message

    return construct


_ENCODER = msgspec.msgpack.Encoder()


def encode(schema: Schema, message: Any, seq: int, stamp: float, source: str, incarnation: int) -> bytes:
    return _ENCODER.encode((schema.name, schema.version, seq, stamp, source, incarnation, schema.fields(message)))


def encoder(schema: Schema, source: str, incarnation: int) -> Callable[[Any, int, float], bytes]:
    """``encode`` for one publisher: ``(message, seq, stamp) -> bytes``, the envelope's
    fixed fields bound once (the publish hot path)."""
    encode_raw, name, version, fields = _ENCODER.encode, schema.name, schema.version, schema.fields

    def encode_sample(message: Any, seq: int, stamp: float) -> bytes:
        return encode_raw((name, version, seq, stamp, source, incarnation, fields(message)))

    return encode_sample


def decode(schema: Schema, payload: bytes) -> tuple[Header, Any]:
    """Decode and validate one sample of ``schema``; raises DecodeError.

    The oversize check comes before any parsing; one C-level msgspec pass decodes and
    validates the envelope and body; only a sample that fails it is walked again by
    ``decode_checked`` to name the reason."""
    return schema.decode(payload)


_astuple = msgspec.structs.astuple


def _check_schema(schema: Schema, header: Header) -> None:
    if header.schema != schema.name:
        raise DecodeError("wrong_schema", f"{header.schema!r} != {schema.name!r}")
    if header.version != schema.version:
        raise DecodeError("wrong_version", f"{header.version} != {schema.version}")


def decode_checked(schema: Schema, payload: bytes) -> tuple[Header, Any]:
    """The reference validator (the slow path): a generic parse, then each check in turn,
    raising the first reason. The fast path accepts exactly what this accepts (tested)."""
    try:
        raw = msgspec.msgpack.decode(payload)
    except Exception as exc:  # garbage input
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
    header = Header(name, version, seq, _check_float(stamp, "stamp"), _check_str(source, "source"), incarnation)
    _check_schema(schema, header)
    if not schema.required <= len(body) <= len(schema.names):
        raise DecodeError("wrong_shape", f"body has {len(body)} fields")
    values = [check(value, name) for check, value, name in zip(schema.checks, body, schema.names)]
    try:
        return header, schema.cls(*values)
    except (TypeError, ValueError) as exc:
        raise DecodeError("invalid_value", str(exc)) from None

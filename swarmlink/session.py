"""Sessions, typed publishers and subscriptions, liveliness: the only code importing zenoh."""

from __future__ import annotations

import atexit
import dataclasses
import itertools
import logging
import random
import threading
import time
import weakref
from collections import Counter
from typing import Any, Callable, Generic, NamedTuple, TypeVar

import zenoh
import zenoh.ext

from swarmlink import codec
from swarmlink.config import LinkConfig, check_name
from swarmlink.keys import Keys
from swarmlink.qos import STATE, Congestion, Priority, QoS
from swarmlink.ratelog import RateLimitedLog

log = logging.getLogger(__name__)
_ratelog = RateLimitedLog(log)

M = TypeVar("M")

_PRIORITY = {
    Priority.REAL_TIME: zenoh.Priority.REAL_TIME,
    Priority.INTERACTIVE: zenoh.Priority.INTERACTIVE_HIGH,
    Priority.DATA: zenoh.Priority.DATA,
    Priority.BACKGROUND: zenoh.Priority.BACKGROUND,
}
_CONGESTION = {Congestion.DROP: zenoh.CongestionControl.DROP, Congestion.BLOCK: zenoh.CongestionControl.BLOCK}
_SCHEMAS: dict[type, codec.Schema] = {}
_OPEN_SESSIONS: "weakref.WeakSet[Session]" = weakref.WeakSet()
_new_tuple = tuple.__new__  # builds a NamedTuple without its Python-level __new__ (hot path)
_wall_time, _monotonic = time.time, time.monotonic


def schema_of(message_type: type) -> codec.Schema:
    """The compiled wire schema of a message class (compiled once)."""
    schema = _SCHEMAS.get(message_type)
    if schema is None:
        schema = _SCHEMAS[message_type] = codec.compile_schema(message_type)
    return schema


def zenoh_config(config: LinkConfig) -> zenoh.Config:
    """Translate a LinkConfig into a zenoh.Config (file first, then our fields over it)."""
    zconfig = zenoh.Config.from_file(str(config.config_file)) if config.config_file else zenoh.Config()
    for path, value in config.to_json5_entries().items():
        zconfig.insert_json5(path, value)
    return zconfig


class Received(NamedTuple, Generic[M]):
    """One accepted sample. ``received_at``: local monotonic clock, s (for staleness:
    never compare the sender's ``header.stamp`` with the local clock)."""

    key: str
    message: M
    header: codec.Header
    received_at: float

    def age(self, now: float | None = None) -> float:
        return (time.monotonic() if now is None else now) - self.received_at


class Stats:
    """Counters of accepted and rejected samples by reason. ``accepted`` is written only by
    its subscription, under the subscription's lock (one lock per sample, not two).
    ``total``: a session's Stats that every rejection also counts in."""

    def __init__(self, total: "Stats | None" = None) -> None:
        self._lock = threading.Lock()
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self._total = total

    def reject(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] += 1
        if self._total is not None:
            self._total.reject(reason)

    @property
    def rejected_total(self) -> int:
        with self._lock:
            return sum(self.rejected.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.rejected)


class Publisher(Generic[M]):
    """Publishes one message type on one key; numbers samples and stamps them."""

    def __init__(self, session: "Session", key: str | None, message_type: type[M], qos: QoS) -> None:
        self._schema = schema_of(message_type)
        self._type = message_type
        self._source = session.name
        self._incarnation = random.getrandbits(31)
        self._seq = itertools.count(1)  # next() on it is atomic under the GIL: no lock per sample
        self._z = session._z
        self.key = key
        self.qos = qos
        congestion = Congestion.BLOCK if session.config.lossless else qos.congestion
        self._options = dict(
            congestion_control=_CONGESTION[congestion],
            priority=_PRIORITY[qos.priority],
            express=qos.express,
            reliability=(zenoh.Reliability.RELIABLE if qos.reliable or session.config.lossless
                         else zenoh.Reliability.BEST_EFFORT),
        )
        self._encode = codec.encoder(self._schema, self._source, self._incarnation)
        self._zpub = self._declare(key) if key is not None else None

    def _declare(self, key: str):
        if self.qos.keep_last:
            return zenoh.ext.declare_advanced_publisher(
                self._z, key, cache=zenoh.ext.CacheConfig(max_samples=1), **self._options
            )
        return self._z.declare_publisher(key, **self._options)

    def _payload(self, message: M, stamp: float | None) -> tuple[int, bytes]:
        if type(message) is not self._type:
            raise TypeError(f"publisher on {self.key} sends {self._type.__name__}, not {type(message).__name__}")
        seq = next(self._seq)
        return seq, self._encode(message, seq, _wall_time() if stamp is None else stamp)

    def publish(self, message: M, stamp: float | None = None) -> int:
        """Send ``message``; returns its sequence number. ``stamp``: sender clock, s."""
        seq, payload = self._payload(message, stamp)
        self._zpub.put(payload)
        return seq

    def close(self) -> None:
        if self._zpub is not None:
            _undeclare(self._zpub)


class CellPublisher(Publisher[M]):
    """Publishes one agent's spatial topic (swarmlink.keys.SPATIAL_TOPICS) into the cell
    its robot stands in. At a cell change the sample goes to the new cell and, once, to
    the old one, so the old cell's receivers see where it went; the old key's publisher
    then goes. With cells it keeps no keep-last cache whatever ``qos`` says: a late joiner
    of a cell would get samples from where an agent was, and every new cell's publisher
    would be queried by every listener (the advanced subscriber holds live samples back
    meanwhile: lockstep ticks stalled on it); a late joiner has the next sample within one
    period. Without cells it is a plain publisher on ``agents/<id>/<topic>`` with ``qos``."""

    def __init__(self, session: "Session", robot_id: str, topic: str, message_type: type[M], qos: QoS) -> None:
        self._keys = session.keys
        self._robot_id, self._topic = robot_id, topic
        self._keys.agent_in_cell(robot_id, topic, (0, 0))  # a clear error for a topic without cells
        self.cell: tuple[int, int] | None = None
        if self._keys.spatial:
            qos = dataclasses.replace(qos, keep_last=False)
        super().__init__(session, None, message_type, qos)  # declared at the first sample, in its cell

    def publish(self, message: M, stamp: float | None = None, *, position: tuple[float, float] = (0.0, 0.0)) -> int:
        """Send ``message`` from world ``position`` (x, y) m; returns its sequence number."""
        cell = self._keys.cell_of(float(position[0]), float(position[1]))
        seq, payload = self._payload(message, stamp)
        if cell == self.cell:
            self._zpub.put(payload)
            return seq
        old = self._zpub
        self.key = self._keys.agent_in_cell(self._robot_id, self._topic, cell)
        self._zpub, self.cell = self._declare(self.key), cell
        self._zpub.put(payload)
        if old is not None:
            old.put(payload)
            _undeclare(old)
        return seq


class Subscription(Generic[M]):
    """Receives one message type on a set of key expressions (wildcards allowed).

    Keeps the latest accepted sample per *entity* (a concrete key without its cell,
    swarmlink.keys: one agent's topic wherever it stands), counts rejections by reason,
    drops replayed or out-of-order samples per (entity, source, incarnation), and calls
    ``callback`` (if any) on the Zenoh thread with every exception caught. A sample sent
    into two cells at a cell change, or heard through two overlapping key expressions,
    is taken once and not counted as a rejection. ``deadline_s``: a key with no sample
    for longer is *stale*. ``set_key_exprs`` changes what is heard (new ones declared
    before old ones go, so nothing in both is missed).
    """

    def __init__(
        self,
        session: "Session",
        key_expr: str | tuple[str, ...] | list[str] | frozenset[str],
        message_type: type[M],
        callback: Callable[[Received[M]], None] | None,
        history: bool,
        deadline_s: float | None,
    ) -> None:
        self._type = message_type
        schema_of(message_type)  # an unsupported type fails here, at subscribe
        self._callback = callback
        self._session = session
        self._history = history
        self._latest: dict[str, Received[M]] = {}
        # stream -> (seq, concrete key, expression index) of the last accepted sample
        self._last_seq: dict[tuple[str, str, int], tuple[int, str, int]] = {}
        self._lock = threading.RLock()  # the hot path takes it directly: Condition's with is Python code
        self._cond = threading.Condition(self._lock)
        self._waiters = 0  # threads in wait_for: notify only when someone listens
        self._zsubs: dict[str, Any] = {}  # key expression -> zenoh subscriber
        self._next_index = itertools.count()
        self.deadline_s = deadline_s
        self.stats = Stats(session._rejections)
        self._closed = False
        self.key_expr = key_expr if isinstance(key_expr, str) else ""
        self.set_key_exprs([key_expr] if isinstance(key_expr, str) else key_expr)

    @property
    def key_exprs(self) -> frozenset[str]:
        return frozenset(self._zsubs)

    def set_key_exprs(self, key_exprs) -> None:
        """Hear exactly ``key_exprs`` from now on."""
        wanted = list(dict.fromkeys(key_exprs))
        for expr in wanted:
            if expr not in self._zsubs:
                self._zsubs[expr] = self._declare(expr)
        for expr in set(self._zsubs) - set(wanted):
            _undeclare(self._zsubs.pop(expr))
        if not self.key_expr and wanted:
            self.key_expr = wanted[0]

    def _declare(self, key_expr: str):
        index = next(self._next_index)
        if self._history:  # a late-joiner query of its own: not shared
            return _Fanout(self._session, key_expr, self._type, history=True).join(self, index)
        return self._session._join_fanout(key_expr, self._type, self, index)

    def _reject_payload(self, key: str, exc: codec.DecodeError) -> None:
        if self._closed:
            return
        self.stats.reject(exc.reason)
        _ratelog.warning(f"{self.key_expr}:{exc.reason}", "dropped sample on %s: %s", key, exc)

    def _accept(self, key: str, entity: str, header: codec.Header, message: M, index: int, arrived: float) -> None:
        """A decoded sample on ``key`` (``entity``: without its cell) heard through
        expression ``index`` at ``arrived`` (monotonic s): keep it unless replayed."""
        if self._closed:
            return
        stream = (entity, header.source, header.incarnation)
        duplicate = False
        with self._lock:
            last = self._last_seq.get(stream)
            replayed = last is not None and header.seq <= last[0]
            if replayed and header.seq == last[0] and (key != last[1] or index != last[2]):
                duplicate = True  # the same sample through another cell or expression
            if not replayed:
                self._last_seq[stream] = (header.seq, key, index)
                received = _new_tuple(Received, (key, message, header, arrived))
                self._latest[entity] = received
                self.stats.accepted += 1
                if self._waiters:
                    self._cond.notify_all()
        if duplicate:
            return
        if replayed:
            self.stats.reject("replayed")
            _ratelog.warning(f"{self.key_expr}:replayed", "dropped replayed/out-of-order sample on %s", key)
            return
        if self._callback is not None:
            try:
                self._callback(received)
            except Exception:
                log.exception("subscriber callback failed on %s", key)
                self.stats.reject("callback_error")

    def latest(self, key: str | None = None) -> Received[M] | None:
        """The newest sample on ``key`` (its entity: any cell; or on any key, if None)."""
        with self._lock:  # the condition's own lock, without its Python-level __enter__
            if key is not None:
                return self._latest.get(Keys.entity(key))
            if not self._latest:
                return None
            return max(self._latest.values(), key=lambda r: r.received_at)

    def all_latest(self) -> dict[str, Received[M]]:
        """The newest sample by entity key (without cells)."""
        with self._lock:
            return dict(self._latest)

    def is_stale(self, key: str, now: float | None = None) -> bool:
        """True when ``key`` never arrived or its last sample is older than the deadline."""
        received = self.latest(key)
        if received is None:
            return True
        return self.deadline_s is not None and received.age(now) > self.deadline_s

    def forget(self, key: str) -> None:
        with self._lock:
            self._latest.pop(Keys.entity(key), None)

    def wait_for(self, predicate: Callable[[dict[str, Received[M]]], bool], timeout_s: float) -> bool:
        """Block until ``predicate(latest samples by key)`` holds or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._waiters += 1
            try:
                while not predicate(self._latest):
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return False
                    self._cond.wait(remaining)
                return True
            finally:
                self._waiters -= 1

    def close(self) -> None:
        self._closed = True
        zsubs, self._zsubs = self._zsubs, {}
        for zsub in zsubs.values():
            _undeclare(zsub)


class _Fanout:
    """One Zenoh subscriber on one key expression for every Subscription of a session that
    hears it with one message type: a sample comes up from Zenoh once per process and is
    decoded once, however many subscriptions take it (a host of agents: each cell is heard
    by several of its agents). Each subscription keeps its own bookkeeping, in the order
    they joined. ``join`` returns the handle ``_undeclare`` leaves by; the Zenoh subscriber
    goes with the last one. A ``history`` subscription (late-joiner query) has one of its
    own, outside the session's."""

    def __init__(self, session: "Session", key_expr: str, message_type: type, history: bool = False) -> None:
        self._session = session
        self.key_expr = key_expr
        self._type = message_type
        self._shared = not history  # a history subscription's own fan-out is not in the session's
        self._decode = schema_of(message_type).decode
        self._fixed = None if "*" in key_expr else key_expr  # no wildcard: every sample's key
        self._members: tuple[tuple[Subscription, int], ...] = ()  # replaced, never changed: read lock-free
        self._lock = threading.Lock()
        handler = zenoh.handlers.Callback(self._on_sample, indirect=session.config.callback_threads)
        if history:
            self._zsub = zenoh.ext.declare_advanced_subscriber(
                session._z, key_expr, handler,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
            )
        else:
            self._zsub = session._z.declare_subscriber(key_expr, handler)

    def join(self, subscription: Subscription, index: int) -> "_Membership":
        with self._lock:
            self._members += ((subscription, index),)
        return _Membership(self, subscription)

    def leave(self, subscription: Subscription) -> None:
        with self._lock:
            self._members = tuple(m for m in self._members if m[0] is not subscription)
            last = not self._members
        if last and (not self._shared or self._session._drop_fanout(self)):
            _undeclare(self._zsub)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: nothing may escape, zenoh would swallow it silently.
        members = self._members
        try:
            key = self._fixed or str(sample.key_expr)
            try:
                header, message = self._decode(sample.payload.to_bytes())
            except codec.DecodeError as exc:
                for subscription, _ in members:
                    subscription._reject_payload(key, exc)
                return
        except Exception:
            log.exception("unexpected error handling a sample on %s", self.key_expr)
            for subscription, _ in members:
                subscription.stats.reject("handler_error")
            return
        entity, arrived = Keys.entity(key), _monotonic()
        for subscription, index in members:
            try:
                subscription._accept(key, entity, header, message, index, arrived)
            except Exception:
                log.exception("unexpected error handling a sample on %s", self.key_expr)
                subscription.stats.reject("handler_error")


class _Membership:
    """A subscription's place in a ``_Fanout`` (undeclared like a Zenoh subscriber)."""

    def __init__(self, fanout: _Fanout, subscription: Subscription) -> None:
        self._fanout, self._subscription = fanout, subscription

    def undeclare(self) -> None:
        fanout, self._fanout = self._fanout, None
        if fanout is not None:
            fanout.leave(self._subscription)


def _undeclare(entity) -> None:
    try:
        entity.undeclare()
    except Exception:  # already undeclared with its session
        pass


class Membership:
    """Who is alive, from liveliness tokens under ``alive/<role>/*``.

    A peer that exits or is SIGKILLed loses its token at once; across a partition it goes
    after Zenoh's lease. ``on_join(role, id)`` / ``on_leave(role, id)`` run on a Zenoh
    thread with exceptions caught.
    """

    def __init__(
        self,
        session: "Session",
        role: str | None,
        on_join: Callable[[str, str], None] | None,
        on_leave: Callable[[str, str], None] | None,
    ) -> None:
        self._keys = session.keys
        self._members: dict[tuple[str, str], float] = {}
        self._cond = threading.Condition()
        self._on_join = on_join
        self._on_leave = on_leave
        self._zsub = session._z.liveliness().declare_subscriber(
            self._keys.alive_all(role), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            member = self._keys.parse_alive(str(sample.key_expr))
            if member is None:
                return
            joined = sample.kind == zenoh.SampleKind.PUT
            with self._cond:
                if joined:
                    self._members[member] = time.monotonic()
                else:
                    self._members.pop(member, None)
                self._cond.notify_all()
            callback = self._on_join if joined else self._on_leave
            if callback is not None:
                callback(*member)
        except Exception:
            log.exception("membership callback failed")

    def members(self, role: str | None = None) -> set[str]:
        with self._cond:
            return {mid for (r, mid) in self._members if role is None or r == role}

    def wait_for(self, predicate: Callable[[set[tuple[str, str]]], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(set(self._members)):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def await_all(self, role: str, expected: set[str], timeout_s: float, *, poll_s: float = 0.1,
                  on_poll: Callable[[], bool] | None = None) -> set[str]:
        """Wait until every id in ``expected`` is alive as ``role``, at most ``timeout_s``
        wall seconds; every ``poll_s`` s ``on_poll`` runs and ends the wait early by
        returning True. Returns the ids still missing (empty: all up)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self.wait_for(lambda m: expected <= {mid for r, mid in m if r == role},
                             min(poll_s, max(deadline - time.monotonic(), 0.0))):
                return set()
            if (on_poll is not None and on_poll()) or time.monotonic() >= deadline:
                return expected - self.members(role)

    def close(self) -> None:
        try:
            self._zsub.undeclare()
        except Exception:
            pass


class Session:
    """A connection to the fleet network; a context manager.

    ``name`` identifies this process in message headers (e.g. ``agent-r1``). Closing
    undeclares every entity first, so no callback runs during interpreter shutdown.
    """

    def __init__(self, config: LinkConfig, name: str = "swarm") -> None:
        self.config = config
        self.name = name
        self.keys = Keys(config.fleet, float(config.cell_m))
        self._entities: list[Any] = []
        self._lock = threading.Lock()
        self._fanouts: dict[tuple[str, type], _Fanout] = {}
        self._rejections = Stats()  # every subscription's rejections, counted as they happen
        self._closed = False
        self._z = zenoh.open(zenoh_config(config))
        _OPEN_SESSIONS.add(self)
        log.debug("zenoh session %s open (%s)", self._z.zid(), config.mode)

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("session is closed")

    def _track(self, entity):
        with self._lock:
            if self._closed:
                entity.close()
                raise RuntimeError("session is closed")
            self._entities.append(entity)
        return entity

    def publisher(self, key: str, message_type: type[M], qos: QoS = STATE) -> Publisher[M]:
        self._check_open()
        return self._track(Publisher(self, key, message_type, qos))

    def cell_publisher(self, robot_id: str, topic: str, message_type: type[M], qos: QoS = STATE) -> CellPublisher[M]:
        """A publisher of agent ``robot_id``'s spatial ``topic`` into its robot's cell."""
        self._check_open()
        return self._track(CellPublisher(self, robot_id, topic, message_type, qos))

    def subscribe(
        self,
        key_expr: str | tuple[str, ...] | list[str] | frozenset[str],
        message_type: type[M],
        callback: Callable[[Received[M]], None] | None = None,
        *,
        history: bool = False,
        deadline_s: float | None = None,
    ) -> Subscription[M]:
        """Subscribe to one key expression or several; ``history`` also fetches the latest
        sample of keep-last publishers."""
        self._check_open()
        return self._track(Subscription(self, key_expr, message_type, callback, history, deadline_s))

    def _join_fanout(self, key_expr: str, message_type: type, subscription: Subscription,
                     index: int) -> "_Membership":
        """Join ``subscription`` to the session's one Zenoh subscriber on ``key_expr`` for
        ``message_type`` (declared by the first to join)."""
        with self._lock:
            fanout = self._fanouts.get((key_expr, message_type))
            if fanout is None:
                fanout = self._fanouts[(key_expr, message_type)] = _Fanout(self, key_expr, message_type)
            return fanout.join(subscription, index)

    def _drop_fanout(self, fanout: _Fanout) -> bool:
        """Forget ``fanout`` if no subscription joined it again meanwhile; True if it went."""
        with self._lock:
            with fanout._lock:
                if fanout._members or self._fanouts.get((fanout.key_expr, fanout._type)) is not fanout:
                    return False
                del self._fanouts[(fanout.key_expr, fanout._type)]
                return True

    def announce(self, role: str, member_id: str) -> "Token":
        """Declare this process alive as ``role``/``member_id`` until closed."""
        check_name("id", member_id)
        self._check_open()
        return self._track(Token(self._z.liveliness().declare_token(self.keys.alive(role, member_id))))

    def membership(
        self,
        role: str | None = None,
        on_join: Callable[[str, str], None] | None = None,
        on_leave: Callable[[str, str], None] | None = None,
    ) -> Membership:
        self._check_open()
        return self._track(Membership(self, role, on_join, on_leave))

    def put_bytes(self, key: str, payload: bytes) -> None:
        """Send raw bytes on ``key``, bypassing the codec: for diagnostics and fault
        injection (fuzzing, replay and flood tests), never for normal traffic."""
        self._z.put(key, payload)

    def rejected(self) -> dict[str, int]:
        """Rejected-sample counts by reason over all subscriptions of this session (an
        agent publishes them every tick: kept as they happen, not summed per call)."""
        return self._rejections.snapshot()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
        for entity in reversed(entities):
            entity.close()
        try:
            self._z.close()
        except Exception:
            log.debug("zenoh close raised", exc_info=True)
        _OPEN_SESSIONS.discard(self)


class Token:
    """A liveliness token; undeclared on close."""

    def __init__(self, ztoken: zenoh.LivelinessToken) -> None:
        self._ztoken = ztoken

    def close(self) -> None:
        try:
            self._ztoken.undeclare()
        except Exception:
            pass


@atexit.register
def _close_open_sessions() -> None:
    # An open session with callback subscribers can hang the interpreter at exit.
    for session in list(_OPEN_SESSIONS):
        session.close()

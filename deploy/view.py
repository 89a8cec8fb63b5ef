"""The fleet live in Foxglove: a Foxglove WebSocket server fed from a fleet session
(``swarm view``, and ``--foxglove [PORT]`` on ``swarm demo`` and ``swarm launch``).

What is streamed, and in which frames, is :mod:`deploy.scene`'s. Open Foxglove, connect
to ``ws://HOST:PORT`` ("Open connection", Foxglove WebSocket), and import the layout
``deploy/foxglove/swarm-layout.json`` for the 3D scene, the scans and the time series.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from typing import Any, Iterator

import foxglove
from foxglove import channels as fc
from foxglove import messages as fm

from deploy.recorder import fleet_topics
from deploy.scene import SCENE_INPUTS, STATUS_SCHEMA, SceneStream
from swarmlink import LinkConfig, Received, Session
from swarmlink.lifecycle import stopping_on_signals, wait_for_stop

log = logging.getLogger(__name__)

DEFAULT_PORT = 8765
_TYPED_CHANNELS = {
    fm.SceneUpdate: fc.SceneUpdateChannel,
    fm.FrameTransforms: fc.FrameTransformsChannel,
    fm.LaserScan: fc.LaserScanChannel,
}


class FoxgloveView:
    """A Foxglove WebSocket server on ``host:port`` (0: any free port, see ``port``)
    streaming ``session``'s fleet until closed; a context manager. ``scenario``: draws
    the world, goals and safety rings (optional)."""

    def __init__(self, session: Session, port: int = DEFAULT_PORT, host: str = "127.0.0.1",
                 scenario: Any = None) -> None:
        self.session = session
        self._stream = SceneStream(scenario)
        self._lock = threading.Lock()
        self._channels: dict[str, Any] = {}
        self._entities: list[Any] = []
        self.sent = 0
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name=f"swarm {session.keys.fleet}", host=host, port=port,
                                             context=self._context)
        self.port = self._server.port
        try:
            for key_expr, message_type in self._topics():
                self._entities.append(session.subscribe(key_expr, message_type, self._on_message, history=True))
        except BaseException:
            self.close()
            raise
        log.info("Foxglove view of fleet %s on ws://%s:%d", session.keys.fleet, host, self.port)

    def _topics(self) -> list[tuple[str, type]]:
        return [(key, kind) for key, kind in fleet_topics(self.session.keys) if kind in SCENE_INPUTS]

    def __enter__(self) -> "FoxgloveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for entity in reversed(self._entities):
            entity.close()
        self._entities.clear()
        if self._server is not None:
            self._server.stop()
            self._server = None

    def _channel(self, topic: str, message: Any) -> Any:
        channel = self._channels.get(topic)
        if channel is None:
            typed = _TYPED_CHANNELS.get(type(message))
            if typed is not None:
                channel = typed(topic, context=self._context)
            else:
                channel = foxglove.Channel(topic, schema=STATUS_SCHEMA, message_encoding="json", context=self._context)
            self._channels[topic] = channel
        return channel

    def _on_message(self, received: Received) -> None:
        # Zenoh's threads call this concurrently: the stream's state is shared.
        with self._lock:
            for emitted in self._stream.feed(received.message, time.time_ns()):
                self._channel(emitted.topic, emitted.message).log(emitted.message, log_time=emitted.time_ns)
                self.sent += 1


@contextlib.contextmanager
def viewing(session: Session, port: int | None, scenario: Any = None) -> Iterator[FoxgloveView | None]:
    """A live Foxglove view of ``session``'s fleet on ``port`` while inside; nothing when
    ``port`` is None (``--foxglove`` not given)."""
    if port is None:
        yield None
        return
    with FoxgloveView(session, port, scenario=scenario) as view:
        yield view


def main(link_config: LinkConfig, port: int = DEFAULT_PORT, host: str = "127.0.0.1", scenario: Any = None,
         duration_s: float | None = None, stop_event: threading.Event | None = None) -> int:
    """``swarm view``: serve the fleet to Foxglove for ``duration_s`` s (None: until
    ``stop_event``, Ctrl-C or SIGTERM). Returns 0."""
    stop_event = stop_event or threading.Event()
    with stopping_on_signals(stop_event, (signal.SIGTERM,)), Session(link_config, name="view") as session:
        with FoxgloveView(session, port, host, scenario):
            wait_for_stop(stop_event, duration_s, "the Foxglove view")
    return 0

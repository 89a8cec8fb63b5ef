"""``swarm router``: a Zenoh router from the same package, for routed fleets."""

from __future__ import annotations

import logging
import threading

from swarmlink.config import LinkConfig
from swarmlink.session import Session
from swarmlink.lifecycle import stop_on_signals

log = logging.getLogger(__name__)


def main(config: LinkConfig, stop: threading.Event | None = None) -> int:
    """Run a router until SIGINT/SIGTERM (or ``stop`` is set)."""
    stop = stop or threading.Event()
    stop_on_signals(stop)
    with Session(config, "router") as session:
        session.announce("tool", "router")
        log.info("router up: listen %s, connect %s", list(config.listen) or "default", list(config.connect) or "-")
        stop.wait()
    log.info("router closed")
    return 0

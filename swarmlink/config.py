"""Connection configuration shared by every networked process.

Precedence, lowest first: built-in defaults < Zenoh json5 file < environment < command
line. The json5 file is handed to Zenoh as is; the fields of ``LinkConfig`` that are set
(mode, endpoints, multicast) are written over it.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Mapping

import zenoh

MODES = ("peer", "client", "router")
DEFAULT_FLEET = "default"
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

ENV_CONFIG = "SWARM_ZENOH_CONFIG"
ENV_MODE = "SWARM_MODE"
ENV_CONNECT = "SWARM_CONNECT"
ENV_LISTEN = "SWARM_LISTEN"
ENV_FLEET = "SWARM_FLEET"
ENV_MULTICAST = "SWARM_MULTICAST"
ENV_CELL = "SWARM_CELL_M"
DEFAULT_CELL_M = 4.0


class LinkConfigError(ValueError):
    """A connection setting is invalid; the message names the setting."""


def check_name(kind: str, value: str) -> str:
    """Fleet names and ids become key-expression chunks: keep them to [A-Za-z0-9_-]."""
    if not isinstance(value, str) or not _NAME.match(value):
        raise LinkConfigError(f"invalid {kind} {value!r}: use 1-64 of [A-Za-z0-9_-]")
    return value


@dataclass(frozen=True)
class LinkConfig:
    """How a process joins the fleet network.

    ``mode``: Zenoh mode (peer, client or router); None keeps the json5 file's mode, or
    Zenoh's default (peer). ``connect``/``listen``: Zenoh endpoints
    such as ``tcp/127.0.0.1:7447``. ``multicast``: multicast scouting on or off (``None``
    keeps the json5 file's or Zenoh's default). ``config_file``: a Zenoh json5 file.
    ``fleet``: the namespace every key lives under. ``cell_m``: the side (m) of the cells
    neighbour data is published into (swarmlink.keys); 0: no cells, every agent hears the
    whole fleet. Every process of a fleet must use the same value. ``lossless``: every
    publisher is reliable and blocks instead of dropping when a link is congested
    (lockstep runs: one dropped state or command stalls a tick and changes the run; bursts
    of many robots' samples on one link, from a host of agents or through a router, do
    congest it; blocking alone still lost best-effort states in a 64-robot mesh).
    ``callback_threads``: each subscription's callbacks run on a Python thread of its own,
    zenoh-python's default (the network thread hands a sample over and reads on: a busy
    stream keeps its throughput); False: on Zenoh's network thread, no thread per
    subscription (a process with hundreds of subscriptions, such as a host of agents,
    spends more CPU on the hand-offs than on the samples).
    """

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast: bool | None = None
    config_file: Path | None = None
    fleet: str = DEFAULT_FLEET
    cell_m: float = DEFAULT_CELL_M
    lossless: bool = False
    callback_threads: bool = True

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise LinkConfigError(f"invalid mode {self.mode!r}: choose one of {', '.join(MODES)}")
        check_name("fleet", self.fleet)
        if not isinstance(self.cell_m, (int, float)) or not (0.0 <= float(self.cell_m) < float("inf")):
            raise LinkConfigError(f"invalid cell_m {self.cell_m!r}: a number of metres >= 0 (0: no cells)")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise LinkConfigError(f"Zenoh config file not found: {self.config_file}")

    def with_overrides(self, **changes) -> "LinkConfig":
        """A copy with the given fields replaced; ``None`` values are ignored."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    @classmethod
    def from_env(cls, base: "LinkConfig | None" = None, env: Mapping[str, str] | None = None) -> "LinkConfig":
        """Apply SWARM_* environment variables on top of ``base``."""
        env = os.environ if env is None else env
        base = base or cls()
        changes: dict = {}
        if env.get(ENV_CONFIG):
            changes["config_file"] = Path(env[ENV_CONFIG])
        if env.get(ENV_MODE):
            changes["mode"] = env[ENV_MODE]
        if env.get(ENV_CONNECT):
            changes["connect"] = _split_endpoints(env[ENV_CONNECT])
        if env.get(ENV_LISTEN):
            changes["listen"] = _split_endpoints(env[ENV_LISTEN])
        if env.get(ENV_FLEET):
            changes["fleet"] = env[ENV_FLEET]
        if env.get(ENV_MULTICAST):
            changes["multicast"] = env[ENV_MULTICAST].strip().lower() in ("1", "true", "yes", "on")
        if env.get(ENV_CELL):
            try:
                changes["cell_m"] = float(env[ENV_CELL])
            except ValueError:
                raise LinkConfigError(f"invalid {ENV_CELL} {env[ENV_CELL]!r}: a number of metres >= 0") from None
        return base.with_overrides(**changes)

    def to_json5_entries(self) -> dict[str, str]:
        """The json5 (path, value) pairs this config writes over the file."""
        entries: dict[str, str] = {
            # Timestamps let advanced publishers cache the latest sample for late joiners.
            "timestamping/enabled": json.dumps({"router": True, "peer": True, "client": True}),
        }
        if self.mode is not None:
            entries["mode"] = json.dumps(self.mode)
        if self.connect:
            entries["connect/endpoints"] = json.dumps(list(self.connect))
        if self.listen:
            entries["listen/endpoints"] = json.dumps(list(self.listen))
        if self.multicast is not None:
            entries["scouting/multicast/enabled"] = json.dumps(self.multicast)
        return entries


def hosted_link(config: LinkConfig) -> LinkConfig:
    """The link of a process serving several robots (a host of agents, the simulator):
    callbacks on Zenoh's network thread (see ``LinkConfig.callback_threads``)."""
    return replace(config, callback_threads=False)


def lockstep_link(config: LinkConfig) -> LinkConfig:
    """The link of a lockstep process: lossless (see ``LinkConfig.lossless``)."""
    return replace(config, lossless=True)


def file_mode(path: Path) -> str:
    """The mode (peer, client or router) a Zenoh json5 file sets, as Zenoh itself reads
    the file; peer, Zenoh's default, when it sets none. LinkConfigError when Zenoh cannot
    read it."""
    try:
        mode = json.loads(zenoh.Config.from_file(str(path)).get_json("mode"))
    except zenoh.ZError as exc:
        raise LinkConfigError(f"Zenoh config file {path}: {exc}") from None
    return mode or "peer"


def _split_endpoints(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def loopback(port: int, connect_ports: tuple[int, ...] = (), fleet: str = DEFAULT_FLEET,
             cell_m: float = DEFAULT_CELL_M) -> LinkConfig:
    """A loopback-only peer config with multicast off: the shape tests and local runs use."""
    return LinkConfig(
        mode="peer",
        listen=(f"tcp/127.0.0.1:{port}",),
        connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect_ports),
        multicast=False,
        fleet=fleet,
        cell_m=cell_m,
    )

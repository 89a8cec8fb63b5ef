"""The command lines of a fleet's processes, built from typed values.

``swarm agent`` and ``swarm sim`` argv (:func:`agent_argv`, :func:`sim_argv`), their
connection flags (:func:`link_args`), and controller overrides as ``--set KEY=VALUE``
text: :func:`format_override` writes a value so that :func:`parse_set_items` (what
``swarm agent --set`` and ``swarm eval --set`` read) gives back the identical value. This
is the only place typed values become text, so every process of a run is configured alike.
"""

from __future__ import annotations

import json
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from scenarios.registry import ScenarioRef

# How an orchestrator runs ``swarm``: this interpreter, so children import the same code.
PYTHON_SWARM = (sys.executable, "-m", "swarm")


# ------------------------------------------------------------------ --set values


def _toml_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string


def format_override(value: Any) -> str:
    """VALUE of ``--set KEY=VALUE`` for a bool, int, float or str: a TOML literal, a
    string bare where that reads back as itself. ``repr`` of a float is the shortest text
    that reads back to the same double (``0.1``, ``0.0001``, ``1e-05``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)  # also inf, -inf and nan, which TOML spells the same
    if isinstance(value, str):
        # parse_set_items strips the text, so surrounding whitespace needs quotes
        bare = value == value.strip() and _toml_value(value) == value
        return value if bare else json.dumps(value)  # a JSON string is a TOML basic string
    raise TypeError(f"a controller override must be a bool, int, float or str, got {value!r}")


def parse_set_items(items: Sequence[str]) -> dict[str, Any]:
    """``["v_max=0.6", "solver=ipopt", "deadlock_resolution=false"]`` -> typed controller
    overrides (each VALUE read as a TOML value, else as a string), as
    ``agent.config.config_for_scenario`` takes them. ValueError for an item without ``=``."""
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        overrides[key.strip()] = _toml_value(value.strip())
    return overrides


def set_args(overrides: Mapping[str, Any]) -> list[str]:
    """``--set KEY=VALUE`` for every override, sorted by key."""
    args: list[str] = []
    for key in sorted(overrides):
        args += ["--set", f"{key}={format_override(overrides[key])}"]
    return args


# ------------------------------------------------------------------ connection


def link_args(*, mode: str | None = None, connect: Sequence[str] = (), listen: Sequence[str] = (),
              config_file: Path | None = None, multicast: bool | None = None, fleet: str | None = None,
              cell_m: float | None = None) -> list[str]:
    """The connection flags of ``swarm agent``/``swarm sim``; None (or empty): no flag, so the
    process keeps its environment's or config file's setting."""
    flags = ["--mode", mode] if mode is not None else []
    for endpoint in connect:
        flags += ["--connect", endpoint]
    for endpoint in listen:
        flags += ["--listen", endpoint]
    if config_file is not None:
        flags += ["--config", str(config_file)]
    if multicast is False:
        flags.append("--no-multicast")  # True needs no flag: the profile (or Zenoh's default) turns it on
    if fleet is not None:
        flags += ["--fleet", fleet]
    if cell_m is not None:
        flags += ["--cell-m", format_override(float(cell_m))]
    return flags


# ------------------------------------------------------------------ processes


@dataclass(frozen=True)
class AgentOptions:
    """How an agent runs its controller. ``controller``: the safety filter (None: the
    scenario's, or the fleet file's). ``overrides``: typed ControllerConfig values.
    ``fleet_file``: take scenario, controller and connection from this fleet file (the
    other options go on top)."""

    controller: str | None = None
    deadlock_resolution: bool = True
    overrides: Mapping[str, Any] = field(default_factory=dict)
    fleet_file: Path | None = None


def agent_options(options: AgentOptions, lockstep: bool) -> list[str]:
    """The ``swarm agent`` flags after ``--robot ID`` and before the connection flags."""
    args = ["--fleet-file", str(options.fleet_file)] if options.fleet_file is not None else []
    if options.controller is not None:
        args += ["--controller", options.controller]
    if not options.deadlock_resolution:
        args.append("--no-deadlock-resolution")
    if lockstep:
        args.append("--lockstep")
    return args + set_args(options.overrides)


def ros2_driver_argv(robot_id: str, frame_offset: str, *, results: Path | None = None,
                     link: Sequence[str] = ()) -> list[str]:
    """``driver ros2 --robot ID --frame-offset X,Y,YAW [--results OUT] [link flags]``."""
    # One word: an offset starting with '-' would otherwise read as a flag.
    args = ["driver", "ros2", "--robot", robot_id, f"--frame-offset={frame_offset}"]
    if results is not None:
        args += ["--results", str(results)]
    return args + list(link)


def agent_argv(scenario: ScenarioRef, robot_id: str | Sequence[str], options: AgentOptions = AgentOptions(), *,
               lockstep: bool = False, link: Sequence[str] = ()) -> list[str]:
    """``agent SCENARIO... --robot ID [--robot ID ...] [options] [link flags]``: the
    arguments after the ``swarm`` program (several robots: one process hosts their
    agents). ``link``: from :func:`link_args`."""
    rids = [robot_id] if isinstance(robot_id, str) else list(robot_id)
    robots = [part for rid in rids for part in ("--robot", rid)]
    return ["agent", *scenario.args(), *robots, *agent_options(options, lockstep), *link]


def sim_argv(scenario: ScenarioRef, *, lockstep: bool = False, duration_s: float | None = None,
             results: Path | None = None, protective_stop: bool = False, start_with_fleet: bool = False,
             ros2: bool = False, stop_when_done: bool = True, link: Sequence[str] = ()) -> list[str]:
    """``sim SCENARIO... [--lockstep] [--start-with-fleet] [--ros2] [--duration S] [--results OUT]
    [--protective-stop] [--no-stop-when-done] [link flags]``. ``stop_when_done`` False: run
    the whole duration even once every robot is at its goal. ``duration_s``: simulated seconds (None: the
    scenario's time limit). ``protective_stop``: every robot driver's own protective stop
    on. ``start_with_fleet``: in real time, the clock starts once every agent is up.
    ``ros2``: the robots are ROS 2 robots (real time)."""
    args = ["sim", *scenario.args()]
    if lockstep:
        args.append("--lockstep")
    elif start_with_fleet:
        args.append("--start-with-fleet")
    if ros2:
        args.append("--ros2")
    if protective_stop:
        args.append("--protective-stop")
    if duration_s is not None:
        args += ["--duration", str(duration_s)]
    if results is not None:
        args += ["--results", str(results)]
    if not stop_when_done:
        args.append("--no-stop-when-done")
    return args + list(link)

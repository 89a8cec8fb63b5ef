"""Fleet files (TOML, format version 1): which robot runs where, and how it connects.

A fleet file names the fleet namespace and the scenario, where the simulator runs (if
any), and for every robot its host, its driver (``simhost``, the built-in ``ros2`` bridge
of a ROS 2 robot with its ``ros2 = { namespace, frame_offset }`` settings, or a named
hardware driver), its connection settings and its controller. Settings cascade, most specific first::

    [robots.<id>]  >  [types.<robot type>]  >  [all]  >  built-in defaults

Tables (``link``, ``controller_overrides``) merge key by key; lists replace. The robot
type comes from the scenario (``RobotSpec.type``), never from the fleet file.

Errors are :class:`FleetError` (a :class:`scenarios.errors.ScenarioError`) and read
``lab.toml:14: robots.r2.link.mode: unknown mode 'peers' (valid: peer, client, router)``;
the line locator and the strict table reader are the scenario file's own.

``agent_command`` / ``sim_command`` give the exact ``swarm`` command lines for a host
(built by :mod:`deploy.command_line`);
``agent_config`` builds the agent's :class:`agent.process.AgentConfig` directly (for
``swarm agent --fleet-file``); ``link_env`` gives the ``SWARM_*`` environment for a
systemd ``EnvironmentFile``. The format is documented in ``docs/deployment.md``.
"""

from __future__ import annotations

import math
import re
import shlex
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from agent.filters import FILTER_NAMES
from deploy.command_line import AgentOptions, agent_argv, agent_options, link_args, sim_argv
from scenarios.registry import ScenarioRef
from scenarios.model import Scenario
from scenarios.errors import ScenarioError, Locator
from scenarios.tables import Table
from swarmlink.config import (
    ENV_CONFIG, ENV_CONNECT, ENV_FLEET, ENV_LISTEN, ENV_MODE, ENV_MULTICAST, MODES,
    LinkConfig, LinkConfigError, check_name, file_mode,
)

__all__ = [
    "FLEET_FORMAT_VERSION",
    "SIMHOST",
    "CONTROLLERS",
    "FleetError",
    "LinkSettings",
    "Level",
    "SimDeployment",
    "HardwareDriver",
    "ROS2",
    "Ros2Settings",
    "Fleet",
    "RobotDeployment",
    "load_fleet",
    "parse_fleet_text",
    "resolve",
    "resolve_all",
    "agent_command",
    "sim_command",
    "driver_command",
    "agent_config",
    "link_config",
    "driver_link_config",
    "link_env",
    "env_file_text",
    "describe",
    "profile_path",
    "profiles",
]

FLEET_FORMAT_VERSION = 1
SIMHOST = "simhost"
ROS2 = "ros2"  # the built-in ROS 2 bridge: swarm driver ros2
BUILTIN_DRIVERS = (SIMHOST, ROS2)
CONTROLLERS = FILTER_NAMES
DEFAULT_HOST = "localhost"
DEFAULT_CONTROLLER = "analytic"
_PROFILE_PACKAGE = "deploy"
_PROFILE_DIR = "profiles"
_DRIVER_NAME = re.compile(r"^[a-z0-9_-]{1,32}$")
# Controller keys with their own field in the fleet file (or their own CLI flag).
_RESERVED_OVERRIDES = {"safety_filter": "controller", "deadlock_resolution": "deadlock_resolution"}


class FleetError(ScenarioError):
    """A fleet file that cannot be used; ``str(err)`` is ``file:line: field: reason``."""


# ------------------------------------------------------------------ data classes


@dataclass(frozen=True)
class LinkSettings:
    """Connection settings of one cascade level; ``None``: not set at this level.

    ``mode``: Zenoh mode. ``connect``/``listen``: Zenoh endpoints (``tcp/10.0.0.2:7447``).
    ``multicast``: multicast scouting. ``profile``: a profile name from ``deploy/profiles``
    (``lan-peer``); ``config``: a Zenoh json5 file (absolute, or relative to the fleet file).
    At most one of ``profile``/``config`` per level; a more specific level's choice wins.
    """

    mode: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    multicast: bool | None = None
    profile: str | None = None
    config: Path | None = None

    def over(self, base: "LinkSettings") -> "LinkSettings":
        """These settings on top of ``base`` (a set profile/config replaces both)."""
        zenoh_file = {"profile": self.profile, "config": self.config}
        if self.profile is None and self.config is None:
            zenoh_file = {"profile": base.profile, "config": base.config}
        return LinkSettings(
            mode=self.mode if self.mode is not None else base.mode,
            connect=self.connect if self.connect is not None else base.connect,
            listen=self.listen if self.listen is not None else base.listen,
            multicast=self.multicast if self.multicast is not None else base.multicast,
            **zenoh_file,
        )


@dataclass(frozen=True)
class Ros2Settings:
    """A ROS 2 robot's settings (``ros2 = { namespace = "/go2", frame_offset = [x, y, yaw] }``)
    for ``driver = "ros2"``; ``None``: not set at this level. ``namespace``: its topics' ROS
    namespace; ``frame_offset``: its odom frame's pose in the world frame (m, m, rad)."""

    namespace: str | None = None
    frame_offset: tuple[float, float, float] | None = None

    def over(self, base: "Ros2Settings") -> "Ros2Settings":
        return Ros2Settings(self.namespace if self.namespace is not None else base.namespace,
                            self.frame_offset if self.frame_offset is not None else base.frame_offset)

    def offset(self):
        """The frame offset as a :class:`ros2bridge.convert.FrameOffset` (None: unset)."""
        from ros2bridge.convert import FrameOffset

        return FrameOffset(*self.frame_offset) if self.frame_offset is not None else None


@dataclass(frozen=True)
class Level:
    """One cascade level (``[all]``, ``[types.X]`` or ``[robots.ID]``); ``None``: unset."""

    host: str | None = None
    driver: str | None = None
    controller: str | None = None
    deadlock_resolution: bool | None = None
    link: LinkSettings = field(default_factory=LinkSettings)
    controller_overrides: Mapping[str, Any] = field(default_factory=dict)
    ros2: Ros2Settings = field(default_factory=Ros2Settings)
    line: int | None = None  # where the level's table starts in the file


@dataclass(frozen=True)
class SimDeployment:
    """Where ``swarm sim`` runs and how it connects (``[sim]``). ``protective_stop``: the
    simulated drivers' own protective stop on (a hardware driver configures its own)."""

    host: str = DEFAULT_HOST
    link: LinkSettings = field(default_factory=LinkSettings)
    protective_stop: bool = False


@dataclass(frozen=True)
class HardwareDriver:
    """A named hardware driver (``[drivers.NAME]``): the program that stands in for
    ``swarm sim`` on the robot's own computer. ``command``: argv, ``{robot}`` is replaced
    by the robot id; it reads its connection from the ``SWARM_*`` environment."""

    name: str
    command: tuple[str, ...]
    description: str = ""


@dataclass(frozen=True)
class Fleet:
    """A parsed, checked fleet file. ``scenario_ref``: what names the scenario (a file path
    resolved against the fleet file's folder); ``scenario``: the scenario it loads, the
    one every process of the fleet loads."""

    source: Path
    version: int
    name: str
    scenario_ref: ScenarioRef
    lockstep: bool
    scenario: Scenario
    sim: SimDeployment | None
    drivers: Mapping[str, HardwareDriver]
    all: Level
    types: Mapping[str, Level]
    robots: Mapping[str, Level]


@dataclass(frozen=True)
class RobotDeployment:
    """One robot's effective settings after the cascade (robot > type > all > defaults).

    ``config_file``: the Zenoh json5 file the profile or config names (absolute).
    ``controller_overrides``: ControllerConfig keys set by the fleet file (validated).
    """

    robot_id: str
    robot_type: str
    host: str
    driver: str
    controller: str
    deadlock_resolution: bool
    mode: str
    connect: tuple[str, ...]
    listen: tuple[str, ...]
    multicast: bool | None
    profile: str | None
    config_file: Path | None
    controller_overrides: Mapping[str, Any]
    ros2: Ros2Settings = field(default_factory=Ros2Settings)

    @property
    def simulated(self) -> bool:
        return self.driver == SIMHOST


# ------------------------------------------------------------------- profiles


def profiles() -> dict[str, Path]:
    """Name -> path of every Zenoh profile shipped in ``deploy/profiles/``."""
    folder = resources.files(_PROFILE_PACKAGE).joinpath(_PROFILE_DIR)
    if not folder.is_dir():
        return {}
    return {
        entry.name[: -len(".json5")]: Path(str(entry))
        for entry in sorted(folder.iterdir(), key=lambda e: e.name)
        if entry.name.endswith(".json5")
    }


def profile_path(name: str) -> Path:
    """The json5 file of the shipped profile ``name``; ValueError naming the valid ones."""
    known = profiles()
    if name not in known:
        raise ValueError(f"unknown profile {name!r} (valid: {', '.join(known) or 'none shipped'})")
    return known[name]


# ------------------------------------------------------------------- the reader


def _read_link(t: Table, base_dir: Path) -> LinkSettings:
    mode = t.string("mode", None, choices=MODES, what="mode") if t.has("mode") else None
    connect = _endpoints(t, "connect")
    listen = _endpoints(t, "listen")
    multicast = t.boolean("multicast") if t.has("multicast") else None
    profile = config = None
    if t.has("profile") and t.has("config"):
        raise ScenarioError("give either 'profile' or 'config', not both", path=t.path + ("config",))
    if t.has("profile"):
        profile = t.string("profile")
        try:
            profile_path(profile)
        except ValueError as err:
            raise ScenarioError(str(err), path=t.path + ("profile",)) from None
    if t.has("config"):
        config = (base_dir / t.string("config")).resolve()
        if not config.is_file():
            raise ScenarioError(f"Zenoh config file not found: {config}", path=t.path + ("config",))
    t.seen.update(("mode", "profile", "config", "multicast"))
    t.finish()
    return LinkSettings(mode=mode, connect=connect, listen=listen, multicast=multicast,
                        profile=profile, config=config)


def _endpoints(t: Table, key: str) -> tuple[str, ...] | None:
    if not t.has(key):
        t.seen.add(key)
        return None
    values = t.strings(key)
    for k, value in enumerate(values):
        # proto/address[:port][?metadata][#config]: what Zenoh accepts as a locator.
        if not re.match(r"^[a-z0-9]+/\S+$", value):
            raise ScenarioError(
                f"bad endpoint {value!r} (expected PROTO/ADDRESS, e.g. tcp/10.0.0.2:7447)",
                path=t.path + (key, k),
            )
    return values


def _read_overrides(t: Table) -> dict[str, Any]:
    from agent.config import ControllerConfig

    for key in t.data:
        if key in _RESERVED_OVERRIDES:
            raise ScenarioError(
                f"set {key} with {_RESERVED_OVERRIDES[key]!r} one level up, not here",
                path=t.path + (key,),
            )
        try:
            ControllerConfig.from_overrides({key: t.data[key]})
        except (ValueError, TypeError) as err:
            raise ScenarioError(str(err), path=t.path + (key,)) from None
        t.seen.add(key)
    return dict(t.data)


def _read_ros2(t: Table) -> Ros2Settings:
    namespace = t.string("namespace") if t.has("namespace") else None
    if namespace is not None and not re.match(r"^/?[A-Za-z0-9_/]*$", namespace):
        raise ScenarioError(f"bad ROS namespace {namespace!r} (letters, digits, _ and /)", path=t.path + ("namespace",))
    offset = None
    if t.has("frame_offset"):
        value = t._raw("frame_offset", None)
        if not (isinstance(value, list) and len(value) == 3 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
            raise ScenarioError("expected [x, y, yaw] (m, m, rad)", path=t.path + ("frame_offset",))
        offset = tuple(float(v) for v in value)
    t.finish()
    return Ros2Settings(namespace, offset)


def _read_level(t: Table, base_dir: Path, locator: Locator) -> Level:
    host = t.string("host") if t.has("host") else None
    driver = t.string("driver") if t.has("driver") else None
    controller = t.string("controller", None, choices=CONTROLLERS, what="controller") if t.has("controller") else None
    deadlock = t.boolean("deadlock_resolution") if t.has("deadlock_resolution") else None
    link = _read_link(t.table("link", {}), base_dir)
    overrides = _read_overrides(t.table("controller_overrides", {}))
    ros2 = _read_ros2(t.table("ros2", {}))
    t.seen.update(("host", "driver", "controller", "deadlock_resolution"))
    t.finish()
    if driver is not None and driver != SIMHOST and not _DRIVER_NAME.match(driver):
        raise ScenarioError(f"bad driver name {driver!r} (use 1-32 of a-z, 0-9, _ and -)", path=t.path + ("driver",))
    return Level(host=host, driver=driver, controller=controller, deadlock_resolution=deadlock,
                 link=link, controller_overrides=overrides, ros2=ros2, line=locator.line_of(t.path))


def _read_levels(t: Table, base_dir: Path, locator: Locator) -> dict[str, Level]:
    levels = {}
    for key in t.data:
        levels[key] = _read_level(t.table(key), base_dir, locator)
    return levels


def _read_drivers(t: Table) -> dict[str, HardwareDriver]:
    drivers = {}
    for name in t.data:
        d = t.table(name)
        if name in BUILTIN_DRIVERS or not _DRIVER_NAME.match(name):
            raise ScenarioError(f"bad driver name {name!r} (use 1-32 of a-z, 0-9, _ and -; not "
                                f"{' or '.join(repr(b) for b in BUILTIN_DRIVERS)}, built in)",
                                path=d.path)
        command = d.strings("command")
        if not command:
            raise ScenarioError("needs at least the program", path=d.path + ("command",))
        drivers[name] = HardwareDriver(name, command, d.string("description", ""))
        d.finish()
        t.seen.add(name)
    return drivers


def _scenario_spec(spec: str, base_dir: Path) -> str:
    """A scenario file path is taken relative to the fleet file; names stay names."""
    if spec.endswith(".toml") or "/" in spec:
        return str((base_dir / spec).resolve())
    return spec


def _params(t: Table) -> dict[str, str]:
    params = {}
    for key, value in t.data.items():
        if isinstance(value, bool):
            value = str(value).lower()
        elif not isinstance(value, (int, float, str)):
            raise ScenarioError("expected a string or number", path=t.path + (key,))
        params[key] = str(value)
        t.seen.add(key)
    return params


def _fleet_from_data(data: dict[str, Any], source: Path, locator: Locator) -> Fleet:
    base_dir = source.parent
    top = Table(data, ())
    version = top._raw("version", None)
    if version is None:
        raise ScenarioError("missing required key 'version' (this build reads version = 1)", path=("version",))
    if not isinstance(version, int) or isinstance(version, bool) or version != FLEET_FORMAT_VERSION:
        raise ScenarioError(
            f"unsupported fleet format version {version!r} (this build reads {FLEET_FORMAT_VERSION})",
            path=("version",),
        )
    name = top.string("fleet")
    try:
        check_name("fleet", name)
    except LinkConfigError as err:
        raise ScenarioError(str(err), path=("fleet",)) from None
    spec = _scenario_spec(top.string("scenario"), base_dir)
    params = _params(top.table("params", {}))
    seed = top.integer("seed", None, minimum=0)
    lockstep = top.boolean("lockstep", False)
    scenario_ref = ScenarioRef.of(spec, params, seed)
    try:
        scenario = scenario_ref.load()
    except ScenarioError as err:
        raise ScenarioError(f"cannot load the scenario: {err}", path=("scenario",)) from None
    sim = None
    if top.has("sim"):
        s = top.table("sim")
        sim = SimDeployment(host=s.string("host", DEFAULT_HOST), link=_read_link(s.table("link", {}), base_dir),
                            protective_stop=s.boolean("protective_stop", False))
        s.finish()
    top.seen.add("sim")
    drivers = _read_drivers(top.table("drivers", {}))
    all_level = _read_level(top.table("all", {}), base_dir, locator)
    types = _read_levels(top.table("types", {}), base_dir, locator)
    robots = _read_levels(top.table("robots", {}), base_dir, locator)
    top.finish()
    fleet = Fleet(source=source, version=version, name=name, scenario_ref=scenario_ref, lockstep=lockstep, scenario=scenario, sim=sim, drivers=drivers, all=all_level,
                  types=types, robots=robots)
    _check_fleet(fleet)
    return fleet


def _check_fleet(fleet: Fleet) -> None:
    """Cross-checks: known robots and types, known drivers, one simulator for simulated robots."""
    known_types = {r.type for r in fleet.scenario.robots}
    for rtype in fleet.types:
        if rtype not in known_types:
            raise ScenarioError(
                f"no robot of type {rtype!r} in scenario {fleet.scenario.name!r} (types: {', '.join(sorted(known_types))})",
                path=("types", rtype),
            )
    ids = fleet.scenario.robot_ids
    for rid in fleet.robots:
        if rid not in ids:
            raise ScenarioError(
                f"no robot {rid!r} in scenario {fleet.scenario.name!r} (robots: {', '.join(ids)})",
                path=("robots", rid),
            )
    simulated = []
    for rid in ids:
        where, driver = _driver_source(fleet, rid)
        if driver not in BUILTIN_DRIVERS and driver not in fleet.drivers:
            raise ScenarioError(
                f"unknown driver {driver!r} (valid: {', '.join([*BUILTIN_DRIVERS, *fleet.drivers])};"
                f" declare hardware drivers in [drivers.{driver}])",
                path=where + ("driver",),
            )
        if driver == SIMHOST:
            simulated.append(rid)
    hardware = [rid for rid in ids if rid not in simulated]
    if simulated and hardware:
        where, driver = _driver_source(fleet, hardware[0])
        raise ScenarioError(
            f"{hardware[0]} uses {driver!r} but {', '.join(simulated)} use simhost: simhost simulates every"
            " robot of the scenario, so a fleet is either all simulated or all hardware",
            path=where + ("driver",),
        )
    if simulated and fleet.sim is None:
        raise ScenarioError("robots use driver 'simhost' but there is no [sim] table saying where it runs",
                            path=("sim",))


def _driver_source(fleet: Fleet, robot_id: str) -> tuple[tuple, str]:
    """(the path of the level that sets the robot's driver, the driver)."""
    rtype = fleet.scenario.robot(robot_id).type
    for path, level in _levels(fleet, robot_id, rtype):
        if level.driver is not None:
            return path, level.driver
    return ("all",), SIMHOST


def _levels(fleet: Fleet, robot_id: str, rtype: str) -> list[tuple[tuple, Level]]:
    """Cascade levels, most specific first."""
    levels = []
    if robot_id in fleet.robots:
        levels.append((("robots", robot_id), fleet.robots[robot_id]))
    if rtype in fleet.types:
        levels.append((("types", rtype), fleet.types[rtype]))
    levels.append((("all",), fleet.all))
    return levels


def _syntax_error(err: tomllib.TOMLDecodeError, source: str) -> FleetError:
    match = re.search(r"\(at line (\d+), column \d+\)", str(err))
    reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", str(err)) or "invalid TOML"
    return FleetError(f"TOML syntax error: {reason}", source=source, line=int(match.group(1)) if match else None)


def parse_fleet_text(text: str, source: str | Path = "fleet.toml") -> Fleet:
    """Parse and check fleet TOML ``text``; ``source`` names it in errors and anchors
    relative paths (scenario file, Zenoh config files)."""
    source = Path(source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise _syntax_error(err, str(source)) from None
    locator = Locator(text)
    try:
        return _fleet_from_data(data, source.resolve(), locator)
    except ScenarioError as err:
        raise FleetError(err.reason, path=err.path, source=str(source), line=locator.line_of(err.path) or 1) from None


def load_fleet(path: str | Path) -> Fleet:
    """Read, parse and check the fleet file at ``path``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise FleetError(f"cannot read fleet file: {err}", source=str(path)) from None
    return parse_fleet_text(text, path)


# ------------------------------------------------------------------ the cascade


def resolve(fleet: Fleet, robot_id: str) -> RobotDeployment:
    """``robot_id``'s effective settings: robot > type > all > built-in defaults."""
    if robot_id not in fleet.scenario.robot_ids:
        raise FleetError(
            f"no robot {robot_id!r} in scenario {fleet.scenario.name!r} (robots: {', '.join(fleet.scenario.robot_ids)})",
            source=str(fleet.source),
        )
    rtype = fleet.scenario.robot(robot_id).type
    levels = [level for _, level in _levels(fleet, robot_id, rtype)]

    def first(attr: str, default: Any) -> Any:
        return next((getattr(l, attr) for l in levels if getattr(l, attr) is not None), default)

    link = LinkSettings()
    ros2 = Ros2Settings()
    overrides: dict[str, Any] = {}
    for level in reversed(levels):  # least specific first, so specific levels write last
        link = level.link.over(link)
        ros2 = level.ros2.over(ros2)
        overrides.update(level.controller_overrides)
    return RobotDeployment(
        robot_id=robot_id,
        robot_type=rtype,
        host=first("host", DEFAULT_HOST),
        driver=first("driver", SIMHOST),
        controller=first("controller", DEFAULT_CONTROLLER),
        deadlock_resolution=first("deadlock_resolution", True),
        mode=link.mode or _file_mode(_zenoh_file(link)),
        connect=link.connect or (),
        listen=link.listen or (),
        multicast=link.multicast,
        profile=link.profile,
        config_file=_zenoh_file(link),
        controller_overrides=overrides,
        ros2=ros2,
    )


def resolve_all(fleet: Fleet) -> dict[str, RobotDeployment]:
    """Every robot's deployment, in scenario order."""
    return {rid: resolve(fleet, rid) for rid in fleet.scenario.robot_ids}


def _file_mode(path: Path | None) -> str:
    """The top-level ``mode:`` a json5 file sets (else peer). Needed because LinkConfig
    always writes its mode over the file, so an unset mode must carry the file's."""
    return "peer" if path is None else file_mode(path)


def _zenoh_file(link: LinkSettings) -> Path | None:
    if link.profile is not None:
        return profile_path(link.profile)
    return link.config


# ------------------------------------------------------------------ what to run


def _link_args(fleet: Fleet, mode: str, connect, listen, multicast, config_file) -> list[str]:
    return link_args(mode=mode, connect=connect, listen=listen, config_file=config_file, multicast=multicast,
                     fleet=fleet.name)


def _agent_options(d: RobotDeployment) -> AgentOptions:
    return AgentOptions(controller=d.controller, deadlock_resolution=d.deadlock_resolution,
                        overrides=d.controller_overrides)


def agent_command(fleet: Fleet, robot_id: str, program: tuple[str, ...] = ("swarm",)) -> list[str]:
    """The exact ``swarm agent`` command line that runs ``robot_id``'s controller on its host.

    Controller overrides other than the safety filter and deadlock resolution become
    ``--set KEY=VALUE`` (one per key, sorted). ``program``: how to call swarm, e.g.
    ``("python3", "-m", "swarm")``.
    """
    d = resolve(fleet, robot_id)
    link = _link_args(fleet, d.mode, d.connect, d.listen, d.multicast, d.config_file)
    return [*program, *agent_argv(fleet.scenario_ref, robot_id, _agent_options(d), lockstep=fleet.lockstep,
                                  link=link)]


def sim_command(fleet: Fleet, program: tuple[str, ...] = ("swarm",), results: Path | None = None) -> list[str]:
    """The ``swarm sim`` command line for the ``[sim]`` host; ValueError for a hardware fleet."""
    if fleet.sim is None or not all(d.simulated for d in resolve_all(fleet).values()):
        raise FleetError("this fleet runs hardware drivers, not simhost: there is no simulator to start",
                         source=str(fleet.source))
    link = fleet.sim.link
    zenoh_file = _zenoh_file(link)
    flags = _link_args(fleet, link.mode or _file_mode(zenoh_file), link.connect or (), link.listen or (),
                       link.multicast, zenoh_file)
    return [*program, *sim_argv(fleet.scenario_ref, lockstep=fleet.lockstep, results=results,
                                protective_stop=fleet.sim.protective_stop, link=flags)]


def driver_command(fleet: Fleet, robot_id: str) -> list[str]:
    """The hardware driver's argv for ``robot_id`` (``{robot}`` filled in); it takes its
    connection from :func:`link_env`. FleetError for a simulated robot."""
    d = resolve(fleet, robot_id)
    if d.simulated:
        raise FleetError(f"robot {robot_id!r} is simulated by simhost: it has no driver process",
                         source=str(fleet.source))
    if d.driver == ROS2:  # it reads its connection, namespace and offset from the file
        return ["swarm", "driver", "ros2", "--robot", robot_id, "--fleet-file", str(fleet.source)]
    return [part.replace("{robot}", robot_id) for part in fleet.drivers[d.driver].command]


def link_config(fleet: Fleet, robot_id: str) -> LinkConfig:
    """The LinkConfig ``robot_id``'s agent (and hardware driver) joins the fleet with."""
    d = resolve(fleet, robot_id)
    return LinkConfig(mode=d.mode, connect=d.connect, listen=d.listen, multicast=d.multicast,
                      config_file=d.config_file, fleet=fleet.name)


def driver_link_config(fleet: Fleet, robot_id: str) -> LinkConfig:
    """The LinkConfig of ``robot_id``'s ``ros2`` driver: it runs beside the agent, so it
    listens on nothing and connects to where the agent listens (and where it connects)."""
    d = resolve(fleet, robot_id)
    return LinkConfig(mode=d.mode, connect=(*d.listen, *d.connect), listen=(), multicast=d.multicast,
                      config_file=d.config_file, fleet=fleet.name)


def link_env(fleet: Fleet, robot_id: str) -> dict[str, str]:
    """``SWARM_*`` variables carrying ``robot_id``'s connection (systemd EnvironmentFile)."""
    d = resolve(fleet, robot_id)
    env = {ENV_FLEET: fleet.name, ENV_MODE: d.mode}
    if d.connect:
        env[ENV_CONNECT] = ",".join(d.connect)
    if d.listen:
        env[ENV_LISTEN] = ",".join(d.listen)
    if d.multicast is not None:
        env[ENV_MULTICAST] = "true" if d.multicast else "false"
    if d.config_file is not None:
        env[ENV_CONFIG] = str(d.config_file)
    return env


def env_file_text(fleet: Fleet, robot_id: str) -> str:
    """An EnvironmentFile for ``swarm-agent@ROBOT.service`` (see ``deploy/systemd``)."""
    env = link_env(fleet, robot_id)
    env["SWARM_SCENARIO_ARGS"] = _words(fleet.scenario_ref.args())
    env["SWARM_AGENT_ARGS"] = _words(agent_options(_agent_options(resolve(fleet, robot_id)), fleet.lockstep))
    lines = [f"# swarm agent {robot_id} of fleet {fleet.name} (from {fleet.source.name})"]
    lines += [f"{key}={shlex.quote(value)}" for key, value in env.items()]
    return "\n".join(lines) + "\n"


def _words(args) -> str:
    """Arguments for an unbraced ``$VAR`` in a unit's ExecStart, which systemd splits on
    whitespace (and does not unquote): so no argument may hold whitespace."""
    for arg in args:
        if not arg or any(ch.isspace() for ch in arg):
            raise FleetError(f"argument {arg!r} cannot be passed through a systemd EnvironmentFile "
                             "(empty or holds whitespace)")
    return " ".join(args)


def agent_config(fleet: Fleet, robot_id: str, link: LinkConfig | None = None):
    """The :class:`agent.process.AgentConfig` of ``robot_id`` (for ``swarm agent --fleet-file``).

    ``link``: replaces the fleet file's connection (e.g. after environment/flags on top).
    """
    from agent.config import config_for_scenario
    from agent.process import AgentConfig

    d = resolve(fleet, robot_id)
    overrides = dict(d.controller_overrides)
    overrides["safety_filter"] = d.controller
    if not d.deadlock_resolution:
        overrides["deadlock_resolution"] = False
    return AgentConfig(
        scenario=fleet.scenario,
        robot_id=robot_id,
        link=link or link_config(fleet, robot_id),
        controller=config_for_scenario(fleet.scenario, overrides, robot_id),
        lockstep=fleet.lockstep,
    )


def describe(fleet: Fleet) -> list[str]:
    """One line per process of the fleet: where it runs and what it runs (for ``--dry-run``)."""
    lines = []
    if fleet.sim is not None and all(d.simulated for d in resolve_all(fleet).values()):
        lines.append(f"{fleet.sim.host}: {shlex.join(sim_command(fleet))}")
    for rid, d in resolve_all(fleet).items():
        if not d.simulated:
            lines.append(f"{d.host}: {shlex.join(driver_command(fleet, rid))}")
        lines.append(f"{d.host}: {shlex.join(agent_command(fleet, rid))}")
    return lines

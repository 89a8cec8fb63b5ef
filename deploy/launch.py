"""Start a whole fleet on this machine: the simulator and one agent process per robot,
over real Zenoh on loopback, each process with its own listen port and multicast off.

The processes are a :class:`deploy.processes.ProcessGroup`: they die with their parent
and are always reaped on close, so Ctrl-C or a crash leaves no orphans.

``via="ros2"``: the simulator presents its robots as ROS 2 robots (``swarm sim --ros2``)
and one ``swarm driver ros2`` per robot bridges each to the fleet, with the robot's start
pose as its frame offset; real time only. These processes stay on this machine's ROS 2
discovery (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless set); give concurrent runs
their own ``ROS_DOMAIN_ID``.

Supervision: every agent is started with the fleet's :class:`RestartPolicy` (systemd's
``Restart=on-failure`` with a start limit, as the shipped unit): a crashed agent is
restarted after ``delay_s`` wall seconds while the rest of the fleet carries on (in
lockstep as in real time: the world does not wait for a dead agent, so its robot stands
for the delay and the new process's start-up, whatever simulated time that is), and one
that keeps crashing is given up on, its robot left standing. Only the simulator's end, or
the operator's Ctrl-C, ends a run (:func:`run_fleet`); then the ground truth received so
far (:class:`deploy.truth.ReceivedTruth`) stands in for the simulator's results if it
wrote none, and the run is ``partial``.
"""

from __future__ import annotations

import json
import logging
import socket
import subprocess
import threading
import time
import uuid
from contextlib import AbstractContextManager, ExitStack, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from deploy.chaos import SIM_TARGET, Chaos, Kill, KillSwitch, kill_plan
from deploy.command_line import PYTHON_SWARM, AgentOptions, agent_argv, link_args, ros2_driver_argv, sim_argv
from deploy.processes import (POLL_S, ChildRestarts, ProcessFailed, ProcessGroup, ProcessTimeout, RestartPolicy,
                              SupervisionEvent, describe_exit)
from deploy.truth import ReceivedTruth
from scenarios.registry import ScenarioRef
from swarmlink import LinkConfig, Session

log = logging.getLogger(__name__)

SIM = "sim"  # the simulator's process name
ROUTER = "router"  # the router's process name (network "router")
NETWORK_MESH, NETWORK_ROUTER = "mesh", "router"
NETWORKS = (NETWORK_MESH, NETWORK_ROUTER)
VIA_ROS2 = "ros2"
VIAS = (VIA_ROS2,)
# A local fleet's ROS 2 processes find each other on this machine only.
_LOCAL_ROS_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


# Past this many robots a local fleet is routed and its agents share processes: a full
# mesh of 64 peers is 2016 links, and 64 interpreters with their imports fill memory.
LARGE_FLEET = 32
LARGE_FLEET_AGENTS_PER_PROCESS = 8


def fleet_layout(robots: int, agents_per_process: int | None = None, network: str | None = None) -> tuple[int, str]:
    """(agents per process, network) for a local fleet of ``robots``: what is given, else
    one process per robot, or for more than ``LARGE_FLEET`` robots
    ``LARGE_FLEET_AGENTS_PER_PROCESS`` agents per process (agent.host: one session each,
    so 128 robots are 16 peers and 153 links, not 8128); a full mesh either way."""
    large = robots > LARGE_FLEET
    k = agents_per_process if agents_per_process is not None else (LARGE_FLEET_AGENTS_PER_PROCESS if large else 1)
    return k, network if network is not None else NETWORK_MESH


def free_ports(count: int) -> list[int]:
    """``count`` distinct free TCP ports on 127.0.0.1."""
    sockets, ports = [], []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            sockets.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in sockets:
            s.close()
    return ports


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def agent_name(robot_id: str) -> str:
    """The process name of ``robot_id``'s agent (and its log file's stem)."""
    return f"agent-{robot_id}"


def driver_name(robot_id: str) -> str:
    """The process name of ``robot_id``'s ROS 2 driver (``via="ros2"``)."""
    return f"driver-{robot_id}"


@dataclass(frozen=True)
class LocalFleetSpec:
    """What to start. ``scenario``: every process loads it, so all see the identical
    scenario. ``agents``: every agent's controller options. ``sim_results``: where the
    simulator writes its results; ``sim_duration_s``: simulated seconds (None: the
    scenario's time limit). ``log_dir``: one log per process (None: discarded).
    ``protective_stop``: the simulated drivers' protective stop on. ``restart``: how
    crashed agents are restarted (None: not at all, a crash is an error). ``via``: None,
    or ``"ros2"``: the robots go through ROS 2 (real time, not lockstep).
    ``agents_per_process``: robots whose agents share a process (agent.host; 1: one
    process per robot, as deployed). ``network``: ``mesh``, every process a Zenoh peer
    connected to the others (N(N-1)/2 links), or ``router``, every process a client of one
    ``swarm router`` (N links). ``sim_stop_when_done`` False: the world runs its whole
    duration even once every robot is at its goal (a benchmark's fixed duration)."""

    scenario: ScenarioRef
    lockstep: bool = True
    agents: AgentOptions = AgentOptions()
    sim_results: Path | None = None
    sim_duration_s: float | None = None
    protective_stop: bool = False
    fleet: str = field(default_factory=lambda: "run" + uuid.uuid4().hex[:8])
    log_dir: Path | None = None
    restart: RestartPolicy | None = RestartPolicy()
    via: str | None = None
    agents_per_process: int = 1
    network: str = NETWORK_MESH
    sim_stop_when_done: bool = True

    def __post_init__(self) -> None:
        if self.agents_per_process < 1:
            raise ValueError("agents per process must be at least 1")
        if self.network not in NETWORKS:
            raise ValueError(f"unknown network {self.network!r} (valid: {', '.join(NETWORKS)})")
        if self.via is not None and self.via not in VIAS:
            raise ValueError(f"unknown --via {self.via!r} (valid: {', '.join(VIAS)})")
        if self.via == VIA_ROS2 and self.lockstep:
            raise ValueError("--via ros2 runs in real time, not in lockstep")
        if self.via == VIA_ROS2 and self.protective_stop:
            raise ValueError("--via ros2 with --protective-stop is not supported: the stop is each driver's")


class LocalFleet:
    """The simulator and agent processes of one fleet on this machine; a context manager.
    ``scenario``: the loaded scenario. ``processes``: the running children, by name
    (``sim``, ``agent-ID``). ``link_for_tools``: a LinkConfig that reaches every process
    (for the orchestrator's own session, dashboard, recorder). ``supervision``: every
    supervision event of the agents (``process``, ``event``, ``returncode``, and
    ``sim_time_s`` from the clock given to :meth:`start`), in order."""

    def __init__(self, spec: LocalFleetSpec) -> None:
        self.spec = spec
        self.scenario = spec.scenario.load()
        ids = self.scenario.robot_ids
        drivers = len(ids) if spec.via == VIA_ROS2 else 0
        ports = free_ports(len(ids) + 3 + drivers)
        self.sim_port, self.tool_port, self.router_port = ports[0], ports[1], ports[2]
        agent_ports, driver_ports = ports[3:3 + len(ids)], ports[3 + len(ids):]
        self.agent_ports = dict(zip(ids, agent_ports))
        self.driver_ports = dict(zip(ids, driver_ports))  # robot id -> its ROS 2 driver's port
        k = spec.agents_per_process
        # Each process's robots, in the scenario's order; named for its robots.
        self.hosts = {agent_name(ids[i]) if k == 1 else f"agents-{ids[i]}-{ids[min(i + k, len(ids)) - 1]}":
                      tuple(ids[i:i + k]) for i in range(0, len(ids), k)}
        self.host_of = {rid: name for name, rids in self.hosts.items() for rid in rids}
        self.supervision: list[dict] = []
        self._peak_mb: dict[str, float] = {}
        self._sim_clock: Callable[[], float | None] = lambda: None
        self.processes = ProcessGroup(on_event=self._note)
        self.routed = spec.network == NETWORK_ROUTER
        if self.routed:
            self.link_for_tools = LinkConfig(mode="client", connect=(endpoint(self.router_port),), multicast=False,
                                             fleet=spec.fleet)
        else:
            self.link_for_tools = LinkConfig(
                mode="peer",
                listen=(endpoint(self.tool_port),),
                connect=tuple(endpoint(p) for p in [self.sim_port, *(self.agent_ports[h[0]] for h in self.hosts.values()),
                                                    *driver_ports]),
                multicast=False,
                fleet=spec.fleet,
            )
        if self.routed:  # up first: clients (the orchestrator's own session too) need it to open
            self.start_router()

    def _link(self, port: int, connect: list[int]) -> list[str]:
        if self.routed:  # every process a client of the router
            return link_args(mode="client", connect=[endpoint(self.router_port)], multicast=False,
                             fleet=self.spec.fleet)
        return link_args(connect=[endpoint(p) for p in connect], listen=[endpoint(port)], multicast=False,
                         fleet=self.spec.fleet)

    def start_router(self, timeout_s: float = 20.0) -> subprocess.Popen:
        """Start the router and wait (bounded) until it accepts connections."""
        proc = self._start(ROUTER, ["router", *link_args(listen=[endpoint(self.router_port)], multicast=False,
                                                         fleet=self.spec.fleet)])
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
                if probe.connect_ex(("127.0.0.1", self.router_port)) == 0:
                    return proc
            time.sleep(0.05)
        self.processes.close()
        raise RuntimeError(f"the router did not come up on port {self.router_port} within {timeout_s:.0f} s")

    def _start(self, name: str, argv: list[str], restart: RestartPolicy | None = None,
               env: dict[str, str] | None = None) -> subprocess.Popen:
        log_file = self.spec.log_dir / f"{name}.log" if self.spec.log_dir is not None else None
        return self.processes.start(name, [*PYTHON_SWARM, *argv], log_file=log_file, restart=restart, env=env)

    def _ros_env(self) -> dict[str, str] | None:
        import os

        if self.spec.via != VIA_ROS2:
            return None
        return {k: v for k, v in _LOCAL_ROS_ENV.items() if k not in os.environ}

    def _note(self, event: SupervisionEvent) -> None:
        self.supervision.append({"process": event.name, "event": event.kind, "returncode": event.returncode,
                                 "sim_time_s": self._sim_clock()})

    def start_sim(self) -> subprocess.Popen:
        spec = self.spec
        # A launched fleet starts together: the world's clock waits for every agent.
        return self._start(SIM, sim_argv(spec.scenario, lockstep=spec.lockstep, duration_s=spec.sim_duration_s,
                                         results=spec.sim_results, protective_stop=spec.protective_stop,
                                         start_with_fleet=True, ros2=spec.via == VIA_ROS2,
                                         stop_when_done=spec.sim_stop_when_done,
                                         link=self._link(self.sim_port, [self.tool_port])), env=self._ros_env())

    def start_driver(self, robot_id: str) -> subprocess.Popen:
        """Start ``robot_id``'s ROS 2 driver (``via="ros2"``): its odometry starts at the
        robot's start pose, so that is its frame offset. Its agent connects to it."""
        from ros2bridge.convert import start_offset

        link = self._link(self.driver_ports[robot_id], [self.tool_port])
        return self._start(driver_name(robot_id),
                           ros2_driver_argv(robot_id, start_offset(self.scenario, robot_id).text(), link=link),
                           env=self._ros_env())

    def start_agent(self, robot_id: str) -> subprocess.Popen:
        """Start the process of ``robot_id``'s agent (and of the others it hosts, see
        ``agents_per_process``); it connects to the simulator, the tools and every earlier
        agent (so the agents form a full mesh without multicast), or to the router."""
        name = self.host_of[robot_id]
        rids = self.hosts[name]
        firsts = [host[0] for host in self.hosts.values()]
        earlier = [self.agent_ports[j] for j in firsts[: firsts.index(rids[0])]]
        own_driver = [self.driver_ports[r] for r in rids if r in self.driver_ports]
        link = self._link(self.agent_ports[rids[0]], [self.sim_port, self.tool_port, *own_driver, *earlier])
        return self._start(name, agent_argv(self.spec.scenario, rids, self.spec.agents,
                                            lockstep=self.spec.lockstep, link=link),
                           restart=self.spec.restart)

    def start(self, sim_clock: Callable[[], float | None] | None = None) -> "LocalFleet":
        """Start the simulator and every agent. ``sim_clock``: simulated time now (s, None
        when unknown), to stamp supervision events with."""
        if sim_clock is not None:
            self._sim_clock = sim_clock
        self.start_sim()
        for rid in self.driver_ports:
            self.start_driver(rid)
        for rids in self.hosts.values():
            self.start_agent(rids[0])
        return self

    def links(self) -> int:
        """Zenoh links between this fleet's processes: a full mesh of the simulator, the
        tools and the agent processes, or one per client to the router."""
        processes = 2 + len(self.hosts) + len(self.driver_ports)
        return processes if self.routed else processes * (processes - 1) // 2

    def sample_memory(self) -> None:
        """Note each process's resident memory; :meth:`memory_mb` reports the peaks."""
        for name, mb in self.processes.rss_mb().items():
            self._peak_mb[name] = max(self._peak_mb.get(name, 0.0), mb)

    def memory_mb(self) -> dict:
        """Peak resident memory (MB): the simulator, the agent processes together, and
        per robot (their sum over the robots: interpreter and imports included)."""
        agents = sum(mb for name, mb in self._peak_mb.items() if name in self.hosts)
        return {"sim": self._peak_mb.get(SIM), "agents": agents, "per_robot": agents / max(len(self.host_of), 1),
                "agent_processes": len(self.hosts)}

    def kill(self, target: str) -> bool:
        """SIGKILL ``target``'s process (a robot id: its agent; ``sim``: the simulator)
        without waiting; False when it was not running."""
        return self.processes.send_signal(SIM if target == SIM_TARGET else self.host_of.get(target, agent_name(target)))

    def restarts(self) -> dict[str, ChildRestarts]:
        """Each robot's agent's restarts so far, and whether it was given up."""
        return {rid: self.processes.restart_record(self.host_of[rid]) for rid in self.agent_ports}

    def wait_for_sim(self, timeout_s: float | None = None, *, stop: threading.Event | None = None,
                     poll_s: float = POLL_S, on_poll: Callable[[], None] | None = None) -> int | None:
        """Wait for the simulator to end, supervising the agents: its exit code (None:
        ``stop`` was set). Raises ProcessFailed when an unsupervised agent fails first,
        ProcessTimeout past ``timeout_s`` (s); see :meth:`ProcessGroup.wait_for_exit`."""
        return self.processes.wait_for_exit(SIM, timeout_s, stop=stop, poll_s=poll_s, on_poll=on_poll)

    def __enter__(self) -> "LocalFleet":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.processes.close()


# ---------------------------------------------------------------- one supervised run
@dataclass(frozen=True)
class RunOutcome:
    """How a run ended. ``partial``: before the world's end (the simulator died, Ctrl-C,
    ``stop``, the wall-clock limit); ``reason`` says which (None for a complete run)."""

    partial: bool = False
    reason: str | None = None

    @property
    def interrupted(self) -> bool:
        return self.reason == INTERRUPTED


INTERRUPTED = "interrupted"


class FleetRun:
    """One run of a local fleet as its orchestrator watches it; a context manager.

    ``fleet``: the processes; ``session``: the orchestrator's own (``name``); ``truth``:
    the ground truth received; ``kills``: the kill plan of ``kills`` and ``chaos`` (see
    :mod:`deploy.chaos`), carried out on the world's status. Closing stops the fleet
    (SIGTERM: a simulator that is still running writes its results) and the session.
    """

    def __init__(self, spec: LocalFleetSpec, name: str, kills: Sequence[Kill] = (), chaos: Chaos | None = None) -> None:
        if (kills or chaos) and spec.agents_per_process > 1:
            raise ValueError("--kill and --chaos kill one robot's agent: run one agent per process "
                             "(--agents-per-process 1)")
        self.spec = spec
        with ExitStack() as stack:
            self.fleet = stack.enter_context(LocalFleet(spec))
            self.scenario = scenario = self.fleet.scenario
            duration_s = spec.sim_duration_s if spec.sim_duration_s is not None else scenario.time_limit_s
            plan = kill_plan(kills, chaos, scenario.robot_ids, duration_s, default_seed=scenario.seed or 0)
            self.session = stack.enter_context(Session(self.fleet.link_for_tools, name))
            self.kills = KillSwitch(plan, self.fleet.kill)
            self.truth = ReceivedTruth(self.session, scenario, spec.protective_stop, self.kills.on_sim_time)
            self._stack = stack.pop_all()

    def __enter__(self) -> "FleetRun":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stack.close()

    def run(self, timeout_s: float | None = None, *, stop: threading.Event | None = None,
            on_poll: Callable[[], None] | None = None) -> RunOutcome:
        """Start the fleet and supervise it until the simulator ends, ``stop`` is set,
        Ctrl-C, or ``timeout_s`` wall seconds; how it ended. ``on_poll``: see
        :meth:`LocalFleet.wait_for_sim`."""
        try:
            self.fleet.start(sim_clock=self.truth.sim_time_s)
            code = self.fleet.wait_for_sim(timeout_s, stop=stop, poll_s=0.1, on_poll=on_poll)
        except KeyboardInterrupt:
            log.warning("interrupted: stopping the fleet")
            return RunOutcome(True, INTERRUPTED)
        except ProcessTimeout as err:
            log.error("%s: stopping the fleet", err)
            return RunOutcome(True, f"wall-clock limit of {timeout_s:.0f} s")
        except ProcessFailed as err:  # only an unsupervised agent (restart None)
            log.error("%s: stopping the fleet", err)
            return RunOutcome(True, str(err))
        if code is None:
            return RunOutcome(True, "stopped")
        if code != 0:
            log.error("the simulator died (%s): the run ends here", describe_exit(code))
            return RunOutcome(True, f"the simulator died ({describe_exit(code)})")
        return RunOutcome()

    def results(self) -> dict:
        """The simulator's results if it wrote them, else the ground truth received (after
        :meth:`close`, so that a stopped simulator has written its own)."""
        path = self.spec.sim_results
        if path is not None and path.exists():
            return json.loads(path.read_text())
        log.warning("no results from the simulator: reporting the ground truth received up to the end")
        return self.truth.results()


def restart_counts(restarts: dict[str, ChildRestarts]) -> tuple[dict[str, int], list[str]]:
    """({robot id: restarts}, [robot ids given up]) from :meth:`LocalFleet.restarts`."""
    return {rid: r.restarts for rid, r in restarts.items()}, [rid for rid, r in restarts.items() if r.given_up]


# ---------------------------------------------------------------- swarm launch / swarm demo
@dataclass(frozen=True)
class LaunchConfig:
    """A whole fleet on this machine in real time (or lockstep). ``dashboard``: the live
    console view; otherwise plain status lines every ``report_every_s``. ``record``: an
    MCAP file of every message; ``plots_dir``: PNGs made from it at the end; ``video``: an
    MP4 of it made at the end (``swarm render``). ``foxglove_port``: a live Foxglove view
    on this port (deploy.view).
    ``fleet_file``: every agent takes its controller and settings from this fleet file.
    ``protective_stop``: the simulated drivers' protective stop on. ``kills``, ``chaos``:
    processes to SIGKILL (see :mod:`deploy.chaos`); ``restart``: how crashed agents are
    restarted. ``wall_timeout_s``: wall time before the run is cut off (s). ``via``: see
    :class:`LocalFleetSpec`."""

    scenario: ScenarioRef
    controller: str | None = None
    deadlock_resolution: bool = True
    lockstep: bool = False
    dashboard: bool = True
    report_every_s: float = 2.0
    record: Path | None = None
    plots_dir: Path | None = None
    video: Path | None = None
    log_dir: Path | None = None
    wall_timeout_s: float = 3600.0
    fleet_file: Path | None = None
    protective_stop: bool = False
    kills: tuple[Kill, ...] = ()
    chaos: Chaos | None = None
    restart: RestartPolicy = RestartPolicy()
    foxglove_port: int | None = None
    via: str | None = None


class LatestStatus:
    """Every agent's latest status, for status lines and the final summary."""

    def __init__(self) -> None:
        self.agents: dict = {}

    def on_agent(self, received) -> None:
        self.agents[received.message.robot_id] = received.message

    def line(self, robots: int, world, restarts: int = 0) -> str:
        """One status line: ``world`` the newest WorldStatus (None: none yet), ``restarts``
        the agent restarts so far."""
        w = world
        if w is None:
            return "waiting for the simulator…"
        errors = [s.formation_error_m for s in self.agents.values()]
        deadlocks = sum(s.deadlocks_detected for s in self.agents.values())
        sep = f"{w.min_separation_m:.2f} m" if w.min_separation_m >= 0 else "-"
        return (
            f"t={w.sim_time_s:6.1f} s  rtf={w.real_time_factor:4.2f}  agents {len(self.agents)}/{robots}  "
            f"collisions {w.collisions}  falls {w.falls}  min sep {sep}  "
            f"formation err {sum(errors) / max(len(errors), 1):.2f} m  deadlocks {deadlocks}  "
            f"at goal {sum(s.at_goal for s in self.agents.values())}  restarts {restarts}"
        )


def _log_model(scenario, controller: str | None) -> None:
    from agent.config import config_for_scenario
    from agent.sapie.metadata import describe_model

    chosen = config_for_scenario(scenario, {"safety_filter": controller} if controller else {})
    log.info("controller %s, SAPIE-CBF model %s", chosen.safety_filter, describe_model(chosen))


def main(config: LaunchConfig, stop=None) -> dict:
    """Start the fleet, supervise it until the simulator ends (or ``stop``/Ctrl-C), summarise."""
    import tempfile

    from deploy.recorder import recording
    from deploy.view import viewing
    from swarmlink.messages import AgentStatus

    stop = stop or threading.Event()
    status = LatestStatus()
    with tempfile.TemporaryDirectory(prefix="swarm-launch-") as tmp:
        spec = LocalFleetSpec(
            scenario=config.scenario,
            lockstep=config.lockstep,
            agents=AgentOptions(controller=config.controller, deadlock_resolution=config.deadlock_resolution,
                                fleet_file=config.fleet_file),
            sim_results=Path(tmp) / "sim.json",
            log_dir=config.log_dir,
            protective_stop=config.protective_stop,
            restart=config.restart,
            via=config.via,
        )
        with FleetRun(spec, "launch", config.kills, config.chaos) as run:
            _log_model(run.scenario, config.controller)
            run.session.subscribe(run.session.keys.all_agents("status"), AgentStatus, status.on_agent)
            with recording(run.session, config.record, run.scenario), \
                    viewing(run.session, config.foxglove_port, run.scenario):
                with _view(config, run, status) as on_poll:
                    outcome = run.run(config.wall_timeout_s, stop=stop, on_poll=on_poll)
        results = run.results()
    summary = _summary(run, config.record, status, results, outcome)
    if config.record is not None and config.plots_dir is not None and config.record.exists():
        try:
            from deploy.plots import main as plots_main

            summary["plots"] = [str(p) for p in plots_main(config.record, config.plots_dir)]
        except Exception as exc:  # plots are a convenience: never lose the run's summary for them
            log.warning("plots failed: %s", exc)
    if config.record is not None and config.video is not None and config.record.exists():
        try:
            from deploy.render import RenderConfig, main as render_main

            summary["video"] = render_main(RenderConfig(config.record, config.video))["output"]
        except Exception as exc:  # the same: the video is a convenience
            log.warning("video failed: %s", exc)
    return summary


def _view(config: LaunchConfig, run: FleetRun, status: LatestStatus) -> AbstractContextManager:
    """The live dashboard (yields no poll hook: it refreshes itself), or a status-line
    printer to poll."""
    if config.dashboard:
        from deploy.dashboard import attached

        return attached(run.session, scenario=run.scenario, restarts=run.fleet.restarts)
    return nullcontext(_status_printer(status, run, config.report_every_s))


def _status_printer(status: LatestStatus, run: FleetRun, every_s: float) -> Callable[[], None]:
    """A poll hook that prints a status line every ``every_s`` wall seconds."""
    robots = len(run.scenario.robots)
    next_line = time.monotonic()

    def print_due_line() -> None:
        nonlocal next_line
        if time.monotonic() >= next_line:
            restarts = sum(r.restarts for r in run.fleet.restarts().values())
            print(status.line(robots, run.truth.world, restarts), flush=True)
            next_line += every_s

    return print_due_line


def _summary(run: FleetRun, record: Path | None, status: LatestStatus, results: dict, outcome: RunOutcome) -> dict:
    gt = results.get("ground_truth", {})
    restarts, given_up = restart_counts(run.fleet.restarts())
    return {
        "scenario": run.scenario.name,
        "robots": len(run.scenario.robots),
        "interrupted": outcome.interrupted,
        "partial": outcome.partial,
        "partial_reason": outcome.reason,
        "sim_time_s": results.get("sim_time_s"),
        "collisions": gt.get("collisions"),
        "falls": gt.get("falls"),
        "min_separation_m": gt.get("min_separation_m"),
        "min_clearance_m": gt.get("min_clearance_m"),
        "reached": results.get("reached"),
        "formation_rmse_m": results.get("formation_rmse_m"),
        "protective_stops": results.get("protective_stops"),
        "deadlocks_detected": sum(s.deadlocks_detected for s in status.agents.values()),
        "deadlocks_resolved": sum(s.deadlocks_resolved for s in status.agents.values()),
        "agent_restarts": restarts,
        "agents_given_up": given_up,
        "kills": sum(k["outcome"] == "killed" for k in run.kills.record()),
        "recording": str(record) if record else None,
    }

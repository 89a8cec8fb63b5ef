"""Faulty links between agents: a delaying relay, packet loss, and the fault-matrix runner.

How faults are injected (``swarm bench faults``)
------------------------------------------------
Every cell runs in a network namespace of its own (:class:`NetnsLab` with one host), so
rules and ports never touch the machine's own network. Inside it, on loopback:

- the simulator listens on ``SIM_PORT``; every agent connects to it directly. That link
  stands in for the robot's own wired connection to its agent and stays clean;
- agent j reaches every earlier agent i only through a :class:`FaultRelay` route (a TCP
  proxy on ``RELAY_BASE_PORT + k``), which holds each chunk for the one-way ``delay_s``
  plus uniform jitter in both directions. A TCP stream cannot be reordered, so jitter is
  clamped to keep delivery times monotone;
- packet loss is real loss: ``iptables -m statistic --mode random`` DROP rules on the
  relay ports (each direction of the agent-to-relay leg), so TCP sees lost segments and
  retransmits (RTO >= 200 ms on Linux). Zenoh over TCP is reliable, so "loss" shows up as
  bursts of late, then flushed, neighbour data, not as missing samples;
- gossip and multicast scouting are off in every process, so two agents never open a
  direct connection that would bypass the relay; each cell reports the bytes the relay
  carried and the packets the rules dropped, as evidence that the faults were applied.

The runs are real time (not lockstep): in lockstep the simulator waits for every agent
each tick, so a delay only slows the run and the control loop never sees old data; in
real time 100 ms of delay is 100 ms of stale neighbour state, which is what a robot on a
bad network experiences. Agents start first; the simulator starts once every agent has
announced itself, so start-up time is not counted in the makespan.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

from deploy.command_line import PYTHON_SWARM, AgentOptions, agent_argv, link_args, sim_argv
from deploy.processes import ProcessFailed, ProcessTimeout
from scenarios.registry import ScenarioRef
from scenarios.scoring import run_succeeded
from swarmlink.lifecycle import stop_on_signals

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
SIM_PORT = 7447            # inside the cell's own namespace, so fixed ports never collide
AGENT_BASE_PORT = 7450
RELAY_BASE_PORT = 7600
RELAY_PORT_SPAN = 100      # relay ports RELAY_BASE_PORT .. +SPAN-1 carry the loss rules
READ_CHUNK_BYTES = 65536
PROBE_MARGIN_S = 15.0      # wall time past the probe's own timeout before it counts as hung


# ---------------------------------------------------------------- the relay
@dataclass(frozen=True)
class Route:
    """One forwarded port: connections to ``listen_port`` on the relay's host are proxied to
    ``target_host:target_port``. ``listen_port`` 0 picks a free port."""

    listen_port: int
    target_port: int
    target_host: str = LOOPBACK


@dataclass(frozen=True)
class RelayConfig:
    """``delay_s``: one-way delay added in each direction (s). ``jitter_s``: half-width of the
    uniform jitter added to it (s), clamped so a stream is never reordered.
    ``max_buffered_chunks``: chunks (of up to 64 KiB) held per direction before the relay
    stops reading (TCP back-pressure), so memory is bounded by 2 x chunks x 64 KiB per
    connection. ``connect_timeout_s``: wall time to reach a target. ``seed``: jitter RNG."""

    routes: tuple[Route, ...]
    host: str = LOOPBACK
    delay_s: float = 0.0
    jitter_s: float = 0.0
    max_buffered_chunks: int = 64
    connect_timeout_s: float = 5.0
    start_timeout_s: float = 5.0
    stop_timeout_s: float = 5.0
    seed: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ValueError(f"delay_s must be finite and >= 0, got {self.delay_s}")
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0):
            raise ValueError(f"jitter_s must be finite and >= 0, got {self.jitter_s}")
        if self.max_buffered_chunks < 1:
            raise ValueError("max_buffered_chunks must be >= 1")


class FaultRelay:
    """A TCP relay that delays, jitters and blackholes traffic; a context manager.

    It runs its own asyncio loop in a daemon thread. ``ports``: the bound listen port of
    each route, in order. ``set_blackhole(True)`` stops forwarding in both directions
    (data is held, up to the buffer bound, then the senders are back-pressured, like a
    partition); ``False`` releases it. ``stats()``: connections, bytes forwarded, peak
    buffered bytes.
    """

    def __init__(self, config: RelayConfig) -> None:
        self.config = config
        self.ports: list[int] = []
        self._rng = random.Random(config.seed)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._servers: list[asyncio.base_events.Server] = []
        self._tasks: set[asyncio.Task] = set()
        self._open: asyncio.Event | None = None  # set while forwarding (not blackholed)
        self._stopping: asyncio.Event | None = None  # set to end the loop
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stats = {"connections": 0, "failed_connects": 0, "bytes_forwarded": 0, "peak_buffered_bytes": 0}
        self._buffered = 0
        self._delay_s = config.delay_s
        self._jitter_s = config.jitter_s

    # -------------------------------------------- lifecycle
    def __enter__(self) -> "FaultRelay":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="fault-relay", daemon=True)
        self._thread.start()
        if not self._ready.wait(self.config.start_timeout_s):
            self.close()
            raise TimeoutError("fault relay did not start")
        if self._error is not None:
            self.close()
            raise RuntimeError(f"fault relay failed to start: {self._error}") from self._error

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # reported to start() through _error
            self._error = exc
        finally:
            self._ready.set()
            try:
                loop.run_until_complete(self._shutdown())
            finally:
                loop.close()

    async def _serve(self) -> None:
        self._open = asyncio.Event()
        self._open.set()
        self._stopping = asyncio.Event()
        for route in self.config.routes:
            server = await asyncio.start_server(
                lambda r, w, route=route: self._spawn(self._handle(r, w, route)),
                self.config.host, route.listen_port, reuse_address=True,
            )
            self._servers.append(server)
            self.ports.append(server.sockets[0].getsockname()[1])
        self._ready.set()
        await self._stopping.wait()

    async def _shutdown(self) -> None:
        for server in self._servers:
            server.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)

    def close(self) -> None:
        loop, thread = self._loop, self._thread
        if loop is not None and thread is not None and thread.is_alive():
            try:
                loop.call_soon_threadsafe(lambda: self._stopping is not None and self._stopping.set())
            except RuntimeError:
                pass  # loop already closed
            thread.join(self.config.stop_timeout_s)
        self._thread = None

    # -------------------------------------------- controls (any thread)
    def set_blackhole(self, on: bool) -> None:
        """Stop (True) or resume (False) forwarding on every route, both directions."""
        if self._loop is None or self._open is None:
            raise RuntimeError("relay not started")
        self._loop.call_soon_threadsafe(self._open.clear if on else self._open.set)

    def set_delay(self, delay_s: float, jitter_s: float = 0.0) -> None:
        """Change the one-way delay and jitter (s) for chunks read from now on."""
        RelayConfig(routes=(), delay_s=delay_s, jitter_s=jitter_s)  # validates
        self._delay_s, self._jitter_s = delay_s, jitter_s

    def stats(self) -> dict:
        return dict(self._stats)

    # -------------------------------------------- forwarding
    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _handle(self, client_r, client_w, route: Route) -> None:
        try:
            target_r, target_w = await asyncio.wait_for(
                asyncio.open_connection(route.target_host, route.target_port), self.config.connect_timeout_s)
        except (OSError, asyncio.TimeoutError) as exc:
            self._stats["failed_connects"] += 1
            log.debug("relay :%d -> %s:%d: %s", route.listen_port, route.target_host, route.target_port, exc)
            client_w.close()
            return
        self._stats["connections"] += 1
        pipes = [self._spawn(self._pipe(client_r, target_w)), self._spawn(self._pipe(target_r, client_w))]
        try:
            await asyncio.wait(pipes, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in pipes:
                task.cancel()
            for writer in (client_w, target_w):
                writer.close()

    def _due(self, now: float, last_due: float) -> float:
        jitter = self._rng.uniform(-self._jitter_s, self._jitter_s) if self._jitter_s > 0 else 0.0
        # A byte stream cannot be reordered: a chunk never overtakes the one before it.
        return max(last_due, now + max(0.0, self._delay_s + jitter))

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Read chunks, stamp each with its delivery time, deliver in order when due."""
        queue: asyncio.Queue = asyncio.Queue(self.config.max_buffered_chunks)
        loop = asyncio.get_running_loop()

        async def read() -> None:
            last_due = 0.0
            while True:
                data = await reader.read(READ_CHUNK_BYTES)
                if not data:
                    await queue.put(None)
                    return
                last_due = self._due(loop.time(), last_due)
                await queue.put((last_due, data))
                self._buffered += len(data)
                self._stats["peak_buffered_bytes"] = max(self._stats["peak_buffered_bytes"], self._buffered)

        reading = self._spawn(read())
        try:
            while True:
                item = await queue.get()
                if item is None:
                    if writer.can_write_eof():
                        writer.write_eof()
                    return
                due, data = item
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                await self._open.wait()
                self._buffered -= len(data)
                self._stats["bytes_forwarded"] += len(data)  # counted before the peer can see it
                writer.write(data)
                await writer.drain()
        except (ConnectionError, OSError):
            return
        finally:
            reading.cancel()


def relay_main(config: RelayConfig, stop: threading.Event | None = None, stats_out: Path | None = None,
               max_wall_s: float = 3600.0) -> dict:
    """Run a relay until SIGTERM/SIGINT, ``stop`` or ``max_wall_s``; returns (and writes) stats."""
    stop = stop or threading.Event()
    stop_on_signals(stop)
    with FaultRelay(config) as relay:
        log.info("relay up: ports %s, delay %.3f s, jitter %.3f s", relay.ports, config.delay_s, config.jitter_s)
        stop.wait(max_wall_s)
        stats = relay.stats() | {"ports": relay.ports}
    if stats_out is not None:
        Path(stats_out).write_text(json.dumps(stats) + "\n")
    return stats


# ---------------------------------------------------------------- packet loss (iptables)
class LossUnavailable(RuntimeError):
    """Packet loss cannot be injected here (no iptables, no namespaces)."""


def iptables_binary() -> str:
    found = shutil.which("iptables")
    if found is None:
        raise LossUnavailable("packet loss needs iptables (apt-get install iptables); the kernel has no netem")
    return found


def loss_rules(probability: float, first_port: int = RELAY_BASE_PORT, span: int = RELAY_PORT_SPAN) -> list[list[str]]:
    """iptables argument lists (without the binary) that drop each TCP segment to or from the
    relay ports on loopback with ``probability`` (0..1), independently per segment."""
    if not 0.0 <= probability <= 1.0:
        raise ValueError(f"loss probability must be in [0, 1], got {probability}")
    ports = f"{first_port}:{first_port + span - 1}"
    stat = ["-m", "statistic", "--mode", "random", "--probability", f"{probability:.6f}", "-j", "DROP"]
    return [["-w", "-A", "INPUT", "-i", "lo", "-p", "tcp", direction, ports, *stat]
            for direction in ("--dport", "--sport")]


def dropped_packets(namespace_command, timeout_s: float = 10.0) -> int:
    """Packets dropped so far by the DROP rules of INPUT, read from the rule counters.
    ``namespace_command(argv)``: ``argv`` wrapped to run inside the namespace."""
    out = subprocess.run(namespace_command([iptables_binary(), "-w", "-L", "INPUT", "-v", "-x", "-n"]),
                         capture_output=True, text=True, timeout=timeout_s, check=True).stdout
    total = 0
    for line in out.splitlines():
        parts = line.split()
        if len(parts) > 2 and parts[2] == "DROP" and parts[0].isdigit():
            total += int(parts[0])
    return total


def direct_agent_links(namespace_command, agent_pids: set[int], agent_ports: set[int],
                       timeout_s: float = 10.0) -> int:
    """Established TCP connections from an agent process straight to another agent's listen
    port, i.e. links that bypass the relay (must be 0). Read with ``ss`` in the namespace."""
    out = subprocess.run(namespace_command(["ss", "-Htnp", "state", "established"]),
                         capture_output=True, text=True, timeout=timeout_s, check=True).stdout
    count = 0
    for line in out.splitlines():
        parts = line.split()
        if len(parts) < 4:
            continue
        peer_port = int(parts[3].rsplit(":", 1)[1])
        pids = {int(chunk.split("=")[1]) for chunk in line.split(",") if chunk.startswith("pid=")}
        if peer_port in agent_ports and pids & agent_pids:
            count += 1
    return count


def _netns_lab():
    """The project's network-namespace lab (``deploy.netns``)."""
    import deploy.netns as lab

    return lab


# ---------------------------------------------------------------- readiness probe
def wait_for_agents(connect: Sequence[str], fleet: str, robots: Sequence[str], config_file: Path | None,
                    timeout_s: float) -> bool:
    """True once every robot id has an announced agent (liveliness), within ``timeout_s``."""
    from swarmlink import LinkConfig, Session

    link = LinkConfig(mode="peer", connect=tuple(connect), multicast=False, fleet=fleet, config_file=config_file)
    with Session(link, "faults-probe") as session:
        members = session.membership("agent")
        return members.wait_for(lambda m: set(robots) <= {mid for _, mid in m}, timeout_s)


# ---------------------------------------------------------------- the fault matrix
@dataclass(frozen=True)
class LinkFault:
    """Faults on every agent-to-agent link. ``loss``: probability (0..1) that a TCP segment
    is dropped, per direction. ``delay_s``: one-way delay (s). ``jitter_s``: uniform ± jitter (s)."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0

    @property
    def label(self) -> str:
        return f"loss {self.loss * 100:.0f} % / delay {self.delay_s * 1000:.0f} ms"


DEFAULT_CASES = (
    ScenarioRef("crossing", (("groups", "4"), ("per_group", "1"))),
    ScenarioRef("paper-scenario-1"),
)
LOSSES = (0.0, 0.10, 0.30)
DELAYS_S = (0.0, 0.050, 0.100)
JITTER_FRACTION = 0.2  # jitter half-width as a fraction of the delay: 50 ± 10 ms, 100 ± 20 ms


def default_faults(quick: bool = False) -> tuple[LinkFault, ...]:
    """The cells run per scenario: the whole 3 x 3 grid of LOSSES x DELAYS_S (9 cells).
    ``quick``: the clean run and 10 % / 50 ms only (2 cells)."""
    pairs = [(0.0, 0.0), (0.10, 0.050)] if quick else [(loss, delay) for loss in LOSSES for delay in DELAYS_S]
    return tuple(LinkFault(loss, delay, delay * JITTER_FRACTION) for loss, delay in pairs)


QUICK_CASES = DEFAULT_CASES[:1]  # --quick: the crossing only


@dataclass(frozen=True)
class FaultMatrixConfig:
    """``cases`` x ``faults``, each cell a real-time run in its own namespace.
    ``controller``: safety filter (None: the scenario's). ``startup_timeout_s``: wall time
    for every agent to come up. ``run_margin_s``: wall time past the scenario's time limit
    before a run is abandoned. ``log_dir``: keep every process's log per cell.
    ``duration_s``: simulated seconds per run (None: the scenario's time limit). ``seed``:
    the relay's jitter RNG (iptables' loss draws come from the kernel and are not seeded)."""

    cases: tuple[ScenarioRef, ...] = DEFAULT_CASES
    faults: tuple[LinkFault, ...] = field(default_factory=default_faults)
    controller: str | None = None
    json_out: Path | None = None
    markdown_out: Path | None = None
    log_dir: Path | None = None
    startup_timeout_s: float = 90.0
    run_margin_s: float = 60.0
    duration_s: float | None = None
    seed: int = 0


def matrix_config(quick: bool = False, **fields) -> FaultMatrixConfig:
    """The standard matrix (both scenarios x the 3 x 3 grid) or the ``quick`` subset (the
    crossing x 2 cells); ``fields`` set the rest (json_out, markdown_out, controller, ...)."""
    return FaultMatrixConfig(cases=QUICK_CASES if quick else DEFAULT_CASES, faults=default_faults(quick), **fields)


class CellError(RuntimeError):
    """A cell could not be run to the end."""


def _gossip_off_config(path: Path) -> Path:
    # Gossip would let an agent learn a neighbour's real locator and connect around the relay.
    path.write_text("{ scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n")
    return path


def _endpoint(port: int) -> str:
    return f"tcp/{LOOPBACK}:{port}"


def relay_routes(robot_ids: Sequence[str]) -> dict[tuple[str, str], Route]:
    """(later agent, earlier agent) -> the relay route the later one connects through."""
    routes: dict[tuple[str, str], Route] = {}
    for j, later in enumerate(robot_ids):
        for i, earlier in enumerate(robot_ids[:j]):
            k = len(routes)
            if k >= RELAY_PORT_SPAN:
                raise ValueError(f"too many agent pairs for the relay port range ({RELAY_PORT_SPAN})")
            routes[(later, earlier)] = Route(RELAY_BASE_PORT + k, AGENT_BASE_PORT + i)
    return routes


class _Cell:
    """The processes of one cell inside its namespace: relay, agents, probe, simulator
    (the lab's processes, named as their logs: ``relay``, ``agent-ID``, ``probe``, ``sim``)."""

    def __init__(self, lab, case: ScenarioRef, fault: LinkFault, config: FaultMatrixConfig, work: Path) -> None:
        self.lab, self.case, self.fault, self.config, self.work = lab, case, fault, config, work
        self.scenario = case.load()
        self.ids = list(self.scenario.robot_ids)
        self.routes = relay_routes(self.ids)
        self.fleet = "faults" + uuid.uuid4().hex[:8]
        self.zenoh_config = _gossip_off_config(work / "zenoh.json5")
        self.repo = Path(__file__).resolve().parent.parent
        self.agents: list[subprocess.Popen] = []

    def ns(self, argv: list[str]) -> list[str]:
        return self.lab.command("fleet", argv)

    def _link(self, listen: int, connect: list[int]) -> list[str]:
        """No multicast, no gossip: a process reaches only the endpoints it is given."""
        return link_args(connect=[_endpoint(p) for p in connect], listen=[_endpoint(listen)],
                         config_file=self.zenoh_config, multicast=False, fleet=self.fleet)

    def _start(self, name: str, argv: list[str]) -> subprocess.Popen:
        return self.lab.run("fleet", argv, self.work / f"{name}.log", cwd=self.repo)

    def _python(self, name: str, *args: str) -> subprocess.Popen:
        return self._start(name, [sys.executable, "-m", *args])

    def add_loss(self) -> None:
        for rule in loss_rules(self.fault.loss) if self.fault.loss > 0 else []:
            subprocess.run(self.ns([iptables_binary(), *rule]), check=True, capture_output=True, timeout=10)

    def start_relay(self) -> None:
        if not self.routes:
            return
        args = ["deploy.faults", "relay", "--delay", str(self.fault.delay_s), "--jitter", str(self.fault.jitter_s),
                "--seed", str(self.config.seed), "--stats", str(self.work / "relay.json")]
        for r in self.routes.values():
            args += ["--route", f"{r.listen_port}:{r.target_port}"]
        self._python("relay", *args)

    def start_agents(self) -> None:
        """Agent k listens on AGENT_BASE_PORT + k, reaches the simulator directly and every
        earlier agent only through its relay route."""
        options = AgentOptions(controller=self.config.controller)
        for k, rid in enumerate(self.ids):
            relayed = [self.routes[(rid, earlier)].listen_port for earlier in self.ids[:k]]
            link = self._link(AGENT_BASE_PORT + k, [SIM_PORT, *relayed])
            argv = agent_argv(self.case, rid, options, link=link)
            self.agents.append(self._start(f"agent-{rid}", [*PYTHON_SWARM, *argv]))

    def await_agents(self) -> None:
        timeout = self.config.startup_timeout_s
        args = ["deploy.faults", "probe", "--fleet", self.fleet, "--config", str(self.zenoh_config),
                "--robots", ",".join(self.ids), "--timeout", str(timeout)]
        for k in range(len(self.ids)):
            args += ["--connect", _endpoint(AGENT_BASE_PORT + k)]
        probe = self._python("probe", *args)
        try:
            probe.wait(timeout + PROBE_MARGIN_S)
        except subprocess.TimeoutExpired:
            raise CellError("the readiness probe hung" + _tail_logs(self.work)) from None
        if probe.returncode != 0:
            raise CellError("agents never came up" + _tail_logs(self.work))

    def run_sim(self) -> float:
        """Start the simulator, wait (bounded) for it to end; its wall time (s)."""
        argv = sim_argv(self.case, duration_s=self.config.duration_s, results=self.work / "sim.json",
                        link=link_args(listen=[_endpoint(SIM_PORT)], config_file=self.zenoh_config,
                                       multicast=False, fleet=self.fleet))
        started = time.monotonic()
        self._start("sim", [*PYTHON_SWARM, *argv])
        limit = (self.config.duration_s or self.scenario.time_limit_s) + self.config.run_margin_s
        try:
            returncode = self.lab.processes.wait_for_exit("sim", limit)
        except (ProcessFailed, ProcessTimeout) as err:
            raise CellError(str(err) + _tail_logs(self.work)) from None
        if returncode != 0:
            raise CellError(f"simulator exited with {returncode}" + _tail_logs(self.work))
        return time.monotonic() - started

    def evidence(self) -> dict:
        """Proof the faults were in the path: packets dropped, links that bypass the relay."""
        return {
            "dropped_packets": dropped_packets(self.ns) if self.fault.loss > 0 else 0,
            "direct_agent_links": direct_agent_links(
                self.ns, {p.pid for p in self.agents}, {AGENT_BASE_PORT + k for k in range(len(self.ids))}),
        }

    def relay_bytes(self) -> int | None:
        """Bytes the relay forwarded (written by the relay on SIGTERM, so after stop_all)."""
        path = self.work / "relay.json"
        return json.loads(path.read_text())["bytes_forwarded"] if path.exists() else None


def run_cell(case: ScenarioRef, fault: LinkFault, config: FaultMatrixConfig, work: Path) -> dict:
    """One real-time run of ``case`` with ``fault`` on every agent-to-agent link; the cell's row."""
    lab_module = _netns_lab()
    with lab_module.NetnsLab(["fleet"]) as lab:
        cell = _Cell(lab, case, fault, config, work)
        cell.add_loss()
        cell.start_relay()
        cell.start_agents()
        cell.await_agents()
        wall = cell.run_sim()
        evidence = cell.evidence()
        lab.stop_all()
        evidence["relay_bytes"] = cell.relay_bytes()
    row = {"scenario": cell.scenario.name, "case": case.label, "robots": len(cell.ids), "loss": fault.loss,
           "delay_ms": fault.delay_s * 1000, "jitter_ms": fault.jitter_s * 1000}
    sim_results = json.loads((work / "sim.json").read_text())
    return row | evidence | _score(sim_results, len(cell.ids), wall)


def check_environment(config: FaultMatrixConfig) -> None:
    """Fail once, up front, where cells cannot run here (no namespaces; no iptables for loss)."""
    lab_module = _netns_lab()
    try:
        lab_module.check_available()
    except lab_module.NetnsUnavailable as err:
        raise LossUnavailable(f"the fault matrix runs each cell in a network namespace: {err}") from None
    if any(f.loss > 0 for f in config.faults):
        iptables_binary()


def _score(sim: dict, robots: int, wall_s: float) -> dict:
    gt = sim["ground_truth"]
    reached, collisions, falls = int(sim["reached"]), int(gt["collisions"]), int(gt["falls"])
    return {
        "collisions": collisions,
        "robot_robot_collisions": int(gt["robot_robot_collisions"]),
        "robot_obstacle_collisions": int(gt["robot_obstacle_collisions"]),
        "falls": falls,
        "success": run_succeeded(robots, reached, collisions, falls),
        "min_separation_m": gt["min_separation_m"],
        "min_clearance_m": gt["min_clearance_m"],
        "min_body_clearance_m": gt.get("min_body_clearance_m"),
        "contact_events": gt.get("contact_events", []),
        "reached": reached,
        "makespan_s": sim["makespan_s"],
        "sim_time_s": sim["sim_time_s"],
        "wall_s": wall_s,
        "real_time_factor": sim["sim_time_s"] / wall_s if wall_s > 0 else None,
    }


def _tail_logs(work: Path, chars: int = 800) -> str:
    parts = [f"\n--- {p.name}\n{p.read_text(errors='replace')[-chars:]}" for p in sorted(work.glob("*.log"))]
    return "".join(parts)


def main(config: FaultMatrixConfig) -> dict:
    """Run every (case, fault) cell; returns (and writes) ``{"config", "cells"}``. A cell
    that fails is reported with its ``error`` and the matrix goes on."""
    check_environment(config)
    cells = []
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="swarm-faults-") as tmp:
        for case in config.cases:
            for fault in config.faults:
                name = f"{case.label}-loss{fault.loss * 100:.0f}-delay{fault.delay_s * 1000:.0f}".replace(":", "_")
                name = name.replace(",", "_").replace("=", "")
                work = (config.log_dir / name) if config.log_dir else Path(tmp) / name
                work.mkdir(parents=True, exist_ok=True)
                log.info("cell %s: %s", case.label, fault.label)
                try:
                    row = run_cell(case, fault, config, work)
                except (RuntimeError, OSError, subprocess.SubprocessError) as exc:  # CellError and kin
                    log.error("cell %s / %s failed: %s", case.label, fault.label, exc)
                    row = {"case": case.label, "loss": fault.loss, "delay_ms": fault.delay_s * 1000,
                           "jitter_ms": fault.jitter_s * 1000, "error": str(exc)[:4000]}
                cells.append(row)
    report = {
        "benchmark": "faults",
        "mode": "real time",
        "injection": {"delay": "TCP relay on every agent-to-agent link (both directions)",
                      "loss": "iptables statistic DROP on the relay ports, per TCP segment, per direction",
                      "clean": "simulator-to-agent links"},
        "config": _config_dict(config),
        "wall_time_s": time.monotonic() - started,
        "cells": cells,
    }
    if config.json_out is not None:
        Path(config.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(config.json_out).write_text(json.dumps(report, indent=2) + "\n")
    if config.markdown_out is not None:
        Path(config.markdown_out).parent.mkdir(parents=True, exist_ok=True)
        Path(config.markdown_out).write_text(markdown_table(report))
    return report


def _config_dict(config: FaultMatrixConfig) -> dict:
    out = asdict(config)
    for key in ("json_out", "markdown_out", "log_dir"):
        out[key] = str(out[key]) if out[key] is not None else None
    return out


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _collisions(cell: dict) -> str:
    total = cell["collisions"]
    if not total or "robot_robot_collisions" not in cell:
        return str(total)
    return f"{total} ({cell['robot_robot_collisions']} r-r, {cell['robot_obstacle_collisions']} r-o)"


def markdown_table(report: dict) -> str:
    """The README table: one row per cell."""
    lines = [
        "| scenario | loss | delay (± jitter) | collisions | success | min sep (m) | reached | makespan (s) | RTF | dropped pkts |",
        "| --- | ---: | ---: | ---: | :---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for c in report["cells"]:
        head = f"| {c['case']} | {c['loss'] * 100:.0f} % | {c['delay_ms']:.0f} ± {c['jitter_ms']:.0f} ms |"
        if "error" in c:
            lines.append(head + f" failed: {c['error'].splitlines()[0][:80]} | | | | | | |")
            continue
        lines.append(
            head + f" {_collisions(c)} | {'yes' if c['success'] else 'no'} | {_fmt(c['min_separation_m'], '.2f')} |"
            f" {c['reached']}/{c['robots']} | {_fmt(c['makespan_s'], '.1f')} | {_fmt(c['real_time_factor'], '.2f')} |"
            f" {c.get('dropped_packets', 0)} |"
        )
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- process entry points
def _parse_route(text: str) -> Route:
    listen, _, target = text.partition(":")
    return Route(int(listen), int(target))


def _entry(argv: Sequence[str] | None = None) -> int:
    """``python -m deploy.faults relay|probe ...``: the helper processes a cell starts
    inside its namespace (the matrix itself is ``swarm bench faults``)."""
    parser = argparse.ArgumentParser(prog="python -m deploy.faults")
    sub = parser.add_subparsers(dest="what", required=True)
    relay = sub.add_parser("relay")
    relay.add_argument("--route", action="append", required=True, metavar="LISTEN:TARGET", type=_parse_route)
    relay.add_argument("--delay", type=float, default=0.0, metavar="S")
    relay.add_argument("--jitter", type=float, default=0.0, metavar="S")
    relay.add_argument("--seed", type=int)
    relay.add_argument("--stats", type=Path)
    relay.add_argument("--max-wall", type=float, default=3600.0, metavar="S")
    probe = sub.add_parser("probe")
    probe.add_argument("--connect", action="append", required=True)
    probe.add_argument("--fleet", required=True)
    probe.add_argument("--config", type=Path)
    probe.add_argument("--robots", required=True)
    probe.add_argument("--timeout", type=float, default=60.0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.what == "relay":
        relay_main(RelayConfig(tuple(args.route), delay_s=args.delay, jitter_s=args.jitter, seed=args.seed),
                   stats_out=args.stats, max_wall_s=args.max_wall)
        return 0
    ok = wait_for_agents(args.connect, args.fleet, args.robots.split(","), args.config, args.timeout)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(_entry())

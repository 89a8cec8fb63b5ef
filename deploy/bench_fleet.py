"""``swarm bench fleet``: the largest fleet that runs in real time on this machine.

For each fleet size N (ramped up, stopping at the first size that fails), a whole local
fleet runs as ``swarm launch`` runs it, in real time (not lockstep): the MuJoCo simulator
plus one real agent process per robot over Zenoh on loopback, scenario ``random-goals``
(standard density) sized N, for a fixed real-time window. ``agents_per_process`` K > 1
hosts K robots' agents per process instead (agent.host: each robot still its own agent,
loop and tick accounting; the layout as ``swarm eval --agents-per-process``,
deploy.launch.fleet_layout), ``network`` ``router`` makes every process a client of one
``swarm router``; each size's row says which layout ran (``agents_per_process``,
``network``, ``processes``). The world keeps running for the
whole window even when every robot is at its goal (``swarm sim --no-stop-when-done``);
the window opens ``warmup_s`` of simulated time after the world's clock starts (which
waits for every agent to be up), so the agents' start-up is not measured.

Per size (``sizes``), from what every agent publishes on ``agents/<id>/status``
(agent.timing) and from ``/proc``:

- ``late_tick_fraction``: late ticks / scheduled ticks, summed over the agents, over the
  window. Tick k of an agent is scheduled at s_k = s_0 + k·dt on its own monotonic clock;
  it is **late** when its command is published more than one control period (dt = 0.1 s)
  after s_k, and every slot the loop skips (it resynchronises when it falls more than a
  period behind) counts as a late tick. An agent that published no status in the window
  fails the size.
- ``command_latency_ms`` {p50, p95, p99, max}: over every tick of every agent, the age of
  the robot state the command was computed from at the moment the command is published
  (wall clock after the publish call minus the simulator's stamp on the state sample; one
  host, one clock): transport + wait for the tick (states at 50 Hz, ticks at 10 Hz) +
  scheduling delay + the control step. ``tick_delay_ms``: the publish time after the
  tick's scheduled time.
- ``cpu_per_agent``: CPU time (utime + stime of ``/proc/<pid>/stat``, every thread) per
  wall second of the window, in cores (1.0 = one core busy), mean/min/max over the
  agents; ``cpu_per_agent_ms_per_tick`` the same per tick run (one status per tick run,
  skipped ticks not counted). A hosted agent's is its process's divided by the robots it
  hosts (one process's threads are not told apart); ``per_process`` has each agent
  process's own. The simulator's (and router's), this process's and the whole machine's
  (``/proc/stat``, other jobs included) beside it, and ``cpu_other_jobs``: the machine's
  busy cores less this fleet's and this process's.
- ``neighbours_mean``: the mean number of neighbours each agent's controller handled per
  tick (every agent it heard, the status's ``neighbours``), and ``neighbours_in_range_mean``
  those within the sensing radius (from the agents' published positions, sampled every
  ``sample_every_s``).
- ``real_time``: ``late_tick_fraction`` ≤ ``max_late_fraction`` (1 %). The report's
  ``max_real_time_robots`` is the largest such N (null: none).

``cpu_vs_neighbours``: a per-size table, and every agent process of the sizes that were
not starved (``late_tick_fraction`` ≤ ``FIT_MAX_LATE``, 5 %: a starved agent's CPU is what
it got, not what it needs) as one point (its robots' mean neighbours, its CPU ms per tick
run; with one robot per process, every agent a point), with a least-squares line through
them: what one more neighbour costs per tick. Points are processes because that is what
``/proc`` measures: a hosted process's per-robot share is one figure for all its robots.
"""

from __future__ import annotations

import logging
import os
import platform
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from deploy.command_line import AgentOptions, link_args
from deploy.launch import (NETWORK_ROUTER, NETWORKS, ROUTER, SIM, LocalFleet, LocalFleetSpec, endpoint,
                           fleet_layout)
from deploy.processes import ProcessFailed, ProcessTimeout, describe_exit
from scenarios.registry import ScenarioRef
from swarmlink import LinkConfig, Received, Session
from swarmlink.messages import AgentState, AgentStatus, WorldStatus
from swarmlink.stats import percentiles

log = logging.getLogger(__name__)

DEFAULT_SIZES = (4, 8, 16, 24, 32)
DEFAULT_SCENARIO = "random-goals"

LATE_TICK_DEFINITION = (
    "tick k of an agent is scheduled at s_k = s_0 + k*dt on its monotonic clock (dt = the controller's, 0.1 s); "
    "it is late when its command is published more than dt after s_k; every slot the loop skips (it resynchronises "
    "when it falls more than one period behind) counts as a late tick; fraction = late / scheduled over all agents "
    "in the window"
)
LATENCY_DEFINITION = (
    "per tick: wall clock just after the command's publish call minus the simulator's stamp on the robot state "
    "the command was computed from (same host, one clock): transport + wait for the tick (state 50 Hz, ticks "
    "10 Hz) + scheduling delay + control step"
)
CPU_DEFINITION = ("utime + stime from /proc/<pid>/stat over the window, per wall second: cores (1.0 = one core); "
                  "a hosted agent's: its process's divided by the robots it hosts")


@dataclass(frozen=True)
class Connection:
    """The connection flags, applied to every process of the fleet on top of its loopback
    wiring: ``mode``, ``config_file`` (e.g. a TLS profile) and extra ``connect`` endpoints
    go to every process; ``listen`` endpoints to this process's session only (where a
    tool elsewhere may join it); ``fleet`` is the namespace (None: a fresh one per size)."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    fleet: str | None = None


@dataclass(frozen=True)
class FleetBenchConfig:
    """``sizes``: fleet sizes, ramped in order; the ramp stops after the first size that
    is not real time unless ``keep_going``. ``scenario``/``params``/``seed``: the family
    (``robots`` is set to each size). ``duration_s``: the measured window, wall s;
    ``warmup_s``: simulated s after the world's clock starts before the window opens.
    ``startup_timeout_s``: wall s for the fleet to come up. ``controller``, ``overrides``:
    every agent's safety filter and ``--set`` values. ``max_late_fraction``: the
    real-time criterion. ``log_dir``: one log per process and size.
    ``agents_per_process``, ``network``: the fleet's layout (None: by its size, as
    ``swarm eval`` lays it out: deploy.launch.fleet_layout)."""

    sizes: tuple[int, ...] = DEFAULT_SIZES
    scenario: str = DEFAULT_SCENARIO
    params: Mapping[str, str] = field(default_factory=dict)
    seed: int | None = None
    duration_s: float = 20.0
    warmup_s: float = 5.0
    startup_timeout_s: float = 300.0
    controller: str | None = None
    overrides: Mapping[str, Any] = field(default_factory=dict)
    max_late_fraction: float = 0.01
    keep_going: bool = False
    sample_every_s: float = 0.5
    connection: Connection = Connection()
    agents_per_process: int | None = None
    network: str | None = None
    log_dir: Path | None = None
    json_out: Path | None = None

    def __post_init__(self) -> None:
        if not self.sizes or any(n < 1 for n in self.sizes):
            raise ValueError(f"--sizes needs fleet sizes >= 1, got {self.sizes}")
        if self.duration_s <= 0 or self.warmup_s < 0:
            raise ValueError("--duration must be > 0 and --warmup >= 0")
        if self.agents_per_process is not None and self.agents_per_process < 1:
            raise ValueError("--agents-per-process must be at least 1")
        if self.network is not None and self.network not in NETWORKS:
            raise ValueError(f"unknown --network {self.network!r} (valid: {', '.join(NETWORKS)})")
        c = self.connection
        if self.network == NETWORK_ROUTER and (c.mode or c.connect or c.listen or c.config_file):
            raise ValueError("--network router wires every process to its own router: "
                             "--mode, --connect, --listen and --config do not apply")


# ---------------------------------------------------------------- /proc
_CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of process ``pid`` (all its threads), s; None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) "; comm may hold spaces
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK  # fields 14, 15 of stat(5)


def machine_busy_seconds() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine so far, summed over its cores."""
    parts = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = parts[3] + (parts[4] if len(parts) > 4 else 0)  # idle + iowait
    total = sum(parts[:8])  # guest time is already in user
    return (total - idle) / _CLK_TCK, total / _CLK_TCK


def loadavg() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


# ---------------------------------------------------------------- the fleet
class StartTimeout(RuntimeError):
    """The fleet did not come up (the world's clock did not start) in time."""


class _BenchFleet(LocalFleet):
    """A local fleet whose processes also take the benchmark's connection flags (a mesh's
    only: a routed fleet's are its router's, see FleetBenchConfig)."""

    def __init__(self, spec: LocalFleetSpec, connection: Connection) -> None:
        super().__init__(spec)
        self.connection = c = connection
        if self.routed:
            return
        tools = self.link_for_tools
        self.link_for_tools = LinkConfig(
            mode=c.mode or tools.mode, listen=(*tools.listen, *c.listen), connect=(*tools.connect, *c.connect),
            multicast=False, config_file=c.config_file, fleet=spec.fleet,
        )

    def _link(self, port: int, connect: list[int]) -> list[str]:
        if self.routed:
            return super()._link(port, connect)
        c = self.connection
        return link_args(mode=c.mode, connect=[*(endpoint(p) for p in connect), *c.connect],
                         listen=[endpoint(port)], config_file=c.config_file, multicast=False, fleet=self.spec.fleet)


class _Recorder:
    """What the benchmark's session hears: agents' status, the world's status."""

    def __init__(self, session: Session) -> None:
        keys = session.keys
        self._lock = threading.Lock()
        self.statuses: list[tuple[float, AgentStatus]] = []  # (receive time, monotonic s; status)
        self.world: WorldStatus | None = None
        self.world_samples: list[tuple[float, float]] = []  # (receive time, sim time)
        self.states = session.subscribe(keys.all_agents("state"), AgentState)
        session.subscribe(keys.all_agents("status"), AgentStatus, self._on_status)
        session.subscribe(keys.world("status"), WorldStatus, self._on_world)

    def _on_status(self, received: Received[AgentStatus]) -> None:
        with self._lock:
            self.statuses.append((received.received_at, received.message))

    def _on_world(self, received: Received[WorldStatus]) -> None:
        with self._lock:
            self.world = received.message
            self.world_samples.append((received.received_at, received.message.sim_time_s))

    def sim_time(self) -> float | None:
        with self._lock:
            return self.world.sim_time_s if self.world is not None else None

    def positions(self) -> dict[str, tuple[float, float]]:
        return {r.message.robot_id: (r.message.state[0], r.message.state[1]) for r in self.states.all_latest().values()}

    def window(self, start: float, end: float) -> tuple[list[tuple[float, AgentStatus]], list[tuple[float, float]]]:
        with self._lock:
            return ([(t, s) for t, s in self.statuses if start <= t <= end],
                    [(t, s) for t, s in self.world_samples if start <= t <= end])


def _in_range_counts(positions: Mapping[str, tuple[float, float]], radius: float) -> dict[str, int]:
    ids = sorted(positions)
    if not ids:
        return {}
    p = np.array([positions[i] for i in ids], dtype=float)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    counts = (d <= radius).sum(axis=1) - 1  # not itself
    return {rid: int(c) for rid, c in zip(ids, counts)}


class _Window:
    """The measurement's state machine, driven from the fleet's wait loop (``poll``)."""

    def __init__(self, cfg: FleetBenchConfig, fleet: _BenchFleet, recorder: _Recorder, radius: float,
                 stop: threading.Event) -> None:
        self.cfg, self.fleet, self.recorder, self.radius, self.stop = cfg, fleet, recorder, radius, stop
        self.started_at = time.monotonic()
        self.start: float | None = None
        self.end: float | None = None
        self.cpu_start: dict[str, float | None] = {}
        self.cpu_end: dict[str, float | None] = {}
        self.machine_start = self.machine_end = (0.0, 0.0)
        self.load_start: list[float] = []
        self.load_end: list[float] = []
        self.in_range: dict[str, list[int]] = {}
        self._next_sample = 0.0

    def _pids(self) -> dict[str, int]:
        return {name: proc.pid for name, proc in self.fleet.processes.procs.items()}

    def _cpu(self) -> dict[str, float | None]:
        out = {name: cpu_seconds(pid) for name, pid in self._pids().items()}
        out["bench"] = cpu_seconds(os.getpid())
        return out

    def poll(self) -> None:
        now = time.monotonic()
        if self.start is None:
            sim_time = self.recorder.sim_time()
            if sim_time is not None and sim_time >= self.cfg.warmup_s:
                self.start, self.cpu_start = now, self._cpu()
                self.machine_start, self.load_start = machine_busy_seconds(), loadavg()
                self._next_sample = now
                log.info("window open (sim t=%.1f s, %.1f s after start): measuring %.0f s", sim_time,
                         now - self.started_at, self.cfg.duration_s)
            elif now - self.started_at > self.cfg.startup_timeout_s + self.cfg.warmup_s:
                raise StartTimeout(f"the world's clock did not reach {self.cfg.warmup_s:g} s within "
                                   f"{self.cfg.startup_timeout_s:.0f} s of wall time")
            return
        if now >= self._next_sample:
            for rid, count in _in_range_counts(self.recorder.positions(), self.radius).items():
                self.in_range.setdefault(rid, []).append(count)
            self._next_sample += self.cfg.sample_every_s
        if now - self.start >= self.cfg.duration_s:
            self.close_window(now)
            self.stop.set()

    def close_window(self, now: float | None = None) -> None:
        if self.start is None or self.end is not None:
            return
        self.end = now if now is not None else time.monotonic()
        self.cpu_end = self._cpu()
        self.machine_end, self.load_end = machine_busy_seconds(), loadavg()


# ---------------------------------------------------------------- one size
def _per_agent(robot_ids: Sequence[str], statuses: list[tuple[float, AgentStatus]]) -> dict[str, list[AgentStatus]]:
    by_robot: dict[str, list[AgentStatus]] = {rid: [] for rid in robot_ids}
    for _, s in sorted(statuses, key=lambda ts: ts[0]):
        if s.robot_id in by_robot:
            by_robot[s.robot_id].append(s)
    return by_robot


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _round(value: float | None, digits: int = 4) -> float | None:
    return None if value is None else round(float(value), digits)


def _summarise(cfg: FleetBenchConfig, n: int, fleet: _BenchFleet, window: _Window, recorder: _Recorder,
               dt: float) -> dict:
    start, end = window.start, window.end
    wall = end - start
    statuses, world = recorder.window(start, end)
    by_robot = _per_agent(fleet.scenario.robot_ids, statuses)

    def cpu_of(name: str) -> float | None:
        c0, c1 = window.cpu_start.get(name), window.cpu_end.get(name)
        return (c1 - c0) / wall if c0 is not None and c1 is not None else None

    late = scheduled = stale = 0
    latencies: list[float] = []
    delays: list[float] = []
    steps: list[float] = []
    agents: list[dict] = []
    processes: list[dict] = []
    silent: list[str] = []
    for name, rids in fleet.hosts.items():
        process_cpu = cpu_of(name)
        cpu = process_cpu / len(rids) if process_cpu is not None else None  # a hosted agent's share
        # per tick run (one status each): a starved agent skips ticks, and those cost nothing
        ticks_run = sum(max(len(by_robot[rid]) - 1, 0) for rid in rids)
        ms_per_tick = _round(process_cpu * wall / ticks_run * 1e3, 3) if process_cpu is not None and ticks_run else None
        hosted: list[dict] = []
        for rid in rids:
            ss = by_robot[rid]
            if len(ss) < 2:
                silent.append(rid)
                hosted.append({"robot": rid, "process": name, "cpu": _round(cpu), "statuses": len(ss)})
                continue
            a_late = ss[-1].late_ticks - ss[0].late_ticks
            a_sched = ss[-1].scheduled_ticks - ss[0].scheduled_ticks
            late, scheduled = late + a_late, scheduled + a_sched
            stale += sum(s.robot_stale for s in ss[1:])
            a_latencies = [s.command_latency_ms for s in ss[1:] if s.command_latency_ms is not None]
            a_delays = [s.tick_delay_ms for s in ss[1:] if s.tick_delay_ms is not None]
            latencies += a_latencies
            delays += a_delays
            steps += [s.control_step_ms for s in ss[1:] if not s.robot_stale]
            hosted.append({
                "robot": rid, "process": name, "cpu": _round(cpu), "cpu_ms_per_tick": ms_per_tick,
                "neighbours": _round(_mean([s.neighbours for s in ss]), 2),
                "neighbours_in_range": _round(_mean(window.in_range.get(rid, [])), 2),
                "late_ticks": a_late, "scheduled_ticks": a_sched, "statuses": len(ss),
                # per robot: a hosted agent its siblings hold up shows here, not only in the sums
                "tick_delay_ms_p99": _round(percentiles(a_delays, (99,))["p99"], 3),
                "command_latency_ms_p99": _round(percentiles(a_latencies, (99,))["p99"], 3),
            })
        agents += hosted
        reporting = [a for a in hosted if "neighbours" in a]  # not silent
        processes.append({
            "process": name, "robots": list(rids), "cpu": _round(process_cpu), "cpu_per_agent": _round(cpu),
            "cpu_ms_per_tick": ms_per_tick,
            "neighbours": _round(_mean([a["neighbours"] for a in reporting]), 2),
            "neighbours_in_range": _round(
                _mean([a["neighbours_in_range"] for a in reporting if a["neighbours_in_range"] is not None]), 2),
            "late_ticks": sum(a["late_ticks"] for a in reporting),
            "scheduled_ticks": sum(a["scheduled_ticks"] for a in reporting),
        })
    cpus = [a["cpu"] for a in agents if a["cpu"] is not None]
    per_tick = [a["cpu_ms_per_tick"] for a in agents if a.get("cpu_ms_per_tick") is not None]
    # Everything else this fleet runs (the simulator, a router) and this process.
    others = {name: _round(cpu_of(name)) for name in [*fleet.processes.procs, "bench"] if name not in fleet.hosts}
    busy = (window.machine_end[0] - window.machine_start[0]) / wall
    sim_rtf = ((world[-1][1] - world[0][1]) / (world[-1][0] - world[0][0])
               if len(world) >= 2 and world[-1][0] > world[0][0] else None)
    fraction = late / scheduled if scheduled else None
    real_time = not silent and fraction is not None and fraction <= cfg.max_late_fraction

    def pct(values: Sequence[float]) -> dict:
        return {k: _round(v, 3) for k, v in percentiles(values, (50, 95, 99)).items()}

    return {
        "robots": n,
        "agents_per_process": fleet.spec.agents_per_process,
        "network": fleet.spec.network,
        "processes": len(fleet.hosts),
        "real_time": real_time,
        "late_tick_fraction": _round(fraction, 5),
        "late_ticks": late,
        "scheduled_ticks": scheduled,
        "expected_ticks": int(round(n * wall / dt)),
        "command_latency_ms": pct(latencies),
        "tick_delay_ms": pct(delays),
        "control_step_ms": pct(steps),
        "cpu_per_agent": {"mean": _round(_mean(cpus)), "min": _round(min(cpus)) if cpus else None,
                          "max": _round(max(cpus)) if cpus else None},
        "cpu_per_agent_ms_per_tick": _round(_mean(per_tick), 3),
        "cpu_agents_total": _round(sum(cpus), 3),
        "cpu_sim": others.get(SIM),
        **({"cpu_router": others[ROUTER]} if ROUTER in others else {}),
        "cpu_bench": others.get("bench"),
        "cpu_machine_busy": _round(busy, 3),
        "cpu_other_jobs": _round(busy - sum(cpus) - sum(v or 0.0 for v in others.values()), 3),
        "neighbours_mean": _round(_mean([a["neighbours"] for a in agents if a.get("neighbours") is not None]), 2),
        "neighbours_in_range_mean": _round(
            _mean([a["neighbours_in_range"] for a in agents if a.get("neighbours_in_range") is not None]), 2),
        "stale_ticks": stale,
        "agents_silent": silent,
        "window_s": round(wall, 2),
        "sim_real_time_factor": _round(sim_rtf, 3),
        "loadavg_start": window.load_start,
        "loadavg_end": window.load_end,
        "per_process": processes,
        "per_agent": agents,
    }


def run_size(cfg: FleetBenchConfig, n: int) -> dict:
    """One fleet of ``n`` robots, measured; its row of the report."""
    from agent.config import config_for_scenario

    ref = ScenarioRef.of(cfg.scenario, {**cfg.params, "robots": str(n)}, cfg.seed)
    per_process, network = fleet_layout(n, cfg.agents_per_process, cfg.network)
    spec = LocalFleetSpec(
        scenario=ref, lockstep=False,
        agents=AgentOptions(controller=cfg.controller, overrides=dict(cfg.overrides)),
        sim_duration_s=cfg.warmup_s + cfg.duration_s + 60.0,  # this process ends the run; margin for a slow world
        fleet=cfg.connection.fleet or "bench" + uuid.uuid4().hex[:8],
        log_dir=cfg.log_dir / f"robots-{n}" if cfg.log_dir is not None else None,
        restart=None,  # a crashed agent fails the size
        sim_stop_when_done=False,
        agents_per_process=per_process, network=network,
    )
    overrides = dict(cfg.overrides)
    if cfg.controller:
        overrides["safety_filter"] = cfg.controller
    stop = threading.Event()
    load_before = loadavg()
    t0 = time.monotonic()
    with _BenchFleet(spec, cfg.connection) as fleet:
        controller = config_for_scenario(fleet.scenario, overrides)
        with Session(fleet.link_for_tools, "bench-fleet") as session:
            recorder = _Recorder(session)
            window = _Window(cfg, fleet, recorder, controller.sensing_radius_m, stop)
            error = None
            try:
                fleet.start()
                code = fleet.wait_for_sim(stop=stop, poll_s=0.05, on_poll=window.poll)
                if code is not None:
                    error = f"the simulator ended before the window closed ({describe_exit(code)})"
            except (ProcessFailed, ProcessTimeout, StartTimeout) as err:
                error = str(err)
            window.close_window()
            if window.start is not None:
                row = _summarise(cfg, n, fleet, window, recorder, controller.dt)
            else:
                row = {"robots": n, "agents_per_process": per_process, "network": network,
                       "processes": len(fleet.hosts), "real_time": False, "late_tick_fraction": None}
    row["scenario"] = fleet.scenario.name
    row["filter"], row["solver"] = controller.safety_filter, controller.solver
    row["wall_s"] = round(time.monotonic() - t0, 1)
    row["loadavg_before"], row["loadavg_after"] = load_before, loadavg()
    if error is not None:
        row["error"] = error
        row["real_time"] = False
    return row


# ---------------------------------------------------------------- the report
FIT_MAX_LATE = 0.05


def cpu_vs_neighbours(rows: Sequence[dict]) -> dict:
    """CPU ms per tick against the neighbours handled: every agent process of every size
    that was not starved (late ticks ≤ FIT_MAX_LATE) a point."""
    fitted = [r for r in rows if r.get("late_tick_fraction") is not None and r["late_tick_fraction"] <= FIT_MAX_LATE]
    points = [(a["neighbours"], a.get("neighbours_in_range"), a["cpu_ms_per_tick"])
              for r in fitted for a in r.get("per_process", ())
              if a.get("neighbours") is not None and a.get("cpu_ms_per_tick") is not None]
    out: dict[str, Any] = {
        "by_size": [{"robots": r["robots"], "neighbours_mean": r.get("neighbours_mean"),
                     "neighbours_in_range_mean": r.get("neighbours_in_range_mean"),
                     "cpu_per_agent": (r.get("cpu_per_agent") or {}).get("mean"),
                     "cpu_per_agent_ms_per_tick": r.get("cpu_per_agent_ms_per_tick")} for r in rows],
        "fit_sizes": [r["robots"] for r in fitted],
        "fit_max_late_fraction": FIT_MAX_LATE,
        "processes": len(points),
    }
    for key, idx in (("fit_neighbours", 0), ("fit_neighbours_in_range", 1)):
        xs = np.array([p[idx] for p in points if p[idx] is not None], dtype=float)
        ys = np.array([p[2] for p in points if p[idx] is not None], dtype=float)
        if len(xs) >= 2 and np.ptp(xs) > 0:
            slope, intercept = np.polyfit(xs, ys, 1)
            pred = slope * xs + intercept
            ss_tot = float(((ys - ys.mean()) ** 2).sum())
            r2 = 1.0 - float(((ys - pred) ** 2).sum()) / ss_tot if ss_tot > 0 else None
            out[key] = {"ms_per_tick_per_neighbour": round(float(slope), 4),
                        "ms_per_tick_at_zero": round(float(intercept), 3), "r2": _round(r2, 3)}
        else:
            out[key] = None
    return out


def main(cfg: FleetBenchConfig) -> dict:
    """Ramp the fleet sizes; the report (written to ``cfg.json_out`` if given)."""
    import json

    from agent.config import ControllerConfig

    solver = dict(cfg.overrides).get("solver", ControllerConfig().solver)
    report: dict[str, Any] = {
        "benchmark": "fleet",
        "scenario": cfg.scenario,
        "params": dict(cfg.params),
        "seed": cfg.seed,
        "controller": cfg.controller,
        "overrides": dict(cfg.overrides),
        "solver": solver,
        "duration_s": cfg.duration_s,
        "warmup_s": cfg.warmup_s,
        "max_late_fraction": cfg.max_late_fraction,
        "agents_per_process": cfg.agents_per_process,  # as asked (None: by size); each row says what ran
        "network": cfg.network,
        "definitions": {"late_tick": LATE_TICK_DEFINITION, "command_latency": LATENCY_DEFINITION,
                        "cpu": CPU_DEFINITION},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "loadavg_start": loadavg(),
        "sizes": [],
    }
    for n in cfg.sizes:
        log.info("fleet of %d robots (%s, %d agents per process, %s)", n, cfg.scenario,
                 *fleet_layout(n, cfg.agents_per_process, cfg.network))
        row = run_size(cfg, n)
        report["sizes"].append(row)
        log.info("%d robots: late %s, latency p99 %s ms, CPU/agent %s, real time %s%s", n,
                 row.get("late_tick_fraction"), (row.get("command_latency_ms") or {}).get("p99"),
                 (row.get("cpu_per_agent") or {}).get("mean"), row["real_time"],
                 f" ({row['error']})" if "error" in row else "")
        if not row["real_time"] and not cfg.keep_going:
            break
    passing = [r["robots"] for r in report["sizes"] if r["real_time"]]
    report["max_real_time_robots"] = max(passing) if passing else None
    report["cpu_vs_neighbours"] = cpu_vs_neighbours(report["sizes"])
    report["loadavg_end"] = loadavg()
    if cfg.json_out is not None:
        Path(cfg.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.json_out).write_text(json.dumps(report, indent=2) + "\n")
    return report


__all__ = ["Connection", "FleetBenchConfig", "main", "run_size", "cpu_vs_neighbours", "cpu_seconds"]

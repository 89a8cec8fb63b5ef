"""``swarm eval``: one scenario, headless, in lockstep, with real agent processes over
Zenoh on loopback; writes the contract JSON (see README, "Evaluation").

``via="ros2"`` (``--via ros2``): the robots go through ROS 2 (the simulator's ROS 2 robots,
one ``swarm driver ros2`` each, see :mod:`deploy.launch`), in real time instead of
lockstep; the JSON is the same, scored on the simulator's ground truth, plus ``via``.

The agents are supervised (a crashed one is restarted, see :mod:`deploy.launch`) and may
be killed on purpose (``kills``, ``chaos``: :mod:`deploy.chaos`). A run the simulator did
not finish (it died, Ctrl-C, the wall-clock limit) still gives its report, from the
ground truth received up to then, with ``partial: true``.
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from agent.filters import FILTER_NAMES
from agent.config import config_for_scenario
from agent.sapie.metadata import describe_model, file_sha256, model_path
from deploy.chaos import Chaos, Kill
from deploy.command_line import AgentOptions
from deploy.launch import NETWORK_MESH, FleetRun, LocalFleetSpec, RunOutcome, fleet_layout, restart_counts
from deploy.processes import RestartPolicy
from deploy.recorder import recording
from scenarios.registry import ScenarioRef
from scenarios.scoring import ideal_makespan, run_succeeded
from swarmlink import Received
from swarmlink.messages import AgentStatus
from swarmlink.stats import percentiles

log = logging.getLogger(__name__)

CONTROLLERS = FILTER_NAMES


class EvalError(RuntimeError):
    """There is nothing to report: the simulator never reported a tick."""


# Wall s per robot and simulated s a lockstep run may take: 0.26 and 0.43 were measured
# here (circle-swap 32 and 64, load 13-50), so this leaves room for a busier machine.
WALL_S_PER_ROBOT_SECOND = 0.75


def default_wall_timeout_s(scenario) -> float:
    """The wall-clock limit of a run of ``scenario`` (a scenarios.model.Scenario), s."""
    return max(1800.0, WALL_S_PER_ROBOT_SECOND * len(scenario.robots) * scenario.time_limit_s)


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run. ``controller`` None: the scenario's/default filter.
    ``overrides``: typed controller values for every agent (``--set KEY=VALUE``).
    ``wall_timeout_s``: wall time for the whole run before it is cut off (s; None: 30 min,
    or ``WALL_S_PER_ROBOT_SECOND`` per robot and simulated second of the time limit if that
    is longer: a lockstep run's wall time grows with both).
    ``protective_stop``: every robot driver's own protective stop on (default off: the
    controller's own safety is what the benchmarks report). ``kills``, ``chaos``:
    processes to SIGKILL at simulated times; ``restart``: how crashed agents are restarted.
    ``via``: None (lockstep, the simulator's own drivers) or ``"ros2"`` (real time through ROS 2).
    ``agents_per_process``, ``network``: how the local fleet is laid out (None: by its
    size, ``deploy.launch.fleet_layout``); a report says so where it is not one process
    per robot in a mesh."""

    scenario: ScenarioRef
    controller: str | None = None
    deadlock_resolution: bool = True
    overrides: Mapping[str, Any] = field(default_factory=dict)
    json_out: Path | None = None
    log_dir: Path | None = None
    record: Path | None = None
    wall_timeout_s: float | None = None
    protective_stop: bool = False
    kills: tuple[Kill, ...] = ()
    chaos: Chaos | None = None
    restart: RestartPolicy = RestartPolicy()
    via: str | None = None
    agents_per_process: int | None = None
    network: str | None = None


class StatusCollector:
    """Collects every agent's status samples (timings, deadlock counts) over the run."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.timings: dict[str, list[float]] = defaultdict(list)
        self.last: dict[str, AgentStatus] = {}
        self.samples = 0
        self.slack_active = 0
        self.filter_active = 0
        self.unsafe = 0

    def __call__(self, received: Received[AgentStatus]) -> None:
        s = received.message
        if s.robot_stale:
            return
        with self._lock:
            self.samples += 1
            self.slack_active += s.slack_active
            self.filter_active += s.filter_active
            self.unsafe += s.h < 0.0
            self.timings["control_step_ms"].append(s.control_step_ms)
            self.timings["mpc_solve_ms"].append(s.mpc_solve_ms)
            self.timings["filter_ms"].append(s.filter_ms)
            self.last[s.robot_id] = s


def main(config: EvalConfig) -> dict:
    """Run the evaluation; returns (and writes) the result object."""
    if config.controller is not None and config.controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {config.controller!r} (valid: {', '.join(CONTROLLERS)})")
    scenario = config.scenario.load()
    overrides = dict(config.overrides)
    if config.controller:
        overrides["safety_filter"] = config.controller
    controller_config = config_for_scenario(scenario, overrides)  # fails early on a bad key
    if not config.deadlock_resolution:
        controller_config = controller_config.replace(deadlock_resolution=False)
    log.info("controller %s, SAPIE-CBF model %s", controller_config.safety_filter, describe_model(controller_config))
    agents = AgentOptions(controller=controller_config.safety_filter,
                          deadlock_resolution=config.deadlock_resolution, overrides=config.overrides)
    per_process, network = fleet_layout(len(scenario.robots), config.agents_per_process, config.network)
    with tempfile.TemporaryDirectory(prefix="swarm-eval-") as tmp:
        spec = LocalFleetSpec(scenario=config.scenario, lockstep=config.via is None, agents=agents,
                              sim_results=Path(tmp) / "sim.json", log_dir=config.log_dir,
                              protective_stop=config.protective_stop, restart=config.restart, via=config.via,
                              agents_per_process=per_process, network=network)
        collector = StatusCollector()
        started = time.monotonic()
        with FleetRun(spec, "eval", config.kills, config.chaos) as run:
            run.session.subscribe(run.session.keys.all_agents("status"), AgentStatus, collector)
            with recording(run.session, config.record, scenario):
                outcome = run.run(config.wall_timeout_s or default_wall_timeout_s(scenario),
                                  on_poll=_every(MEMORY_SAMPLE_S, run.fleet.sample_memory))
        wall = time.monotonic() - started
        sim = run.results()
    if sim["sim_time_s"] is None:
        raise EvalError(f"the simulator never reported ({outcome.reason})" + _see_logs(config))
    report = build_report(scenario, controller_config, sim, collector, wall, config, outcome)
    report.update(_supervision(run, outcome))
    report["memory_mb"], report["links"] = run.fleet.memory_mb(), run.fleet.links()
    if config.via is not None:  # only then: the lockstep report stays as it always was
        report["via"] = config.via
    if (per_process, network) != (1, NETWORK_MESH):  # likewise: which layout ran
        report["agents_per_process"], report["network"] = per_process, network
    if config.json_out is not None:
        Path(config.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(config.json_out).write_text(json.dumps(report, indent=2) + "\n")
    return report


MEMORY_SAMPLE_S = 2.0  # how often the processes' memory is sampled, wall s


def _every(period_s: float, action):
    """A poll hook that runs ``action`` at most every ``period_s`` wall seconds."""
    last = [-math.inf]

    def poll() -> None:
        now = time.monotonic()
        if now - last[0] >= period_s:
            last[0] = now
            action()

    return poll


def _see_logs(config: EvalConfig) -> str:
    return f" (logs in {config.log_dir})" if config.log_dir else " (rerun with --logs DIR to see why)"


def _supervision(run: FleetRun, outcome: RunOutcome) -> dict:
    """The report's keys on how the run ended and what its supervision and kills did."""
    restarts, given_up = restart_counts(run.fleet.restarts())
    return {
        "partial": outcome.partial,
        "partial_reason": outcome.reason,
        "agent_restarts": restarts,
        "agents_given_up": given_up,
        "kills": run.kills.record(),
        "supervision_events": run.fleet.supervision,
    }


def build_report(scenario, controller_config, sim: dict, collector: StatusCollector, wall: float,
                 config: EvalConfig, outcome: RunOutcome = RunOutcome()) -> dict:
    """The contract JSON from the simulator's results (or the ground truth received, with
    None where nothing was). A partial run (``outcome``) is never a success."""
    gt = sim["ground_truth"]
    last = collector.last.values()
    reached = int(sim["reached"])
    collisions, falls = int(gt["collisions"]), int(gt["falls"])
    return {
        "scenario": scenario.name,
        "robots": len(scenario.robots),
        "seed": scenario.seed,
        "controller": controller_config.safety_filter,
        "deadlock_resolution": controller_config.deadlock_resolution,  # --set may turn it off too
        "sapie_model": str(model_path(controller_config)),
        "sapie_model_sha256": file_sha256(model_path(controller_config)),
        "params": dict(config.scenario.params),
        "sim_time_s": sim["sim_time_s"],
        "wall_time_s": wall,
        "collisions": collisions,
        "robot_robot_collisions": gt["robot_robot_collisions"],
        "robot_obstacle_collisions": gt["robot_obstacle_collisions"],
        "falls": falls,
        "min_separation_m": gt["min_separation_m"],
        "min_clearance_m": gt["min_clearance_m"],
        # Any robot collision geom (trunk, legs) to any obstacle, MuJoCo's geometry; null
        # without obstacles. The centre-based min_clearance_m misses what the legs reach.
        "min_body_clearance_m": gt["min_body_clearance_m"],
        "min_body_clearance_by_part_m": gt["min_body_clearance_by_part_m"],
        "safety_distance_m": scenario.safety_distance_m,
        "reached": reached,
        "success": not outcome.partial and run_succeeded(len(scenario.robots), reached, collisions, falls),
        "makespan_s": sim["makespan_s"],
        "ideal_makespan_s": ideal_makespan(scenario, controller_config.v_max),
        "formation_rmse_m": sim["formation_rmse_m"],
        "protective_stop": sim["protective_stop"],
        "protective_stops": sim["protective_stops"],  # driver activations summed over robots
        "protective_stops_by_robot": sim["protective_stops_by_robot"],
        "deadlocks_detected": sum(s.deadlocks_detected for s in last),
        "deadlocks_resolved": sum(s.deadlocks_resolved for s in last),
        "control_step_ms": percentiles(collector.timings["control_step_ms"]),
        "mpc_solve_ms": percentiles(collector.timings["mpc_solve_ms"]),
        "filter_ms": percentiles(collector.timings["filter_ms"]),
        "slack_active_fraction": collector.slack_active / max(collector.samples, 1),
        "filter_active_fraction": collector.filter_active / max(collector.samples, 1),
        # Ticks inside the barrier's margin (h < 0); with sapie, those the analytic
        # barrier's recovery commands.
        "unsafe_fraction": collector.unsafe / max(collector.samples, 1),
        "contact_events": gt["contact_events"],  # one per collision: time_s, a, b, kind, position, part
        "late_ticks": sim["late_ticks"],
        "ticks_without_agent": sim["ticks_without_agent"],
        # Lockstep ticks an agent went ahead without some neighbour's sample (its wait ran out).
        "neighbour_timeouts": {rid: collector.last[rid].neighbour_timeouts for rid in sorted(collector.last)},
        "at_goal": sim["at_goal"],
        "final_poses": sim["final_poses"],
        "formation_series": sim["formation_series"],
    }

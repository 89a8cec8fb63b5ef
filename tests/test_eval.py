"""Whole-system runs: `swarm eval` with the real simulator and one agent process per robot
over Zenoh on loopback, in lockstep."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.chaos import parse_kill
from deploy.evaluate import EvalConfig, main
from scenarios.registry import ScenarioRef

pytestmark = [pytest.mark.integration, pytest.mark.slow]

DATA = Path(__file__).parent / "data"
CONTRACT_KEYS = {
    "scenario", "robots", "seed", "controller", "sim_time_s", "wall_time_s", "collisions", "falls",
    "min_separation_m", "min_clearance_m", "safety_distance_m", "reached", "success", "makespan_s",
    "ideal_makespan_s", "formation_rmse_m", "deadlocks_detected", "deadlocks_resolved",
    "control_step_ms", "mpc_solve_ms", "filter_ms", "contact_events", "min_body_clearance_m",
    "protective_stops",
}


@pytest.fixture(scope="module")
def swap_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "swap.json"
    proc = subprocess.run(
        # SPEC:key=value, as in a matrix: the reproducibility test below compares it with -p.
        [sys.executable, "-m", "swarm", "eval", "circle-swap:robots=2,radius=2",
         "--seed", "3", "--controller", "analytic", "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(out.read_text())


def test_eval_json_has_every_contract_key_with_sane_values(swap_report):
    r = swap_report
    assert CONTRACT_KEYS <= set(r)
    assert r["scenario"] == "circle-swap" and r["robots"] == 2 and r["seed"] == 3
    assert r["controller"] == "analytic"
    assert 0 < r["sim_time_s"] <= 60 and r["wall_time_s"] > 0
    assert r["formation_rmse_m"] is None  # per-robot goals, no formation
    for key in ("control_step_ms", "mpc_solve_ms", "filter_ms"):
        stats = r[key]
        assert 0 <= stats["p50"] <= stats["p95"] <= stats["p99"] <= stats["max"]
    assert r["ideal_makespan_s"] > 0
    assert 0.0 <= r["unsafe_fraction"] <= 1.0 and r["deadlock_resolution"] is True
    # a run without kills: nobody restarted, nothing missing, complete
    assert r["agent_restarts"] == {"r1": 0, "r2": 0} and r["agents_given_up"] == [] and r["kills"] == []
    # every lockstep tick had its neighbours' samples in time: no wait ran out
    assert r["neighbour_timeouts"] == {"r1": 0, "r2": 0}
    assert r["ticks_without_agent"] == {"r1": 0, "r2": 0} and r["supervision_events"] == []
    assert r["partial"] is False and r["partial_reason"] is None
    assert r["protective_stop"] is False and r["protective_stops"] == 0  # off unless asked for
    assert r["protective_stops_by_robot"] == {"r1": 0, "r2": 0}
    assert len(r["contact_events"]) == r["collisions"]
    if r["min_clearance_m"] is None:
        assert r["min_body_clearance_m"] is None
    else:  # the trunk box alone reaches 0.095 m (its half-width) out from the centre
        assert r["min_body_clearance_m"] <= r["min_clearance_m"] - 0.095
        assert r["min_body_clearance_m"] == min(v for v in r["min_body_clearance_by_part_m"].values() if v is not None)


def test_two_robots_head_on_swap_without_collision(swap_report):
    r = swap_report
    assert r["collisions"] == 0 and r["falls"] == 0
    assert r["min_separation_m"] >= 0.5
    assert r["reached"] == 2 and r["success"]


def test_lockstep_runs_are_reproducible(swap_report, tmp_path):
    again = main(EvalConfig(ScenarioRef.of("circle-swap", {"robots": "2", "radius": "2"}, 3), controller="analytic"))
    assert again["final_poses"] == swap_report["final_poses"]
    assert again["sim_time_s"] == swap_report["sim_time_s"]


def test_the_drivers_protective_stop_runs_end_to_end_when_asked_for(swap_report):
    r = main(EvalConfig(ScenarioRef.of("circle-swap", {"robots": "2", "radius": "2"}, 3), controller="analytic",
                        protective_stop=True))
    assert r["protective_stop"] is True and r["protective_stops"] == sum(r["protective_stops_by_robot"].values())
    assert r["collisions"] == 0 and r["reached"] == 2


def test_three_robot_formation_reaches_its_goal_and_holds_formation():
    r = main(EvalConfig(ScenarioRef(str(DATA / "formation3.toml")), controller="analytic"))
    assert r["collisions"] == 0 and r["falls"] == 0
    assert r["reached"] == 3
    assert r["formation_rmse_m"] is not None and r["formation_rmse_m"] <= 0.15


def test_agents_hosted_several_per_process_run_and_without_cells_the_run_is_the_same(swap_report, monkeypatch):
    """Several agents in one process (agent.host) run the task and the report says how it
    ran; without cells the lockstep run comes out bit for bit the same as with them."""
    ref = ScenarioRef.of("circle-swap", {"robots": "2", "radius": "2"}, 3)
    hosted = main(EvalConfig(ref, controller="analytic", agents_per_process=2))
    assert hosted["agents_per_process"] == 2 and hosted["network"] == "mesh"
    assert hosted["memory_mb"]["agent_processes"] == 1 and hosted["links"] == 3
    assert hosted["success"] and hosted["collisions"] == 0 and hosted["reached"] == 2
    assert hosted["neighbour_timeouts"] == {"r1": 0, "r2": 0}
    assert "agents_per_process" not in swap_report  # one per process: the report as it always was
    assert swap_report["memory_mb"]["agent_processes"] == 2 and swap_report["memory_mb"]["per_robot"] > 20
    monkeypatch.setenv("SWARM_CELL_M", "0")  # the agent processes inherit it
    whole_fleet = main(EvalConfig(ref, controller="analytic"))
    assert whole_fleet["final_poses"] == swap_report["final_poses"]
    assert whole_fleet["sim_time_s"] == swap_report["sim_time_s"]


def test_kills_need_one_agent_per_process():
    with pytest.raises(ValueError, match="agents-per-process"):
        main(EvalConfig(ScenarioRef.of("circle-swap", {"robots": "2", "radius": "2"}, 3), controller="analytic",
                        agents_per_process=2, kills=(parse_kill("r1@1"),)))

"""``swarm bench fleet``: a real-time fleet (simulator + one agent process per robot, or both
robots' agents in one process) of two robots for a few seconds, as real processes; and
the parts that need no fleet."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from types import SimpleNamespace

import pytest

from agent.host import tick_phases
from agent.timing import TickTiming
from deploy.bench_fleet import cpu_seconds, cpu_vs_neighbours


def test_tick_timing_counts_late_and_skipped_ticks():
    now = [0.0]
    timing = TickTiming(0.1, clock=lambda: now[0], wall=lambda: 100.0 + now[0])
    timing.begin(0.0, state_stamp=100.0 - 0.01)  # the state was published 10 ms before the tick
    now[0] = 0.005
    first = timing.command_sent()
    assert (first.late_ticks, first.scheduled_ticks) == (0, 1)
    assert first.command_latency_ms == pytest.approx(15.0)
    assert first.tick_delay_ms == pytest.approx(5.0)
    timing.begin(0.1, state_stamp=None)  # no robot state: a stop, no latency
    now[0] = 0.25  # published 0.15 s after its slot: late
    second = timing.command_sent()
    assert (second.late_ticks, second.scheduled_ticks, second.command_latency_ms) == (1, 2, None)
    assert timing.command_sent() is None  # outside a tick
    # the next slot (0.2) was missed by 0.35 s: 0.2 and 0.3 passed their deadlines, 0.4 did not
    assert timing.resynchronised(0.2, 0.55) == 3
    assert (timing.late_ticks, timing.scheduled_ticks) == (4, 5)


def test_hosted_agents_tick_at_phases_spread_over_the_period():
    agents = [SimpleNamespace(config=SimpleNamespace(controller=SimpleNamespace(dt=0.1)))] * 4
    assert tick_phases(agents) == pytest.approx([0.0, 0.025, 0.05, 0.075])
    assert tick_phases(agents[:1]) == [0.0]  # one agent: no wait


def test_cpu_seconds_reads_this_process():
    assert cpu_seconds(os.getpid()) > 0
    assert cpu_seconds(2 ** 22 + 12345) is None


def test_cpu_vs_neighbours_fits_a_line():
    rows = [{"robots": n, "late_tick_fraction": 0.0,
             "per_process": [{"neighbours": n - 1, "neighbours_in_range": 1.0,
                              "cpu_ms_per_tick": 5.0 + 0.5 * (n - 1)}] * n} for n in (2, 4, 8)]
    starved = {"robots": 16, "late_tick_fraction": 0.5,
               "per_process": [{"neighbours": 15, "neighbours_in_range": 3.0, "cpu_ms_per_tick": 1.0}] * 16}
    fit = cpu_vs_neighbours([*rows, starved])
    assert fit["processes"] == 14 and fit["fit_sizes"] == [2, 4, 8]
    assert len(fit["by_size"]) == 4
    assert fit["fit_neighbours"]["ms_per_tick_per_neighbour"] == pytest.approx(0.5)
    assert fit["fit_neighbours"]["ms_per_tick_at_zero"] == pytest.approx(5.0)
    assert fit["fit_neighbours_in_range"] is None  # no spread to fit


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.parametrize("hosted", [False, True], ids=["process-per-robot", "hosted"])
def test_bench_fleet_of_two_real_processes(tmp_path, hosted):
    out = tmp_path / "fleet.json"
    layout = ["--agents-per-process", "2"] if hosted else []
    proc = subprocess.run(
        [sys.executable, "-m", "swarm", "bench", "fleet", "--sizes", "2", "--duration", "3", "--warmup", "1",
         "--set", "solver=rti-daqp", *layout, "--fleet", "t" + os.urandom(5).hex(), "--json", str(out)],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads(out.read_text())
    assert {"max_real_time_robots", "sizes", "cpu_vs_neighbours", "definitions", "overrides"} <= set(report)
    assert report["overrides"] == {"solver": "rti-daqp"}
    assert report["agents_per_process"] == (2 if hosted else None)
    (row,) = report["sizes"]
    assert {"robots", "late_tick_fraction", "command_latency_ms", "cpu_per_agent", "neighbours_mean",
            "real_time", "per_agent", "per_process"} <= set(row)
    assert "error" not in row
    assert row["robots"] == 2 and row["solver"] == "rti-daqp"
    # which layout ran
    assert (row["agents_per_process"], row["network"], row["processes"]) == ((2, "mesh", 1) if hosted
                                                                            else (1, "mesh", 2))
    assert row["agents_silent"] == []
    assert 0.0 <= row["late_tick_fraction"] <= 1.0
    # 3 s at 10 Hz per agent: every scheduled tick is counted (status at the window's edges aside)
    assert 0.7 * row["expected_ticks"] <= row["scheduled_ticks"] <= 1.1 * row["expected_ticks"]
    latency = row["command_latency_ms"]
    assert 0.0 < latency["p50"] <= latency["p99"] < 1000.0
    assert 0.0 < row["cpu_per_agent"]["mean"] < 2.0
    assert row["neighbours_mean"] == pytest.approx(1.0)
    # per robot, hosted or not: each agent its own ticks, summing to the row's
    agents = row["per_agent"]
    assert sorted(a["robot"] for a in agents) == ["r1", "r2"]
    for a in agents:
        assert 0.35 * row["expected_ticks"] <= a["scheduled_ticks"] <= 0.55 * row["expected_ticks"]
        assert 0 <= a["late_ticks"] <= a["scheduled_ticks"]
        assert a["tick_delay_ms_p99"] is not None and a["command_latency_ms_p99"] is not None
    assert sum(a["late_ticks"] for a in agents) == row["late_ticks"]
    assert sum(a["scheduled_ticks"] for a in agents) == row["scheduled_ticks"]
    # CPU per process, and per agent its process's share
    processes = row["per_process"]
    assert sorted(r for p in processes for r in p["robots"]) == ["r1", "r2"]
    for p in processes:
        assert p["cpu_per_agent"] == pytest.approx(p["cpu"] / len(p["robots"]), abs=1e-4)
        assert all(a["cpu"] == p["cpu_per_agent"] for a in agents if a["process"] == p["process"])
    assert row["cpu_agents_total"] == pytest.approx(sum(p["cpu"] for p in processes), abs=1e-3)
    assert report["max_real_time_robots"] in (None, 2)
    assert report["max_real_time_robots"] == (2 if row["real_time"] else None)

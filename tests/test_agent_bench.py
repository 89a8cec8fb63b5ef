"""The control benchmark's report: every run it was asked for, as many steps as configured,
percentiles in order and consistent with how the step is timed. Speeds are not asserted
(a shared machine decides them); orderings that hold whatever the speed are."""

import math

from agent.bench import main
from agent.config import ControllerConfig

PERCENTILES = ("p50", "p95", "p99", "max")
METRICS = ("control_step_ms", "mpc_solve_ms", "filter_ms")


def _ordered(stats: dict) -> list[float]:
    assert set(stats) == set(PERCENTILES), stats
    values = [stats[p] for p in PERCENTILES]
    assert all(math.isfinite(v) and v >= 0 for v in values), stats
    assert values == sorted(values), stats
    return values


def test_bench_reports_every_filter_with_consistent_timings():
    config = ControllerConfig()
    duration_s = 1.0
    report = main(config, filters=("nominal", "analytic"), duration_s=duration_s)
    assert report["horizon"] == config.horizon and report["dt"] == config.dt
    assert (report["neighbours"], report["robots"], report["duration_s"]) == (4, 5, duration_s)
    assert set(report["runs"]) == {"sqp-daqp/nominal", "sqp-daqp/analytic"} and report["skipped"] == {}
    for key, run in report["runs"].items():
        # one step per robot per control period
        assert run["steps"] == report["robots"] * round(duration_s / config.dt), key
        step, mpc, filt = (_ordered(run[m]) for m in METRICS)
        # The MPC solve and the filter are timed inside the control step, so each of their
        # order statistics is at most the step's.
        assert all(m <= s for m, s in zip(mpc, step)) and all(f <= s for f, s in zip(filt, step)), key
        assert 0 < step[0] and step[-1] < 60e3, key  # ms: a step is timed, and not in minutes
        assert 0 <= run["mpc_fallbacks"] <= run["steps"], key
        assert 0 <= run["slack_active_fraction"] <= 1 and 0 <= run["filter_active_fraction"] <= 1, key
        # the wedge starts 1.41 m apart and clear of the cylinders; a second does not close that
        assert run["min_separation_m"] > config.safety_distance_m, key
        assert run["min_clearance_m"] > config.obstacle_clearance_m, key
    # the headline figures are those of the configured filter and solver
    assert report["reported_run"] == f"{config.solver}/{config.safety_filter}"
    for metric in METRICS:
        assert report[metric] == report["runs"][report["reported_run"]][metric]


def test_bench_breakdown_adds_up_to_the_step():
    report = main(ControllerConfig(), filters=("nominal",), solvers=("rti-daqp",), duration_s=0.5)
    run = report["runs"]["rti-daqp/nominal"]
    parts = run["breakdown_ms"]
    assert set(parts) == {"nominal", "avoid_set", "mpc_solve", "observation", "filter", "other"}
    for name, stats in parts.items():
        assert all(v is not None and math.isfinite(v) for v in stats.values()), name
    # every part is timed inside the step: no part's median exceeds the step's largest
    assert all(parts[p]["p50"] <= run["control_step_ms"]["max"] for p in parts)
    assert parts["mpc_solve"] == run["mpc_solve_ms"]


def test_bench_control_cli_reports_the_do_mpc_peer(tmp_path):
    """``swarm bench control --peer do-mpc`` writes the peer's figures beside ours: one peer
    solve per recorded step, the ratios from the medians, and first inputs that agree (the
    same problem)."""
    import json

    from swarm.cli import main as cli

    out = tmp_path / "control.json"
    duration = 0.5
    assert cli(["bench", "control", "--filters", "nominal", "--controller", "nominal", "--solvers", "rti-daqp",
                "--solver", "rti-daqp", "--peer", "do-mpc", "--duration", str(duration), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    run = report["runs"]["rti-daqp/nominal"]
    peer = run["peer"]
    assert report["peer"] == "do-mpc" and report["reported_run"] == "rti-daqp/nominal"
    assert peer["steps"] == run["steps"] == report["robots"] * round(duration / 0.1)
    assert peer["failures"] == 0
    _ordered(peer["step_ms"])
    assert report["peer_ratio"] == peer["peer_ratio"] == peer["step_ms"]["p50"] / run["control_step_ms"]["p50"]
    assert report["peer_ratio_mpc"] == peer["step_ms"]["p50"] / run["mpc_solve_ms"]["p50"]
    diff = peer["first_input_diff"]
    assert diff["compared"] == peer["steps"]  # no fallback on either side in the open field
    assert diff["a"]["max"] < 0.1 and diff["omega"]["max"] < 0.1, diff  # m/s^2, rad/s


def test_bench_rejects_an_unknown_peer():
    import pytest

    with pytest.raises(ValueError, match="unknown peer"):
        main(ControllerConfig(), filters=("nominal",), duration_s=0.1, peer="acados")

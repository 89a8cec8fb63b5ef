"""The simulation benchmark writes its JSON report with the contract keys."""

from __future__ import annotations

import json

from simhost.bench import BenchConfig, bench_scenario, main


def test_bench_writes_report(tmp_path):
    out = tmp_path / "bench.json"
    report = main(BenchConfig(robots=2, duration_s=4.0, segment_s=2.0, settle_s=1.0, json_out=str(out)))
    written = json.loads(out.read_text())
    assert written == report
    for key in ("robots", "real_time_factor", "tracking_error_mps", "tracking_error_radps", "falls"):
        assert key in report
    assert report["robots"] == 2 and report["mode"] == "legged"
    assert report["sim_time_s"] == 4.0
    assert report["real_time_factor"] > 0 and report["tracking_samples"] == 4
    assert report["falls"] == 0 and report["collisions"] == 0


def test_bench_robots_start_far_apart():
    sc = bench_scenario(BenchConfig(robots=20))
    xy = [r.start[:2] for r in sc.robots]
    gaps = [((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2) ** 0.5 for i, a in enumerate(xy) for b in xy[i + 1:]]
    assert len(sc.robots) == 20 and min(gaps) >= 40.0


def test_bench_sim_takes_the_robot_type_as_robot_type_or_type():
    from swarm.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["bench", "sim", "--robot-type", "go2"]).type == "go2"
    assert parser.parse_args(["bench", "sim", "--type", "xg-black"]).type == "xg-black"
    assert parser.parse_args(["bench", "sim"]).type == "xg"

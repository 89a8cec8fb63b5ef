"""The link and mesh benchmarks run end to end on small sizes (figures are not checked:
speed is reported by the benchmarks, never asserted in tests)."""

from __future__ import annotations

import pytest

from conftest import free_port
from swarmlink.bench import LinkBenchConfig, MeshBenchConfig, main, mesh_main

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_link_bench_reports_both_paths(tmp_path):
    out = tmp_path / "link.json"
    report = main(LinkBenchConfig(pings=50, warmup=5, messages=300, rounds=2, base_port=free_port(), json_out=out))
    assert out.is_file()
    for impl in ("raw", "swarmlink"):
        assert report[f"{impl}_rtt_us"]["p50"] > 0 and report[f"{impl}_throughput_msgs"] > 0
    assert report["rtt_ratio"] > 0 and report["throughput_ratio"] > 0


def test_mesh_bench_delivers_between_every_pair(tmp_path):
    report = mesh_main(MeshBenchConfig(peers=3, rate_hz=20.0, duration_s=1.0, base_port=free_port(),
                                       json_out=tmp_path / "mesh.json"))
    assert report["samples_expected"] > 0 and report["delivery_ratio"] > 0.5
    assert report["phases"] == "random" and report["latency_ms"]["p50"] > 0

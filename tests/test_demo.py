"""`swarm demo`, the main job, as a user runs it (headless, lockstep so the run is the same
every time): real MuJoCo world, one agent process per robot over Zenoh on loopback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from deploy.recorder import recording_metadata

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_demo_runs_scenario_1_with_the_learned_filter_and_writes_its_outputs(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "swarm", "demo", "--headless", "--lockstep", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    assert "filter sapie" in (tmp_path / "logs" / "agent-r1.log").read_text()
    summary = {line.split("│")[1].strip(): line.split("│")[2].strip()
               for line in proc.stdout.splitlines() if line.count("│") >= 3}
    assert summary["scenario"] == "paper-scenario-1" and summary["robots"] == "5"
    assert summary["collisions"] == "0" and summary["falls"] == "0" and summary["reached"] == "5"
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "formation_error.png", "min_separation.png", "safety_filter.png", "trajectories.png"]
    assert recording_metadata(tmp_path / "run.mcap")

"""``swarm render``: a real lockstep run's recording replayed in the MuJoCo world as an MP4."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from deploy.render import frame_times


def test_frames_are_taken_every_speed_over_fps_seconds_to_the_end():
    np.testing.assert_allclose(frame_times(1.0, fps=10, speed=2.0, max_frames=None), [0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert len(frame_times(60.0, fps=10, speed=1.0, max_frames=25)) == 25
    with pytest.raises(ValueError):
        frame_times(1.0, fps=0, speed=1.0, max_frames=None)


@pytest.mark.integration
@pytest.mark.slow
def test_a_recorded_run_renders_to_a_playable_mp4_that_shows_the_robots_moving(tmp_path):
    import av

    run, result = tmp_path / "run.mcap", tmp_path / "eval.json"
    done = subprocess.run([sys.executable, "-m", "swarm", "eval", "crossing", "-p", "groups=2", "--json", str(result),
                           "--record", str(run)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    video = tmp_path / "run.mp4"
    done = subprocess.run([sys.executable, "-m", "swarm", "render", str(run), "-o", str(video), "--fps", "5",
                           "--speed", "2", "--width", "320", "--height", "240"], capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout[done.stdout.find("\n{") + 1:])  # after any log lines
    sim_time = json.loads(result.read_text())["sim_time_s"]
    # A frame every 0.4 s of simulated time, to the end of the recording (the run's end).
    assert abs(report["sim_time_s"] - sim_time) <= 0.5
    assert report["frames"] == round(report["sim_time_s"] / 0.4) + 1
    with av.open(str(video)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == report["frames"] and frames[0].shape == (240, 320, 3)
    assert all(float(f.std()) > 5.0 for f in frames), "a blank frame"
    # The robots crossed the arena: the first and last frames differ.
    assert float(np.abs(frames[0].astype(float) - frames[-1].astype(float)).mean()) > 1.0


def test_a_missing_recording_is_a_clear_error(tmp_path):
    done = subprocess.run([sys.executable, "-m", "swarm", "render", str(tmp_path / "none.mcap"), "-o",
                           str(tmp_path / "x.mp4")], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "no such recording" in done.stdout + done.stderr


@pytest.mark.integration
@pytest.mark.slow
def test_launch_with_video_writes_the_mp4_beside_its_recording(tmp_path):
    import av

    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "swarm", "launch", "crossing", "-p", "groups=2", "--lockstep",
                           "--headless", "--out", str(out), "--video"], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert (out / "run.mcap").is_file()
    with av.open(str(out / "run.mp4")) as container:
        assert sum(1 for _ in container.decode(video=0)) > 10


def test_video_without_a_recording_is_refused(tmp_path):
    done = subprocess.run([sys.executable, "-m", "swarm", "launch", "crossing", "--lockstep", "--headless", "--video"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "--video needs a recording" in done.stdout + done.stderr

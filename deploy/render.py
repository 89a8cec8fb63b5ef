"""``swarm render``: a recording replayed in the MuJoCo world, written as an MP4.

Every robot's recorded ``RobotState`` (trunk position and quaternion, the 12 joint
angles; world frame, m, rad) poses the same MJCF the simulator runs (``simhost.mjcf``),
the scripted moving obstacles are placed where they were at that time, and a camera
above the fleet follows its centre (smoothed, zoomed to its spread). Frames are taken at
``fps`` frames per video second, ``speed`` simulated seconds per video second, rendered
off-screen (``MUJOCO_GL=egl`` on a headless machine; the CLI sets it) and encoded with
PyAV (H.264 where the build has it, else MPEG-4).
"""

from __future__ import annotations

import bisect
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deploy.plots import scenario_of
from deploy.recorder import read_recording
from scenarios.model import Scenario
from swarmlink.messages import RobotState

log = logging.getLogger(__name__)

LEG_JOINTS = 12
CAMERA_SMOOTHING = 0.85  # share of the last frame's camera kept per frame (no jitter)


@dataclass(frozen=True)
class RenderConfig:
    """``recording``: an MCAP from ``swarm record``/``--record``; ``output``: the .mp4.
    ``fps``: frames per video second; ``speed``: simulated seconds per video second;
    ``width``/``height``: pixels (even); ``scenario``: the world to draw, when the
    recording does not hold it (as ``swarm plot --scenario``); ``max_frames``: a cap."""

    recording: Path
    output: Path
    fps: float = 10.0
    speed: float = 1.0
    width: int = 640
    height: int = 480
    scenario: str | None = None
    max_frames: int | None = None


class Tracks:
    """Each robot's recorded states by simulated time (s)."""

    def __init__(self) -> None:
        self.times: dict[str, list[float]] = {}
        self.states: dict[str, list[RobotState]] = {}

    def add(self, state: RobotState) -> None:
        times = self.times.setdefault(state.robot_id, [])
        states = self.states.setdefault(state.robot_id, [])
        if times and state.sim_time_s < times[-1]:
            return  # a restarted publisher's older clock: keep time increasing
        times.append(state.sim_time_s)
        states.append(state)

    def at(self, robot_id: str, t: float) -> RobotState | None:
        """The newest state of ``robot_id`` at or before ``t`` (its first one before that)."""
        times = self.times.get(robot_id)
        if not times:
            return None
        k = bisect.bisect_right(times, t) - 1
        return self.states[robot_id][max(k, 0)]

    @property
    def end_s(self) -> float:
        return max((t[-1] for t in self.times.values() if t), default=0.0)


def load_tracks(recording: Path) -> Tracks:
    tracks = Tracks()
    for record in read_recording(recording, {RobotState.SCHEMA}):
        tracks.add(record.message)
    return tracks


class Poser:
    """Puts recorded states into the MuJoCo model of ``scenario``."""

    def __init__(self, scenario: Scenario, width: int, height: int) -> None:
        import mujoco

        from simhost.mjcf import scenario_model
        from simhost.robots import JOINT_NAMES, LEG_NAMES

        self.scenario = scenario
        self.model = scenario_model(scenario, visual=True)
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.root = {rid: int(m.joint(f"{rid}/root").qposadr[0]) for rid in scenario.robot_ids}
        self.joints = {rid: [int(m.joint(f"{rid}/{leg}_{j}").qposadr[0]) for leg in LEG_NAMES for j in JOINT_NAMES]
                       for rid in scenario.robot_ids}
        self.mocap = [int(m.body_mocapid[m.body(f"moving/{k}").id]) for k in range(len(scenario.world.moving))]
        mujoco.mj_forward(m, self.data)

    def pose(self, tracks: Tracks, t: float) -> np.ndarray:
        """Pose every robot and moving obstacle as at time ``t`` s; returns the robots'
        (x, y) positions (N, 2) m (those never recorded stay at their starts)."""
        import mujoco

        from simhost.world import moving_obstacle_xy

        d = self.data
        for rid, adr in self.root.items():
            state = tracks.at(rid, t)
            if state is None:
                continue
            values = (*state.position, *state.quaternion)
            if all(math.isfinite(v) for v in values):
                d.qpos[adr:adr + 7] = values
            if len(state.joint_positions) == LEG_JOINTS and all(math.isfinite(v) for v in state.joint_positions):
                d.qpos[self.joints[rid]] = state.joint_positions
        for k, mob in enumerate(self.scenario.world.moving):
            x, y = moving_obstacle_xy(mob, t)
            d.mocap_pos[self.mocap[k]] = (x, y, mob.height / 2)
        mujoco.mj_forward(self.model, d)
        return np.array([d.qpos[adr:adr + 2] for adr in self.root.values()]).reshape(-1, 2)


def frame_times(end_s: float, fps: float, speed: float, max_frames: int | None) -> np.ndarray:
    """Simulated times (s) of the frames: every ``speed / fps`` s from 0 to ``end_s``."""
    if fps <= 0 or speed <= 0:
        raise ValueError("fps and speed must be positive")
    step = speed / fps
    n = int(math.floor(end_s / step + 1e-9)) + 1
    if max_frames is not None:
        n = min(n, max_frames)
    return step * np.arange(max(n, 1))


def _encoder(path: Path, width: int, height: int, fps: float):
    import av
    from fractions import Fraction

    container = av.open(str(path), "w")
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
    stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
    return container, stream


def main(config: RenderConfig) -> dict:
    """Render the recording; returns {"output", "frames", "fps", "sim_time_s", "codec"}."""
    if config.width % 2 or config.height % 2 or config.width < 16 or config.height < 16:
        raise ValueError(f"width and height must be even and at least 16, got {config.width}x{config.height}")
    recording = Path(config.recording)
    if not recording.is_file():
        raise FileNotFoundError(f"no such recording: {recording}")
    scenario = scenario_of(recording, config.scenario)
    if scenario is None:
        raise ValueError(f"{recording} names no scenario that loads: give --scenario SPEC")
    tracks = load_tracks(recording)
    if not tracks.times:
        raise ValueError(f"{recording} holds no robot states to render")
    os.environ.setdefault("MUJOCO_GL", "egl")
    import av
    import mujoco

    poser = Poser(scenario, config.width, config.height)
    times = frame_times(tracks.end_s, config.fps, config.speed, config.max_frames)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.elevation, camera.azimuth = -55.0, 90.0
    output = Path(config.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    container, stream = _encoder(output, config.width, config.height, config.fps)
    visible = mujoco.MjvOption()
    visible.geomgroup[:] = 1  # the floor and the obstacles sit in groups the viewer hides by default
    lookat, distance = None, None
    with mujoco.Renderer(poser.model, config.height, config.width) as renderer:
        for t in times:
            xy = poser.pose(tracks, float(t))
            centre = xy.mean(axis=0)
            spread = float(np.max(np.linalg.norm(xy - centre, axis=1))) if len(xy) else 1.0
            want = max(4.0, 2.6 * spread + 2.0)
            if lookat is None:
                lookat, distance = centre, want
            else:
                lookat = CAMERA_SMOOTHING * lookat + (1 - CAMERA_SMOOTHING) * centre
                distance = CAMERA_SMOOTHING * distance + (1 - CAMERA_SMOOTHING) * want
            camera.lookat[:] = (lookat[0], lookat[1], 0.2)
            camera.distance = distance
            renderer.update_scene(poser.data, camera, visible)
            frame = av.VideoFrame.from_ndarray(renderer.render(), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    codec = stream.codec_context.name
    container.close()
    log.info("wrote %s: %d frames, %.1f s simulated, %s", output, len(times), float(times[-1]), codec)
    return {"output": str(output), "frames": int(len(times)), "fps": config.fps,
            "sim_time_s": float(times[-1]), "codec": codec}

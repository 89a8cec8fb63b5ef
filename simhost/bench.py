"""``swarm bench sim``: real-time factor and velocity tracking of the legged simulation.

N robots stand far apart on an open floor (they never touch) and each follows its own
sequence of random body-frame commands, uniform within the command limits, each held for
``segment_s``. Tracking is measured from actual displacement: over the part of every
segment after ``settle_s`` (slew and trim transients excluded), the body-frame
displacement is accumulated in short steps of ``sample_s`` (so turning is handled) and
divided by the time; the error is that mean velocity minus the command.

Reports (JSON): ``robots``, ``sim_time_s``, ``wall_time_s``, ``real_time_factor``
(sim s per wall s, one process; ``mode`` says "legged" (the default, physics + gait)
or "kinematic"), ``real_time_factor_cpu`` (sim s per CPU s of this
process: what the factor would be on an idle core), ``tracking_error_mps`` (mean of
the planar error norm ‖(vx, vy) − cmd‖), ``tracking_error_vx_mps``,
``tracking_error_vy_mps``, ``tracking_error_radps`` (mean |yaw rate − cmd|),
``tracking_samples``; ``tracking_error_dynamic_mps``/``_radps``: the same errors against
the slew-limited reference over every ``dynamic_window_s`` window, transients included
(what a planner above sees); ``falls``, ``collisions``, and the settings used.
"""

from __future__ import annotations

import json
import logging
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scenarios.model import RobotSpec, Scenario
from scenarios.model import World as ArenaSpec
from simhost.world import World, WorldConfig
from swarmlink.stats import percentile

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class BenchConfig:
    """``robots`` count; ``robot_type`` one of ``scenarios.ROBOT_TYPES``; ``duration_s`` simulated time;
    ``segment_s`` how long each random command is held; ``settle_s`` excluded start of each
    segment; ``sample_s`` displacement sampling step; ``dynamic_window_s`` window
    of the dynamic tracking error; ``spacing_m`` grid spacing of start
    positions (large enough that robots never meet); ``speed_scale`` scales the sampled
    command ranges (1 = the full limits); ``seed``; ``json_out`` path or None."""

    robots: int = 20
    robot_type: str = "xg"
    duration_s: float = 120.0
    segment_s: float = 4.0
    settle_s: float = 1.0
    sample_s: float = 0.05
    dynamic_window_s: float = 0.5
    spacing_m: float = 40.0
    speed_scale: float = 1.0
    seed: int = 0
    json_out: str | None = None
    world: WorldConfig = field(default_factory=WorldConfig)


def bench_scenario(cfg: BenchConfig) -> Scenario:
    """N robots on a square grid ``spacing_m`` apart on an open floor, random headings."""
    rng = np.random.default_rng(cfg.seed)
    cols = max(1, math.ceil(math.sqrt(cfg.robots)))
    rows = max(1, math.ceil(cfg.robots / cols))
    robots = []
    for k in range(cfg.robots):
        x = (k % cols - (cols - 1) / 2) * cfg.spacing_m
        y = (k // cols - (rows - 1) / 2) * cfg.spacing_m
        robots.append(RobotSpec(id=f"r{k}", type=cfg.robot_type, start=(x, y, float(rng.uniform(-math.pi, math.pi)))))
    size = (cols * cfg.spacing_m, rows * cfg.spacing_m)
    return Scenario(name="bench", robots=tuple(robots), world=ArenaSpec(size=size, walls=False), seed=cfg.seed)


def _random_commands(rng: np.random.Generator, n: int, world: World, scale: float) -> np.ndarray:
    """(n,3) commands uniform within the command limits times ``scale``."""
    lim = world.cfg.gait.limits
    lo = np.array([-lim.max_vx_back, -lim.max_vy, -lim.max_wz]) * scale
    hi = np.array([lim.max_vx, lim.max_vy, lim.max_wz]) * scale
    return rng.uniform(lo, hi, size=(n, 3))


def _body_displacement(prev: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(N,3) displacement (dx, dy body frame at the mid heading, m; dθ rad) between poses."""
    dth = (pose[:, 2] - prev[:, 2] + math.pi) % (2 * math.pi) - math.pi
    mid = prev[:, 2] + dth / 2
    d = pose[:, :2] - prev[:, :2]
    return np.column_stack((np.cos(mid) * d[:, 0] + np.sin(mid) * d[:, 1],
                            -np.sin(mid) * d[:, 0] + np.cos(mid) * d[:, 1], dth))


def main(config: BenchConfig) -> dict:
    """Run the benchmark, write ``config.json_out`` if set, return the report."""
    cfg = config
    rng = np.random.default_rng(cfg.seed + 1)
    scenario = bench_scenario(cfg)
    n_seg = max(1, int(cfg.duration_s // cfg.segment_s))
    n_sub = max(1, int(round(cfg.segment_s / cfg.sample_s)))
    settle_sub = int(round(cfg.settle_s / cfg.sample_s))
    lin_err, vx_err, vy_err, yaw_err = [], [], [], []
    dyn_lin, dyn_yaw = [], []
    window_sub = max(1, int(round(cfg.dynamic_window_s / cfg.sample_s)))
    n = cfg.robots
    win_disp, win_ref, win_k = np.zeros((n, 3)), np.zeros((n, 3)), 0
    wall = 0.0
    cpu = 0.0
    with World(scenario, cfg.world) as world:
        ids = world.robot_ids
        for _ in range(n_seg):
            cmd = _random_commands(rng, len(ids), world, cfg.speed_scale)
            for i, rid in enumerate(ids):
                world.set_command(rid, "walk", *cmd[i])
            target = np.array([world.gait.clamp(*c) for c in cmd])
            disp = np.zeros((len(ids), 3))
            prev = world.poses()
            t0, c0 = time.perf_counter(), time.process_time()
            for k in range(n_sub):
                ref = world.gait.v_ref.copy()
                world.step(cfg.sample_s)
                pose = world.poses()
                step = _body_displacement(prev, pose)
                if k >= settle_sub:
                    disp += step
                win_disp += step
                win_ref += ref * cfg.sample_s
                win_k += 1
                if win_k == window_sub:
                    e = (win_disp - win_ref) / (window_sub * cfg.sample_s)
                    ok = ~world.gait.fallen
                    dyn_lin += list(np.linalg.norm(e[:, :2], axis=1)[ok])
                    dyn_yaw += list(np.abs(e[:, 2])[ok])
                    win_disp[:], win_ref[:], win_k = 0.0, 0.0, 0
                prev = pose
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
            span = (n_sub - settle_sub) * cfg.sample_s
            upright = ~world.gait.fallen
            err = disp[:, :2] / span - target[:, :2]
            logger.debug("segment: cmd %s err %s trim %s", np.round(target, 2).tolist(),
                         np.round(err, 3).tolist(), np.round(world.gait.trim, 2).tolist())
            lin_err += list(np.linalg.norm(err, axis=1)[upright])
            vx_err += list(np.abs(err[:, 0])[upright])
            vy_err += list(np.abs(err[:, 1])[upright])
            yaw_err += list(np.abs(disp[:, 2] / span - target[:, 2])[upright])
        gt = world.ground_truth_summary()
        sim_time = world.time
    report = {
        "robots": cfg.robots,
        "robot_type": cfg.robot_type,
        "mode": cfg.world.locomotion,
        "sim_time_s": sim_time,
        "wall_time_s": wall,
        "real_time_factor": sim_time / wall if wall > 0 else None,
        "cpu_time_s": cpu,
        "real_time_factor_cpu": sim_time / cpu if cpu > 0 else None,
        "tracking_error_mps": float(np.mean(lin_err)) if lin_err else None,
        "tracking_error_vx_mps": float(np.mean(vx_err)) if vx_err else None,
        "tracking_error_vy_mps": float(np.mean(vy_err)) if vy_err else None,
        "tracking_error_radps": float(np.mean(yaw_err)) if yaw_err else None,
        "tracking_error_p95_mps": percentile(lin_err, 95),
        "tracking_error_p95_radps": percentile(yaw_err, 95),
        "tracking_samples": len(lin_err),
        "tracking_error_dynamic_mps": float(np.mean(dyn_lin)) if dyn_lin else None,
        "tracking_error_dynamic_radps": float(np.mean(dyn_yaw)) if dyn_yaw else None,
        "falls": gt.falls,
        "collisions": gt.collisions,
        "physics_dt_s": world.dt,
        "control_rate_hz": cfg.world.gait.rate_hz,
        "segment_s": cfg.segment_s,
        "settle_s": cfg.settle_s,
        "speed_scale": cfg.speed_scale,
        "seed": cfg.seed,
        "machine": platform.machine(),
        "python": platform.python_version(),
    }
    if cfg.json_out:
        Path(cfg.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.json_out).write_text(json.dumps(report, indent=2) + "\n")
    logger.info("bench: %s", report)
    return report


"""The compiled backup barrier (agent/_barrier.c) against its numpy reference."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from agent import safety
from agent.config import ControllerConfig
from agent.safety import Others, backup_barrier, backup_barrier_reference

CFG = ControllerConfig()


def _others(rng: np.random.Generator, robots: int, points: int, moving_points: bool) -> Others:
    n = robots + points
    pos = rng.uniform(-3.0, 3.0, (n, 2))
    vel = np.zeros((n, 2))
    vel[:robots] = rng.uniform(-0.6, 0.6, (robots, 2))
    if moving_points:
        vel[robots:] = rng.uniform(-0.3, 0.3, (points, 2))
    D = np.full(n, 0.5)
    D[:robots] = rng.choice([-np.inf, 0.8], robots)
    coop = np.zeros(n, dtype=bool)
    coop[:robots] = rng.random(robots) < 0.5
    body = np.zeros(n, dtype=bool)
    body[robots:] = rng.random(points) < 0.8
    robot_body = np.zeros(n, dtype=bool)
    robot_body[:robots] = rng.random(robots) < 0.8
    theta = np.zeros(n)
    theta[:robots] = np.where(robot_body[:robots], rng.uniform(-3.0, 3.0, robots), 0.0)
    return Others(pos, vel, D, coop, body, robot_body, theta)


def test_the_kernel_is_built_where_a_compiler_is():
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler: the numpy reference is in use")
    assert safety._kernel is not None, "agent._barrier was not built (pip install -e . compiles it)"


@pytest.mark.skipif(safety._kernel is None, reason="agent._barrier not built")
@pytest.mark.parametrize("sweep", [0.0, 2.0])
def test_the_kernel_gives_the_reference_numbers(sweep):
    """Random robots (cooperating or not, with and without footprints), points (moving or
    not), candidate states (standing, reversing, turning), one elapsed time or one per
    state, with and without the footprint barriers alone: the same numbers."""
    config = CFG.replace(turn_sweep_accel_rad_s2=sweep)
    rng = np.random.default_rng(7)
    compared = 0
    for trial in range(300):
        others = _others(rng, int(rng.integers(0, 6)), int(rng.integers(1, 30)), trial % 3 == 0)
        c = int(rng.integers(1, 6))
        p = rng.uniform(-1.0, 1.0, (c, 2))
        theta = rng.uniform(-3.0, 3.0, c)
        v = np.zeros(c) if trial % 4 == 0 else rng.uniform(-0.3, 1.2, c)
        omega = None if trial % 5 == 0 else rng.uniform(-1.0, 1.0, c) * (trial % 2)
        elapsed = CFG.dt if trial % 2 else np.array([0.0] + [CFG.dt] * (c - 1))
        for with_body in (False, True):
            got = backup_barrier(p, theta, v, others, elapsed, config, omega, with_body)
            want = backup_barrier_reference(p, theta, v, others, elapsed, config, omega, with_body)
            for g, w in zip(*((got, want) if with_body else ((got,), (want,)))):
                assert g.shape == w.shape
                np.testing.assert_allclose(g, w, rtol=0.0, atol=1e-12)
                compared += g.size
    assert compared > 10_000


@pytest.mark.skipif(safety._kernel is None, reason="agent._barrier not built")
def test_a_non_finite_state_reads_as_the_reference_does():
    rng = np.random.default_rng(3)
    others = _others(rng, 3, 10, False)
    p = np.array([[0.0, 0.0], [np.nan, 0.0]])
    theta, v = np.array([0.0, 0.3]), np.array([0.5, np.nan])
    got = backup_barrier(p, theta, v, others, 0.0, CFG)
    want = backup_barrier_reference(p, theta, v, others, 0.0, CFG)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], rtol=0.0, atol=1e-12)


@pytest.mark.skipif(safety._kernel is None, reason="agent._barrier not built")
def test_the_kernel_refuses_arrays_of_the_wrong_size():
    rng = np.random.default_rng(5)
    others = _others(rng, 2, 4, False)
    tau = np.linspace(0.0, CFG.cbf_lookahead_s, CFG.cbf_samples)
    args = [1, len(others.D), len(tau), safety._kernel_params(CFG), np.zeros((1, 2)), np.zeros(1), np.zeros(1),
            None, np.zeros(1), *others.kernel_arrays(), tau, np.empty((1, len(others.D))), None]
    assert safety._kernel.backup_barrier(*args) >= 1
    short = list(args)
    short[-2] = np.empty((1, len(others.D) - 1))  # h_out one short
    with pytest.raises(ValueError, match="h_out"):
        safety._kernel.backup_barrier(*short)
    ints = list(args)
    ints[4] = np.zeros((1, 2), dtype=np.int64)  # p as integers
    with pytest.raises(ValueError, match="p needs"):
        safety._kernel.backup_barrier(*ints)


def _numpy_trig_is_libm() -> bool:
    import math
    x = np.linspace(-40.0, 40.0, 20001)
    return np.array_equal(np.cos(x), [math.cos(v) for v in x]) and np.array_equal(np.sin(x), [math.sin(v) for v in x])


@pytest.mark.skipif(safety._kernel is None, reason="agent._barrier not built")
@pytest.mark.parametrize("scene, filter_name, solver, duration_s", [
    ("bench", "sapie", "rti-daqp", 10.0),
    ("doorway", "analytic", "sqp-daqp", 12.0),
    ("random-goals", "sapie", "rti-daqp", 8.0),
])
def test_closed_loop_runs_are_the_same_with_and_without_the_kernel(monkeypatch, scene, filter_name, solver,
                                                                   duration_s):
    """Whole planning-model runs, bit for bit: the kernel changes the speed, not the robots."""
    if not _numpy_trig_is_libm():
        pytest.skip("numpy's sin/cos differ from libm's on this CPU: the two agree to rounding only")
    from agent.bench import bench_scenario
    from agent.config import config_for_scenario
    from agent.planning_sim import simulate
    from scenarios.families import build_family

    scenario = bench_scenario() if scene == "bench" else build_family(
        scene, {"robots": 12} if scene == "random-goals" else None, 0)
    config = config_for_scenario(scenario, {"safety_filter": filter_name, "solver": solver})
    compiled = simulate(scenario, config, duration_s)
    monkeypatch.setattr(safety, "_kernel", None)
    reference = simulate(scenario, config, duration_s)
    np.testing.assert_array_equal(compiled.states, reference.states)
    h = [[tick[r].status.h for r in compiled.robot_ids] for tick in compiled.outputs]
    assert h == [[tick[r].status.h for r in reference.robot_ids] for tick in reference.outputs]


def test_past_the_kernel_s_buffers_the_reference_answers():
    """More time samples than the kernel holds: the numpy reference runs, no error."""
    config = CFG.replace(cbf_samples=safety.KERNEL_MAX_SAMPLES + 1)
    others = _others(np.random.default_rng(11), 2, 5, False)
    args = (np.zeros((1, 2)), np.zeros(1), np.full(1, 0.5), others, 0.0, config)
    np.testing.assert_array_equal(backup_barrier(*args), backup_barrier_reference(*args))

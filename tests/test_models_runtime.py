"""models.runtime.SapieFilter with the shipped model: loading, robustness, head-on case."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest

from agent.config import ControllerConfig
from agent.safety import Observation, clearances, input_bounds, make_filter
from models.metadata import ModelMetadataError
from agent.dynamics import step as planning_step
from models.cbf_qp import SCALAR, solve_cbf_qp
from models.runtime import DEFAULT_MODEL_PATH, SapieFilter, step_and_jacobian

CTRL = ControllerConfig()


@pytest.fixture(scope="module")
def filt() -> SapieFilter:
    return SapieFilter(CTRL)


def _obs(state, nb=None, nv=None, pts=None, pv=None) -> Observation:
    z4, z2 = np.zeros((0, 4)), np.zeros((0, 2))
    return Observation(
        state=np.asarray(state, float),
        neighbour_states=z4 if nb is None else np.asarray(nb, float),
        neighbour_velocities=z2 if nv is None else np.asarray(nv, float),
        obstacle_points=z2 if pts is None else np.asarray(pts, float),
        obstacle_velocities=z2 if pv is None else np.asarray(pv, float))


def test_make_filter_returns_sapie():
    f = make_filter("sapie", CTRL)
    assert isinstance(f, SapieFilter) and f.name == "sapie"


def test_missing_or_mismatched_model_is_a_clear_error(tmp_path):
    with pytest.raises(ModelMetadataError, match="swarm train"):
        SapieFilter(CTRL, tmp_path / "nope.onnx")
    with pytest.raises(ModelMetadataError, match="safety_distance_m"):
        SapieFilter(CTRL.replace(safety_distance_m=0.8))
    with pytest.raises(ModelMetadataError, match="neighbour_margin_m"):
        SapieFilter(CTRL.replace(neighbour_margin_m=CTRL.neighbour_margin_m + 0.1))
    copy = tmp_path / "sapie_cbf.onnx"
    shutil.copy(DEFAULT_MODEL_PATH, copy)
    shutil.copy(DEFAULT_MODEL_PATH.with_suffix(".json"), copy.with_suffix(".json"))
    copy.write_bytes(copy.read_bytes()[:-8])
    with pytest.raises(ModelMetadataError, match="sha256"):
        SapieFilter(CTRL, copy)


def test_free_space_passes_nominal_through(filt):
    res = filt.filter(_obs([3.0, 4.0, 0.2, 0.5]), np.array([0.3, -0.4]))
    assert res.h > 0 and not res.active and not res.braking
    np.testing.assert_allclose(res.u, [0.3, -0.4])


def test_never_nan_and_within_bounds(filt):
    rng = np.random.default_rng(0)
    bad = [np.nan, np.inf]
    for i in range(200):
        state = np.array([rng.normal(), rng.normal(), rng.uniform(-4, 4), rng.uniform(0, 0.8)])
        nb = state[:2] + rng.uniform(-2, 2, (rng.integers(0, 20), 2))
        nb = np.hstack([nb, rng.uniform(-3, 3, (len(nb), 1)), rng.uniform(0, 0.8, (len(nb), 1))])
        pts = state[:2] + rng.uniform(-3, 3, (rng.integers(0, 80), 2))
        u_nom = rng.uniform(-3, 3, 2)
        if i % 10 == 0:
            u_nom[0] = bad[i % 20 // 10]
        if i % 15 == 0 and len(pts):
            pts[0, 0] = np.nan
        obs = _obs(state, nb, rng.normal(0, 0.5, (len(nb), 2)), pts, np.zeros_like(pts))
        res = filt.filter(obs, u_nom)
        lo, hi = input_bounds(state, CTRL)
        assert np.all(np.isfinite(res.u)) and math.isfinite(res.h)
        assert np.all(res.u >= lo - 1e-9) and np.all(res.u <= hi + 1e-9)
    res = filt.filter(_obs([np.nan, 0, 0, 0]), np.zeros(2))
    assert res.braking and np.all(np.isfinite(res.u))


def test_h_continuous_as_neighbour_enters_range(filt):
    r = CTRL.sensing_radius_m
    hs = [filt.filter(_obs([0, 0, 0, 0.5], [[d, 0.0, math.pi, 0.5]], [[-0.5, 0.0]]),
                      np.zeros(2)).h for d in np.linspace(r - 0.05, r + 0.05, 101)]
    empty = filt.filter(_obs([0, 0, 0, 0.5]), np.zeros(2)).h
    assert np.max(np.abs(np.diff(hs))) < 2e-3
    assert abs(hs[-1] - empty) < 1e-6


def _step(x, u, dt):
    """Planning model (midpoint rule, as agent.dynamics.step) with speed kept in bounds."""
    th_mid = x[2] + 0.5 * dt * u[1]
    v_next = x[3] + dt * u[0]
    vm = 0.5 * (x[3] + v_next)
    return np.array([x[0] + dt * vm * math.cos(th_mid), x[1] + dt * vm * math.sin(th_mid),
                     x[2] + dt * u[1], v_next])


def _nominal(x, goal, cruise):
    """Goal-seeking P-control that ignores the other robot (the filter must handle it)."""
    heading = math.atan2(goal[1] - x[1], goal[0] - x[0])
    err = (heading - x[2] + math.pi) % (2 * math.pi) - math.pi
    return np.array([2.0 * (cruise - x[3]), 2.0 * err])


@pytest.mark.parametrize("lateral", [0.0, 0.15])
def test_head_on_keeps_h_nonnegative_and_distance(filt, lateral):
    dt = CTRL.dt
    xs = [np.array([-2.5, 0.0, 0.0, CTRL.v_max]),
          np.array([2.5, lateral, math.pi, CTRL.v_max])]
    goals = [np.array([2.5, lateral]), np.array([-2.5, 0.0])]
    min_d, min_h = np.inf, np.inf
    for _ in range(100):
        us = []
        for i in (0, 1):
            j = 1 - i
            vj = xs[j][3] * np.array([math.cos(xs[j][2]), math.sin(xs[j][2])])
            res = filt.filter(_obs(xs[i], [xs[j]], [vj]), _nominal(xs[i], goals[i], CTRL.v_max))
            min_h = min(min_h, res.h)
            us.append(res.u)
        xs = [_step(x, u, dt) for x, u in zip(xs, us)]
        min_d = min(min_d, float(np.linalg.norm(xs[0][:2] - xs[1][:2])))
    assert min_h >= 0.0
    assert min_d >= CTRL.safety_distance_m


def test_step_and_jacobian_match_the_planning_model():
    x, u, dt = np.array([1.0, -2.0, 0.7, 0.4]), np.array([0.3, -0.8]), CTRL.dt
    step, jac = step_and_jacobian(x, u, dt)
    want = planning_step(x, u, dt)
    np.testing.assert_allclose(step[:2] + x[:2], want[:2], atol=1e-12)
    np.testing.assert_allclose(step[2:], want[2:], atol=1e-12)
    for j in range(2):
        du = np.zeros(2)
        du[j] = 1e-6
        fd = (planning_step(x, u + du, dt) - planning_step(x, u - du, dt)) / 2e-6
        np.testing.assert_allclose(jac[:, j], fd, atol=1e-8)


@pytest.mark.parametrize("speed", [0.0, CTRL.v_max])
def test_does_not_creep_into_a_wall(filt, speed):
    """A robot pushed straight at a wall by its nominal stops short of the clearance and
    stays there, however long it is pushed (the sampled-data condition; the continuous
    one lets it creep in one hold step at a time)."""
    wall = np.array([[2.0, y] for y in np.linspace(-1.5, 1.5, 31)])
    x = np.array([0.0, 0.0, 0.0, speed])
    min_gap = np.inf
    for _ in range(300):
        res = filt.filter(_obs(x, pts=wall, pv=np.zeros_like(wall)), np.array([CTRL.a_max, 0.0]))
        x = _step(x, res.u, CTRL.dt)
        x[3] = min(max(x[3], CTRL.v_min), CTRL.v_max)
        min_gap = min(min_gap, 2.0 - x[0])
    assert min_gap >= CTRL.obstacle_clearance_m


@pytest.mark.parametrize("heading, leaves", [(2.5, True), (2.0, True), (0.0, False)])
def test_inside_the_margin_a_robot_walks_out_but_never_in(filt, heading, leaves):
    """Stopped inside the barrier's margin of a wall (h < 0) but outside the clearance: a
    nominal that walks away is followed, so the robot leaves (braking there froze jams for
    good); one that walks in is refused."""
    _, d_ob = clearances(CTRL)
    wall = np.array([[2.0, y] for y in np.linspace(-1.5, 1.5, 31)])
    x = np.array([2.0 - 0.5 * (CTRL.obstacle_clearance_m + d_ob), 0.0, heading, 0.0])
    first = filt.filter(_obs(x, pts=wall, pv=np.zeros_like(wall)), np.array([CTRL.a_max, 0.0]))
    assert first.h < 0
    gaps = []
    for _ in range(30):
        res = filt.filter(_obs(x, pts=wall, pv=np.zeros_like(wall)), np.array([CTRL.a_max, 0.0]))
        x = _step(x, res.u, CTRL.dt)
        x[3] = min(max(x[3], CTRL.v_min), CTRL.v_max)
        gaps.append(2.0 - x[0])
    assert min(gaps) >= CTRL.obstacle_clearance_m
    assert (gaps[-1] > d_ob + 0.5) == leaves


def _random_obs(rng):
    state = np.array([*rng.normal(0, 2, 2), rng.uniform(-4, 4), rng.uniform(0, 0.8)])
    nb = state[:2] + rng.uniform(-2.5, 2.5, (rng.integers(0, 6), 2))
    nb = np.hstack([nb, rng.uniform(-3, 3, (len(nb), 1)), rng.uniform(0, 0.8, (len(nb), 1))])
    pts = state[:2] + rng.uniform(-3, 3, (rng.integers(0, 50), 2))
    return _obs(state, nb, rng.normal(0, 0.5, (len(nb), 2)), pts, rng.normal(0, 0.1, pts.shape))


def _reference_filter(filt, obs, u_nom):
    """SapieFilter.filter's maths in its former all-numpy form (finite inputs)."""
    cfg = filt.config
    state = np.asarray(obs.state, dtype=float)
    lo, hi = input_bounds(state, cfg, obs.yaw_rate_command)
    u_box = np.minimum(np.maximum(u_nom, lo), hi)
    step, jac = step_and_jacobian(state, u_box, cfg.dt)
    h, h_ahead, grad = filt.model.evaluate(obs, step, cfg.dt)
    G = grad @ jac
    c = filt._decay * h - h_ahead + float(G @ u_box) + 2.0 * cfg.filter_tolerance_m
    if h < 0.0:
        return None  # the analytic barrier's recovery, not this maths
    u, _, _ = solve_cbf_qp(SCALAR, u_box, G, c, lo, hi, cfg.filter_weight_omega)
    u = np.minimum(np.maximum(u, lo), hi)
    return (u.tolist(), h, bool(float(np.abs(u - u_box).sum()) > 1e-9), float(np.linalg.norm(u - u_nom)))


def test_filter_matches_the_numpy_reference_bit_for_bit(filt):
    rng = np.random.default_rng(7)
    compared = 0
    for _ in range(200):
        obs, u_nom = _random_obs(rng), rng.uniform(-2, 2, 2)
        res = filt.filter(obs, u_nom)
        expected = _reference_filter(filt, obs, u_nom)
        if expected is not None:
            assert (res.u.tolist(), res.h, res.active, res.correction) == expected
            compared += 1
    assert compared >= 100


def test_filters_sharing_a_session_do_not_disturb_each_other():
    a, b = SapieFilter(CTRL), SapieFilter(CTRL)
    assert a.model.session is b.model.session  # one session per model file per process
    rng = np.random.default_rng(8)
    cases = [(_random_obs(rng), rng.uniform(-2, 2, 2)) for _ in range(40)]
    c = SapieFilter(CTRL)
    alone = [c.filter(o, u) for o, u in cases]
    # a and b interleaved, each with its own bound buffers
    mixed = [(a if i % 2 else b).filter(o, u) for i, (o, u) in enumerate(cases)]
    compared = 0
    for x, y in zip(alone, mixed):
        if x.h < 0.0:
            continue  # the analytic recovery keeps a tie-break memory of its own per filter
        assert (x.u.tolist(), x.h, x.active, x.braking) == (y.u.tolist(), y.h, y.active, y.braking)
        compared += 1
    assert compared >= 10


def test_filter_bench_splits_safe_and_unsafe_calls(tmp_path):
    from models.bench import BenchConfig, main as bench_main

    out = tmp_path / "filter.json"
    report = bench_main(BenchConfig(ticks=120, warmup=5, json_out=out))
    assert 0.0 < report["unsafe_fraction"] < 1.0  # drawn like the training scenes: both kinds
    for key in ("filter_ms", "filter_safe_ms", "filter_unsafe_ms", "inference_ms"):
        stats = report[key]
        assert 0 < stats["p50"] <= stats["p99"] <= stats["max"]
    assert out.exists()

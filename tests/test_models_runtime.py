"""agent.sapie.runtime.SapieFilter with the shipped model: loading, robustness, head-on case."""

from __future__ import annotations

import dataclasses
import functools
import math
import shutil

import numpy as np
import onnxruntime as ort
import pytest

from agent.config import ControllerConfig
from agent.filters import make_filter
from agent.safety import Observation, clearances, footprint_distance, input_bounds
from agent.sapie.metadata import ModelMetadataError
from agent.dynamics import step as planning_step, step_jacobian
from agent.sapie.qp import solve_cbf_qp
from agent.sapie.features import PackedInputs, pack_observation
from agent.sapie.metadata import SHIPPED_MODEL_PATH
from agent.sapie.runtime import DA, DW, SapieFilter, slots_for, states_ahead

# The learned filter and its centre-distance recovery alone; the footprint guard is
# tested on its own below.
CTRL = ControllerConfig(footprint_barrier=False, sapie_guard=False)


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
    runtime = SHIPPED_MODEL_PATH.with_name("sapie_cbf_runtime.onnx")
    for broken in ("sapie_cbf.onnx", "sapie_cbf_runtime.onnx"):
        folder = tmp_path / broken
        folder.mkdir()
        for f in (SHIPPED_MODEL_PATH, SHIPPED_MODEL_PATH.with_suffix(".json"), runtime):
            shutil.copy(f, folder / f.name)
        SapieFilter(CTRL, folder / "sapie_cbf.onnx")  # the intact copy loads
        (folder / broken).write_bytes((folder / broken).read_bytes()[:-8])
        with pytest.raises(ModelMetadataError, match="sha256"):
            SapieFilter(CTRL, folder / "sapie_cbf.onnx")
        (folder / broken).unlink()
        with pytest.raises(ModelMetadataError, match="not found"):
            SapieFilter(CTRL, folder / "sapie_cbf.onnx")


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


def test_rows_ahead_are_the_planning_model_steps():
    x, u, dt = [1.0, -2.0, 0.7, 0.4], (0.3, -0.8), CTRL.dt
    rows = states_ahead(x, u, dt)
    assert rows[0] == (0.0, 0.0, 0.7, 0.4)
    for row, du in zip(rows[1:], ((0.0, 0.0), (DA, 0.0), (0.0, DW))):
        want = planning_step(np.array(x), np.add(u, du), dt)
        np.testing.assert_allclose(np.add(row[:2], x[:2]), want[:2], atol=1e-12)
        np.testing.assert_allclose(row[2:], want[2:], atol=1e-12)


def test_step_jacobian_matches_the_planning_model():
    x, u, dt = np.array([1.0, -2.0, 0.7, 0.4]), np.array([0.3, -0.8]), CTRL.dt
    jac = step_jacobian(x, u, dt)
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
    nominal that walks away is followed, so the robot leaves (braking there would freeze a
    jam for good); one that walks in is refused."""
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


def _reference_rows(filt, obs, u):
    """(h (2,), dh/du (2,)) of the reference export (exact gradient): the observation now
    and one planning-model step ahead under u, packed independently of the run time (all
    slots, the nearest elements in range or not: one just outside may enter in a step)."""
    cfg = filt.config
    spec = dataclasses.replace(filt.model.spec, sensing_radius_m=1e9)
    inp = PackedInputs.allocate(spec, batch=2)
    pack_observation(spec, inp, obs.state, obs.neighbour_states, obs.neighbour_velocities,
                     obs.obstacle_points, obs.obstacle_velocities)
    s = obs.state.tolist()
    inp.state[:] = states_ahead(s, u, cfg.dt)[:2]
    inp.nb_state[1, :, :2] += inp.nb_vel[0] * cfg.dt
    inp.ob_pos[1] += inp.ob_vel[0] * cfg.dt
    h, grad, _ = _reference_session().run(None, inp.feeds())
    return h, grad[1] @ step_jacobian(s, u, cfg.dt)


@functools.lru_cache(maxsize=1)
def _reference_session():
    return ort.InferenceSession(str(SHIPPED_MODEL_PATH), providers=["CPUExecutionProvider"])


def test_run_time_graph_and_differences_match_the_reference_export(filt):
    """h now and ahead from the run-time graph (in its smaller slots) equal the reference
    export's; the forward differences follow its exact gradient dh/dx . dx/du."""
    rng = np.random.default_rng(7)
    rel = []
    for _ in range(300):
        obs = _random_obs(rng)
        u = (rng.uniform(-1.0, 0.5), rng.uniform(-0.25, 0.25))
        h, h_ahead, g_a, g_w = filt.model.evaluate(obs, obs.state.tolist(), u, CTRL.dt)
        want_h, want_g = _reference_rows(filt, obs, u)
        np.testing.assert_allclose((h, h_ahead), want_h, atol=1e-5)
        got_g, big = np.array((g_a, g_w)), np.abs(want_g) > 1e-3
        rel.extend(np.abs(got_g[big] - want_g[big]) / np.abs(want_g[big]))
    assert len(rel) > 300
    assert np.median(rel) < 0.02 and np.percentile(rel, 90) < 0.15


def test_filter_solves_the_qp_of_the_model_rows(filt):
    rng = np.random.default_rng(9)
    compared = 0
    cfg = filt.config
    for _ in range(200):
        obs, u_nom = _random_obs(rng), rng.uniform(-2, 2, 2)
        res = filt.filter(obs, u_nom)
        lo, hi = input_bounds(obs.state, cfg, obs.yaw_rate_command)
        u_box = np.minimum(np.maximum(u_nom, lo), hi)
        h, h_ahead, g_a, g_w = filt.model.evaluate(obs, obs.state.tolist(), u_box, cfg.dt)
        assert res.h == h
        if h < 0.0:
            continue  # the analytic barrier's recovery, not this maths
        G = np.array([g_a, g_w])
        c = filt._decay * h - h_ahead + float(G @ u_box) + 2.0 * cfg.filter_tolerance_m
        u, _, _ = solve_cbf_qp(np, u_box, G, c, lo, hi, cfg.filter_weight_omega)
        np.testing.assert_allclose(res.u, np.minimum(np.maximum(u, lo), hi), atol=1e-9)
        assert res.active == bool(np.abs(res.u - u_box).sum() > 1e-9)
        compared += 1
    assert compared >= 100


def test_slots_follow_the_element_count(filt):
    assert [slots_for(n, 16) for n in (0, 1, 4, 5, 9, 16, 40)] == [1, 4, 4, 8, 12, 16, 16]
    obs = _obs([0, 0, 0, 0.5], [[1.0, 0.5, 0.0, 0.3]] * 3, [[0.2, 0.0]] * 3,
               [[1.5, y] for y in np.linspace(-1, 1, 5)], np.zeros((5, 2)))
    filt.model.evaluate(obs, obs.state.tolist(), (0.0, 0.0), CTRL.dt)
    assert filt.model.last_counts == (3, 5)
    assert filt.model.batch.inputs.nb_mask.shape == (4, 4)
    assert filt.model.batch.inputs.ob_pos.shape == (4, 8, 2)
    cap = filt.model.spec.max_obstacle_points
    wall = np.array([[1.5, y] for y in np.linspace(-2, 2, cap + 20)])
    filt.model.evaluate(_obs([0, 0, 0, 0.5], pts=wall, pv=np.zeros_like(wall)), [0, 0, 0, 0.5],
                        (0.0, 0.0), CTRL.dt)
    assert filt.model.last_counts == (0, cap)
    kept = filt.model.batch.inputs.ob_pos[0]
    nearest = wall[np.argsort(np.abs(wall[:, 1]))[:cap]]
    assert sorted(map(tuple, kept.astype(float).round(5))) == sorted(map(tuple, nearest.round(5)))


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
    assert 0 < report["kernels"]["runtime"] < report["kernels"]["reference"]
    assert report["difference_relative_error"]["p50"] < 0.02
    for key in ("filter_ms", "filter_safe_ms", "filter_unsafe_ms", "inference_ms"):
        stats = report[key]
        assert 0 < stats["p50"] <= stats["p99"] <= stats["max"]
    assert out.exists()


# --- the footprint guard (sapie_guard) ---------------------------------------------------

GUARDED = ControllerConfig()


@pytest.fixture(scope="module")
def guarded() -> SapieFilter:
    return SapieFilter(GUARDED)


def _rear_wall(x_wall: float) -> np.ndarray:
    return np.array([[x_wall, y] for y in np.linspace(-1.5, 1.5, 61)])


def _footprint_gap(x, wall, cfg) -> float:
    rel = wall - x[:2]
    return float(np.min(footprint_distance(rel[None, :, 0], rel[None, :, 1], np.array([x[2]]), cfg)))


@pytest.mark.parametrize("guard", [True, False])
def test_the_guard_stops_the_rear_swinging_into_a_wall_when_turning_in_place(guard):
    """A wall 0.47 m behind the trunk centre: the learned barrier (centre distance, 0.40 m)
    lets the robot spin, which swings its rear knees 3 cm nearer the wall. The footprint
    guard, inside its own margin there, forbids getting nearer."""
    cfg = dataclasses.replace(GUARDED, sapie_guard=guard)
    filt = SapieFilter(cfg)
    wall = _rear_wall(-0.47)
    x = np.array([0.0, 0.0, 0.0, 0.0])
    start = _footprint_gap(x, wall, cfg)
    gaps = []
    for _ in range(20):
        res = filt.filter(_obs(x, pts=wall, pv=np.zeros_like(wall)), np.array([0.0, cfg.omega_max]))
        x = _step(x, res.u, cfg.dt)
        x[3] = min(max(x[3], cfg.v_min), cfg.v_max)
        gaps.append(_footprint_gap(x, wall, cfg))
    if guard:
        assert min(gaps) >= start - 1e-3
    else:
        assert min(gaps) < start - 0.02  # what the guard is for


def test_the_guard_changes_the_learned_input_only_where_the_footprint_barrier_fails(guarded):
    from agent.safety import barrier_next, barrier_now

    plain = SapieFilter(dataclasses.replace(GUARDED, sapie_guard=False))
    rng = np.random.default_rng(5)
    changed = 0
    tol = GUARDED.filter_tolerance_m
    for _ in range(300):
        obs, u_nom = _random_obs(rng), rng.uniform(-2, 2, 2)
        on, off = guarded.filter(obs, u_nom), plain.filter(obs, u_nom)
        assert on.h == off.h
        if np.allclose(on.u, off.u, atol=1e-12):
            continue
        changed += 1
        h, others = barrier_now(obs, GUARDED, neighbour_centres=False)
        target = np.where(h >= 0.0, (1.0 - GUARDED.cbf_alpha * GUARDED.dt) * h, h)
        assert np.min(barrier_next(obs.state, off.u[None, :], others, GUARDED)[0] - target) < -tol
        assert on.active
    assert changed > 0


XG_BLACK_PAIR = GUARDED.replace(
    footprint_front_m=0.25, footprint_rear_m=0.435, footprint_half_width_m=0.19,
    neighbour_footprint_front_m=0.25, neighbour_footprint_rear_m=0.435, neighbour_footprint_half_width_m=0.19)


@pytest.mark.parametrize("robots", [True, False])
def test_the_guard_keeps_two_xg_black_footprints_apart_nose_to_tail(robots):
    """An XG Black walks up behind one standing on its line. The learned barrier keeps the
    centres 0.70 m apart, but nose to tail the two footprints touch at 0.685 m: the
    footprint-to-footprint guard stops it ``footprint_clearance`` plus the other's
    ``turn_room`` short of the other's rear, and the other can still turn."""
    from agent.safety import footprint_clearance, footprints_distance

    cfg = XG_BLACK_PAIR.replace(neighbour_footprint_barrier=robots)
    filt = SapieFilter(cfg)
    ahead = np.array([[0.0, 0.0, 0.0, 0.0]])
    x = np.array([-1.5, 0.0, 0.0, 0.0])
    gaps = []
    for _ in range(100):
        u_nom = np.array([1.0, -2.0 * x[1] - x[2]])  # straight on along y = 0
        res = filt.filter(_obs(x, ahead, np.zeros((1, 2))), u_nom)
        x = _step(x, res.u, cfg.dt)
        x[3] = min(max(x[3], cfg.v_min), cfg.v_max)
        dx, dy = x[:2] - ahead[0, :2]
        gaps.append(footprints_distance(np.full((1, 1, 1), dx), np.full((1, 1, 1), dy), x[2:3], ahead[:, 2], cfg)[0, 0, 0])
    if not robots:
        assert min(gaps) < 0.0  # what the guard is for: the learned filter alone lets them touch
        return
    assert min(gaps) >= footprint_clearance(cfg) - 0.005
    # Stopped on the line, so the gap is the centre distance less the two lengths: the
    # follower leaves the room the one ahead needs to turn in place.
    assert abs(x[1]) < 0.02 and abs(x[2]) < 0.05
    nose_to_tail = ahead[0, 0] - x[0] - cfg.footprint_front_m - cfg.neighbour_footprint_rear_m
    room = math.hypot(cfg.neighbour_footprint_rear_m, cfg.neighbour_footprint_half_width_m) - cfg.neighbour_footprint_rear_m
    assert nose_to_tail >= footprint_clearance(cfg) + room - 0.005
    # The one ahead can still turn in place with the follower at its tail (it never
    # reverses, so without the room it would be pinned in front of an obstacle).
    lead, follower = ahead[0].copy(), x.copy()
    lead_filter = SapieFilter(cfg)
    for _ in range(30):
        res = lead_filter.filter(_obs(lead, follower[None, :], np.zeros((1, 2))), np.array([0.0, cfg.omega_max]))
        lead = _step(lead, res.u, cfg.dt)
        lead[3] = min(max(lead[3], cfg.v_min), cfg.v_max)
        dx, dy = follower[:2] - lead[:2]
        assert footprints_distance(np.full((1, 1, 1), dx), np.full((1, 1, 1), dy), follower[2:3], lead[2:3],
                                   cfg)[0, 0, 0] > 0.0
    assert lead[2] > math.pi / 2

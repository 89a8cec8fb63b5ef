"""Run-time SAPIE-CBF safety filter: numpy + onnxruntime only (no torch).

``SapieFilter`` is what ``agent.safety.make_filter("sapie", config)`` returns. Per control
tick it makes ONE onnxruntime call, of the run-time graph (models.runtime_graph: h only,
in few kernels), on a four-row batch:

* row 0, the observation now: the learned barrier h_k = h(x_k);
* row 1, one control step ahead: the robot moved by the planning model
  (agent.dynamics.step) under the reference input u_ref, every neighbour and obstacle point
  moved by its published / estimated velocity for dt: h(x_hat);
* rows 2 and 3, the same under u_ref + (DA, 0) and u_ref + (0, DW): the forward
  differences that give G = d h_{k+1} / du, the two directional derivatives the filter
  needs, in the same batch.

With h_{k+1}(u) ~ h(x_hat) + G (u - u_ref), the filter solves the sampled-data form of the
paper's condition (h_dot + alpha h >= 0 held over one zero-order-hold step, as the
analytic filter does):

    u_check = argmin (a - a_hat)^2 + w (omega - omega_hat)^2
              s.t. h_{k+1}(u) >= (1 - alpha dt) h_k,  u in the input box

in closed form (agent.sapie.qp; the same function training used). The continuous form
lets a robot creep into the boundary one hold step at a time; this one does not. World
frame, SI units; u = (a m/s^2, omega rad/s).

Only the elements present are sent: the slots are their count rounded up to a multiple of
four (padding does not change h), so a sparse scene costs a sparse scene's compute.

Where the model says the robot is already unsafe (h_k < 0) the learned slope is no guide:
every training label there is "unsafe" whatever the robot does next (the margin is violated
now), so h is flat in the input. There the analytic filter takes over, with the same
clearances: its braking-distance barrier is computed from the geometry, not learned, and
inside its own margin it only forbids getting worse (so a robot stopped just inside the
margin walks out along the nominal instead of freezing, which jammed paper scenario 2 for
good); where no input satisfies it, it brakes.
If no bounded input satisfies the learned condition, the input that makes h_{k+1} largest
is used. Any non-finite state, nominal or model output gives the plain braking input; no
NaN leaves.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import onnxruntime as ort

from agent import dynamics
from agent.config import ControllerConfig
from agent.safety import (AnalyticFilter, FilterResult, Observation, SafetyFilter, braking_input,
                          input_limits)
from agent.sapie.qp import SCALAR, ScalarPair, solve_cbf_qp
from agent.sapie.features import Elements, FeatureSpec, PackedInputs, select_elements
from agent.sapie.metadata import (INPUT_NAMES, RUNTIME_OUTPUT_NAMES, ModelMetadataError, check_model,
                                  model_path as configured_model_path, runtime_path)

log = logging.getLogger(__name__)


# Forward-difference steps of the input (a m/s^2, omega rad/s): ControllerConfig.sapie_fd_step,
# the same for both. Small, because h bends sharply in places (near v = 0 the braking gap's
# max(0, closing); wherever the max pooling switches elements): at 0.5 m/s^2 the difference
# missed the exact slope by 3x at v = 0, and the error's tail shrinks with the step down to
# 0.01, where float32's rounding of h is still far below the differences. ``swarm bench
# filter`` reports the error against the reference graph's exact gradient; a test bounds it.
DA = DW = ControllerConfig.sapie_fd_step
ROWS = 4


@functools.lru_cache(maxsize=8)
def _session(path: Path, sha256: str) -> ort.InferenceSession:
    """Single-threaded, sequential, fully optimised CPU session (latency over throughput).

    One per model file (``sha256``: its checked hash, for a file rewritten in place) per
    process: every filter in a process (the planning sim and the control benchmark run
    several robots) binds its own buffers to it, so one copy of the weights, their
    prepacked forms and the graph's scratch memory stays in cache, not one per robot.
    A session may be run by several callers; each SapieModel has its own IOBindings."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts,
                                providers=["CPUExecutionProvider"])


SLOT_STEP = 4


def slots_for(n: int, cap: int) -> int:
    """Padded slots for n present elements: the next multiple of SLOT_STEP, within
    [1, cap] (a few sizes, each bound once; compute grows with the slots)."""
    return min(cap, max(1, -(-n // SLOT_STEP) * SLOT_STEP))


def _slot_sizes(cap: int) -> list[int]:
    """Every value slots_for(n, cap) takes."""
    return sorted({slots_for(n, cap) for n in range(cap + 1)})


class _Batch:
    """The four-row inputs for one slot count, bound once to the session: a tick then
    runs without converting inputs or allocating outputs."""

    def __init__(self, session: ort.InferenceSession, spec: FeatureSpec, k: int, m: int):
        self.inputs = PackedInputs.allocate(
            dataclasses.replace(spec, max_neighbours=k, max_obstacle_points=m), batch=ROWS)
        self.h = np.zeros(ROWS, np.float32)
        self.binding = session.io_binding()
        for name, buf in self.inputs.feeds().items():
            self.binding.bind_input(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
        self.binding.bind_output("h", "cpu", 0, np.float32, [ROWS], self.h.ctypes.data)

    def fill(self, el: Elements, states: Sequence[Sequence[float]], dt: float) -> bool:
        """Row 0 the elements now, rows 1.. moved by their velocities for dt; the robot
        rows from ``states`` ((dx, dy, theta, v) relative to its position now). True if
        every input is finite in float32."""
        inp, n, m = self.inputs, len(el.neighbours), len(el.points)
        inp.clear()
        inp.state[:] = states
        nb = el.neighbours
        inp.nb_state[:, :n] = nb
        inp.nb_state[1:, :n, :2] = nb[:, :2] + el.neighbour_velocities * dt
        inp.nb_vel[:, :n] = el.neighbour_velocities
        inp.nb_mask[:, :n] = 1.0
        if el.point_velocities.any():
            inp.ob_pos[0, :m] = el.points
            inp.ob_pos[1:, :m] = el.points + el.point_velocities * dt
            inp.ob_vel[:, :m] = el.point_velocities
        else:  # a static scene (the usual one): the same points in every row, velocities 0
            inp.ob_pos[:, :m] = el.points
        inp.ob_mask[:, :m] = 1.0
        return bool(np.isfinite(inp.block).all())


def states_ahead(state: Sequence[float], u: Sequence[float], dt: float, step: float = DA
                 ) -> list[tuple[float, float, float, float]]:
    """The robot rows of the batch, (dx m, dy m, theta rad, v m/s) relative to its
    position now: now, then one planning-model step (agent.dynamics.step) under u,
    u + (step, 0) and u + (0, step). Plain floats (four small steps a tick)."""
    here = (0.0, 0.0, state[2], state[3])
    a, w = u
    return [here] + [dynamics.step(here, (a + da, w + dw), dt, xp=math)
                     for da, dw in ((0.0, 0.0), (step, 0.0), (0.0, step))]


class SapieModel:
    """The exported SAPIE-CBF with its metadata, evaluated now and one step ahead."""

    def __init__(self, config: ControllerConfig, model_path: Path | str | None = None) -> None:
        path = Path(model_path) if model_path is not None else configured_model_path(config)
        self.path = path
        self.fd_step = config.sapie_fd_step
        self.metadata, warnings = check_model(config, path)
        self.runtime_path = runtime_path(path, self.metadata)
        for warning in warnings:
            log.warning("SAPIE-CBF model %s: %s", path.name, warning)
        log.info("SAPIE-CBF model %s (sha256 %s)", path, self.metadata["model_sha256"])
        self.spec = FeatureSpec.from_dict(self.metadata["features"])
        self.session = _session(self.runtime_path, self.metadata["runtime"]["sha256"])
        names = tuple(i.name for i in self.session.get_inputs())
        outs = tuple(o.name for o in self.session.get_outputs())
        if names != INPUT_NAMES or outs != RUNTIME_OUTPUT_NAMES:
            raise ModelMetadataError(
                f"{self.runtime_path}: graph inputs {names} / outputs {outs} do not match the "
                f"expected {INPUT_NAMES} / {RUNTIME_OUTPUT_NAMES}")
        # Every slot size bound and run once now: a first binding or a first run of a
        # shape costs a few tenths of a ms, which would otherwise land on control ticks.
        self._batches = {
            (k, m): _Batch(self.session, self.spec, k, m)
            for k in _slot_sizes(self.spec.max_neighbours)
            for m in _slot_sizes(self.spec.max_obstacle_points)}
        for batch in self._batches.values():
            self.session.run_with_iobinding(batch.binding)
        self.batch = batch  # the last filled (here: the largest)
        self.last_counts = (0, 0)

    def evaluate(self, obs: Observation, state: Sequence[float], u: Sequence[float], dt: float
                 ) -> tuple[float, float, float, float]:
        """(h now, h one step ahead under u, dh_ahead/da, dh_ahead/domega) for a finite
        ``state`` (px m, py m, theta rad, v m/s, world frame) and u = (a m/s^2, omega rad/s);
        elements move with their velocities."""
        step = self.fd_step
        states = states_ahead(state, u, dt, step)
        el = self._direct(obs, state)
        if el is None or not self._fill(el, states, dt):
            # Something non-finite (or malformed): choose with care (select_elements also
            # drops what is out of range now).
            el = select_elements(self.spec, state, obs.neighbour_states,
                                 obs.neighbour_velocities, obs.obstacle_points,
                                 obs.obstacle_velocities)
            self._fill(el, states, dt)
        self.last_counts = (len(el.neighbours), len(el.points))
        self.infer()
        h_now, h_ahead, h_da, h_dw = self.batch.h.tolist()
        return h_now, h_ahead, (h_da - h_ahead) / step, (h_dw - h_ahead) / step

    def _direct(self, obs: Observation, state: Sequence[float]) -> Elements | None:
        """The elements relative to the robot, with few numpy calls (the usual case: the
        controller passes the neighbours in range, perception the points in range): all
        of them, or the nearest if there are more than the slots. One out of range is
        harmless, its features fade to exactly neutral. Non-finite values are left in
        (``_fill`` detects them); None if the arrays do not pair up."""
        nb = np.asarray(obs.neighbour_states, dtype=float).reshape(-1, 4)
        nv = np.asarray(obs.neighbour_velocities, dtype=float).reshape(-1, 2)
        pts = np.asarray(obs.obstacle_points, dtype=float).reshape(-1, 2)
        pv = np.asarray(obs.obstacle_velocities, dtype=float).reshape(-1, 2)
        if len(nv) != len(nb) or len(pv) != len(pts):
            return None
        px, py = state[0], state[1]
        nb, pts = nb - (px, py, 0.0, 0.0), pts - (px, py)
        if len(nb) > self.spec.max_neighbours:
            keep = _nearest(nb[:, :2], self.spec.max_neighbours)
            nb, nv = nb[keep], nv[keep]
        if len(pts) > self.spec.max_obstacle_points:
            keep = _nearest(pts, self.spec.max_obstacle_points)
            pts, pv = pts[keep], pv[keep]
        return Elements(nb, nv, pts, pv)

    def _fill(self, el: Elements, states: Sequence[Sequence[float]], dt: float) -> bool:
        spec = self.spec
        self.batch = self._batches[slots_for(len(el.neighbours), spec.max_neighbours),
                                   slots_for(len(el.points), spec.max_obstacle_points)]
        return self.batch.fill(el, states, dt)

    def infer(self) -> None:
        """One onnxruntime call on the last filled batch as it stands."""
        self.session.run_with_iobinding(self.batch.binding)


def _nearest(rel: np.ndarray, n: int) -> np.ndarray:
    """Indices of the n rows of rel (N, 2) nearest the origin (any order)."""
    return np.argpartition((rel * rel).sum(axis=1), n - 1)[:n]


def _all_finite(values: Sequence[float]) -> bool:
    """np.all(np.isfinite(values)) for a few plain floats, without numpy's per-call cost."""
    return all(map(math.isfinite, values))


class SapieFilter(SafetyFilter):
    """The learned SAPIE-CBF safety filter (paper III.B-C) behind the agent's filter API."""

    name = "sapie"

    def __init__(self, config: ControllerConfig, model_path: Path | str | None = None) -> None:
        self.config = config
        self.model = SapieModel(config, model_path)
        self._decay = 1.0 - config.cbf_alpha * config.dt
        self._recovery = AnalyticFilter(config)
        self._guard = AnalyticFilter(config, neighbour_centres=False)

    def _brake(self, state: np.ndarray, u_nom: np.ndarray, h: float) -> FilterResult:
        st = state if np.all(np.isfinite(state)) else np.zeros(4)
        u = braking_input(st, self.config)
        corr = float(np.linalg.norm(u - u_nom)) if np.all(np.isfinite(u_nom)) else 0.0
        return FilterResult(u=u, h=h, active=True, correction=corr, braking=True)

    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult:
        # Plain floats: numpy's per-call cost dominates at this size.
        cfg = self.config
        s = np.asarray(obs.state, dtype=float).reshape(-1).tolist()
        if len(s) != 4 or not _all_finite(s):
            log.warning("sapie filter: non-finite state, braking")
            return self._brake(np.zeros(4), np.zeros(2), -1.0)
        u_in = np.asarray(u_nom, dtype=float).reshape(-1).tolist()
        if len(u_in) != 2 or not _all_finite(u_in):
            u_in = braking_input(s, cfg).tolist()
        a_lo, w_lo, a_hi, w_hi = input_limits(s, cfg, obs.yaw_rate_command)
        a_in, w_in = u_in
        a_box, w_box = min(max(a_in, a_lo), a_hi), min(max(w_in, w_lo), w_hi)
        h, h_ahead, g_a, g_w = self.model.evaluate(obs, s, (a_box, w_box), cfg.dt)
        if not _all_finite((h, h_ahead, g_a, g_w)):
            log.warning("sapie filter: non-finite model output, braking")
            return self._brake(np.array(s), np.array(u_in), -1.0)
        if h < 0.0:
            return self._recover(obs, np.array(u_in), h)
        # h_{k+1}(u) ~ h_ahead + G (u - u_box) >= decay h (+ the tolerance margin)
        margin = self._decay * h + 2.0 * cfg.filter_tolerance_m
        if h_ahead >= margin:  # met at u_box: the QP's answer is u_box (most ticks)
            return self._guarded(obs, u_in, FilterResult(
                u=np.array((a_box, w_box)), h=h, active=False,
                correction=math.hypot(a_box - a_in, w_box - w_in), braking=False))
        c = margin - h_ahead + (g_a * a_box + g_w * w_box)
        (a, w), _, feasible = solve_cbf_qp(
            SCALAR, ScalarPair((a_box, w_box)), ScalarPair((g_a, g_w)), c,
            ScalarPair((a_lo, w_lo)), ScalarPair((a_hi, w_hi)), cfg.filter_weight_omega)
        a, w = min(max(a, a_lo), a_hi), min(max(w, w_lo), w_hi)
        if not (math.isfinite(a) and math.isfinite(w)):
            return self._brake(np.array(s), np.array(u_in), h)
        if not feasible:
            log.debug("sapie filter: CBF condition infeasible in the input box (h=%.3g)", h)
        return self._guarded(obs, u_in, FilterResult(
            u=np.array((a, w)),
            h=h,
            active=abs(a - a_box) + abs(w - w_box) > 1e-9,
            correction=math.hypot(a - a_in, w - w_in),
            braking=False,
        ))

    def _guarded(self, obs: Observation, u_in: Sequence[float], learned: FilterResult) -> FilterResult:
        """The learned filter's input, checked by the analytic footprint barriers (to the
        obstacle points, and footprint to footprint to other robots; ``sapie_guard``) and
        changed only where they would not hold."""
        cfg = self.config
        if not cfg.sapie_guard:
            return learned
        robots = cfg.neighbour_footprint_barrier and len(obs.neighbour_states) > 0
        if not robots and len(obs.obstacle_points) == 0:
            return learned
        out = self._guard.filter(obs, learned.u)
        if not out.active:
            return learned
        return FilterResult(u=out.u, h=learned.h, active=True,
                            correction=math.hypot(out.u[0] - u_in[0], out.u[1] - u_in[1]),
                            braking=out.braking)

    def _recover(self, obs: Observation, u_in: np.ndarray, h: float) -> FilterResult:
        """Inside the learned unsafe set. There every label is "unsafe" whatever the robot
        does next (the margin is already violated now), so the model's slope says nothing
        about the way out; the analytic filter's geometric barrier, with the same
        clearances, decides (see the module docstring)."""
        out = self._recovery.filter(obs, u_in)
        return FilterResult(u=out.u, h=h, active=out.active, correction=out.correction, braking=out.braking)

    def describe(self) -> dict[str, Any]:
        """Model path, seed and training summary (for logs and eval JSON)."""
        meta = self.model.metadata
        return {"model": str(self.model.path), "seed": meta.get("seed"),
                "training": meta.get("training", {})}

"""Run-time SAPIE-CBF safety filter: numpy + onnxruntime only (no torch).

``SapieFilter`` is what ``agent.safety.make_filter("sapie", config)`` returns. Per control
tick it makes ONE onnxruntime call on a preallocated two-row batch:

* row 0, the observation now: the learned barrier h_k = h(x_k);
* row 1, one control step ahead: the robot moved by the planning model
  (agent.dynamics.step) under the reference input u_ref, every neighbour and obstacle point
  moved by its published / estimated velocity for dt. It gives h(x_hat) and dh/dx there.

With J = d x_{k+1} / d u of the planning model, h_{k+1}(u) ~ h(x_hat) + dh/dx J (u - u_ref),
and the filter solves the sampled-data form of the paper's condition
(h_dot + alpha h >= 0 held over one zero-order-hold step, as the analytic filter does):

    u_check = argmin (a - a_hat)^2 + w (omega - omega_hat)^2
              s.t. h_{k+1}(u) >= (1 - alpha dt) h_k,  u in the input box

in closed form (models.cbf_qp; the same function training used). The continuous form
lets a robot creep into the boundary one hold step at a time; this one does not. World
frame, SI units; u = (a m/s^2, omega rad/s).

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

import functools
import logging
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import onnxruntime as ort

from agent.config import ControllerConfig
from agent import dynamics
from agent.safety import (AnalyticFilter, FilterResult, Observation, SafetyFilter, braking_input,
                          input_bounds)
from models.cbf_qp import SCALAR, ScalarPair, solve_cbf_qp
from models.features import FeatureSpec, PackedInputs, pack_observation
from models.metadata import (INPUT_NAMES, OUTPUT_NAMES, ModelMetadataError, check_config,
                             check_model_file, metadata_path, read_metadata)

log = logging.getLogger(__name__)

DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "trained" / "sapie_cbf.onnx"


@functools.lru_cache(maxsize=8)
def _session(path: Path, sha256: str) -> ort.InferenceSession:
    """Single-threaded, sequential, fully optimised CPU session (latency over throughput).

    One per model file (``sha256``: its checked hash, for a file rewritten in place) per
    process: every filter in a process (the planning sim and the control benchmark run
    several robots) binds its own buffers to it, so one copy of the weights, their
    prepacked forms and the graph's scratch memory stays in cache, not one per robot.
    A session may be run by several callers; each SapieModel has its own IOBinding."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts,
                                providers=["CPUExecutionProvider"])


class SapieModel:
    """The exported SAPIE-CBF with its metadata, evaluated now and one step ahead."""

    def __init__(self, config: ControllerConfig, model_path: Path | str | None = None) -> None:
        path = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
        self.path = path
        self.metadata = read_metadata(metadata_path(path))
        check_model_file(path, self.metadata)
        for warning in check_config(self.metadata, config):
            log.warning("SAPIE-CBF model %s: %s", path.name, warning)
        self.spec = FeatureSpec.from_dict(self.metadata["features"])
        self.session = _session(path, self.metadata["model_sha256"])
        names = tuple(i.name for i in self.session.get_inputs())
        outs = tuple(o.name for o in self.session.get_outputs())
        if names != INPUT_NAMES or outs != OUTPUT_NAMES:
            raise ModelMetadataError(
                f"{path}: graph inputs {names} / outputs {outs} do not match the expected "
                f"{INPUT_NAMES} / {OUTPUT_NAMES}")
        self.inputs = PackedInputs.allocate(self.spec, batch=2)
        self._feeds = self.inputs.feeds()
        self._h = np.zeros(2, np.float32)
        self._grad = np.zeros((2, 4), np.float32)
        self._hdot = np.zeros(2, np.float32)
        self._binding = self._bind()
        self.last_counts = (0, 0)

    def _bind(self) -> ort.IOBinding:
        """Bind the preallocated buffers once: each tick then runs without converting
        inputs or allocating outputs (the call is dominated by fixed per-call costs)."""
        binding = self.session.io_binding()
        for name, buf in self._feeds.items():
            binding.bind_input(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
        for name, buf in zip(OUTPUT_NAMES, (self._h, self._grad, self._hdot)):
            binding.bind_output(name, "cpu", 0, np.float32, list(buf.shape), buf.ctypes.data)
        return binding

    def evaluate(self, obs: Observation, step: np.ndarray, dt: float
                 ) -> tuple[float, float, np.ndarray]:
        """(h now, h one step ahead, dh/d(px, py, theta, v) there (4,)) for a finite
        obs.state. ``step``: the robot's state after dt s relative to its position now
        (dx m, dy m, theta rad, v m/s, world frame); elements move with their velocities."""
        inp = self.inputs
        state = np.asarray(obs.state, dtype=float)
        self.last_counts = pack_observation(
            self.spec, inp, state, obs.neighbour_states, obs.neighbour_velocities,
            obs.obstacle_points, obs.obstacle_velocities)
        # pack filled both rows with the observation now; move row 1 one step ahead (float32).
        inp.state[1] = step
        np.multiply(inp.nb_vel[0], dt, out=inp.nb_state[1, :, :2])
        inp.nb_state[1, :, :2] += inp.nb_state[0, :, :2]
        np.multiply(inp.ob_vel[0], dt, out=inp.ob_pos[1])
        inp.ob_pos[1] += inp.ob_pos[0]
        self.infer()
        return float(self._h[0]), float(self._h[1]), self._grad[1].astype(float)

    def infer(self) -> None:
        """One onnxruntime call on the bound buffers as they stand."""
        self.session.run_with_iobinding(self._binding)


def _all_finite(values: Sequence[float]) -> bool:
    """np.all(np.isfinite(values)) for a few plain floats, without numpy's per-call cost."""
    return all(map(math.isfinite, values))


def step_and_jacobian(state: Sequence[float], u: Sequence[float], dt: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The planning-model step (agent.dynamics.step) from ``state`` under ``u``, relative
    to the start position ((dx, dy, theta, v), world frame), and its Jacobian (4, 2)
    with respect to u = (a, omega)."""
    step = dynamics.step(state, u, dt)
    step[:2] -= state[:2]
    th_mid = float(state[2]) + 0.5 * dt * float(u[1])
    c, s = math.cos(th_mid), math.sin(th_mid)
    length = dt * float(state[3]) + 0.5 * dt * dt * float(u[0])
    jac = np.array([[0.5 * dt * dt * c, -0.5 * dt * length * s],
                    [0.5 * dt * dt * s, 0.5 * dt * length * c],
                    [0.0, dt],
                    [dt, 0.0]])
    return step, jac


class SapieFilter(SafetyFilter):
    """The learned SAPIE-CBF safety filter (paper III.B-C) behind the agent's filter API."""

    name = "sapie"

    def __init__(self, config: ControllerConfig, model_path: Path | str | None = None) -> None:
        self.config = config
        self.model = SapieModel(config, model_path)
        self._decay = 1.0 - config.cbf_alpha * config.dt
        self._recovery = AnalyticFilter(config)

    def _brake(self, state: np.ndarray, u_nom: np.ndarray, h: float) -> FilterResult:
        st = state if np.all(np.isfinite(state)) else np.zeros(4)
        u = braking_input(st, self.config)
        corr = float(np.linalg.norm(u - u_nom)) if np.all(np.isfinite(u_nom)) else 0.0
        return FilterResult(u=u, h=h, active=True, correction=corr, braking=True)

    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult:
        # 2-vectors as plain floats where the maths is scalar (numpy's per-call cost
        # dominates at this size); products that numpy does with BLAS (G, c, the
        # correction norm) stay numpy, so every number is the same as before.
        cfg = self.config
        state = np.asarray(obs.state, dtype=float).reshape(-1)
        u_in = np.asarray(u_nom, dtype=float).reshape(-1)
        s = state.tolist()
        if len(s) != 4 or not _all_finite(s):
            log.warning("sapie filter: non-finite state, braking")
            return self._brake(np.zeros(4), np.zeros(2), -1.0)
        if u_in.shape != (2,) or not _all_finite(u_in.tolist()):
            u_in = braking_input(state, cfg)
        lo, hi = input_bounds(s, cfg, obs.yaw_rate_command)
        lo_f, hi_f = ScalarPair(lo.tolist()), ScalarPair(hi.tolist())
        (a_lo, w_lo), (a_hi, w_hi) = lo_f, hi_f
        a_in, w_in = u_in.tolist()
        a_box, w_box = min(max(a_in, a_lo), a_hi), min(max(w_in, w_lo), w_hi)
        u_box = np.array((a_box, w_box))
        step, jac = step_and_jacobian(s, (a_box, w_box), cfg.dt)
        h, h_ahead, grad = self.model.evaluate(obs, step, cfg.dt)
        if not (math.isfinite(h) and math.isfinite(h_ahead) and _all_finite(grad.tolist())):
            log.warning("sapie filter: non-finite model output, braking")
            return self._brake(state, u_in, -1.0)
        if h < 0.0:
            return self._recover(obs, u_in, h)
        G = grad @ jac  # d h_{k+1} / d u at u_box
        c = self._decay * h - h_ahead + float(G @ u_box) + 2.0 * cfg.filter_tolerance_m
        u, _, feasible = solve_cbf_qp(SCALAR, ScalarPair((a_box, w_box)), ScalarPair(G.tolist()), c, lo_f, hi_f,
                                      cfg.filter_weight_omega)
        a, w = u.tolist()
        a, w = min(max(a, a_lo), a_hi), min(max(w, w_lo), w_hi)
        if not (math.isfinite(a) and math.isfinite(w)):
            return self._brake(state, u_in, h)
        if not feasible:
            log.debug("sapie filter: CBF condition infeasible in the input box (h=%.3g)", h)
        u = np.array((a, w))
        return FilterResult(
            u=u,
            h=h,
            active=bool(abs(a - a_box) + abs(w - w_box) > 1e-9),
            correction=float(np.linalg.norm(u - u_in)),
            braking=False,
        )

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

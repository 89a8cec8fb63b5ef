"""Run-time SAPIE-CBF safety filter: numpy + onnxruntime only (no torch).

``SapieFilter`` is what ``agent.safety.make_filter("sapie", config)`` returns. Per control
tick it makes ONE onnxruntime call on preallocated, padded inputs, which gives the learned
barrier h, dh/dx of the robot's own state and the neighbours'/obstacles' share of h_dot
(their motion through their published / estimated velocities), then solves

    u_check = argmin (a - a_hat)^2 + w (omega - omega_hat)^2
              s.t. L_f h + h_dot_others + L_g h u + alpha h >= 0,  u in the input box

in closed form (models.cbf_qp; the same function training used). World frame, SI units;
u = (a m/s^2, omega rad/s); f, g are the unicycle-with-speed planning model, so
L_f h = dh/dpx v cos(theta) + dh/dpy v sin(theta) and L_g h = (dh/dv, dh/dtheta).

Where the model says the robot is already unsafe (h < 0) the filter brakes: the braking
input (strongest allowed deceleration, no turn) is the nominal, minimally corrected so that
h recovers (the same constraint, whose right side alpha*|h| > 0 then asks h to increase),
so a stopped robot inside the unsafe set can still turn/move away instead of freezing.
If no bounded input satisfies the constraint, the input that makes h_dot largest is used.
Any non-finite state, nominal or model output gives the plain braking input; no NaN leaves.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from agent.config import ControllerConfig
from agent.safety import FilterResult, Observation, SafetyFilter, braking_input, input_bounds
from models.cbf_qp import SCALAR, solve_cbf_qp
from models.features import FeatureSpec, PackedInputs, pack_observation
from models.metadata import (INPUT_NAMES, OUTPUT_NAMES, ModelMetadataError, check_config,
                             check_model_file, metadata_path, read_metadata)

log = logging.getLogger(__name__)

DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "trained" / "sapie_cbf.onnx"


def _session(path: Path) -> ort.InferenceSession:
    """Single-threaded, sequential, fully optimised CPU session (latency over throughput)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts,
                                providers=["CPUExecutionProvider"])


class SapieModel:
    """The exported SAPIE-CBF with its metadata: observation -> (h, dh/dx, h_dot_others)."""

    def __init__(self, config: ControllerConfig, model_path: Path | str | None = None) -> None:
        path = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
        self.path = path
        self.metadata = read_metadata(metadata_path(path))
        check_model_file(path, self.metadata)
        for warning in check_config(self.metadata, config):
            log.warning("SAPIE-CBF model %s: %s", path.name, warning)
        self.spec = FeatureSpec.from_dict(self.metadata["features"])
        self.session = _session(path)
        names = tuple(i.name for i in self.session.get_inputs())
        outs = tuple(o.name for o in self.session.get_outputs())
        if names != INPUT_NAMES or outs != OUTPUT_NAMES:
            raise ModelMetadataError(
                f"{path}: graph inputs {names} / outputs {outs} do not match the expected "
                f"{INPUT_NAMES} / {OUTPUT_NAMES}")
        self.inputs = PackedInputs.allocate(self.spec)
        self._feeds = self.inputs.feeds()
        self.last_counts = (0, 0)

    def evaluate(self, obs: Observation) -> tuple[float, np.ndarray, float]:
        """(h, dh/d(px, py, theta, v) (4,), h_dot_others 1/s) for a finite obs.state."""
        state = np.asarray(obs.state, dtype=float)
        self.last_counts = pack_observation(
            self.spec, self.inputs, state, obs.neighbour_states, obs.neighbour_velocities,
            obs.obstacle_points, obs.obstacle_velocities)
        h, grad, hdot = self.session.run(None, self._feeds)
        return float(h[0]), grad[0].astype(float), float(hdot[0])


class SapieFilter(SafetyFilter):
    """The learned SAPIE-CBF safety filter (paper III.B-C) behind the agent's filter API."""

    name = "sapie"

    def __init__(self, config: ControllerConfig, model_path: Path | str | None = None) -> None:
        self.config = config
        self.model = SapieModel(config, model_path)

    def _brake(self, state: np.ndarray, u_nom: np.ndarray, h: float) -> FilterResult:
        st = state if np.all(np.isfinite(state)) else np.zeros(4)
        u = braking_input(st, self.config)
        corr = float(np.linalg.norm(u - u_nom)) if np.all(np.isfinite(u_nom)) else 0.0
        return FilterResult(u=u, h=h, active=True, correction=corr, braking=True)

    def filter(self, obs: Observation, u_nom: np.ndarray) -> FilterResult:
        cfg = self.config
        state = np.asarray(obs.state, dtype=float).reshape(-1)
        u_in = np.asarray(u_nom, dtype=float).reshape(-1)
        if state.shape != (4,) or not np.all(np.isfinite(state)):
            log.warning("sapie filter: non-finite state, braking")
            return self._brake(np.zeros(4), np.zeros(2), -1.0)
        if u_in.shape != (2,) or not np.all(np.isfinite(u_in)):
            u_in = braking_input(state, cfg)
        h, grad, hdot_others = self.model.evaluate(obs)
        if not (math.isfinite(h) and np.all(np.isfinite(grad)) and math.isfinite(hdot_others)):
            log.warning("sapie filter: non-finite model output, braking")
            return self._brake(state, u_in, -1.0)
        lo, hi = input_bounds(state, cfg)
        theta, v = state[2], state[3]
        lf = grad[0] * v * math.cos(theta) + grad[1] * v * math.sin(theta) + hdot_others
        G = np.array([grad[3], grad[2]])  # a drives v, omega drives theta
        c = -(lf + cfg.cbf_alpha * h)
        braking = h < 0.0
        ref = braking_input(state, cfg) if braking else u_in
        u, _, feasible = solve_cbf_qp(SCALAR, ref, G, float(c), lo, hi,
                                      cfg.filter_weight_omega)
        u = np.clip(u, lo, hi)
        if not np.all(np.isfinite(u)):
            return self._brake(state, u_in, h)
        if not feasible:
            log.debug("sapie filter: CBF condition infeasible in the input box (h=%.3g)", h)
        u_box = np.clip(u_in, lo, hi)
        return FilterResult(
            u=u,
            h=h,
            active=bool(braking or float(np.abs(u - u_box).sum()) > 1e-9),
            correction=float(np.linalg.norm(u - u_in)),
            braking=bool(braking),
        )

    def describe(self) -> dict[str, Any]:
        """Model path, seed and training summary (for logs and eval JSON)."""
        meta = self.model.metadata
        return {"model": str(self.model.path), "seed": meta.get("seed"),
                "training": meta.get("training", {})}

"""The MPC-CLF of agent.mpc written the way a do-mpc user writes it, as a timing peer for
``swarm bench control --peer do-mpc``.

Same problem: horizon N, dt, the midpoint-discretised unicycle-with-speed model
(agent.dynamics.step), the input bounds, v_min <= v <= v_max on the predicted states, the
discrete CLF decrease softened by a slack s_k >= 0 with cost rho (s_k + s_k^2), the
effort dt (w_a a^2 + w_omega omega^2), the terminal weight on V(e_N), the avoidance penalty
on the predicted positions at t_{k+1}, and (when ``yaw_accel_max`` > 0) the yaw slew.
In do-mpc terms: a discrete model with states (px, py, theta, v[, omega_last]) and inputs
(a, omega, s) (the slack as an input, so its cost is exactly the MPC's), the nominal
states and avoidance slots as time-varying parameters, the CLF row and the slew as
``set_nl_cons`` (both evaluated at stage k from x_k, u_k and the stage's parameters, which
hold x̂_k and x̂_{k+1}). Solved by IPOPT through do-mpc, warm-started by do-mpc itself (it
starts each solve from the previous solution and multipliers), output suppressed,
otherwise do-mpc's and IPOPT's defaults.

do-mpc is imported only here, when a peer is built (``pip install 'swarm[bench]'``).
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass
from typing import Sequence

import casadi as ca
import numpy as np

from agent import dynamics
from agent.config import ControllerConfig
from agent.mpc import AvoidSet, MpcClf, avoid_slots, clf_value

log = logging.getLogger(__name__)

PEERS = ("do-mpc",)


@dataclass(frozen=True)
class MpcProblem:
    """One MPC solve of a run, as the controller called it, and our answer. World frame:
    x0 (4,) state, xhat (N+1, 4) nominal future, omega_prev rad/s (None: no slew limit on
    the first step), avoid (None: nothing), u (2,) our first input (a m/s^2, omega rad/s),
    fallback: ours was the braking plan."""

    x0: np.ndarray
    xhat: np.ndarray
    omega_prev: float | None
    avoid: AvoidSet | None
    u: np.ndarray
    fallback: bool
    inputs: np.ndarray | None = None  # our whole plan (N, 2)


def _import_do_mpc():
    try:
        with warnings.catch_warnings():
            # do-mpc warns at import that its optional OPC UA part is missing.
            warnings.filterwarnings("ignore", message="The opcua feature is not available")
            import do_mpc  # noqa: F401  (heavy, and only the benchmark needs it)
    except ImportError as exc:
        raise ImportError(
            "the do-mpc peer needs do-mpc: python3 -m pip install 'do-mpc==5.1.2' "
            "(or install swarm with the bench extra: pip install -e '.[bench]')"
        ) from exc
    return do_mpc


class DoMpcPeer:
    """One robot's MPC-CLF in do-mpc + IPOPT, built once, warm-started by do-mpc."""

    def __init__(self, config: ControllerConfig) -> None:
        do_mpc = _import_do_mpc()
        cfg, N, dt = config, config.horizon, config.dt
        self.config = config
        M, K = cfg.mpc_avoid_points, cfg.mpc_avoid_neighbours
        self._slew = cfg.yaw_accel_max * dt if cfg.yaw_accel_max > 0 else None

        model = do_mpc.model.Model("discrete", "SX")
        names = ("px", "py", "theta", "v")
        x = ca.vertcat(*(model.set_variable("_x", n) for n in names))
        a, om = model.set_variable("_u", "a"), model.set_variable("_u", "omega")
        model.set_variable("_u", "s")
        model.set_variable("_tvp", "xhat", shape=(4, 1))
        model.set_variable("_tvp", "xhat_next", shape=(4, 1))
        model.set_variable("_tvp", "opos", shape=(2, M))  # obstacle points at t_{k+1}
        model.set_variable("_tvp", "orad", shape=(M, 1))
        model.set_variable("_tvp", "npos", shape=(2, K))  # neighbours at step k+1
        model.set_variable("_tvp", "nrad", shape=(K, 1))
        x_next = dynamics.step(x, ca.vertcat(a, om), dt, ca)
        for i, n in enumerate(names):
            model.set_rhs(n, x_next[i])
        if self._slew is not None:
            model.set_variable("_x", "omega_last")
            model.set_rhs("omega_last", om)
        model.setup()
        # The objective and constraints in the set-up model's symbols (do-mpc's idiom).
        x = ca.vertcat(*(model.x[n] for n in names))
        a, om, s = (model.u[n] for n in ("a", "omega", "s"))
        xhat, xhat_next = model.tvp["xhat"], model.tvp["xhat_next"]
        opos, orad, npos, nrad = (model.tvp[n] for n in ("opos", "orad", "npos", "nrad"))
        x_next = dynamics.step(x, ca.vertcat(a, om), dt, ca)

        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = N
        mpc.settings.t_step = dt
        mpc.settings.store_full_solution = False
        mpc.settings.supress_ipopt_output()
        avoid = 0
        if cfg.mpc_avoid_weight > 0:
            for j in range(M):
                avoid += ca.fmax(0, orad[j] - ca.sqrt(ca.sumsqr(x_next[:2] - opos[:, j]) + 1e-6)) ** 2
            for j in range(K):
                avoid += ca.fmax(0, nrad[j] - ca.sqrt(ca.sumsqr(x_next[:2] - npos[:, j]) + 1e-6)) ** 2
        lterm = (dt * (cfg.weight_a * a**2 + cfg.weight_omega * om**2) + cfg.slack_penalty * (s + s**2)
                 + cfg.mpc_avoid_weight * avoid)
        mterm = cfg.terminal_weight * clf_value(x, xhat, cfg, ca)  # x̂ of the last stage: x̂_N
        mpc.set_objective(lterm=lterm, mterm=mterm)
        mpc.set_rterm(a=0.0, omega=0.0, s=0.0)  # the MPC-CLF has no input-rate penalty
        mpc.bounds["lower", "_u", "a"], mpc.bounds["upper", "_u", "a"] = cfg.a_min, cfg.a_max
        mpc.bounds["lower", "_u", "omega"], mpc.bounds["upper", "_u", "omega"] = -cfg.omega_max, cfg.omega_max
        mpc.bounds["lower", "_u", "s"] = 0.0
        mpc.bounds["lower", "_x", "v"], mpc.bounds["upper", "_x", "v"] = cfg.v_min, cfg.v_max
        clf_row = clf_value(x_next, xhat_next, cfg, ca) - (1.0 - cfg.beta * dt) * clf_value(x, xhat, cfg, ca) - s
        mpc.set_nl_cons("clf", clf_row, ub=0.0)
        if self._slew is not None:
            om_last = model.x["omega_last"]
            mpc.set_nl_cons("slew_up", om - om_last, ub=self._slew)
            mpc.set_nl_cons("slew_down", om_last - om, ub=self._slew)
        self._tvp = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda t_now: self._tvp)
        with warnings.catch_warnings():
            # do-mpc's own checks call numpy on CasADi values (CasADi 3.8 warns once).
            warnings.filterwarnings("ignore", category=FutureWarning, module="casadi")
            mpc.setup()
        self._mpc = mpc
        self._first = True

    def restart(self) -> None:
        """Forget the warm start (the next solve starts like the first): one peer serves
        every robot of a run in turn, since building it takes seconds."""
        mpc = self._mpc
        mpc.opt_x_num.master = ca.DM.zeros(mpc.opt_x_num.master.shape)
        mpc.u0 = np.zeros(mpc.model.n_u)
        mpc.flags["initial_run"] = False  # do-mpc passes the multipliers only after a first solve
        mpc.reset_history()
        self._first = True

    def _fill_tvp(self, xhat: np.ndarray, avoid: AvoidSet | None) -> None:
        """Stage k's parameters: x̂_k, x̂_{k+1}, obstacle points at t_{k+1}, neighbours at k+1."""
        cfg, N = self.config, self.config.horizon
        opos, ovel, orad, npos, nrad = avoid_slots(avoid, cfg)
        for k in range(N + 1):
            kn = min(k + 1, N)
            tk = (k + 1) * cfg.dt
            self._tvp["_tvp", k, "xhat"] = xhat[k]
            self._tvp["_tvp", k, "xhat_next"] = xhat[kn]
            self._tvp["_tvp", k, "opos"] = (opos + tk * ovel).T
            self._tvp["_tvp", k, "orad"] = orad
            self._tvp["_tvp", k, "npos"] = npos[:, min(k, N - 1)].T
            self._tvp["_tvp", k, "nrad"] = nrad

    def solve(self, x0: np.ndarray, xhat: np.ndarray, omega_prev: float | None = None,
              avoid: AvoidSet | None = None) -> tuple[np.ndarray, float, bool]:
        """(u (2,) first input, wall ms of the step (parameters + make_step), IPOPT success)."""
        t0 = time.perf_counter()
        self._fill_tvp(np.asarray(xhat, dtype=float), avoid)
        state = np.asarray(x0, dtype=float).reshape(-1)
        if self._slew is not None:
            # No previous command: a last yaw rate equal to the best first one is no limit
            # only approximately; the bench always passes it.
            state = np.concatenate([state, [0.0 if omega_prev is None else float(omega_prev)]])
        if self._first:
            self._mpc.x0 = state
            self._mpc.set_initial_guess()
            self._first = False
        u = np.asarray(self._mpc.make_step(state)).reshape(-1)
        ms = (time.perf_counter() - t0) * 1e3
        return u[:2].copy(), ms, bool(self._mpc.solver_stats.get("success", False))

    def plan(self) -> np.ndarray:
        """The last solve's inputs (N, 2): (a, omega) of every stage."""
        opt = self._mpc.opt_x_num
        return np.array([np.asarray(opt["_u", k, 0]).reshape(-1)[:2] for k in range(self.config.horizon)])


# First inputs farther apart than this (either component, m/s^2 or rad/s) are a
# disagreement, whose plans are then costed by our objective.
DISAGREE = 0.05


def replay(problems: Sequence[Sequence[MpcProblem]], config: ControllerConfig, peer: str = "do-mpc",
           judge: MpcClf | None = None) -> dict:
    """Solve every robot's recorded problems in order with ``peer`` (restarted for each
    robot, so its warm start follows that robot's run). Returns the peer's step times (ms, list),
    its failures, the first inputs' differences to ours where neither fell back, and for
    each disagreement (> ``DISAGREE``) the objective and bound violation
    (``judge.plan_cost``) of both plans and of ``judge``'s own solve from scratch (give it
    enough iterations to converge; None: not costed)."""
    if peer not in PEERS:
        raise ValueError(f"unknown peer {peer!r}; valid: {list(PEERS)}")
    times: list[float] = []
    diff_a: list[float] = []
    diff_w: list[float] = []
    disagreements: list[dict] = []
    failures = 0
    solver = DoMpcPeer(config)
    for robot in problems:
        solver.restart()
        for prob in robot:
            u, ms, ok = solver.solve(prob.x0, prob.xhat, prob.omega_prev, prob.avoid)
            times.append(ms)
            failures += not ok
            if not ok or prob.fallback:
                continue
            diff_a.append(abs(float(u[0] - prob.u[0])))
            diff_w.append(abs(float(u[1] - prob.u[1])))
            if judge is not None and prob.inputs is not None and max(diff_a[-1], diff_w[-1]) > DISAGREE:
                ours = judge.plan_cost(prob.x0, prob.xhat, prob.inputs, prob.omega_prev, prob.avoid)
                theirs = judge.plan_cost(prob.x0, prob.xhat, solver.plan(), prob.omega_prev, prob.avoid)
                judge.reset()  # a cold solve to convergence: the reference optimum
                ref = judge.solve(prob.x0, prob.xhat, prob.omega_prev, prob.avoid)
                converged = judge.plan_cost(prob.x0, prob.xhat, ref.inputs, prob.omega_prev, prob.avoid)
                disagreements.append({"ours": ours, "peer": theirs, "converged": converged})
    return {"step_ms": times, "failures": failures, "diff_a": diff_a, "diff_omega": diff_w,
            "disagreements": disagreements}

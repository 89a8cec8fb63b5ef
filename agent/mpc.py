"""MPC-CLF (paper eq. 3) on the unicycle-with-speed planning model, with CasADi.

    min   dt Σ_k (w_a a_k^2 + w_ω ω_k^2) + ρ Σ_k (s_k + s_k^2) + w_T V(e_N)
          + w_o Σ_k Σ_j max(0, R_j - |p_k - o_j(t_k)|)^2          (avoidance, see below)
    s.t.  x_{k+1} = step(x_k, u_k)                    (agent.dynamics, single shooting)
          V(e_{k+1}) <= (1 - β dt) V(e_k) + s_k,  s_k >= 0   (discrete CLF, softened)
          v_min <= v_{k+1} <= v_max,  u_min <= u_k <= u_max
          |ω_k - ω_{k-1}| <= yaw_accel_max dt   (ω_{-1}: last command; the robot's yaw slew)

e_k = x_k - x̂_k with the nominal state's future x̂_k (from neighbours' plans or constant
velocity, computed by the caller). The CLF (``clf_value``) is the paper's V = e^T P e
made a valid CLF for this model: the position error is taken between points L m ahead
of the robot and of the nominal state (so steering acts on a lateral error), the speed
error against v̂ plus a gain times the along-track error (so acceleration acts on a
position error), and the heading error in the smooth wrapped form 2(1 - cos).

Avoidance (``mpc_avoid_weight`` > 0): the paper's MPC knows nothing of obstacles, so a
robot whose nominal state lies behind an obstacle or a neighbour drives straight at it
and the safety filter stops it there (a local minimum only the deadlock rotation breaks).
A soft penalty on the predicted intrusion into a ring of radius R_j around the nearest
obstacle points (moving with their estimated velocity) and the neighbours' predicted
positions (their published plans, see agent.neighbours.predict) makes the plan go round
instead; the filter still guarantees safety. Unused slots are parked far away.

Solvers (``ControllerConfig.solver``):
  "sqp-daqp"  CasADi sqpmethod (exact Hessian, regularised) with the dual active-set QP
              solver DAQP, a few warm-started iterations (default: fastest and steady);
  "sqp-qrqp"  the same with CasADi's qrqp (fast median, long active-set tails);
  "sqp-osqp"  the same with OSQP (ADMM);
  "ipopt"     interior point, warm-started;
  "rti-daqp"  real-time iteration (agent.rti): one Gauss-Newton QP per tick at the shifted
              previous plan, condensed, solved by DAQP warm-started from the previous
              multipliers (a cold start iterates up to ``sqp_max_iter`` times).
Every solver is built and solved once at construction so the first control step has no
cold-start spike. A failed, non-finite or late solve gives the braking plan.

Measured (``agent.bench``: horizon 12, dt 0.1 s, 5-robot formation, 4 neighbours each, 1000
steps, analytic filter; this 2-core machine shared with other jobs, load ~3), MPC solve
ms p50/p95/p99/max: sqp-daqp 0.90/1.10/1.23/2.67; sqp-qrqp 1.42/3.87/6.01/184.93 (long
active-set tails, 1 late fallback); sqp-osqp 3.80/4.18/5.40/9.47; ipopt (warm-started)
4.83/14.58/29.11/148.46 (1 late fallback). ``mpc_jit`` (C-compiled functions) gives
sqp-daqp 0.67/0.84/1.01/3.74 for ~5 s of compiling at start. The full control step
with sqp-daqp + analytic filter: 1.68/2.18/2.51/6.81 ms. rti-daqp (2026-12-18, the same
benchmark with the sapie filter, load 4-10, 3 runs): MPC solve p50 0.62-0.97 ms against
sqp-daqp's 5.2-5.4 ms in the same runs (README, "Benchmarks", for the do-mpc peer).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from agent import dynamics
from agent.config import ControllerConfig
from agent.rti import CondensedNlp, NumpyFunction, RtiDaqp

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MpcResult:
    """One MPC solve. World frame, SI units.

    u: (2,) first input (a m/s^2, omega rad/s). inputs: (N, 2). states: (N+1, 4) predicted.
    clf: V(e_0) now. effort: the control-effort cost J_CLF of the plan.
    slack: largest CLF slack (units of V); slack_active: slack > tolerance.
    fallback: the braking plan replaced the solution (reason in ``status``).
    """

    u: np.ndarray
    inputs: np.ndarray
    states: np.ndarray
    clf: float
    effort: float
    slack: float
    slack_active: bool
    fallback: bool
    status: str
    solve_ms: float


def _clf_errors(x, xhat, config: ControllerConfig, xp=np):
    """(rx, ry, speed_err) of ``clf_value``: the look-ahead points' error (m) and the
    backstepping speed error (m/s)."""
    L = config.clf_lookahead_m
    c, s = xp.cos(x[2]), xp.sin(x[2])
    rx = xhat[0] + L * xp.cos(xhat[2]) - (x[0] + L * c)
    ry = xhat[1] + L * xp.sin(xhat[2]) - (x[1] + L * s)
    along = rx * c + ry * s
    # Saturated so that a distant target does not demand an unreachable speed.
    cap = config.clf_speed_margin
    speed_err = x[3] - xhat[3] - cap * xp.tanh(config.clf_speed_gain * along / cap)
    return rx, ry, speed_err


def clf_residuals(x, xhat, config: ControllerConfig, xp=np) -> list:
    """Residuals r with sum(r_i^2) = ``clf_value`` (2(1 - cos d) = (2 sin(d/2))^2): the
    least-squares form the Gauss-Newton Hessian of the RTI solver (agent.rti) needs."""
    rx, ry, speed_err = _clf_errors(x, xhat, config, xp)
    wp, wh, wv = (float(np.sqrt(w)) for w in (config.clf_weight_pos, config.clf_weight_heading, config.clf_weight_speed))
    return [wp * rx, wp * ry, wh * 2.0 * xp.sin(0.5 * (x[2] - xhat[2])), wv * speed_err]


def clf_value(x, xhat, config: ControllerConfig, xp=np):
    """V(e) for state x and nominal xhat (4,) each; numpy or casadi (``xp``).

    V = P_p |r|^2 + P_θ 2(1 - cos(θ - θ̂)) + P_v (v - v̂ - c tanh(k (r · e_θ) / c))^2
    with r = q̂ - q the error between the look-ahead points. The speed error is taken
    against v̂ plus a saturated gain on the along-track error, not v̂ (backstepping): with a plain (v - v̂)^2 the
    derivative of V does not depend on u whenever the speeds match (relative degree 2
    along the track), and the hard CLF decrease is infeasible exactly there.
    """
    rx, ry, speed_err = _clf_errors(x, xhat, config, xp)
    return (
        config.clf_weight_pos * (rx**2 + ry**2)
        + config.clf_weight_heading * 2.0 * (1.0 - xp.cos(x[2] - xhat[2]))
        + config.clf_weight_speed * speed_err**2
    )


def braking_plan(x0: np.ndarray, config: ControllerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(inputs (N,2), states (N+1,4)): strongest allowed deceleration to v_min, no turning."""
    N, dt = config.horizon, config.dt
    x0 = np.where(np.isfinite(x0), x0, 0.0)
    inputs = np.zeros((N, 2))
    v = float(x0[3])
    for k in range(N):
        a = float(np.clip((config.v_min - v) / dt, config.a_min, config.a_max))
        inputs[k, 0] = a
        v += a * dt
    return inputs, dynamics.rollout(x0, inputs, dt)


_FAR = 1.0e3  # where unused avoidance slots are parked, m


@dataclass(frozen=True)
class AvoidSet:
    """What a plan keeps away from, world frame: obstacle points (M, 2) m with velocities
    (M, 2) m/s and radii (M,) m; neighbours' predicted positions (K, N+1, 2) m at
    t + k*dt with radii (K,) m. Nearest first: extra entries beyond the MPC's slots are
    dropped."""

    points: np.ndarray
    velocities: np.ndarray
    point_radius: np.ndarray
    neighbours: np.ndarray
    neighbour_radius: np.ndarray


def avoid_slots(avoid: "AvoidSet | None", config: ControllerConfig) -> tuple[np.ndarray, ...]:
    """The MPC's fixed avoidance slots filled from ``avoid``, world frame: obstacle points
    (M, 2) m, their velocities (M, 2) m/s, radii (M,) m, neighbours' positions at steps
    1..N (K, N, 2) m, their radii (K,) m; unused slots parked far away with radius 0, and
    non-finite entries parked too."""
    N, M, K = config.horizon, config.mpc_avoid_points, config.mpc_avoid_neighbours
    opos, ovel, orad = np.full((M, 2), _FAR), np.zeros((M, 2)), np.zeros(M)
    npos, nrad = np.full((K, N, 2), _FAR), np.zeros(K)
    if avoid is not None:
        m = min(M, len(avoid.points))
        opos[:m], ovel[:m], orad[:m] = avoid.points[:m], avoid.velocities[:m], avoid.point_radius[:m]
        k = min(K, len(avoid.neighbours))
        npos[:k], nrad[:k] = avoid.neighbours[:k, 1 : N + 1], avoid.neighbour_radius[:k]
    return tuple(np.where(np.isfinite(part), part, _FAR) for part in (opos, ovel, orad, npos, nrad))


class MpcClf:
    """The MPC-CLF of one robot: fixed structure, built once, warm-started every solve."""

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config
        self.N = config.horizon
        self._build()
        self._prev_w: np.ndarray | None = None
        self._prev_duals: tuple | np.ndarray | None = None  # (lam_g, lam_x) for CasADi, DAQP's lam for RTI
        self._warm_up()

    # --- construction ------------------------------------------------------------------------
    def _build(self) -> None:
        cfg, N, dt = self.config, self.N, self.config.dt
        U = ca.SX.sym("U", 2, N)
        S = ca.SX.sym("S", N)
        x0 = ca.SX.sym("x0", 4)
        Xhat = ca.SX.sym("Xhat", 4, N + 1)
        w_prev = ca.SX.sym("w_prev")  # the yaw rate commanded last tick, rad/s
        M, K = cfg.mpc_avoid_points, cfg.mpc_avoid_neighbours
        Opos = ca.SX.sym("Opos", 2, M)  # obstacle points now, world m
        Ovel = ca.SX.sym("Ovel", 2, M)  # their velocities, m/s
        Orad = ca.SX.sym("Orad", M)  # avoidance radius R_j, m
        Npos = ca.SX.sym("Npos", 2, K * N)  # neighbour j at step k+1: column j*N + k, world m
        Nrad = ca.SX.sym("Nrad", K)
        # Single shooting: x_{k+1} = step(x_k, u_k), the predicted states as expressions of U.
        states, x = [], x0
        for k in range(N):
            x = dynamics.step(x, U[:, k], dt, ca)
            states.append(x)
        effort = 0
        for k in range(N):
            u = U[:, k]
            effort += dt * (cfg.weight_a * u[0] ** 2 + cfg.weight_omega * u[1] ** 2)

        def state_terms(xs: list) -> tuple:
            """What depends on the predicted states x_1..x_N (``xs``): the avoidance cost,
            its residuals, the speed and CLF rows, V(e_N), and the terminal residuals."""
            avoid, avoid_res, v_rows, clf_rows = 0, [], [], []
            v_prev = clf_value(x0, Xhat[:, 0], cfg, ca)
            for k, x in enumerate(xs):
                if cfg.mpc_avoid_weight > 0:
                    tk = (k + 1) * dt
                    for j in range(M):
                        d = ca.sqrt((x[0] - Opos[0, j] - tk * Ovel[0, j]) ** 2 + (x[1] - Opos[1, j] - tk * Ovel[1, j]) ** 2 + 1e-6)
                        intrusion = ca.fmax(0, Orad[j] - d)
                        avoid += intrusion**2
                        avoid_res.append(intrusion)
                    for j in range(K):
                        c = j * N + k
                        d = ca.sqrt((x[0] - Npos[0, c]) ** 2 + (x[1] - Npos[1, c]) ** 2 + 1e-6)
                        intrusion = ca.fmax(0, Nrad[j] - d)
                        avoid += intrusion**2
                        avoid_res.append(intrusion)
                v_rows.append(x[3])
                v_next = clf_value(x, Xhat[:, k + 1], cfg, ca)
                clf_rows.append(v_next - (1.0 - cfg.beta * dt) * v_prev - S[k])
                v_prev = v_next
            terminal_res = clf_residuals(xs[-1], Xhat[:, N], cfg, ca)
            return avoid, avoid_res, v_rows, clf_rows, v_prev, terminal_res

        avoid, _, v_rows, clf_rows, v_end, _ = state_terms(states)
        slack_cost = cfg.slack_penalty * (ca.sum1(S) + ca.sumsqr(S))
        objective = effort + slack_cost + cfg.terminal_weight * v_end + cfg.mpc_avoid_weight * avoid
        # Yaw-rate slew: omega_k - omega_{k-1} (omega_{-1} the last command), linear rows.
        slew_rows = [U[1, 0] - w_prev] + [U[1, k] - U[1, k - 1] for k in range(1, N)]
        w = ca.vertcat(ca.vec(U), S)
        p = ca.vertcat(x0, ca.vec(Xhat), w_prev, ca.vec(Opos), ca.vec(Ovel), Orad, ca.vec(Npos), Nrad)
        g = ca.vertcat(*v_rows, *clf_rows, *slew_rows)
        self._nlp = {"x": w, "p": p, "f": objective, "g": g}
        self._condensing = None
        if cfg.solver == "rti-daqp":
            # The same objective and rows with the predicted states as free symbols Xs (4, N),
            # for the RTI solver's condensing: derivatives through Xs are local (sparse), and
            # d states / d U is one small Jacobian (agent.rti). Built only for that solver:
            # the others would pay for it at every agent's start.
            Xs = ca.SX.sym("Xs", 4, N)
            avoid_s, avoid_res, v_rows_s, clf_rows_s, v_end_s, terminal_res = state_terms([Xs[:, k] for k in range(N)])
            residuals = [np.sqrt(dt * cfg.weight_a) * U[0, :].T, np.sqrt(dt * cfg.weight_omega) * U[1, :].T,
                         np.sqrt(cfg.slack_penalty) * S, np.sqrt(cfg.terminal_weight) * ca.vertcat(*terminal_res)]
            if avoid_res:
                residuals.append(np.sqrt(cfg.mpc_avoid_weight) * ca.vertcat(*avoid_res))
            self._condensing = CondensedNlp(
                w=w, p=p, states=ca.vertcat(*states), xs=ca.vec(Xs),
                f=effort + slack_cost + cfg.terminal_weight * v_end_s + cfg.mpc_avoid_weight * avoid_s,
                g=ca.vertcat(*v_rows_s, *clf_rows_s, *slew_rows), residuals=ca.vertcat(*residuals),
            )
        self._effort_fn = NumpyFunction(ca.Function("effort", [w], [effort]))
        self.lbw = np.concatenate([np.tile([cfg.a_min, -cfg.omega_max], N), np.zeros(N)])
        self.ubw = np.concatenate([np.tile([cfg.a_max, cfg.omega_max], N), np.full(N, np.inf)])
        slew = cfg.yaw_accel_max * dt if cfg.yaw_accel_max > 0 else np.inf
        self.lbg = np.concatenate([np.full(N, cfg.v_min), np.full(N, -np.inf), np.full(N, -slew)])
        self.ubg = np.concatenate([np.full(N, cfg.v_max), np.zeros(N), np.full(N, slew)])
        self._solver = self._make_solver(cfg.solver)

    def _make_solver(self, name: str) -> "ca.Function | RtiDaqp":
        cfg = self.config
        if name == "rti-daqp":
            return RtiDaqp(self._condensing, cfg.sqp_max_iter)
        common: dict = {"print_time": False, "error_on_fail": False}
        if cfg.mpc_jit:
            # Compile the NLP's functions to C (needs a C compiler; costs ~seconds at start).
            common.update({"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O2"], "verbose": False}})
        if name == "ipopt":
            opts = {
                **common,
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "max_iter": cfg.ipopt_max_iter,
                    "tol": 1e-6,
                    "acceptable_tol": 1e-4,
                    "warm_start_init_point": "yes",
                    "warm_start_bound_push": 1e-6,
                    "warm_start_mult_bound_push": 1e-6,
                    "mu_init": 1e-3,
                },
            }
            return ca.nlpsol("mpc_clf", "ipopt", self._nlp, opts)
        qpsol = name.removeprefix("sqp-")
        qp_opts: dict = {"error_on_fail": False}
        if qpsol == "qrqp":
            qp_opts.update({"print_iter": False, "print_header": False})
        elif qpsol == "osqp":
            qp_opts.update(
                {
                    "osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 400},
                    "warm_start_primal": True,
                }
            )
        opts = {
            **common,
            "qpsol": qpsol,
            "qpsol_options": qp_opts,
            "max_iter": cfg.sqp_max_iter,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "convexify_strategy": "regularize",
            "convexify_margin": 1e-6,
            "tol_pr": 1e-6,
            "tol_du": 1e-6,
        }
        return ca.nlpsol("mpc_clf", "sqpmethod", self._nlp, opts)

    def _warm_up(self) -> None:
        """Solve once on a representative problem so no control step pays the cold start."""
        x0 = np.array([0.0, 0.0, 0.0, 0.0])
        xhat = np.zeros((self.N + 1, 4))
        xhat[:, 0] = 1.0
        self.solve(x0, xhat)
        self.reset()

    def reset(self) -> None:
        """Forget the warm start (e.g. after a long pause)."""
        self._prev_w = None
        self._prev_duals = None

    # --- solving ---------------------------------------------------------------------------------
    def _initial_guess(self, x0: np.ndarray) -> np.ndarray:
        N = self.N
        if self._prev_w is None:
            return np.zeros(3 * N)
        U = self._prev_w[: 2 * N].reshape(N, 2)
        S = self._prev_w[2 * N :]
        U = np.vstack([U[1:], U[-1:]])
        S = np.concatenate([S[1:], S[-1:]])
        return np.concatenate([U.reshape(-1), S])

    def solve(self, x0: np.ndarray, xhat: np.ndarray, omega_prev: float | None = None,
              avoid: "AvoidSet | None" = None) -> MpcResult:
        """Plan from state x0 (4,) towards the nominal future xhat (N+1, 4).

        omega_prev: the yaw rate commanded last tick (rad/s); the first input then changes
        it by at most ``yaw_accel_max * dt``. None: no limit on the first step.
        avoid: what the plan keeps away from (``AvoidSet``); None: nothing.
        """
        t0 = time.perf_counter()
        cfg, N = self.config, self.N
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        xhat = np.asarray(xhat, dtype=float)
        if x0.shape != (4,) or xhat.shape != (N + 1, 4):
            return self._fallback(x0, xhat, "bad input shape", t0)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(xhat))):
            return self._fallback(x0, xhat, "non-finite input", t0)
        lbg, ubg = self.lbg, self.ubg
        if omega_prev is None or not np.isfinite(omega_prev):
            omega_prev = 0.0
            lbg, ubg = lbg.copy(), ubg.copy()
            lbg[2 * N], ubg[2 * N] = -np.inf, np.inf
        p = np.concatenate([x0, xhat.reshape(-1), [float(omega_prev)], self._avoid_params(avoid)])
        try:
            if isinstance(self._solver, RtiDaqp):
                step = self._solver.solve(self._initial_guess(x0), p, self.lbw, self.ubw, lbg, ubg, self._prev_duals)
                w, status, usable, duals = step.w, step.status, step.ok, step.duals
            else:
                w, status, usable, duals = self._solve_nlp(x0, p, lbg, ubg)
        except RuntimeError as exc:  # CasADi raises on internal errors
            log.warning("MPC solver raised: %s", exc)
            return self._fallback(x0, xhat, f"solver error: {exc}", t0)
        solve_s = time.perf_counter() - t0
        if not np.all(np.isfinite(w)):
            self.reset()
            return self._fallback(x0, xhat, "non-finite solution", t0)
        if solve_s > cfg.solve_deadline_s:
            return self._fallback(x0, xhat, f"late ({solve_s * 1e3:.1f} ms)", t0)
        if not usable:
            self.reset()
            return self._fallback(x0, xhat, f"solver failed: {status}", t0)
        self._prev_w = w
        self._prev_duals = duals
        inputs = np.clip(w[: 2 * N].reshape(N, 2), self.lbw[:2], self.ubw[:2])
        slack = float(np.max(w[2 * N :]))
        if isinstance(self._solver, RtiDaqp):
            states = self._solver.rollout(inputs, x0, p)
        else:
            states = dynamics.rollout(x0, inputs, cfg.dt)
        if not self._speeds_ok(x0, states):
            self.reset()
            return self._fallback(x0, xhat, f"infeasible plan ({status})", t0)
        return MpcResult(
            u=inputs[0].copy(),
            inputs=inputs,
            states=states,
            clf=float(clf_value(x0, xhat[0], cfg)),
            effort=float(self._effort_fn(w)[0]),
            slack=max(slack, 0.0),
            slack_active=slack > cfg.slack_active_tol,
            fallback=False,
            status=status,
            solve_ms=(time.perf_counter() - t0) * 1e3,
        )

    def _solve_nlp(self, x0: np.ndarray, p: np.ndarray, lbg: np.ndarray,
                   ubg: np.ndarray) -> tuple[np.ndarray, str, bool, tuple[np.ndarray, np.ndarray]]:
        """One CasADi nlpsol call, warm-started: (w, status, usable, (lam_g, lam_x))."""
        args = {
            "x0": self._initial_guess(x0),
            "p": p,
            "lbx": self.lbw,
            "ubx": self.ubw,
            "lbg": lbg,
            "ubg": ubg,
        }
        if self._prev_duals is not None:
            args["lam_g0"], args["lam_x0"] = self._prev_duals
        sol = self._solver(**args)
        stats = self._solver.stats()
        w = np.asarray(sol["x"]).reshape(-1)
        duals = (np.asarray(sol["lam_g"]).reshape(-1), np.asarray(sol["lam_x"]).reshape(-1))
        return w, str(stats.get("return_status", "unknown")), self._usable(stats), duals

    def _avoid_params(self, avoid: "AvoidSet | None") -> np.ndarray:
        """The avoidance parameters of the NLP, flat (see ``avoid_slots``)."""
        # Row-major (M, 2) / (K, N, 2) flattening is CasADi's column-major vec of (2, M) / (2, K*N).
        return np.concatenate([part.reshape(-1) for part in avoid_slots(avoid, self.config)])

    def plan_cost(self, x0: np.ndarray, xhat: np.ndarray, inputs: np.ndarray, omega_prev: float | None = None,
                  avoid: "AvoidSet | None" = None) -> tuple[float, float]:
        """(objective, worst bound violation) of a plan ``inputs`` (N, 2) for the problem
        ``solve`` would get, with the least CLF slacks the plan needs: to compare the
        answers of two solvers (agent.mpc_peer). Violation: of the speed, slew and input
        bounds, in their units (0 when feasible)."""
        N = self.N
        if not hasattr(self, "_cost_fn"):
            nlp = self._nlp
            self._cost_fn = ca.Function("plan_cost", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
        omega = 0.0 if omega_prev is None or not np.isfinite(omega_prev) else float(omega_prev)
        p = np.concatenate([np.asarray(x0, dtype=float), np.asarray(xhat, dtype=float).reshape(-1), [omega],
                            self._avoid_params(avoid)])
        u = np.asarray(inputs, dtype=float).reshape(-1)
        _, g = self._cost_fn(np.concatenate([u, np.zeros(N)]), p)
        slack = np.maximum(np.asarray(g).reshape(-1)[N : 2 * N], 0.0)  # CLF rows at zero slack
        f, g = self._cost_fn(np.concatenate([u, slack]), p)
        g = np.asarray(g).reshape(-1)
        lbg, ubg = self.lbg.copy(), self.ubg.copy()
        if omega_prev is None:
            lbg[2 * N], ubg[2 * N] = -np.inf, np.inf
        viol = max(float(np.max(np.maximum(lbg - g, 0.0))), float(np.max(np.maximum(g - ubg, 0.0))),
                   float(np.max(np.maximum(self.lbw[: 2 * N] - u, 0.0))), float(np.max(np.maximum(u - self.ubw[: 2 * N], 0.0))))
        return float(f), viol

    def _speeds_ok(self, x0: np.ndarray, states: np.ndarray) -> bool:
        """The plan keeps v in bounds (or, starting outside them, moves towards them)."""
        cfg, tol = self.config, self.config.plan_speed_tol
        v = states[1:, 3]
        lo = min(cfg.v_min, float(x0[3])) - tol
        hi = max(cfg.v_max, float(x0[3])) + tol
        return bool(np.all(v >= lo) and np.all(v <= hi))

    def _usable(self, stats: dict) -> bool:
        """Converged, or stopped at the iteration cap (real-time iterations) with a finite point."""
        if stats.get("success", False):
            return True
        status = str(stats.get("return_status", ""))
        return status in (
            "Maximum_Iterations_Exceeded",
            "Solved_To_Acceptable_Level",
            "Search_Direction_Becomes_Too_Small",
        )

    def _fallback(self, x0: np.ndarray, xhat: np.ndarray, reason: str, t0: float) -> MpcResult:
        cfg = self.config
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (4,):
            x0 = np.zeros(4)
        inputs, states = braking_plan(x0, cfg)
        clf = float("nan")
        if np.all(np.isfinite(x0)) and np.shape(xhat) == (self.N + 1, 4) and np.all(np.isfinite(xhat)):
            clf = float(clf_value(x0, np.asarray(xhat)[0], cfg))
        return MpcResult(
            u=inputs[0].copy(),
            inputs=inputs,
            states=states,
            clf=clf if np.isfinite(clf) else 0.0,
            effort=0.0,
            slack=0.0,
            slack_active=False,
            fallback=True,
            status=reason,
            solve_ms=(time.perf_counter() - t0) * 1e3,
        )

"""Real-time iteration (RTI) backend of the MPC-CLF (``ControllerConfig.solver = "rti-daqp"``).

One Gauss-Newton SQP iteration per control tick on the condensed problem of agent.mpc
(decision vector w = (U, S): the states are eliminated by single shooting, so the QP is
dense in 3N variables), linearised at the previous solution shifted by one step:

    min_dw  1/2 dw' H dw + grad f(w̄)' dw
    s.t.    lbw - w̄ <= dw <= ubw - w̄                         (input bounds, s >= 0)
            lbg - g(w̄) <= Jg(w̄) dw <= ubg - g(w̄)              (speed, CLF, yaw slew)
    w = w̄ + dw   (full step, no line search: the RTI scheme)

H = 2 Jr' Jr + reg I is the Gauss-Newton Hessian of the objective written as a sum of
squared residuals r(w) (effort, slack, terminal CLF, avoidance; agent.mpc builds them):
positive definite without convexification, and it leaves the fixed point unchanged (a
fixed point of the iteration is a KKT point of the NLP, since the gradient is exact).
The QP is solved by DAQP (dual active set), warm-started with the previous multipliers.
A cold start (no previous solution: the first tick, or after a fallback) iterates up to
``sqp_max_iter`` times instead of once, so it starts from a converged plan.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)

_INF = 1.0e30  # DAQP's infinity: bounds beyond it are treated as absent
_REG = 1.0e-6  # Hessian regularisation, as the SQP path's convexify margin


class NumpyFunction:
    """A CasADi function of dense vector inputs evaluated through CasADi's buffer interface
    into preallocated numpy arrays: the same evaluation as calling it (same results, bit
    for bit), without the DM conversions of a call, which cost more than a small function
    itself. ``__call__`` copies the inputs in and returns the first output (a view,
    overwritten by the next call)."""

    def __init__(self, fn: ca.Function) -> None:
        self._fn = fn  # keeps the function alive for its buffer
        self._args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._res = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        buffer, self._evaluate = fn.buffer()
        for i, a in enumerate(self._args):
            buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            buffer.set_res(i, memoryview(r))
        self._buffer = buffer

    def __call__(self, *args: np.ndarray) -> np.ndarray:
        return self.evaluate(*args)[0]

    def evaluate(self, *args: np.ndarray) -> list[np.ndarray]:
        """Every output's nonzeros (views, overwritten by the next call)."""
        for dst, src in zip(self._args, args):
            dst[:] = src
        self._evaluate()
        return self._res


class _Scatter:
    """A dense (rows, cols) numpy matrix filled from a CasADi sparse output's nonzeros: the
    structural zeros are written once, so a call writes only the nonzeros."""

    def __init__(self, expr: ca.SX) -> None:
        rows, cols = expr.sparsity().get_triplet()
        self.dense = np.zeros(expr.shape)
        self._index = np.asarray(rows, dtype=np.intp) * expr.shape[1] + np.asarray(cols, dtype=np.intp)

    def fill(self, nonzeros: np.ndarray) -> np.ndarray:
        self.dense.flat[self._index] = nonzeros
        return self.dense


@dataclass(frozen=True)
class RtiStep:
    """One RTI solve: the new iterate w (3N,), DAQP's multipliers (bounds then rows) for
    the next warm start, whether every QP was solved, and a status text."""

    w: np.ndarray
    duals: np.ndarray
    ok: bool
    status: str


@dataclass(frozen=True)
class CondensedNlp:
    """The MPC's NLP for condensing (CasADi SX): decisions w (3N: U then S), parameters p,
    the predicted states (4N) as expressions of (w, p) (single shooting), and with the
    states as free symbols xs (4N, same order): objective f(xs, w, p), rows g(xs, w, p),
    residuals r(xs, w, p) with f = |r|^2 + (terms linear in w)."""

    w: ca.SX
    p: ca.SX
    states: ca.SX
    xs: ca.SX
    f: ca.SX
    g: ca.SX
    residuals: ca.SX


class RtiDaqp:
    """The condensed QP of one Gauss-Newton iteration, built once, solved with DAQP.

    Derivatives by condensing: Jx = d states / d w once, then every other derivative taken
    with respect to the states as free symbols (each residual and row depends on one or
    two states) and chained in numpy: d r / d w = (d r / d xs) Jx + (d r / d w)|xs. The
    same numbers as differentiating through the shooting expressions, at a fraction of
    the operations.
    """

    def __init__(self, nlp: CondensedNlp, max_cold_iter: int) -> None:
        import daqp  # a dependency of swarm; imported here so other solvers do not load it

        self._daqp = daqp
        self.n = int(nlp.w.numel())
        self.max_cold_iter = max(1, int(max_cold_iter))
        # Sparse outputs (writing the structural zeros would be most of the work), scattered
        # into dense numpy matrices.
        jx = ca.jacobian(nlp.states, nlp.w)
        self._states = NumpyFunction(ca.Function("rti_states", [nlp.w, nlp.p], [nlp.states, jx], {"cse": True}))
        self._jx = _Scatter(jx)
        # Residuals, rows and objective stacked, so one product chains them all:
        # [dr; dg; df'] / dw = A_x Jx + A_w.
        stacked = ca.vertcat(nlp.residuals, nlp.g, nlp.f)
        local = [ca.jacobian(stacked, nlp.xs), ca.jacobian(stacked, nlp.w), nlp.g]
        self._local = NumpyFunction(ca.Function("rti_local", [nlp.xs, nlp.w, nlp.p], local, {"cse": True}))
        self._chain, self._direct = _Scatter(local[0]), _Scatter(local[1])
        self._n_res = int(nlp.residuals.numel())
        self._reg = _REG * np.eye(self.n)

    def _linearise(self, w: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Jr, grad f, g, Jg) at (w, p), by condensing."""
        states, jx_nz = self._states.evaluate(w, p)
        jx = self._jx.fill(jx_nz)  # (4N, 3N)
        a_x_nz, a_w_nz, g = self._local.evaluate(states, w, p)
        # A dense product: numpy's sparse-style alternatives (gather + reduceat) were slower here.
        jac = self._chain.fill(a_x_nz) @ jx + self._direct.fill(a_w_nz)
        nr = self._n_res
        return jac[:nr], jac[-1], g.copy(), jac[nr:-1]

    def rollout(self, inputs: np.ndarray, x0: np.ndarray, p: np.ndarray) -> np.ndarray:
        """States (N+1, 4) under ``inputs`` (N, 2) from x0: agent.dynamics.rollout's model,
        evaluated by the shooting function already built (a Python loop costs more)."""
        w = np.zeros(self.n)
        w[: inputs.size] = inputs.reshape(-1)
        states = self._states.evaluate(w, p)[0]
        return np.vstack([x0, states.reshape(-1, 4)])

    def solve(self, w_guess: np.ndarray, p: np.ndarray, lbw: np.ndarray, ubw: np.ndarray,
              lbg: np.ndarray, ubg: np.ndarray, duals: np.ndarray | None) -> RtiStep:
        """Iterate from ``w_guess`` (one step when ``duals`` from a previous solve are given,
        else up to ``max_cold_iter`` steps until the step is below 1e-6)."""
        w = np.array(w_guess, dtype=float)
        iterations = 1 if duals is not None else self.max_cold_iter
        status = "rti: no iteration"
        for it in range(iterations):
            jr, grad, g, jg = self._linearise(w, p)
            jr = jr[np.any(jr != 0.0, axis=1)]  # most avoidance residuals are inactive (zero rows)
            H = 2.0 * (jr.T @ jr) + self._reg
            upper = np.concatenate([ubw - w, ubg - g])
            lower = np.concatenate([lbw - w, lbg - g])
            np.clip(upper, -_INF, _INF, out=upper)
            np.clip(lower, -_INF, _INF, out=lower)
            dw, _, exitflag, info = self._daqp.solve(
                H, grad.copy(), np.ascontiguousarray(jg), upper, lower,
                dual_start=duals,
            )
            if exitflag < 1:
                return RtiStep(w, np.zeros(0), False, f"rti: DAQP exit flag {exitflag} (iteration {it + 1})")
            w = w + np.asarray(dw)
            duals = np.asarray(info["lam"])
            status = f"rti: {it + 1} iteration(s)"
            if iterations > 1 and float(np.max(np.abs(dw))) < 1e-6:
                break
        return RtiStep(w, duals, True, status)

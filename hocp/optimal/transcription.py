"""The stage-wise transcription of the reference optimum's NLP (direct multiple shooting).

Variables, stage by stage,

    w = [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N],

parameters ``[p; x0; r_scale]``, and the equality constraints in the order a structure-
exploiting solver (fatrop's ``structure_detection: auto``) reads stage by stage: the
dynamics gap of stage k right after its variables,

    g = [x_1 - F(x_0, u_0);  x_0 - x0;  x_2 - F(x_1, u_1);  ...;  x_N - F(x_{N-1}, u_{N-1})]

(fatrop needs the first row to close a gap and the gaps in the form x_{k+1} - F(x_k, u_k);
the initial-state constraint is the only path constraint, of stage 0). The objective is the
cost convention of :mod:`hocp.model` with the control cost weighted by ``r_scale``,

    J = phi(x_N) + dt * sum_k [ q(t_k, x_k) + r_scale * 1/2 u_k^T R(x_k) u_k ],

times a constant ``obj_scale`` (1 unless a solver is given a scaled objective; the solution's
objective is divided by it again). The graph is MX with the stage functions mapped over the
horizon, so generated C code does not grow with N; ``expand`` (casadi's option) turns it
into SX for the virtual machine.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..model import Problem

__all__ = ["StageLayout", "transcribe"]


@dataclass(frozen=True)
class StageLayout:
    """Where the states and controls sit in w = [x_0, u_0, ..., x_{N-1}, u_{N-1}, x_N]."""

    N: int
    n_x: int
    n_u: int

    @property
    def n_w(self) -> int:
        return self.N * (self.n_x + self.n_u) + self.n_x

    @property
    def n_g(self) -> int:
        return self.n_x * (self.N + 1)

    def pack(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """w from x (N+1, n_x) and u (N, n_u)."""
        return np.concatenate([np.hstack([x[:-1], u]).reshape(-1), x[-1]])

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x (N+1, n_x), u (N, n_u)) from w."""
        N, n_x = self.N, self.n_x
        Z = w[:N * (n_x + self.n_u)].reshape(N, n_x + self.n_u)
        return np.vstack([Z[:, :n_x], w[N * (n_x + self.n_u):].reshape(1, n_x)]), Z[:, n_x:].copy()

    def constraint_violations(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(initial-state rows (n_x,), dynamics gaps (N, n_x)) of g."""
        n_x = self.n_x
        gaps = np.concatenate([g[:n_x], g[2 * n_x:]]).reshape(self.N, n_x)
        return g[n_x:2 * n_x], gaps


def transcribe(problem: Problem, obj_scale: float = 1.0) -> dict:
    """The stage-wise NLP of ``problem`` as casadi's nlpsol dict {x, p, f, g} (module
    docstring); parameters [p; x0; r_scale]."""
    sym, N, dt = problem.plant.sym, problem.steps, problem.dt
    n_x, n_u, n_p = sym.n_x, sym.n_u, sym.p.numel()
    lay = StageLayout(N, n_x, n_u)
    w = ca.MX.sym("w", lay.n_w)
    Z = ca.reshape(w[:N * (n_x + n_u)], n_x + n_u, N)     # column k = [x_k; u_k]
    X, U, xN = Z[:n_x, :], Z[n_x:, :], w[N * (n_x + n_u):]
    par = ca.MX.sym("par", n_p + n_x + 1)
    p, x0, r_scale = par[:n_p], par[n_p:n_p + n_x], par[n_p + n_x]
    P = ca.repmat(p, 1, N)
    x, u, t, s = sym.x, sym.u, sym.t, ca.SX.sym("r_scale")
    running = dt * problem.cost.q_expr + s * dt * 0.5 * ca.bilin(problem.cost.R_expr, u, u)
    L = ca.Function("l_dt", [t, x, u, sym.p, s], [running]).map(N)
    T = ca.DM(problem.times[:-1].reshape(1, -1))
    J = ca.sum2(L(T, X, U, P, r_scale)) + problem.cost.terminal(xN, p)
    gaps = ca.horzcat(X[:, 1:], xN) - problem.F.map(N)(X, U, P)
    g = ca.vertcat(gaps[:, 0], X[:, 0] - x0, ca.vec(gaps[:, 1:]))
    f = J if obj_scale == 1.0 else float(obj_scale) * J
    return {"x": w, "p": par, "f": f, "g": g}

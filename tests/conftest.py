"""Shared builders for tests: small plants declared through the public API."""
from __future__ import annotations

import itertools
import os
import signal

import casadi as ca
import numpy as np
import pytest

import hocp
from hocp.plants import make_plant

# pytest-xdist's worker processes ignore SIGINT (execnet), and an ignored signal stays ignored in
# every process they start: the interrupt tests would then test a shell no user has. A worker
# takes Python's default, as a pytest run in a terminal has it (its children start with SIG_DFL).
if os.environ.get("PYTEST_XDIST_WORKER") and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def point_mass_problem(target=1.0, steps=100, dt=0.01, R=0.01, w=100.0):
    pl = make_plant("point_mass", extra_params={"target": target})
    S = pl.sym
    task = hocp.Task(pl, S["p"], outputs=["pos"])
    cost = hocp.Cost(S, task=task, terminal_y=w * (task.y[0] - S["target"]) ** 2, R=R)
    return hocp.Problem(pl, task, cost, dt=dt, steps=steps, x0=[0.0, 0.0])


def redundant_sum_problem(target=1.0, x0=(0.8, -0.4), steps=100, dt=0.01, w=100.0, decay=0.0):
    pl = make_plant("redundant_sum", {"decay": decay}, extra_params={"target": target})
    S = pl.sym
    task = hocp.Task(pl, S["x1"] + S["x2"], outputs=["s"])
    cost = hocp.Cost(S, task=task, terminal_y=w * (task.y[0] - S["target"]) ** 2, R=1.0)
    return hocp.Problem(pl, task, cost, dt=dt, steps=steps, x0=list(x0))


def random_linear_plant(n_x=6, n_u=4, n_y=2, seed=0, lb=None, ub=None, R=None):
    """x' = A x + B u with a random (state-dependent-free) B, y = C x; returns (plant, task, cost)."""
    rng = np.random.default_rng(seed)
    S = hocp.symbols([f"x{i}" for i in range(n_x)], [f"u{i}" for i in range(n_u)])
    A = rng.standard_normal((n_x, n_x)) * 0.5
    B = rng.standard_normal((n_x, n_u))
    C = rng.standard_normal((n_y, n_x))
    pl = hocp.Plant(S, ca.mtimes(ca.DM(A), S.x), ca.DM(B), u_lb=lb, u_ub=ub)
    task = hocp.Task(pl, ca.mtimes(ca.DM(C), S.x))
    Rm = np.diag(rng.uniform(0.5, 2.0, n_u)) if R is None else R
    cost = hocp.Cost(S, task=task, terminal_y=ca.sumsqr(task.y), R=Rm)
    return pl, task, cost


def nonlinear_plant(n_x=10, n_u=6, n_y=2, seed=1, bounded=False):
    """A 10-state, 6-control, 2-output nonlinear control-affine plant (for timing and QP tests)."""
    rng = np.random.default_rng(seed)
    S = hocp.symbols([f"x{i}" for i in range(n_x)], [f"u{i}" for i in range(n_u)])
    A = ca.DM(rng.standard_normal((n_x, n_x)) * 0.3)
    B0 = rng.standard_normal((n_x, n_u))
    a = ca.mtimes(A, S.x) - 0.1 * S.x ** 3 + 0.2 * ca.sin(ca.vertcat(S.x[1:], S.x[0]))
    B = ca.DM(B0) * (1 + 0.1 * ca.cos(S.x[0]))
    lb, ub = ([0.0] * n_u, [1.0] * n_u) if bounded else (None, None)
    pl = hocp.Plant(S, a, B, u_lb=lb, u_ub=ub)
    C = ca.DM(rng.standard_normal((n_y, n_x)))
    task = hocp.Task(pl, ca.mtimes(C, S.x) + 0.1 * ca.sin(S.x[:n_y]))
    cost = hocp.Cost(S, task=task, terminal_y=ca.sumsqr(task.y), R=np.diag(rng.uniform(0.5, 2, n_u)))
    return pl, task, cost


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def enumerate_qp(X, c, W, d, lb, ub, E=None, l=None, h=None):
    """The minimiser of 1/2 u'Wu + d'u s.t. X u = c, lb <= u <= ub and (optionally) l <= E u <= h,
    by trying every active set of the controls and the rows (KKT solves): the independent
    reference of the low level's QP; None when no set is feasible."""
    if E is None:
        E, l, h = np.zeros((0, len(d))), np.zeros(0), np.zeros(0)
    n, n_l = len(d), len(l)
    best = None
    for combo in itertools.product((0, 1, 2), repeat=n + n_l):
        cb, cr = np.array(combo[:n]), np.array(combo[n:])
        b = np.where(cb == 1, lb, 0.0) + np.where(cb == 2, ub, 0.0)
        f = np.nonzero(cb == 0)[0]
        A = np.vstack([X, E[cr > 0]])
        t = np.r_[c, np.where(cr == 1, l, h)[cr > 0]]
        if A.shape[0] > f.size:
            continue
        K = np.block([[W[np.ix_(f, f)], A[:, f].T], [A[:, f], np.zeros((A.shape[0],) * 2)]])
        try:
            s = np.linalg.solve(K, np.concatenate([-(d + W @ b)[f], t - A @ b]))
        except np.linalg.LinAlgError:
            continue
        u = b.copy()
        u[f] = s[:f.size]
        tol = 1e-10 * (1 + np.abs(E @ u))
        if ((u >= lb - 1e-12).all() and (u <= ub + 1e-12).all() and (E @ u >= l - tol).all()
                and (E @ u <= h + tol).all() and np.abs(X @ u - c).max() <= 1e-9 * (1 + np.abs(c).max())):
            J = 0.5 * u @ W @ u + d @ u
            if best is None or J < best[0]:
                best = (J, u)
    return None if best is None else best[1]


#: a two-joint URDF arm and its spec (``{path}``: the URDF's path): quick to build, for the
#: model-file tests of tests/spec/ and the workers' of tests/test_scaleout.py
TWO_URDF = """<?xml version="1.0"?>
<robot name="two">
  <link name="base"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="10" velocity="3"/>
    <dynamics damping="0.1" friction="0" D="1"/></joint>
  <link name="l1"><inertial><origin xyz="0 0 0.2"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.001"/></inertial></link>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.4"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="10" velocity="3"/></joint>
  <link name="l2"><inertial><origin xyz="0 0 0.15"/><mass value="0.5"/>
    <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.001"/></inertial></link>
  <joint name="hand_joint" type="fixed"><parent link="l2"/><child link="hand"/><origin xyz="0 0 0.3"/></joint>
  <link name="hand"/>
</robot>
"""
TWO_SPEC = """name: two
plant: {{urdf: {path}, joints: [j1, j2], frame: hand}}
task: {{h: {{px: hand_x, pz: hand_z}}}}
cost: {{terminal: "(px - 0.3)**2 + (pz - 0.6)**2", R: 1.0e-3}}
horizon: {{steps: 5, dt: 0.01}}
x0: [0.3, 0.5, 0, 0]
controllers: [{{type: hierarchical, label: hier}}]
"""

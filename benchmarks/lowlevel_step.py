"""Median time of one low-level step (derived-quantity evaluation + solve) for a 10-state,
6-control, 2-output nonlinear plant, explicit (eq. 11) and bounded QP (eq. 7, Clarabel).

Baseline run side by side: the same step with plain ``casadi.Function.__call__`` for the
derived quantities (what a hand-written CasADi script does) instead of hocp's buffer path.

    python benchmarks/lowlevel_step.py
"""
from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import hocp  # noqa: E402
from conftest import nonlinear_plant  # noqa: E402


def median_time(fn, n=3000, warm=200):
    for _ in range(warm):
        fn()
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts))


def build(bounded: bool, form: str):
    pl, task, cost = nonlinear_plant(bounded=bounded)
    prob = hocp.Problem(pl, task, cost, dt=0.01, steps=10, x0=np.full(10, 0.1))
    return hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(task), form=form)


def main():
    rng = np.random.default_rng(0)
    states = rng.uniform(-0.5, 0.5, (64, 10))
    rows = []
    for label, bounded, form in (("explicit (eq. 11)", False, "explicit"), ("bounded QP (Clarabel)", True, "qp")):
        ll = build(bounded, form)
        cmds = []
        for x in states:    # commands that a control in [0, 1] can realise: feasible QPs
            X, c0, *_ = ll.evaluate(np.zeros(2), x)
            cmds.append(X @ rng.uniform(0.2, 0.8, 6) - c0)
        it = iter(range(10**9))

        def step():
            i = next(it) % len(states)
            return ll.step(cmds[i], states[i])

        def baseline():
            i = next(it) % len(states)
            out = ll.terms(states[i], cmds[i], ll.p)               # plain casadi call
            X, c, W, d = (np.array(o, float) for o in out[:4])
            return ll.solve(X, c.ravel(), W, d.ravel())

        t_step, t_base = median_time(step), median_time(baseline)
        statuses = {ll.step(cmds[i], states[i]).status for i in range(len(states))}
        rows.append((label, t_step * 1e6, t_base * 1e6, t_base / t_step, statuses))
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__}")
    print("| form | hocp step median [us] | baseline (casadi __call__) [us] | ratio | statuses |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.1f} | {r[2]:.1f} | {r[3]:.2f}x | {sorted(r[4])} |")


if __name__ == "__main__":
    main()

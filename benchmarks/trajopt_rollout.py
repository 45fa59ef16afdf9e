"""Compiled against step-by-step rollouts in the high-level trajectory optimisation
(hocp.highlevel.trajopt, explicit low level, implicit method eq. 37), side by side on one machine.

Problems: the 2-link arm with gravity reaching with y = [p; pd] (the spec
tests/specs/good/manipulator_fit_trajopt.yaml, controller ``implicit``: G = [0; I], 100 steps,
X = H B has two structurally zero rows) and the 10-state, 6-control nonlinear plant of
tests/conftest.py (y in R^2, unbounded, 100 steps). Timed: HighLevelTrajOpt construction +
solve(); ``compiled=False`` is the baseline. Medians of ``--repeats``.

    python benchmarks/trajopt_rollout.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))
import hocp  # noqa: E402
from conftest import nonlinear_plant  # noqa: E402
from hierarchy_vs_nlp import machine  # noqa: E402
from hocp.highlevel.trajopt import HighLevelTrajOpt  # noqa: E402
from hocp.spec import load_study  # noqa: E402


def arm():
    pr = load_study(ROOT / "tests" / "specs" / "good" / "manipulator_fit_trajopt.yaml").problems[0]
    G = ca.DM([[0, 0], [0, 0], [1, 0], [0, 1]])
    return hocp.LowLevelController(pr, hocp.HighLevelModel.implicit_model(pr.task, G)), {"max_iter": 30}


def plant10():
    pl, task, cost = nonlinear_plant(bounded=False)
    pr = hocp.Problem(pl, task, cost, dt=0.01, steps=100, x0=np.full(10, 0.5))
    return hocp.LowLevelController(pr, hocp.HighLevelModel.implicit_model(task)), {}


def timed(ll, opts, compiled):
    t0 = time.perf_counter()
    opt = HighLevelTrajOpt(ll, compiled=compiled, **opts)
    res = opt.solve()
    return time.perf_counter() - t0, res, opt.rollout_counts


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    print(f"Machine: {machine()}. Run on {time.strftime('%Y-%m-%d')}; medians of {args.repeats}.\n")
    print("| problem | iterations | rollouts (compiled / stepwise) | compiled [ms] | stepwise [ms] | ratio | rel. cost difference |")
    print("|---|---:|---|---:|---:|---:|---:|")
    for name, make in (("2-link arm, y = [p; pd]", arm), ("10-state plant, y in R^2", plant10)):
        ll, opts = make()
        runs = {c: [timed(ll, opts, c) for _ in range(args.repeats)] for c in (True, False)}
        tc, ts = (float(np.median([r[0] for r in runs[c]])) for c in (True, False))
        rc, rs = runs[True][-1][1], runs[False][-1][1]
        counts = runs[True][-1][2]
        dJ = abs(rc.cost.total - rs.cost.total) / abs(rs.cost.total)
        print(f"| {name} | {rc.iterations} | {counts['compiled']} / {counts['stepwise']} | {1e3 * tc:.1f} | "
              f"{1e3 * ts:.1f} | {ts / tc:.2f}x | {dJ:.1e} |")


if __name__ == "__main__":
    main()

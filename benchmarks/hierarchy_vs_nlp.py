"""Time to a closed-loop trajectory: the hierarchy (high-level solve + one closed-loop rollout)
against the full optimal-control NLP (hocp.optimal.OptimalControl, IPOPT), same problem.

Problem: tests/conftest.py ``nonlinear_plant`` (10 states, 6 controls, 2 outputs), 100 steps
of dt = 0.01, x0 = 0.5, cost |y_N|^2 + dt sum 1/2 u^T R u; unbounded (explicit low level,
eq. 11/37) and with u in [0, 1] (bounded QP low level, Clarabel, as in Section 5.2).

Hierarchy rows (everything from the Problem object on is timed, construction included):

- ``trajopt (eq. 37)``: LowLevelController(implicit model) + iLQR on v through the augmented
  plant (hocp.highlevel.trajopt, default tolerances; and with the looser ftol = 1e-3) + one
  closed-loop rollout (hocp.simulate).
  ``stepwise rollouts``: the same with ``compiled=False`` (N Python-level low-level steps per
  rollout instead of the compiled rollout of the explicit low level; the QP low level is
  always stepwise).
- ``fitted LQ (eq. 58-59)``: one excitation rollout (integrator model, random v), a least-
  squares fit of y' = F y + f0 + G v~ (v~ = H B u) and r~ (hocp.highlevel.fitting), the low level on
  the fitted model, the reduced LQ (design_reduced_lq) + one closed-loop rollout.

NLP rows: ``OptimalControl(problem)`` (transcription + nlpsol, expand=True) + ``solve()``;
"solve only" excludes the construction. Ratios are NLP time / hierarchy time (medians).

    python benchmarks/hierarchy_vs_nlp.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import casadi as ca
import clarabel
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import hocp  # noqa: E402
from conftest import nonlinear_plant  # noqa: E402
from hocp.highlevel.fitting import fit_rollouts  # noqa: E402
from hocp.highlevel.trajopt import HighLevelTrajOpt  # noqa: E402
from hocp.optimal import OptimalControl  # noqa: E402

STEPS, DT = 100, 0.01


def problem(bounded: bool) -> hocp.Problem:
    pl, task, cost = nonlinear_plant(bounded=bounded)
    return hocp.Problem(pl, task, cost, dt=DT, steps=STEPS, x0=np.full(10, 0.5))


def run_trajopt(prob, ftol=1e-6, compiled=True):
    t0 = time.perf_counter()
    ll = hocp.LowLevelController(prob, hocp.HighLevelModel.implicit_model(prob.task))
    opt = HighLevelTrajOpt(ll, ftol=ftol, compiled=compiled)
    res = opt.solve()
    t1 = time.perf_counter()
    ro = hocp.simulate(prob, opt.controller(res))
    t2 = time.perf_counter()
    return {"solve": t1 - t0, "total": t2 - t0, "cost": float(ro.cost_total[0]),
            "info": f"{res.status}, {res.iterations} it"}


def run_fitted_lq(prob):
    t0 = time.perf_counter()
    task, sym = prob.task, prob.plant.sym
    ll0 = hocp.LowLevelController(prob, hocp.HighLevelModel.integrator(task))
    rng = np.random.default_rng(0)
    pol0 = hocp.AffinePolicy(0.3 * rng.standard_normal((STEPS, 2)), np.zeros((STEPS, 2, 2)), np.zeros((STEPS, 2)))
    data = hocp.simulate(prob, hocp.HierarchicalController(ll0, pol0))
    v_tilde = ca.mtimes(ca.mtimes(ca.jacobian(task.h_expr, sym.x), prob.plant.B_expr), sym.u)
    model, rep = fit_rollouts(prob, data, v_tilde)
    ctrl = hocp.design_reduced_lq(hocp.LowLevelController(prob, model), R_v=rep.R_v)
    t1 = time.perf_counter()
    ro = hocp.simulate(prob, ctrl)
    t2 = time.perf_counter()
    ve = ", ".join(f"{v:.2f}" for v in rep.variance_explained)
    return {"solve": t1 - t0, "total": t2 - t0, "cost": float(ro.cost_total[0]),
            "info": f"VE y' [{ve}], r {rep.variance_explained_cost:.2f}"}


def run_nlp(prob):
    t0 = time.perf_counter()
    oc = OptimalControl(prob)
    t1 = time.perf_counter()
    res = oc.solve()
    t2 = time.perf_counter()
    return {"solve": t2 - t1, "total": t2 - t0, "cost": float(res.cost.total),
            "info": f"{res.status}, {res.iterations} it"}


def median(fn, prob, repeats: int) -> dict:
    runs = [fn(prob) for _ in range(repeats)]
    out = {k: float(np.median([r[k] for r in runs])) for k in ("solve", "total")}
    return {**out, "cost": runs[-1]["cost"], "info": runs[-1]["info"]}


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout.splitlines():
            if line.startswith("Model name:"):
                cpu = line.split(":", 1)[1].strip()
    except OSError:
        pass
    return (f"{platform.machine()}, {os.cpu_count()} cores ({cpu}), Python {platform.python_version()}, "
            f"numpy {np.__version__}, casadi {ca.__version__}, clarabel {clarabel.__version__}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    print(f"Machine: {machine()}. Run on {time.strftime('%Y-%m-%d')}; medians of {args.repeats}.\n")
    print("| plant | hierarchy | hierarchy solve [ms] | + rollout = total [ms] | J hierarchy | "
          "NLP build+solve [ms] | NLP solve only [ms] | J NLP | ratio total | ratio solve only | notes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for bounded in (False, True):
        prob = problem(bounded)
        nlp = median(run_nlp, prob, args.repeats)
        rows = [("trajopt (eq. 37)", run_trajopt),
                ("trajopt (eq. 37), ftol 1e-3", lambda pr: run_trajopt(pr, ftol=1e-3)),
                ("trajopt (eq. 37), stepwise rollouts", lambda pr: run_trajopt(pr, compiled=False)),
                ("fitted LQ (eq. 58-59)", run_fitted_lq)]
        for name, fn in rows:
            h = median(fn, prob, args.repeats)
            print(f"| {'u in [0, 1], QP' if bounded else 'unbounded, explicit'} | {name} | "
                  f"{1e3 * h['solve']:.1f} | {1e3 * h['total']:.1f} | {h['cost']:.5f} | "
                  f"{1e3 * nlp['total']:.1f} | {1e3 * nlp['solve']:.1f} | {nlp['cost']:.5f} | "
                  f"{nlp['total'] / h['total']:.1f}x | {nlp['solve'] / h['total']:.2f}x | "
                  f"{h['info']}; NLP {nlp['info']} |")


if __name__ == "__main__":
    main()

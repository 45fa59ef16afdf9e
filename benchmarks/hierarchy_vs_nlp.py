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

Figure 6 rows (``--fig6``): the study's own objects, built once (the targets are CasADi
parameters): per target, the hierarchies' design time (continuation + iLQR on v, cross-starts
excluded) against the NLP's zero-start IPOPT solve, side by side in the same process, with
the CasADi VM and with C code generation (``--codegen``; the build times are reported apart).
Planar arm rows (``--arms 3,4,5``; ``--arm3`` = ``--arms 3``): planar n-link arms (no gravity,
the start postures ``ARM_Q0``), y = [p; pd], implicit model, the default design, ``--reaches``
reaches of 15 cm in equally spaced directions; design vs the NLP's solve, the gap to the
better of the NLP's zero and hierarchy starts, the gap of the same design started from the
optimum's controls (what the hierarchy's structure allows near the optimum), and the share
of the optimum's torque (squared norm, mean over steps) outside the row space of X = H B,
which the minimum-effort low level (eq. 11) never produces.

``--parts``: what one iteration of a Figure 6 design costs (rollout, derivatives, backward
pass; with ``--codegen`` also compiled). The Figure 6 rows time each target once (medians
over the 8 targets); ``--repeats`` applies to the default rows.

    python benchmarks/hierarchy_vs_nlp.py [--repeats 5] [--fig6] [--codegen] [--parts] [--arms 3,4,5] [--reaches 8]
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


def fig6_rows(codegen: bool) -> None:
    """Per-target design and solve times of the Figure 6 study's objects (module docstring)."""
    from hocp.studies import STUDIES, fig6
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    setup = fig6.reaching_setup(o)
    t0 = time.perf_counter()
    solvers = fig6.build_solvers(o, setup, codegen=codegen)
    build = time.perf_counter() - t0
    rows = {k: [] for k in ("y_p", "y_p_pd", "nlp")}
    gaps = {k: [] for k in fig6.HIERARCHIES}
    for i, target in enumerate(setup["targets"]):
        pr = fig6._problem(setup, "y_p", target)
        sol = solvers["ocp"].bind(pr).solve(None)
        rows["nlp"].append(sol.solve_time_s)
        for key in fig6.HIERARCHIES:
            design = fig6._hierarchy(solvers, setup, key, target, o)
            rows[key].append(design.seconds)
            gaps[key].append(design.res.cost.total / sol.cost.total - 1)
    med = {k: float(np.median(v)) for k, v in rows.items()}
    print(f"\nFigure 6, {'C code generation' if codegen else 'CasADi VM'} (build once: {build:.1f} s for the NLP, "
          f"two low levels and their augmented plants{', compile included' if codegen else ''}):\n")
    print("| | median per target [ms] | min / max [ms] | median / NLP solve | median gap to the zero-start NLP |")
    print("|---|---:|---:|---:|---:|")
    for k in ("nlp", "y_p", "y_p_pd"):
        g = f"{100 * np.median(gaps[k]):+.1f}%" if k in gaps else "-"
        print(f"| {'NLP zero-start solve' if k == 'nlp' else 'design ' + k} | {1e3 * med[k]:.0f} | "
              f"{1e3 * min(rows[k]):.0f} / {1e3 * max(rows[k]):.0f} | {med[k] / med['nlp']:.2f} | {g} |")


def fig6_parts(codegen: bool, calls: int = 20) -> None:
    """What one iLQR iteration of a Figure 6 design costs (target 0, y = [p; pd], a rollout of
    v = 0.3): the closed-loop rollout with the bounded QP inside, the derivatives through the
    QP's KKT system, the compiled backward pass; medians of ``calls`` calls."""
    from hocp.studies import STUDIES, fig6
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    setup = fig6.reaching_setup(o)
    solvers = fig6.build_solvers(o, setup, codegen=codegen)
    opt = fig6._hierarchy(solvers, setup, "y_p_pd", setup["targets"][0], o).opt
    v = np.full((opt.N, opt.n_v), 0.3)
    tr = opt.rollout(v, warm=None)
    D = opt._derivatives(tr, 1.0)

    def med(fn):
        ts = []
        for _ in range(calls):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(ts))
    parts = {"rollout (bounded QP inside)": med(lambda: opt.rollout(v, warm=None)),
             "derivatives (through the QP's KKT system)": med(lambda: opt._derivatives(tr, 1.0)),
             "backward pass": med(lambda: opt.backward(D, opt.mu0, 0.0))}
    print(f"\nOne iteration's parts, Figure 6 target 0, y = [p; pd], "
          f"{'C code generation' if codegen else 'CasADi VM'} (medians of {calls} calls):\n")
    print("| part | ms |\n|---|---:|")
    for k, t in parts.items():
        print(f"| {k} | {t:.2f} |")


#: start postures of the planar arms (relative joint angles, rad): the hand 15 cm reaches
#: start from a bent arm away from singularities
ARM_Q0 = {3: (0.3, 0.9, 0.9), 4: (0.3, 0.6, 0.6, 0.6), 5: (0.3, 0.5, 0.5, 0.5, 0.5)}


def arm_rows(links=(3,), reaches: int = 4) -> None:
    """The planar-arm reaches of the module docstring, for each number of links."""
    from hocp.plants import make_plant
    R = 2e-4
    for n in links:
        pl = make_plant("planar_manipulator", {"n": n})
        S, sig = pl.sym, pl.signals
        task = hocp.Task(pl, ca.vertcat(sig["hand_x"], sig["hand_y"], sig["hand_vx"], sig["hand_vy"]),
                         outputs=["px", "py", "vx", "vy"])
        x0 = np.concatenate([ARM_Q0[n], np.zeros(n)])
        p0 = np.array(task.h(x0, S.param_vector())).ravel()[:2]
        G = ca.vertcat(ca.SX.zeros(2, 2), ca.SX.eye(2))
        print(f"\n{n}-link arm, y = [p; pd], implicit model (eq. 37), 100 steps of 5 ms, q0 = {ARM_Q0[n]}:\n")
        print("| reach | design [ms] | status | start kept | gap from v = 0 alone | NLP solve [ms] | ratio | gap "
              "| gap from the optimum's start | optimum's torque in the null space of H B |")
        print("|---|---:|---|---|---:|---:|---:|---:|---:|---:|")
        gaps = []
        for ang in np.linspace(0, 2 * np.pi, reaches, endpoint=False):
            tgt = p0 + 0.15 * np.array([np.cos(ang), np.sin(ang)])
            y = task.y
            cost = hocp.Cost(S, task=task, terminal_y=10 * ((y[0] - tgt[0]) ** 2 + (y[1] - tgt[1]) ** 2)
                             + 0.1 * (y[2] ** 2 + y[3] ** 2), R=R)
            pr = hocp.Problem(pl, task, cost, dt=0.005, steps=100, x0=x0)
            ll = hocp.LowLevelController(pr, hocp.HighLevelModel.implicit_model(task, G))
            t0 = time.perf_counter()
            res = HighLevelTrajOpt(ll, ftol=1e-4).solve()
            td = time.perf_counter() - t0
            oc = OptimalControl(pr)
            s0, s1 = oc.solve(None), oc.solve((res.x, res.u))
            best = min((s for s in (s0, s1) if s.success), key=lambda s: s.cost.total)
            Jo = best.cost.total
            warm = HighLevelTrajOpt(ll, ftol=1e-4).solve(ll.commands_reproducing(best.u))
            share = []       # |u - P u|^2 / |u|^2, P the projection on the row space of X = H B
            for k in range(pr.steps):
                X = ll.evaluate(np.zeros(ll.n_v), best.x[k])[0]
                u = best.u[k]
                Pu = X.T @ np.linalg.solve(X @ X.T, X @ u)
                share.append(np.sum((u - Pu) ** 2) / max(np.sum(u ** 2), 1e-300))
            gaps.append(100 * (res.cost.total / Jo - 1))
            zero = res.starts[0]["cost"] if res.starts else res.cost.total
            print(f"| {np.degrees(ang):.0f} deg | {1e3 * td:.0f} | {res.status} | {res.start} | "
                  f"{100 * (zero / Jo - 1):+.1f}% | {1e3 * s0.solve_time_s:.0f} | "
                  f"{td / s0.solve_time_s:.2f} | {gaps[-1]:+.1f}% | {100 * (warm.cost.total / Jo - 1):+.1f}% | "
                  f"{np.mean(share):.2f} |", flush=True)
        print(f"\n{n} links: mean gap {np.mean(gaps):+.1f}%, median {np.median(gaps):+.1f}%, "
              f"{sum(g <= 30 for g in gaps)} of {reaches} reaches within 30%")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--fig6", action="store_true", help="the Figure 6 rows")
    ap.add_argument("--codegen", action="store_true", help="Figure 6 with C code generation too")
    ap.add_argument("--parts", action="store_true", help="what one Figure 6 iteration costs, by part")
    ap.add_argument("--arm3", action="store_true", help="the 3-link arm rows (= --arms 3)")
    ap.add_argument("--arms", default=None, help="planar arm rows for these link counts, e.g. 3,4,5")
    ap.add_argument("--reaches", type=int, default=4, help="reach directions per arm")
    args = ap.parse_args(argv)
    print(f"Machine: {machine()}. Run on {time.strftime('%Y-%m-%d')}.\n")
    if args.fig6:
        fig6_rows(False)
        if args.codegen:
            fig6_rows(True)
    if args.parts:
        fig6_parts(False)
        if args.codegen:
            fig6_parts(True)
    links = tuple(int(n) for n in args.arms.split(",")) if args.arms else ((3,) if args.arm3 else ())
    if links:
        arm_rows(links, args.reaches)
    if args.fig6 or args.parts or links:
        return
    print(f"Medians of {args.repeats} runs.\n")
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

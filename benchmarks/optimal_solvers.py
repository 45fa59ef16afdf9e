"""Benchmark: IPOPT against fatrop (and the CasADi VM against compiled C) on the NLPs of the
bundled problems, from the starts the reference's search uses.

For every spec in problems/ with an ``optimal`` controller (its state bounds, ``expand`` and
``ipopt`` options) and for the NLPs of the Figure 5 and Figure 6 studies (their own
construction: fig6's objective scaling 0.1 / r, for fatrop too, fig5's joint ranges), for the first
``--targets`` targets, the NLP is built once per solver and solved from the built-in starts
of :func:`hocp.optimal.search.search_optimum` (zero, rest where it differs, and the
continuation on R, whose four stages count as one start). Per problem the table gives, for
each contestant, the build time, the median solve time per start and its ratio to IPOPT
(VM) solving the same start in the same round, how many solves were ``optimal``, and how the
cost compares with IPOPT's from the same start: equal (within 1e-6 relative), lower, higher;
and the best-of-starts cost's relative difference (the reference keeps the best). Contestants:
IPOPT and fatrop in the VM, and with ``--codegen`` both compiled (``codegen=True``; the build
column then includes the C compile on a cold cache, or the cached library's load).

    python benchmarks/optimal_solvers.py [--targets 2] [--codegen] [--only planar_arm_reach,fig6]
"""
from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hocp.optimal import OptimalControl  # noqa: E402
from hocp.optimal.search import CONTINUATION, _rollout, rest_controls  # noqa: E402
from hocp.spec.loader import PaperStudy, load_study  # noqa: E402

REL = 1e-6


def spec_nlps(path: Path, n_targets: int):
    """(name, [problem per target], OptimalControl keywords) of a spec's first optimal controller."""
    study = load_study(path)
    if isinstance(study, PaperStudy):
        return paper_nlps(study.type, study.options, n_targets)
    opt = next((c for c in study.controllers if c.type == "optimal"), None)
    if opt is None:
        return None
    o = opt.options
    kw = {"expand": o.get("expand", True), "x_lb": o.get("x_lb"), "x_ub": o.get("x_ub")}
    return path.stem, study.problems[:n_targets], kw, o.get("ipopt")


def paper_nlps(typ: str, o: dict, n_targets: int):
    if typ == "fig6_arm_reaching":
        from hocp.studies import fig6
        setup = fig6.reaching_setup(o)
        probs = [fig6._problem(setup, "y_p", t) for t in setup["targets"][:n_targets]]
        return "fig6 (study)", probs, {}, {"obj_scaling_factor": 0.1 / o["r"]}
    if typ == "fig5_adaptation":
        from hocp.studies import fig5
        setup = fig5.reaching_setup(o)
        lb, ub = fig5.joint_bounds(o)
        return "fig5 (study)", setup["problems"][:n_targets], {"x_lb": lb, "x_ub": ub}, None
    return None


def starts(problem) -> dict:
    """The search's built-in starts: 'zero', 'rest' (unless it is zero) and 'continuation'."""
    out = {"zero": [(None, 1.0)]}
    u_rest = rest_controls(problem)
    zero_u = np.clip(np.zeros(problem.plant.n_u), problem.plant.u_lb, problem.plant.u_ub)
    start = _rollout(problem, u_rest)
    if start is not None and not np.allclose(u_rest, zero_u, rtol=0, atol=1e-12):
        out["rest"] = [(start, 1.0)]
    out["continuation"] = [("previous", s) for s in CONTINUATION]
    return out


def run_start(ocp, stages):
    """Solve one start (the continuation's stages in turn); (result, seconds, iterations)."""
    res, secs, its = None, 0.0, 0
    for init, r_scale in stages:
        if init == "previous":
            init = None if res is None or not np.isfinite(res.x).all() else (res.x, res.u)
        t0 = time.perf_counter()
        res = ocp.solve(init, r_scale=r_scale)
        secs += time.perf_counter() - t0
        its += res.iterations
    return res, secs, its


def contestants(codegen: bool) -> dict:
    out = {"IPOPT (VM)": {"solver": "ipopt"}, "fatrop (VM)": {"solver": "fatrop"}}
    if codegen:
        out.update({"IPOPT (C)": {"solver": "ipopt", "codegen": True},
                    "fatrop (C)": {"solver": "fatrop", "codegen": True}})
    return out


def bench(name, problems, kw, ipopt, codegen: bool) -> list[str]:
    rows, stats = [], {}
    builds, ocps = {}, {}
    for cname, ckw in contestants(codegen).items():
        extra = {}
        if ipopt and ckw["solver"] == "ipopt":
            extra = {"ipopt": ipopt}
        elif ipopt and "obj_scaling_factor" in ipopt:      # the same objective scaling for fatrop
            extra = {"fatrop": {"obj_scaling_factor": ipopt["obj_scaling_factor"]}}
        t0 = time.perf_counter()
        ocps[cname] = OptimalControl(problems[0], **kw, **ckw, **extra)
        builds[cname] = time.perf_counter() - t0
    for pr in problems:
        bound = {c: (o if pr is problems[0] else o.bind(pr)) for c, o in ocps.items()}
        best = {}
        for sname, stages in starts(pr).items():
            ref = None
            for cname, ocp in bound.items():
                res, secs, its = run_start(ocp, stages)
                if cname == "IPOPT (VM)":
                    ref = (res, secs)
                st = stats.setdefault(cname, {"t": [], "ratio": [], "optimal": 0, "n": 0, "eq": 0, "lo": 0,
                                              "hi": 0, "its": []})
                st["t"].append(secs)
                st["ratio"].append(secs / ref[1])
                st["its"].append(its)
                st["n"] += 1
                st["optimal"] += res.status == "optimal"
                J, J0 = res.cost.total, ref[0].cost.total
                rel = (J - J0) / abs(J0) if np.isfinite(J) and np.isfinite(J0) else np.nan
                st["eq" if abs(rel) <= REL else ("lo" if rel < 0 else "hi")] += 1
                if res.success and np.isfinite(J):
                    best[cname] = min(best.get(cname, np.inf), J)
        for cname in bound:
            b0, b = best.get("IPOPT (VM)", np.nan), best.get(cname, np.nan)
            stats[cname].setdefault("best", []).append((b - b0) / abs(b0))
    for cname, st in stats.items():
        best = np.array(st["best"])
        rows.append(f"| {name} | {cname} | {builds[cname]:.2f} | {1e3 * statistics.median(st['t']):.1f} | "
                    f"{statistics.median(st['ratio']):.2f} | {int(statistics.median(st['its']))} | "
                    f"{st['optimal']}/{st['n']} | {st['eq']} / {st['lo']} / {st['hi']} | "
                    f"{np.nanmax(np.abs(best)) if np.isfinite(best).any() else float('nan'):.1e} |")
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=2)
    ap.add_argument("--codegen", action="store_true")
    ap.add_argument("--only", default="")
    args = ap.parse_args(argv)
    print(f"Machine: {platform.machine()}, {platform.processor() or 'see lscpu'}; Python "
          f"{platform.python_version()}, casadi {ca.__version__}; {datetime.date.today()}")
    print(f"Command: python benchmarks/optimal_solvers.py --targets {args.targets}"
          f"{' --codegen' if args.codegen else ''}{' --only ' + args.only if args.only else ''}\n")
    print("| problem | contestant | build [s] | solve per start, median [ms] | ratio to IPOPT (VM) | iterations "
          "| optimal | cost vs IPOPT's from the same start: equal / lower / higher | best-of-starts rel. diff |")
    print("|---|---|---:|---:|---:|---:|---|---|---:|")
    only = {s for s in args.only.split(",") if s}
    for path in sorted((ROOT / "problems").glob("*.yaml")):
        if only and not any(o in path.stem for o in only):
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                spec = spec_nlps(path, args.targets)
            except Exception as exc:           # a plant whose optional dependency is missing
                print(f"| {path.stem} | skipped: {type(exc).__name__}: {exc!s:.80} | | | | | | | |")
                continue
            if spec is None:
                continue
            for row in bench(*spec, args.codegen):
                print(row, flush=True)


if __name__ == "__main__":
    main()

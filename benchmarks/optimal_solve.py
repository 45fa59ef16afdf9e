"""Benchmark: the reference-optimum NLP (hocp.optimal) on the bundled small problems.

For point_mass (unbounded and with |f| <= 0.7) and redundant_sum, horizon 100, dt 0.01,
built in Python exactly like tests/optimal/test_optimal.py, time

- building the solver (``OptimalControl(...)``: transcription + casadi nlpsol setup),
- the IPOPT solve from the zero initial guess (``solve_time_s``),
- the TVLQR feedback design about the optimum (``optimal_feedback``),

with ``expand=True`` (SX) and ``expand=False`` (MX), median of ``--repeats`` runs, and print
a markdown table. Run:  python benchmarks/optimal_solve.py [--repeats 7]
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import casadi as ca  # noqa: E402

from hocp.optimal import OptimalControl, optimal_feedback  # noqa: E402

STEPS, DT = 100, 0.01


# the very problems of tests/optimal/test_optimal.py (horizon 100, dt 0.01)
from test_optimal import point_mass_problem, redundant_sum_problem  # noqa: E402


PROBLEMS = {
    "point_mass": lambda: point_mass_problem(),
    "point_mass, abs(f) <= 0.7": lambda: point_mass_problem(0.7),
    "redundant_sum": lambda: redundant_sum_problem(),
}


def bench(make, expand: bool, repeats: int) -> dict:
    builds, solves, designs, res = [], [], [], None
    for _ in range(repeats):
        pr = make()
        t0 = time.perf_counter()
        oc = OptimalControl(pr, expand=expand)
        builds.append(time.perf_counter() - t0)
        res = oc.solve()
        solves.append(res.solve_time_s)
        t0 = time.perf_counter()
        optimal_feedback(pr, res)
        designs.append(time.perf_counter() - t0)
    return {"build": statistics.median(builds), "solve": statistics.median(solves),
            "design": statistics.median(designs), "result": res}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    print(f"Machine: {platform.machine()}, {cpu_name()}, "
          f"{os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}; "
          f"Python {platform.python_version()}, casadi {ca.__version__}")
    print(f"Command: python benchmarks/optimal_solve.py --repeats {args.repeats} "
          f"(median of {args.repeats}; horizon {STEPS}, dt {DT}, zero initial guess, IPOPT with "
          f"MUMPS, hocp defaults tol 1e-10, obj_scaling 1/dt)\n")
    print("| problem | expand | build [ms] | solve [ms] | iterations | status | cost | "
          "feedback design [ms] |")
    print("|---|---|---:|---:|---:|---|---:|---:|")
    for name, make in PROBLEMS.items():
        for expand in (True, False):
            b = bench(make, expand, args.repeats)
            r = b["result"]
            print(f"| {name} | {expand} | {1e3 * b['build']:.1f} | {1e3 * b['solve']:.2f} | "
                  f"{r.iterations} | {r.status} | {r.cost.total:.10g} | {1e3 * b['design']:.1f} |")


if __name__ == "__main__":
    main()

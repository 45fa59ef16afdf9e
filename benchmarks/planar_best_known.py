"""Issue 22's deterministic yardstick on arms a user writes: is the reported optimum within 1%
of the best optimum known for the problem, and does any controller beat it?

The cases are kept outside the project (so the search cannot be tuned to them): a JSON of
best-known optima (``{"cases": [{"n", "r", "target", "best_cost", ...}, ...]}``, found by a
long independent search) and a directory of specs ``planar{n}_r{r}.yaml`` (planar n-link arm
reaches in the style of problems/planar_arm_reach.yaml, 8 targets each). Every spec is run as
a user would, ``hocp run SPEC`` with its controllers at their defaults (the hierarchy's
``design: auto``, the optimum's search), deterministic only (``noise.sigma=0``).

    python benchmarks/planar_best_known.py BEST.json SPECS_DIR --out DIR [--arms 3,4,5] [--r 2e-4,1e-3]

Prints, per spec and overall, the optimum's and the hierarchy's cost against the best known,
the counts within 1% (optimum) and 30% (hierarchy), and any controller below the optimum.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def run_spec(spec: Path, out: Path) -> tuple[dict, float, int]:
    cmd = [sys.executable, "-m", "hocp", "run", str(spec), "--out", str(out), "--force", "--quiet",
           "--set", "noise.sigma=0", "--set", "controllers[0]={type: hierarchical, label: hierarchical}"]
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, capture_output=True, text=True).returncode
    secs = time.perf_counter() - t0
    return json.loads((out / "summary.json").read_text()), secs, rc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("best", type=Path)
    ap.add_argument("specs", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--arms", default="3,4,5")
    ap.add_argument("--r", default="2e-4,1e-3")
    ap.add_argument("--report-only", action="store_true", help="read the runs already in --out")
    a = ap.parse_args(argv)
    cases = json.loads(a.best.read_text())["cases"]
    best = {(int(c["n"]), float(c["r"]), int(c["target"])): float(c["best_cost"]) for c in cases}
    tot = {"cases": 0, "within_1pct": 0, "beaten": 0, "hier_30pct": 0}
    for n in (int(v) for v in a.arms.split(",")):
        for r in a.r.split(","):
            spec, out = a.specs / f"planar{n}_r{r}.yaml", a.out / f"{n}_{r}"
            if a.report_only:
                summary, secs, rc = json.loads((out / "summary.json").read_text()), float("nan"), -1
            else:
                summary, secs, rc = run_spec(spec, out)
            rows, within, beaten, hier = [], 0, 0, 0
            for i, t in enumerate(summary["targets"]):
                c = t["controllers"]
                o = c["optimal"]["cost_total"]
                h = c["hierarchical"]["cost_total"]
                b = best[(n, float(r), i)]
                below = [k for k, e in c.items() if k != "optimal" and e["cost_total"] is not None
                         and e["cost_total"] < o * (1 - 1e-6)]
                within += o <= 1.01 * b
                beaten += bool(below)
                hier += h is not None and h <= 1.3 * b
                rows.append(f"{o / b - 1:+.2%}/{(h / b - 1) if h is not None else float('nan'):+.0%}")
            tot["cases"] += len(rows)
            tot["within_1pct"] += within
            tot["beaten"] += beaten
            tot["hier_30pct"] += hier
            print(f"n={n} r={r}: optimum within 1% of best {within}/{len(rows)}; hierarchy within 30% "
                  f"{hier}/{len(rows)}; targets with a controller below the optimum {beaten}; "
                  f"{secs:.0f} s, exit {rc}")
            print("   optimum/hierarchy vs best per target:", " ".join(rows))
    print(f"all: optimum within 1% of the best known on {tot['within_1pct']}/{tot['cases']}; "
          f"hierarchy within 30% on {tot['hier_30pct']}/{tot['cases']}; "
          f"a controller below the optimum on {tot['beaten']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

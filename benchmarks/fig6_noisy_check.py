"""Figure 6 under noise, judged by an independent yardstick: a ``hocp run`` of
problems/fig6_arm_reaching.yaml against the independent noise-aware iLQG of
benchmarks/independent_noisy_reference.py, on the same 40 evaluation draws per target
(seed [2005, target]).

Per target: hocp's reference under noise (its Monte Carlo mean), the independent one's, their
ratio with the standard error of the paired difference, hocp's predicted E[J] against its
Monte Carlo mean, the candidate hocp chose; then each hierarchy's noisy gap to the independent
reference per target, their mean and the ratio of the means.

    python benchmarks/independent_noisy_reference.py --out /tmp/fig6_ref.json     # ~20-30 min
    hocp run problems/fig6_arm_reaching.yaml --out /tmp/f6 --force --quiet
    python benchmarks/fig6_noisy_check.py /tmp/f6 /tmp/fig6_ref.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a hocp run directory of problems/fig6_arm_reaching.yaml")
    ap.add_argument("independent", help="the JSON of benchmarks/independent_noisy_reference.py")
    args = ap.parse_args(argv)
    s = json.loads((Path(args.run) / "summary.json").read_text())["study"]
    z = np.load(Path(args.run) / "trajectories.npz")
    ref = json.loads(Path(args.independent).read_text())["targets"]
    n = len(s["targets"])
    ours = s["cost_noisy_per_target"]["optimal"]
    pred = s["optimal_nlp"]["predicted_noisy_cost"]
    print("| target | hocp | independent | ratio | s.e. of the paired difference | predicted / Monte Carlo - 1 | chosen |")
    print("|---|---:|---:|---:|---:|---:|---|")
    ratios = []
    for i in range(n):
        r = ref[str(i)]
        a, b = z["optimal/cost_noisy"][i], np.array(r["eval_costs"])
        ratios.append(ours[i] / r["eval_mean"])
        se = float(np.std(a - b, ddof=1) / np.sqrt(a.size) / b.mean())
        p = f"{pred[i] / ours[i] - 1:+.1%}" if pred[i] else "-"
        print(f"| {i} | {ours[i]:.4e} | {r['eval_mean']:.4e} | {ratios[-1]:.3f} | {se:.3f} | {p} | "
              f"{s['optimal_nlp']['feedback'][i]} |")
    print(f"\nwithin 3% of the independent reference on {sum(q <= 1.03 for q in ratios)} of {n} targets; "
          f"mean ratio {np.mean(ratios):.3f}\n")
    indep = [ref[str(i)]["eval_mean"] for i in range(n)]
    for c in ("y_p", "y_p_pd"):
        g = [s["cost_noisy_per_target"][c][i] / indep[i] - 1 for i in range(n)]
        print(f"{c}: noisy gap to the independent reference per target "
              f"{', '.join(f'{100 * x:+.0f}%' for x in g)}; mean {100 * np.mean(g):+.1f}%, ratio of the means "
              f"{100 * (np.mean(s['cost_noisy_per_target'][c]) / np.mean(indep) - 1):+.1f}%")
    print(f"\ndeterministic gaps {s['gap']}; study {s.get('seconds', float('nan')):.0f} s")


if __name__ == "__main__":
    main()

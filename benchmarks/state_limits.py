"""Whether the hierarchy keeps a model-file plant's joint ranges and velocity limits (issue 20).

Runs the hierarchical controllers of a spec (the optimum is left out: it has the state bounds
as NLP constraints) and reports, per controller over the deterministic and the noisy
rollouts of every target: the mean cost, the worst max |dq_i| / velocity limit_i, the worst
excursion of q outside its range (rad), the low level's fallbacks (steps) out of all steps,
and the digest of every rollout array (two runs equal to the bit have the same digest).

    python benchmarks/state_limits.py problems/arm7_reach.yaml [--set task.lowlevel.state_bounds=none]
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import time

import numpy as np

from hocp.runner import run_study
from hocp.spec.loader import load_study


def _limits(plant):
    n = plant.n_x // 2
    return n, plant.x_lb[:n], plant.x_ub[:n], plant.x_ub[n:]


def measure(path: str, overrides: list[str]) -> dict:
    study = load_study(path, overrides)
    keep = [c for c in study.controllers if c.type == "hierarchical"]
    study = dataclasses.replace(study, controllers=keep)
    t0 = time.perf_counter()
    res = run_study(study)
    wall = time.perf_counter() - t0
    plant = study.problems[0].plant
    n, qlo, qhi, vmax = _limits(plant)
    out = {"wall_s": wall}
    digest = hashlib.sha256()
    for c in keep:
        rows = {}
        for kind, runs in (("det", res.rollouts), ("noisy", res.noisy)):
            ratio, excess, costs = 0.0, 0.0, []
            for ti, per in enumerate(runs):
                ro = per.get(c.label)
                if ro is None:
                    continue
                x = ro.x
                digest.update(np.ascontiguousarray(x).tobytes())
                digest.update(np.ascontiguousarray(ro.u).tobytes())
                with np.errstate(divide="ignore", invalid="ignore"):
                    r = np.abs(x[..., n:]) / vmax
                ratio = max(ratio, float(np.nanmax(np.where(np.isfinite(vmax), r, 0.0))))
                q = x[..., :n]
                exc = np.maximum(np.maximum(qlo - q, q - qhi), 0.0)
                excess = max(excess, float(np.nanmax(np.where(np.isfinite(exc), exc, 0.0))))
                costs.append(float(np.mean(ro.cost_state + ro.cost_control + ro.cost_terminal)))
            rows[kind] = {"max_dq_over_limit": ratio, "max_q_outside_range": excess,
                          "mean_cost": float(np.mean(costs)) if costs else None}
        entry = res.summary["controllers"][c.label]
        rows["status"] = entry.get("status")
        for kind, runs in (("det", res.rollouts), ("noisy", res.noisy)):
            fb: dict = {}
            for per in runs:
                ro = per.get(c.label)
                for k, v in ((ro.diagnostics.get("fallbacks") or {}) if ro is not None else {}).items():
                    fb[k] = fb.get(k, 0) + v
            rows[kind]["fallbacks"] = fb
            rows[kind]["steps"] = sum(per[c.label].x.shape[0] * (per[c.label].x.shape[1] - 1)
                                      for per in runs if per.get(c.label) is not None)
        out[c.label] = rows
    out["digest"] = digest.hexdigest()[:16]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    a = ap.parse_args()
    out = measure(a.spec, a.overrides)
    for k, v in out.items():
        print(k, v)


if __name__ == "__main__":
    main()

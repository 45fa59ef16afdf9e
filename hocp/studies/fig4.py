"""Figure 4 / Section 5.1: energy and noise sensitivity of five methods on planar
manipulators with n = 2..10 links (a 50,000-sample database per manipulator).

Per sample: the control energy ||tau||^2 (N^2 m^2) and the end-effector acceleration error
||pdd - pdd*|| (m/s^2) under tau (1 + sigma eps). Both are heavy-tailed: near singular
postures the torque that produces pdd* grows without bound, so the expected energy diverges
and the means at n = 2, 3 (all methods) and for impedance control (every n) move by orders of
magnitude with the seed. The **medians and interquartile ranges are the headline**; the
means are kept as secondary keys.

summary.json ``study``:

- ``energy_median[method][n]``, ``energy_iqr[method][n]`` = [25th, 75th percentile];
  ``accel_error_median``, ``accel_error_iqr``: the same for the error
- ``ranking[n]``: methods by median energy; ``ranking_accel_error[n]``: by median error
- secondary: ``energy_mean``, ``accel_error_mean`` (the paper's "averaged over the entire
  database"), ``ranking_by_mean_energy[n]``
- ``ns``, ``samples``, ``noise_sigma``, ``seed``, ``units``, ``seconds``

trajectories.npz: ``ns`` and per method ``{m}/energy_median``, ``{m}/energy_q25``,
``{m}/energy_q75``, ``{m}/energy_mean`` and the same for ``accel_error``. Figure ``fig4``:
(a) the manipulator family, (b) energy, (c) error.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..baselines import FIGURE4_STATISTICS
from ..errors import SpecError
from ..noise import MAX_SIGMA
from . import StudyOutput, StudyType, register_study

__all__ = ["LABELS", "UNITS", "STATISTICS", "figure4_statistics", "run"]

LABELS = {"moore_penrose": "Moore-Penrose", "dynamically_consistent": "dynamically consistent",
          "impedance": "impedance control", "operational_space": "operational space",
          "hierarchical": "hierarchical (eq. 54)"}
UNITS = {"energy": "N^2 m^2", "accel_error": "m/s^2"}
STATISTICS = FIGURE4_STATISTICS      # ("median", "q25", "q75", "mean")


def figure4_statistics(rng: np.random.Generator, ns: Sequence[int], size: int, noise_sigma: float,
                       *, delta: float, jdot: str, executor=None, progress=None) -> dict:
    """Median, quartiles and mean of energy and error per method and n:
    :func:`hocp.baselines.figure4_study` (one database, then one noise draw per n, shared by
    all methods; ``executor``: its link counts as units, the same numbers), its statistics
    keyed by this study's names. Returns {quantity: {statistic: {method: array over ns}}}
    and ``seconds``.
    """
    from ..baselines import figure4_study
    r = figure4_study(rng, ns, size, noise_sigma=noise_sigma, delta=delta, jdot=jdot,
                      executor=executor, progress=progress)
    return {"energy": r.statistics["energy"], "accel_error": r.statistics["error"], "seconds": r.seconds}


def _validate(o: dict) -> None:
    if not o["ns"] or any(not 2 <= n <= 10 for n in o["ns"]):
        raise SpecError("study.ns", f"link counts must lie in 2..10, found {o['ns']}")
    if len(set(o["ns"])) != len(o["ns"]):
        raise SpecError("study.ns", f"link counts must be distinct, found {o['ns']}")
    if o["samples"] < 4 or o["samples"] > 1_000_000:
        raise SpecError("study.samples", f"must be between 4 and 1e6, found {o['samples']}")
    if not 0 <= o["noise_sigma"] <= MAX_SIGMA:
        raise SpecError("study.noise_sigma", f"must lie in [0, {MAX_SIGMA:g}] (a multiple of the control), found {o['noise_sigma']}")
    if not 0 < o["delta"] <= 1:
        raise SpecError("study.delta", f"must lie in (0, 1] s, found {o['delta']}")
    if o["jdot"] not in ("compensate", "paper"):
        raise SpecError("study.jdot", f"expected compensate or paper, found {o['jdot']!r}")
    if o["seed"] < 0:
        raise SpecError("study.seed", f"must be >= 0, found {o['seed']}")


def _per_n(ns, d: dict) -> dict:
    return {m: {str(n): float(v[i]) for i, n in enumerate(ns)} for m, v in d.items()}


def _iqr(ns, lo: dict, hi: dict) -> dict:
    return {m: {str(n): [float(lo[m][i]), float(hi[m][i])] for i, n in enumerate(ns)} for m in lo}


def _ranking(ns, d: dict) -> dict:
    return {str(n): sorted(d, key=lambda m: d[m][i]) for i, n in enumerate(ns)}


def run(o: dict, progress=None, executor=None) -> StudyOutput:
    from ..progress import as_progress
    ns = [int(n) for n in o["ns"]]
    progress = as_progress(progress)
    progress.reset(len(ns), desc="fig4: manipulators", unit="n")
    st = figure4_statistics(np.random.default_rng(o["seed"]), ns, o["samples"], o["noise_sigma"],
                            delta=o["delta"], jdot=o["jdot"], executor=executor, progress=progress)
    e, a = st["energy"], st["accel_error"]
    study = {"ns": ns, "samples": o["samples"], "noise_sigma": o["noise_sigma"], "seed": o["seed"],
             "units": dict(UNITS),
             "energy_median": _per_n(ns, e["median"]), "energy_iqr": _iqr(ns, e["q25"], e["q75"]),
             "accel_error_median": _per_n(ns, a["median"]), "accel_error_iqr": _iqr(ns, a["q25"], a["q75"]),
             "ranking": _ranking(ns, e["median"]), "ranking_accel_error": _ranking(ns, a["median"]),
             "energy_mean": _per_n(ns, e["mean"]), "accel_error_mean": _per_n(ns, a["mean"]),
             "ranking_by_mean_energy": _ranking(ns, e["mean"]), "seconds": st["seconds"]}
    arrays = {"ns": np.array(ns)}
    for q in UNITS:
        for s in STATISTICS:
            for m, v in st[q][s].items():
                arrays[f"{m}/{q}_{s}"] = v
    from .fig4_figures import figure
    return StudyOutput(study=study, arrays=arrays, figures={"fig4": figure(study, LABELS)})


register_study(StudyType(
    name="fig4_manipulators",
    description="Section 5.1 / Figure 4: five control methods on planar n-link manipulators",
    defaults={"ns": [2, 3, 4, 5, 6, 7, 8, 9, 10], "samples": 50000, "noise_sigma": 0.1, "seed": 2005,
              "delta": 0.01, "jdot": "compensate"},
    run=run, validate=_validate))

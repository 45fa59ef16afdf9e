"""Figure 4 / Section 5.1: energy and noise sensitivity of five methods on planar
manipulators with n = 2..10 links (a 50,000-sample database per manipulator).

summary.json ``study``: ``energy[method][n]`` and ``accel_error[method][n]`` (means over
the database of ||tau||^2 and of ||pdd - pdd*|| under tau (1 + sigma eps)), their medians
``energy_median`` / ``accel_error_median``, ``ranking[n]`` (methods by mean energy) and
``seconds``.
"""
from __future__ import annotations

import numpy as np

from ..errors import SpecError
from . import StudyOutput, StudyType, register_study

LABELS = {"moore_penrose": "Moore-Penrose", "dynamically_consistent": "dynamically consistent",
          "impedance": "impedance control", "operational_space": "operational space",
          "hierarchical": "hierarchical (eq. 54)"}


def _validate(o: dict) -> None:
    if not o["ns"] or any(not 2 <= n <= 10 for n in o["ns"]):
        raise SpecError("study.ns", f"link counts must lie in 2..10, found {o['ns']}")
    if o["samples"] < 1 or o["samples"] > 1_000_000:
        raise SpecError("study.samples", f"must be between 1 and 1e6, found {o['samples']}")
    if o["noise_sigma"] < 0:
        raise SpecError("study.noise_sigma", "must be >= 0")
    if not o["delta"] > 0:
        raise SpecError("study.delta", "must be > 0")
    if o["jdot"] not in ("compensate", "paper"):
        raise SpecError("study.jdot", f"expected compensate or paper, found {o['jdot']!r}")


def _figures(res):
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for m in res.energy:
        axes[0].semilogy(res.ns, res.energy[m], "o-", label=LABELS[m])
        axes[1].plot(res.ns, res.error[m], "o-", label=LABELS[m])
    axes[0].set(xlabel="number of links n", ylabel="mean control energy ||tau||^2", title="Figure 4(b)")
    axes[1].set(xlabel="number of links n", ylabel="mean |pdd - pdd*| under 10% noise", title="Figure 4(c)")
    axes[1].set_ylim(0, max(3 * res.error["hierarchical"].max(), 1e-9))
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return {"fig4": fig}


def run(o: dict, progress=None, executor=None) -> StudyOutput:
    from ..baselines import figure4_study
    from ..progress import as_progress
    progress = as_progress(progress)
    progress.reset(len(o["ns"]), desc="fig4: manipulators", unit="n")
    rng = np.random.default_rng(o["seed"])
    res = figure4_study(rng, ns=o["ns"], size=o["samples"], noise_sigma=o["noise_sigma"],
                        delta=o["delta"], jdot=o["jdot"], executor=executor, progress=progress)
    per_n = lambda d: {m: {str(n): float(v[i]) for i, n in enumerate(res.ns)} for m, v in d.items()}  # noqa: E731
    ranking = {str(n): sorted(res.energy, key=lambda m: res.energy[m][i]) for i, n in enumerate(res.ns)}
    study = {"ns": list(res.ns), "samples": o["samples"], "noise_sigma": o["noise_sigma"],
             "energy": per_n(res.energy), "accel_error": per_n(res.error),
             "energy_median": per_n(res.energy_median), "accel_error_median": per_n(res.error_median),
             "ranking": ranking, "seconds": res.seconds}
    arrays = {"ns": np.array(res.ns)}
    for m in res.energy:
        arrays[f"{m}/energy"] = res.energy[m]
        arrays[f"{m}/accel_error"] = res.error[m]
    return StudyOutput(study=study, arrays=arrays, figures=_figures(res))


register_study(StudyType(
    name="fig4_manipulators",
    description="Section 5.1 / Figure 4: five control methods on planar n-link manipulators",
    defaults={"ns": [2, 3, 4, 5, 6, 7, 8, 9, 10], "samples": 50000, "noise_sigma": 0.1, "seed": 2005,
              "delta": 0.01, "jdot": "compensate"},
    run=run, validate=_validate))

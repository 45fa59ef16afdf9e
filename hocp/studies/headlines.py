"""Headline tables of the paper studies: the numbers docs/reproduction.md quotes, as rows.

``headline_rows(study_type, study_dict)`` returns a list of dicts (one row per controller or
method) that ``hocp run`` prints at the end of a study and writes to ``results.csv``, and
that ``hocp sweep`` collects into ``sweep.csv``. Controller rows use the column names of
:data:`hocp.results.COLUMNS` (``controller``, ``cost``, ``cost_noisy``, ``gap``,
``gap_noisy``, ``final_error``, ``seconds``) so sweeps of different studies read alike;
gaps are ratios (cost / cost_optimal - 1). Each function reads only the keys it names, so a
study that gains keys keeps its headline.
"""
from __future__ import annotations

__all__ = ["headline_rows", "fig4_headline", "fig5_headline", "fig6_headline", "fig7_headline", "HEADLINES"]


def _get(d: dict | None, key):
    return d.get(key) if isinstance(d, dict) else None


def fig6_headline(s: dict) -> list[dict]:
    """Per controller: cost, noisy cost, gap, noisy gap, final hand error (m); study seconds."""
    cost = s.get("cost") or {}
    return [{"controller": c, "cost": cost[c], "cost_noisy": _get(s.get("cost_noisy"), c),
             "gap": _get(s.get("gap"), c), "gap_noisy": _get(s.get("gap_noisy"), c),
             "final_error": _get(s.get("final_error"), c), "seconds": s.get("seconds")} for c in cost]


def fig5_headline(s: dict) -> list[dict]:
    """trivial / adapted / optimal: cost (eq. 57), gap, final error; the fit's r^2 and the
    cost reduction on every row."""
    pt = s.get("per_target") or {}
    rows = []
    for c in ("trivial", "adapted", "optimal"):
        cost = s.get(f"cost_{c}")
        if cost is None:
            continue
        fe = pt.get(f"final_error_{c}")
        rows.append({"controller": c, "cost": cost, "gap": s.get(f"gap_{c}") if c != "optimal" else None,
                     "final_error": sum(fe) / len(fe) if fe else None,
                     "cost_reduction": s.get("cost_reduction"), "r2_accel": s.get("r2_accel"),
                     "r2_cost": s.get("r2_cost"), "seconds": s.get("seconds")})
    return rows


def fig4_headline(s: dict) -> list[dict]:
    """Per method: median energy and acceleration error (the study's headline statistics; the
    means are heavy-tailed) at the smallest n >= 3 and the largest n."""
    ns = [int(n) for n in s.get("ns", [])]
    energy = s.get("energy_median") or s.get("energy")          # runs before the medians headline
    error = s.get("accel_error_median") or s.get("accel_error") or {}
    if not ns or not energy:
        return []
    picks = sorted({min([n for n in ns if n >= 3] or ns), max(ns)})
    rows = []
    for m, by_n in energy.items():
        row = {"controller": m}
        for n in picks:
            row[f"energy_median_n{n}"] = by_n.get(str(n))
        for n in picks:
            row[f"accel_error_median_n{n}"] = error.get(m, {}).get(str(n))
        row["seconds"] = s.get("seconds")
        rows.append(row)
    return rows


def fig7_headline(s: dict) -> list[dict]:
    """Optimal vs hierarchical gain: singular values, alignment, expected cost, hand error."""
    sv = s.get("singular_values") or [None] * 3
    rows = []
    for c in ("optimal", "hierarchical"):
        rows.append({"controller": c, "sigma_1": sv[0] if c == "optimal" else s.get("L_singular_value"),
                     "sigma_2": sv[1] if c == "optimal" else None,    # L = g K H has rank one
                     "cos_H": None if c == "optimal" else s.get("cos_H"),
                     "cos_K": None if c == "optimal" else s.get("cos_K"),
                     "expected_cost": _get(s.get("expected_cost"), c),
                     "hand_rms_error": _get(s.get("hand_rms_error"), c), "hand_std": _get(s.get("hand_std"), c),
                     "seconds": s.get("seconds")})
    return rows


HEADLINES = {"fig4_manipulators": fig4_headline, "fig5_adaptation": fig5_headline,
             "fig6_arm_reaching": fig6_headline, "fig7_synergies": fig7_headline}


def headline_rows(study_type: str, study: dict) -> list[dict]:
    """The headline rows of a study (a registered ``StudyType.headline`` first); [] if none."""
    from . import STUDIES
    st = STUDIES.get(study_type)
    fn = (st.headline if st is not None and st.headline is not None else None) or HEADLINES.get(study_type)
    if fn is None or not study:
        return []
    try:
        return fn(study)
    except (KeyError, TypeError, IndexError, AttributeError):
        return []       # a study dict of another shape (an older run): no headline rather than a crash

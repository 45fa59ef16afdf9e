"""docs/reproduction.md states numbers; rerunning its commands gives the same numbers.
The machine-readable block at the end of the document is the reference."""
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

import hocp

ROOT = Path(__file__).resolve().parent.parent
DOC = (ROOT / "docs" / "reproduction.md").read_text()
VALUES = yaml.safe_load(re.findall(r"## Machine-readable values\s+```yaml\n(.*?)```", DOC, re.S)[0])


def run(spec, overrides=()):
    return hocp.run_study(hocp.load_study(ROOT / "problems" / spec, list(overrides))).summary


def test_minimal_intervention_numbers():
    ref = VALUES["minimal_intervention"]
    c = run("minimal_intervention.yaml")["controllers"]
    ratio = c["optimal"]["var_redundant"] / c["optimal"]["var_task"]
    np.testing.assert_allclose(ratio, ref["var_redundant_over_task_optimal"], rtol=5e-3)
    np.testing.assert_allclose(c["drive_to_half"]["cost_control"] / c["hierarchical"]["cost_control"],
                               ref["energy_drive_to_half_over_hierarchical"], rtol=5e-3)
    assert abs(c["hierarchical"]["gap"] - ref["gap_hierarchical"]) < 1e-9


def test_point_mass_numbers():
    ref = VALUES["point_mass"]
    study = hocp.load_study(ROOT / "problems" / "point_mass.yaml")
    p = study.problems[0]
    d = hocp.Derivation(p.task, p.dt).at(p.x0, p.p)
    np.testing.assert_allclose(d["HB_tilde"], [[ref["HB_tilde"]]], rtol=1e-14)
    c = hocp.run_study(study).summary["controllers"]
    assert abs(c["hier_p_pd"]["gap"] - ref["gap_hier_p_pd"]) < 1e-8


@pytest.mark.slow
def test_fig4_numbers():
    ref = VALUES["fig4_manipulators"]
    s = run("fig4_manipulators.yaml")["study"]
    for key in ("energy_median", "accel_error_median", "energy_mean"):
        for m, v in ref[f"{key}_n10"].items():
            np.testing.assert_allclose(s[key][m]["10"], v, rtol=5e-3, err_msg=f"{key} {m}")


def test_fig7_numbers():
    ref = VALUES["fig7_synergies"]
    s = run("fig7_synergies.yaml")["study"]
    np.testing.assert_allclose(s["singular_values"][:2], ref["singular_values"][:2], rtol=1e-3)
    assert s["singular_values"][2] < 1e-9 * s["singular_values"][0]
    np.testing.assert_allclose([s["cos_H"], s["cos_K"]], [ref["cos_H"], ref["cos_K"]], atol=1e-4)


@pytest.mark.slow
def test_fig5_numbers():        # the same numbers are asserted in tests/studies/test_fig5.py (fast suite)
    ref = VALUES["fig5_adaptation"]
    s = run("fig5_adaptation.yaml")["study"]
    for k, v in ref.items():
        np.testing.assert_allclose(s[k], v, rtol=5e-3, err_msg=k)
    assert s["path_curvature"]["trivial"] < 1e-3 < s["path_curvature"]["adapted"]

"""Paper studies run from specs (small sizes here; the full runs are in docs/reproduction.md)."""
import json
from pathlib import Path

import numpy as np
import pytest

from hocp.cli import main

ROOT = Path(__file__).resolve().parents[2]


def test_fig4_small_study_orders_methods_as_the_paper(tmp_path, capsys):
    """Section 5.1: all methods coincide at n = 2; the hierarchical method has the lowest
    energy and the lowest noise-induced error once there is redundancy. Judged on the
    medians (the headline; the means are heavy-tailed), and on the means as well."""
    out = tmp_path / "f4"
    code = main(["run", str(ROOT / "problems" / "fig4_manipulators.yaml"), "--out", str(out), "--quiet",
                 "--set", "study.samples=3000", "--set", "study.ns=[2, 3, 6]"])
    assert code == 0, capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())["study"]
    for e, err in ((s["energy_median"], s["accel_error_median"]), (s["energy_mean"], s["accel_error_mean"])):
        vals2 = [e[m]["2"] for m in e]
        np.testing.assert_allclose(vals2, vals2[0], rtol=1e-6)
        for n in ("3", "6"):
            assert min(e, key=lambda m: e[m][n]) == "hierarchical"
            assert min(err, key=lambda m: err[m][n]) == "hierarchical"
            # dynamic methods beat the kinematic ones
            assert max(e["hierarchical"][n], e["operational_space"][n]) < min(
                e["moore_penrose"][n], e["dynamically_consistent"][n], e["impedance"][n])
    for n in ("3", "6"):
        assert s["ranking"][n][0] == s["ranking_accel_error"][n][0] == s["ranking_by_mean_energy"][n][0] == "hierarchical"
    assert s["units"] == {"energy": "N^2 m^2", "accel_error": "m/s^2"}
    assert (out / "fig4.png").exists() and (out / "fig4.pdf").exists()


@pytest.mark.slow
def test_fig4_medians_are_seed_stable_and_means_are_not():
    """Issue 11: the paper-size study (50,000 samples, n = 2..10) with seeds 2005 and 1: every
    median moves by less than 5% (measured: energy 3.4%, error 1.9%), while the impedance
    method's mean energy moves by more than 10x (measured 94x at n = 10) and the n = 2 means
    by more than 5x (measured 12.9x)."""
    from hocp.studies import STUDIES
    run = lambda seed: STUDIES["fig4_manipulators"].run({**STUDIES["fig4_manipulators"].defaults, "seed": seed}).study  # noqa: E731
    a, b = run(2005), run(1)
    for key in ("energy_median", "accel_error_median"):
        r = np.array([[b[key][m][n] / a[key][m][n] for n in a[key][m]] for m in a[key]])
        assert np.abs(np.log(r)).max() < np.log(1.05), key
    imp = b["energy_mean"]["impedance"]["10"] / a["energy_mean"]["impedance"]["10"]
    assert max(imp, 1 / imp) > 10
    two = b["energy_mean"]["hierarchical"]["2"] / a["energy_mean"]["hierarchical"]["2"]
    assert max(two, 1 / two) > 5
    for n in map(str, range(3, 11)):
        assert a["ranking"][n] == b["ranking"][n] and a["ranking_accel_error"][n] == b["ranking_accel_error"][n]


def test_study_spec_errors_have_key_paths(tmp_path, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text("study: {type: fig4_manipulators, ns: [1, 2]}\n")
    assert main(["validate", str(spec)]) == 2 and "study.ns" in capsys.readouterr().err
    spec.write_text("study: {type: fig4_manipulators, samples: many}\n")
    assert main(["validate", str(spec)]) == 2 and "study.samples" in capsys.readouterr().err
    spec.write_text("study: {type: fig4_manipulators, colour: red}\n")
    assert main(["validate", str(spec)]) == 2 and "study.colour" in capsys.readouterr().err
    spec.write_text("study: {type: fig99}\n")
    assert main(["validate", str(spec)]) == 2 and "study.type" in capsys.readouterr().err


def test_call_run_passes_executor_and_codegen_only_to_runs_that_take_them():
    """A study's ``run`` gets ``executor`` / ``codegen`` only if its signature names them; a
    run without an executor given workers warns that it runs serially."""
    from hocp.parallel import SerialExecutor
    from hocp.studies import StudyOutput, StudyType, call_run
    seen = []

    def full(o, progress=None, executor=None, codegen=False):
        seen.append(("full", executor, codegen))
        return StudyOutput(study={})

    def bare(o, progress=None):
        seen.append(("bare",))
        return StudyOutput(study={})

    ex = SerialExecutor()
    call_run(StudyType("a", "", {}, full), {}, None, ex, codegen=True)
    call_run(StudyType("a", "", {}, full), {}, None)
    call_run(StudyType("b", "", {}, bare), {}, None, ex, codegen=True)

    class Two:
        workers = 2
    with pytest.warns(UserWarning, match="runs serially"):
        call_run(StudyType("b", "", {}, bare), {}, None, Two(), codegen=True)
    assert seen == [("full", ex, True), ("full", None, False), ("bare",), ("bare",)]


def test_a_study_spec_loads_as_a_paper_study_with_typed_fields():
    from hocp.spec import PaperStudy, Study, load_study
    root = Path(__file__).resolve().parents[2] / "problems"
    s = load_study(root / "fig6_arm_reaching.yaml")
    assert isinstance(s, PaperStudy) and not isinstance(s, Study)
    assert s.type == "fig6_arm_reaching" and s.seed == s.options["seed"] == 2005 and s.codegen is False
    assert not hasattr(s, "controllers")
    p = load_study(root / "point_mass.yaml")
    assert isinstance(p, Study) and p.seed == p.noise.seed


def test_run_study_hands_a_paper_studys_codegen_to_its_run(monkeypatch):
    """``hocp run --codegen`` sets PaperStudy.codegen; run_study hands it (a typed field, no
    option key) to the study's run, whose options stay the validated ones."""
    from hocp.runner import run_study
    from hocp.spec import PaperStudy
    from hocp.spec.settings import OutputSettings
    from hocp.studies import STUDIES, StudyOutput, StudyType
    seen = {}

    def run(o, progress=None, codegen=False):
        seen.update(options=dict(o), codegen=codegen)
        return StudyOutput(study={"n": 1})
    monkeypatch.setitem(STUDIES, "probe", StudyType("probe", "a probe", {"a": 1}, run))
    st = PaperStudy(name="p", description="", spec={}, type="probe", options={"a": 1}, outputs=OutputSettings())
    st.codegen = True
    res = run_study(st)
    assert seen == {"options": {"a": 1}, "codegen": True}
    assert res.summary["study_type"] == "probe" and res.summary["study"] == {"n": 1} and not res.failed

"""The hocp command: end-to-end runs of bundled problems, exit codes, atomic outputs."""
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hocp.cli import main

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = ROOT / "problems"


def run(args, capsys=None):
    code = main([str(a) for a in args])
    out = capsys.readouterr() if capsys else None
    return code, out


def test_run_minimal_intervention_end_to_end(tmp_path, capsys):
    out = tmp_path / "mi"
    code, io = run(["run", PROBLEMS / "minimal_intervention.yaml", "--out", out, "--quiet",
                    "--set", "noise.rollouts=150"], capsys)
    assert code == 0, io.err
    s = json.loads((out / "summary.json").read_text())
    assert s["problem"] == "minimal_intervention" and s["failed"] is False
    assert s["spec"]["noise"]["rollouts"] == 150            # resolved spec with the override
    assert {"hocp", "casadi", "clarabel"} <= set(s["versions"]) and s["seed"] == 1
    h, half = s["controllers"]["hierarchical"], s["controllers"]["drive_to_half"]
    for e in (h, half):
        for k in ("cost_total", "cost_state", "cost_control", "final_error", "status", "solve_time_s",
                  "var_task", "var_redundant"):
            assert k in e, k
    assert h["var_redundant"] > h["var_task"]
    assert h["cost_control"] < half["cost_control"]
    z = np.load(out / "trajectories.npz")
    assert z["hierarchical/x"].shape == (101, 2) and z["hierarchical/x_noisy"].shape == (150, 101, 2)
    assert list(z["state_names"]) == ["x1", "x2"]
    assert (out / "comparison.png").stat().st_size > 1000 and (out / "ucm.png").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no temp dirs left


def test_run_point_mass_and_refuse_existing_dir(tmp_path, capsys):
    out = tmp_path / "pm"
    assert run(["run", PROBLEMS / "point_mass.yaml", "--out", out, "--quiet"], capsys)[0] == 0
    before = (out / "summary.json").read_text()
    code, io = run(["run", PROBLEMS / "point_mass.yaml", "--out", out, "--quiet"], capsys)
    assert code == 2 and "--force" in io.err and (out / "summary.json").read_text() == before
    assert run(["run", PROBLEMS / "point_mass.yaml", "--out", out, "--quiet", "--force",
                "--set", "parameters.target=2.0"], capsys)[0] == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["spec"]["parameters"]["target"] == 2.0
    c = s["controllers"]
    assert set(c) == {"hier_p", "hier_p_pd", "optimal"} and c["optimal"]["status"] == "optimal"
    assert abs(c["hier_p_pd"]["final_error"]) < 0.1 and abs(c["hier_p"]["final_error"]) < 0.1
    # no redundancy and y = [p; pd] with pdd = v: the hierarchy is the optimum (issue 4)
    assert abs(c["hier_p_pd"]["gap"]) < 1e-6
    # y = p is far from optimal on the point mass (its velocity oscillates, see the spec)
    assert c["hier_p"]["gap"] > 10


def test_show_json_point_mass(capsys):
    code, io = run(["show", PROBLEMS / "point_mass.yaml", "--json"], capsys)
    assert code == 0
    d = json.loads(io.out)
    np.testing.assert_allclose(d["T"], [[1, 0.005], [0, 1]])
    np.testing.assert_allclose(d["HB_tilde"], [[0.005]])
    assert d["compatibility"]["rank_HB"] == 0 and d["compatibility"]["rank_HB_tilde"] == 1
    assert d["compatibility"]["predictive"] is True and d["lowlevel_form"] == "explicit"
    # condition 36 (linear h): a = [v; 0] with y = p violates it (H a = v varies along null(H))
    assert d["condition_35"]["condition"] == "36" and d["condition_35"]["holds"] is False
    code, io = run(["show", PROBLEMS / "minimal_intervention.yaml", "--json"], capsys)
    assert json.loads(io.out)["condition_35"]["holds"] is True      # H a = 0 for the redundant sum


REPRS = ("DM(", "array(", "np.", "float64", "Function(", "SX(")


def _leaves(d):
    if isinstance(d, dict):
        for v in d.values():
            yield from _leaves(v)
    elif isinstance(d, list):
        for v in d:
            yield from _leaves(v)
    else:
        yield d


def _matrix_block(lines: list, key: str) -> tuple[list, list]:
    """The header line and the rows of the table printed under ``key: R x C (...)``."""
    i = next(i for i, ln in enumerate(lines) if ln.strip().startswith(f"{key}: "))
    n_rows = int(lines[i].split(":")[1].split("x")[0])
    return lines[i + 1], lines[i + 2:i + 2 + n_rows]


def test_show_prints_plain_aligned_numbers(capsys):
    """hocp show: no numpy / CasADi reprs; matrices as aligned tables labelled by signal
    names whose numbers are the JSON's (6 significant digits); --json numbers are numbers."""
    code, io = run(["show", PROBLEMS / "planar_arm_reach.yaml"], capsys)
    assert code == 0 and not [r for r in REPRS if r in io.out], io.out
    text = io.out.splitlines()
    code, io = run(["show", PROBLEMS / "planar_arm_reach.yaml", "--json"], capsys)
    assert code == 0 and not [r for r in REPRS if r in io.out]
    d = json.loads(io.out)
    assert all(isinstance(v, (str, int, float, bool)) or v is None for v in _leaves(d))
    assert isinstance(d["condition_35"]["relative_violation"], float)
    assert all(isinstance(v, float) for row in d["H"] for v in row)
    for key, rows, cols in (("H", "outputs", "states"), ("B_tilde", "states", "controls")):
        header, body = _matrix_block(text, key)
        assert header.split() == d[cols] and [r.split()[0] for r in body] == d[rows]
        np.testing.assert_allclose([[float(c) for c in r.split()[1:]] for r in body], d[key], rtol=1e-5, atol=1e-12)
        ends = {tuple(m.end() for m in re.finditer(r"\S+", ln))[-len(d[cols]):] for ln in [header] + body}
        assert len(ends) == 1, f"{key}: columns not aligned\n" + "\n".join([header] + body)
    assert any(ln.strip() == "relative_violation: 0.538482" for ln in text)
    i = next(i for i, ln in enumerate(text) if ln.strip().startswith("x0:"))
    assert text[i + 1].split() == d["states"] and [float(c) for c in text[i + 2].split()] == d["x0"]


def test_plain_turns_numpy_and_casadi_values_into_python_numbers():
    import casadi as ca
    from hocp.cli.show import format_number, plain, show_json
    v = {"dm": ca.DM([[1, 2], [3, -0.0]]), "f": np.float64(2.5), "b": np.bool_(True), "i": np.int64(3),
         "a": np.array([1.0, np.nan, np.inf]), (1, 2): ("x", None)}
    assert plain(v, finite_only=True) == {"dm": [[1.0, 2.0], [3.0, 0.0]], "f": 2.5, "b": True, "i": 3,
                                          "a": [1.0, None, None], "(1, 2)": ["x", None]}
    assert [type(x) for x in plain(v)["a"]] == [float] * 3
    assert json.loads(show_json(v))["a"] == [1.0, None, None]
    assert [format_number(x) for x in (0.005, -0.0, 1e-8, 3, 0.73489123456, True, float("nan"))] == \
        ["0.005", "0", "1e-08", "3", "0.734891", "true", "nan"]


def test_validate_list_and_bad_spec(tmp_path, capsys):
    assert run(["validate", PROBLEMS / "minimal_intervention.yaml"], capsys)[0] == 0
    code, io = run(["list"], capsys)
    assert code == 0 and "minimal_intervention " in io.out and "point_mass " in io.out
    bad = tmp_path / "bad.yaml"
    bad.write_text((PROBLEMS / "point_mass.yaml").read_text().replace("h: {pos: p}", "h: {pos: pp}"))
    code, io = run(["validate", bad], capsys)
    assert code == 2 and "task.h.pos: unknown name 'pp'" in io.err and "Traceback" not in io.err
    out = tmp_path / "never"
    code, io = run(["run", bad, "--out", out], capsys)
    assert code == 2 and not out.exists()


def test_console_script_subprocess(tmp_path):
    """The installed entry point: exit code 2 and one line on stderr for a missing file."""
    r = subprocess.run([sys.executable, "-m", "hocp.cli", "validate", str(tmp_path / "nope.yaml")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr


def test_targets_list_runs_once_per_target_and_reports_mean(tmp_path, capsys):
    out = tmp_path / "t"
    code, io = run(["run", PROBLEMS / "point_mass.yaml", "--out", out, "--set", "targets=[{target: 0.5}, {target: 1.5}]",
                    "--set", "noise.rollouts=10"], capsys)
    assert code == 0 and io.err == ""            # stderr is not a terminal: no progress bar
    s = json.loads((out / "summary.json").read_text())
    per = [t["controllers"]["hier_p_pd"]["cost_total"] for t in s["targets"]]
    assert [t["params"]["target"] for t in s["targets"]] == [0.5, 1.5]
    assert per[0] < per[1]                        # the farther target costs more
    np.testing.assert_allclose(s["controllers"]["hier_p_pd"]["cost_total"], np.mean(per))
    z = np.load(out / "trajectories.npz")
    np.testing.assert_allclose(z["target1/hier_p_pd/y"][-1, 0], 1.5, atol=0.02)


def test_solver_failure_exits_3_and_writes_marked_results(tmp_path, capsys):
    out = tmp_path / "fail"
    code, io = run(["run", ROOT / "tests" / "specs" / "good" / "cart_pendulum.yaml", "--out", out, "--quiet",
                    "--set", "controllers=[{type: hierarchical, label: h}, "
                             "{type: optimal, label: optimal, ipopt: {max_iter: 2}}]"], capsys)
    assert code == 3 and "failed" in io.err
    s = json.loads((out / "summary.json").read_text())
    assert s["failed"] is True and s["controllers"]["optimal"]["status"] == "max-iterations"
    assert "Maximum_Iterations_Exceeded" in s["controllers"]["optimal"]["message"]
    h = s["controllers"]["h"]                                # the others are still reported: this
    assert h["cost_total"] is not None and h["status"] != "error"   # hierarchy misses the target
    assert h["status"] == "unreached" and "misses its target" in h["message"], h["message"]


@pytest.mark.parametrize("spec", sorted(PROBLEMS.glob("*.yaml")) + sorted((ROOT / "tests" / "specs" / "good").glob("*.yaml")),
                         ids=lambda p: p.stem)
def test_show_works_for_every_spec(spec, capsys):
    code, io = run(["show", spec, "--json"], capsys)
    assert code == 0, io.err
    d = json.loads(io.out)
    if "study_type" in d:
        assert d["options"] and d["description"]
        return
    assert d["n_y"] == len(d["outputs"]) and len(d["H"]) == d["n_y"] and len(d["H"][0]) == d["n_x"]


def test_fitted_model_and_trajopt_from_yaml(tmp_path, capsys):
    """model: {fitted: ...} fits eq. 58 on an earlier controller's rollouts; design: trajopt
    optimises v through the augmented plant (eq. 37); with y = [p; pd] on a non-redundant
    2-link arm the implicit hierarchy reaches the NLP optimum."""
    out = tmp_path / "fit"
    code, io = run(["run", ROOT / "tests" / "specs" / "good" / "manipulator_fit_trajopt.yaml", "--out", out,
                    "--quiet", "--debug"], capsys)
    assert code == 0, io.err
    c = json.loads((out / "summary.json").read_text())["controllers"]
    assert all(e["status"] == "optimal" for e in c.values())
    fit = c["adapted"]["fit"]
    assert fit["fitted_outputs"] == ["vx", "vy"] and fit["variance_explained"]["px"] == 1.0
    assert fit["samples"] == 20 * 100 and 0.5 < fit["variance_explained_pooled"] <= 1.0
    assert abs(c["implicit"]["gap"]) < 1e-3
    assert c["trivial"]["gap"] > 1.0          # the trivial point-mass high level is far from optimal here
    # noise_aware: true designs the gains for the spec's noise.sigma; the nominal is unchanged
    assert c["implicit_ilqg"]["gains_noise_sigma"] == c["optimal"]["gains_noise_sigma"] == 0.3
    assert c["implicit"]["gains_noise_sigma"] == 0.0
    assert c["implicit_ilqg"]["cost_total"] == pytest.approx(c["implicit"]["cost_total"], rel=1e-12)
    assert c["implicit_ilqg"]["noisy"]["cost_total"] != c["implicit"]["noisy"]["cost_total"]
    # the path folds the elbow through q2 = pi: the implicit hierarchies' X nears singular
    from hocp.cli.run import print_table as _print_table
    assert c["implicit"]["lowlevel"]["min_singular_ratio"] < 1e-2 < c["trivial"]["lowlevel"]["min_singular_ratio"]
    capsys.readouterr()
    _print_table(json.loads((out / "summary.json").read_text()))
    notes = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("note:")]
    assert [n.split(":")[1].strip() for n in notes] == ["implicit", "implicit_ilqg"]


def test_debug_flag_after_the_subcommand(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("plant: {builtin: nope}\ntask: {h: {y: 1}}\nhorizon: {steps: 1, dt: 1}\nx0: [0]\n")
    with pytest.raises(Exception, match="nope"):
        main(["validate", str(bad), "--debug"])


def test_killed_run_leaves_no_output_dir(tmp_path):
    """hocp run writes into a temporary directory and renames it at the end (issue 5)."""
    import signal
    import time
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "hocp.cli", "run", str(PROBLEMS / "fig4_manipulators.yaml"),
                             "--out", str(out), "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(3.0)
    assert proc.poll() is None, "the study finished too early for this test"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert not out.exists()
    # SIGTERM: same result, a one-line message, exit 130
    proc = subprocess.Popen([sys.executable, "-m", "hocp.cli", "run", str(PROBLEMS / "fig4_manipulators.yaml"),
                             "--out", str(out), "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "interrupted" in err and not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_exponent_floats_are_numbers_in_specs_and_overrides(tmp_path, capsys):
    """YAML 1.1 (PyYAML's default) reads 1e-2 as a string; hocp's loader reads it as YAML 1.2
    does, in files and in --set, and leaves quoted strings strings."""
    from hocp.spec import load_study
    from hocp.spec.loader import _yaml
    assert _yaml("[1e-9, 2E3, -2.5e+3, 1.0e-5, .5, 3]") == [1e-9, 2000.0, -2500.0, 1e-5, 0.5, 3]
    assert _yaml("'1e-3'") == "1e-3" and _yaml("e5") == "e5"
    spec = tmp_path / "s.yaml"
    spec.write_text("plant: {builtin: point_mass}\ntask: {h: {pos: p}}\nhorizon: {steps: 10, dt: 1e-2}\n"
                    "x0: [0, 0]\ncost: {R: 1e-3}\n")
    st = load_study(spec, ["horizon.dt=5e-3"])
    assert st.problems[0].dt == 0.005
    assert main(["validate", str(spec)]) == 0, capsys.readouterr().err

"""Issue 12: parallel runs (identical to serial), sweeps with --resume, results read back,
controllers saved and reloaded, headline tables, progress. One 2-worker LocalCluster on
127.0.0.1 serves every Dask test of this module (it takes a few seconds to start)."""
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import hocp
from hocp.cli import main
from hocp.errors import SolverError, SpecError
from hocp.parallel import DaskExecutor, SerialExecutor, UnitError
from hocp.results import format_gap, format_rows, read_csv, results_table
from hocp.runner import run_study

ROOT = Path(__file__).resolve().parent.parent
PROBLEMS = ROOT / "problems"
MANIP = ROOT / "tests" / "specs" / "good" / "manipulator_fit_trajopt.yaml"
#: The spec's two trajopt controllers on the explicit point-mass model instead of the implicit
#: one (eq. 37): on main at 2b65494 the implicit designs' rollouts diverge at step 43 on this
#: arm (tests/cli/test_cli.py::test_fitted_model_and_trajopt_from_yaml fails there too), and this
#: module tests running, reading back and reloading, not that design. Still: reduced LQ,
#: fitted model, trajectory optimisation (deterministic and noise-aware gains), optimum
#: started from a trajopt controller.
MANIP_BASE = ["controllers[2]={type: hierarchical, label: implicit, design: trajopt, trajopt: {max_iter: 30}}",
              "controllers[3]={type: hierarchical, label: implicit_ilqg, design: trajopt, trajopt: {max_iter: 30}, "
              "noise_aware: true}"]
#: two targets, fewer rollouts: still exercises the fitted model (pooled over targets), the
#: optimum's init from another controller, trajopt, noise and common random numbers
MANIP_SETS = MANIP_BASE + ["targets=[{tx: 0.55, ty: 0.45}, {tx: 0.5, ty: 0.5}]", "noise.rollouts=6"]
TIMING = ("design_time_s", "rollout_time_s", "solve_time_s", "mean_step_time_s", "seconds")


def _untimed(obj):
    """A summary without wall-clock times (the only numbers allowed to differ)."""
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if k not in TIMING}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def cluster():
    ex = DaskExecutor(workers=2)
    assert all(addr.startswith("tcp://127.0.0.1:") for addr in ex.client.scheduler_info()["workers"])
    yield ex
    ex.close()


def _fail_on_three(ctx, item, progress=None):
    if item == 3:
        raise SolverError(f"unit {item} diverged (offset {ctx['offset']})")
    return item + ctx["offset"]


@pytest.mark.parametrize("which", ["serial", "dask"])
def test_failing_unit_is_named_and_the_others_finish(which, request):
    ex = SerialExecutor() if which == "serial" else request.getfixturevalue("cluster")
    seen = {}
    with pytest.raises(UnitError) as err:
        ex.map(_fail_on_three, range(5), context={"offset": 10}, names=[f"target {i}" for i in range(5)],
               on_result=lambda i, v: seen.__setitem__(i, v))
    assert "1 of 5" in str(err.value) and "target 3: SolverError: unit 3 diverged (offset 10)" in str(err.value)
    assert seen == {0: 10, 1: 11, 2: 12, 4: 14}          # every other unit ran and was handed over


def test_dask_run_is_bit_identical_to_serial(cluster):
    serial = run_study(hocp.load_study(MANIP, MANIP_SETS), save_controllers=True)
    par = run_study(hocp.load_study(MANIP, MANIP_SETS), executor=cluster, save_controllers=True)
    assert _untimed(par.summary) == _untimed(serial.summary)
    assert set(par.arrays) == set(serial.arrays)
    for k, v in serial.arrays.items():
        assert np.array_equal(par.arrays[k], v), k
    assert set(par.controllers) == set(serial.controllers) and len(par.controllers) == 12   # + 2 optima's .noisy
    assert par.summary["targets"][1]["controllers"]["adapted"]["fit"] == serial.summary["targets"][1][
        "controllers"]["adapted"]["fit"]


def test_dask_fig4_and_fig7_studies_identical_to_serial(cluster):
    from hocp.studies import STUDIES
    o4 = {**STUDIES["fig4_manipulators"].defaults, "ns": [2, 3, 5], "samples": 2000}
    a, b = (STUDIES["fig4_manipulators"].run(o4, None, executor=ex).study for ex in (None, cluster))
    assert _untimed(a) == _untimed(b) and a["energy_median"]["hierarchical"]["5"] > 0
    o7 = {**STUDIES["fig7_synergies"].defaults, "rollouts": 4, "horizon": 1.0, "cost_targets": 2,
          "dt_sweep": [0.005, 0.02]}
    a, b = (STUDIES["fig7_synergies"].run(o7, None, executor=ex).study for ex in (None, cluster))
    assert _untimed(a["singular_values_by_dt"]) == _untimed(b["singular_values_by_dt"])
    assert set(a["singular_values_by_dt"]) == {"0.005", "0.01", "0.02"}


@pytest.mark.slow     # moved from the default suite to keep it under 5 minutes (2026-12-25)
def test_parallel_sweep_equals_serial_sweep(cluster, tmp_path):
    grid = ["parameters.target=0.5,2.0"]
    sets = ["noise.rollouts=5"]
    hocp.run_sweep(PROBLEMS / "point_mass.yaml", tmp_path / "s", grid, sets=sets)
    hocp.run_sweep(PROBLEMS / "point_mass.yaml", tmp_path / "p", grid, sets=sets, executor=cluster)
    rows = [read_csv(tmp_path / d / "sweep.csv") for d in ("s", "p")]
    strip = lambda rs: [{k: v for k, v in r.items() if k not in TIMING + ("run_seconds",)} for r in rs]  # noqa: E731
    assert strip(rows[0]) == strip(rows[1]) and len(rows[0]) == 6


@pytest.mark.slow     # moved from the default suite to keep it under 5 minutes (2026-12-25)
def test_run_on_an_existing_scheduler_equals_serial(cluster, tmp_path):
    """hocp run --scheduler ADDRESS: the units go to the cluster of the fixture."""
    addr = cluster.client.scheduler.address
    args = ["run", str(PROBLEMS / "point_mass.yaml"), "--quiet", "--set", "targets=[{target: 1.0}, {target: 2.0}]",
            "--set", "noise.rollouts=10"]
    assert main(args + ["--out", str(tmp_path / "serial")]) == 0
    assert main(args + ["--out", str(tmp_path / "dist"), "--scheduler", addr]) == 0
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("serial", "dist"))
    assert _untimed(a["targets"]) == _untimed(b["targets"]) and len(a["targets"]) == 2
    za, zb = (np.load(tmp_path / d / "trajectories.npz") for d in ("serial", "dist"))
    assert all(np.array_equal(za[k], zb[k]) for k in za.files)


def test_model_file_spec_on_workers_and_read_back(cluster, tmp_path):
    """A URDF plant (relative to its spec file) rebuilt on the workers and by load_run."""
    pytest.importorskip("adam")
    from conftest import TWO_SPEC, TWO_URDF              # a two-joint arm: quick to rebuild
    (tmp_path / "spec").mkdir()
    (tmp_path / "spec" / "two.urdf").write_text(TWO_URDF)
    spec = tmp_path / "spec" / "two.yaml"
    spec.write_text(TWO_SPEC.format(path="two.urdf").replace("(px - 0.3)", "(px - tx)") + "parameters: {tx: 0.3}\n")
    args = ["run", str(spec), "--quiet", "--set", "targets=[{tx: 0.3}, {tx: 0.35}]",
            "--set", "noise={sigma: 0.1, rollouts: 3}", "--set", "horizon.steps=40",
            "--set", "controllers=[{type: hierarchical, label: hier_lq}]"]
    assert main(args + ["--out", str(tmp_path / "serial")]) == 0
    assert main(args + ["--out", str(tmp_path / "dist"), "--scheduler", cluster.client.scheduler.address]) == 0
    a, b = (hocp.load_run(tmp_path / d) for d in ("serial", "dist"))
    assert _untimed(a.summary["targets"]) == _untimed(b.summary["targets"])
    tr = b["hier_lq", 1]
    assert np.array_equal(tr.x, a["hier_lq", 1].x)
    assert np.array_equal(tr.signal("hand_z"), tr.signal("pz"))     # a plant signal, rebuilt from the URDF


@pytest.mark.slow     # moved from the default suite to keep it under 5 minutes (2026-12-25)
def test_models_dir_reaches_the_workers_and_leaves_them(cluster, tmp_path):
    """--models-dir on Dask workers: they rebuild the study from the spec, whose URDF lies
    outside the spec's directory; the worker plugin is removed from the cluster afterwards."""
    pytest.importorskip("adam")
    from conftest import TWO_SPEC, TWO_URDF              # a two-joint arm: quick to rebuild
    (tmp_path / "robots").mkdir()
    (tmp_path / "spec").mkdir()
    (tmp_path / "robots" / "two.urdf").write_text(TWO_URDF)
    spec = tmp_path / "spec" / "two.yaml"
    spec.write_text(TWO_SPEC.format(path=tmp_path / "robots" / "two.urdf"))
    args = ["run", str(spec), "--quiet", "--models-dir", str(tmp_path / "robots"),
            "--set", "noise={sigma: 0.1, rollouts: 3}"]
    assert main(args + ["--out", str(tmp_path / "serial")]) == 0
    assert main(args + ["--out", str(tmp_path / "dist"), "--scheduler", cluster.client.scheduler.address]) == 0
    a, b = (hocp.load_run(tmp_path / d) for d in ("serial", "dist"))
    assert _untimed(a.summary["controllers"]) == _untimed(b.summary["controllers"])
    assert np.array_equal(a["hier", 0].x, b["hier", 0].x) and b.summary["models_dir"] == str(tmp_path / "robots")
    from hocp import parallel
    assert set(cluster.client.run(lambda: parallel._WORKER_MODELS_DIR).values()) == {None}


def test_workers_without_dask_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)       # import distributed -> ImportError
    code = main(["run", str(PROBLEMS / "point_mass.yaml"), "--out", str(tmp_path / "o"), "--workers", "2"])
    err = capsys.readouterr().err
    assert code == 2 and 'pip install "hocp[dask]"' in err and not (tmp_path / "o").exists()
    assert main(["run", str(PROBLEMS / "point_mass.yaml"), "--out", str(tmp_path / "o"), "--workers", "2",
                 "--scheduler", "tcp://127.0.0.1:1"]) == 2


@pytest.fixture(scope="module")
def manip_run(tmp_path_factory):
    """hocp run of the manipulator spec with saved controllers, and the same run in Python."""
    out = tmp_path_factory.mktemp("runs") / "manip"
    sets = [a for item in MANIP_BASE for a in ("--set", item)]
    assert main(["run", str(MANIP), "--out", str(out), "--quiet", "--save-controllers", *sets]) == 0
    return out, run_study(hocp.load_study(MANIP, MANIP_BASE))


def test_load_run_round_trip(manip_run):
    out, res = manip_run
    run = hocp.load_run(out)
    assert _untimed(run.summary["controllers"]) == _untimed(res.summary["controllers"])
    assert run.spec == json.loads(json.dumps(hocp.load_study(MANIP, MANIP_BASE).spec))
    assert run.labels == list(res.summary["controllers"])
    for label, det in res.rollouts[0].items():
        tr, noisy = run[label], res.noisy[0][label]
        assert np.array_equal(tr.x, det.x[0]) and np.array_equal(tr.u, det.u[0])
        assert np.array_equal(tr.signal("px"), det.signal("px")[0])
        assert np.array_equal(tr.signal("tau1", noisy=True), noisy.signal("tau1"))
    # a plant signal that is no output, evaluated from the spec on the stored states
    assert np.allclose(run["optimal"].signal("hand_x"), run["optimal"].signal("px"), rtol=0, atol=1e-12)
    table = run.table()
    assert [r["controller"] for r in table] == run.labels
    assert _untimed(read_csv(out / "results.csv")) == _untimed(table)
    opt = next(r for r in table if r["controller"] == "optimal")
    assert opt["cost"] == res.summary["controllers"]["optimal"]["cost_total"]      # full precision


def test_load_run_errors(tmp_path, manip_run):
    with pytest.raises(SpecError, match="not a run directory"):
        hocp.load_run(tmp_path / "nothing")
    run = hocp.load_run(manip_run[0])
    with pytest.raises(KeyError, match="no controller 'nope'"):
        run["nope"]
    with pytest.raises(KeyError, match="unknown signal"):
        run["optimal"].signal("nope")


@pytest.mark.parametrize("label", ["optimal", "trivial", "implicit", "adapted"])
def test_saved_controller_reproduces_rollouts(manip_run, label):
    """optimal: TVLQR; trivial: hierarchical LQ; implicit: hierarchical trajopt (on the
    point-mass model, MANIP_BASE); adapted: hierarchical LQ on a fitted model. Same deterministic and noisy rollouts, same seed."""
    out, res = manip_run
    run = hocp.load_run(out)
    ctrl = run.controller(label)
    problem = run.problem(label)
    det = hocp.simulate(problem, ctrl)
    assert np.array_equal(det.x[0], run[label].x) and np.array_equal(det.u[0], run[label].u)
    nz = run.spec["noise"]
    ctrl = run.controller(label, noisy=True)      # an optimum's noisy rollouts run its reference under noise
    noisy = hocp.simulate(problem, ctrl, sigma=nz["sigma"], rollouts=nz["rollouts"],
                          rng=np.random.default_rng(nz["seed"]))
    assert np.array_equal(noisy.x, run[label].x_noisy)


def test_saved_implicit_trajopt_controller_reproduces_rollouts(tmp_path):
    """The implicit model (eq. 37) through hocp run --save-controllers and load_run."""
    sets = ["controllers[1]={type: hierarchical, label: hier_p_pd, design: trajopt, "
            "task: {h: {pos: p, vel: v}, model: {implicit: {G: [[0], [1]]}}}}", "noise.rollouts=5"]
    out = tmp_path / "imp"
    assert main(["run", str(PROBLEMS / "point_mass.yaml"), "--out", str(out), "--quiet", "--save-controllers",
                 *[a for item in sets for a in ("--set", item)]]) == 0
    run = hocp.load_run(out)
    ctrl, problem = run.controller("hier_p_pd"), run.problem("hier_p_pd")
    assert ctrl.lowlevel.model.implicit and problem.task.outputs == ("pos", "vel")
    nz = run.spec["noise"]
    noisy = hocp.simulate(problem, ctrl, sigma=nz["sigma"], rollouts=nz["rollouts"], rng=np.random.default_rng(nz["seed"]))
    assert np.array_equal(hocp.simulate(problem, ctrl).x[0], run["hier_p_pd"].x)
    assert np.array_equal(noisy.x, run["hier_p_pd"].x_noisy)


def test_save_load_controller_python_api_and_bad_files(tmp_path, manip_run):
    from tests.conftest import point_mass_problem
    pm = point_mass_problem()
    lq = hocp.design_state_lq(pm, label="lq")
    path = hocp.save_controller(lq, tmp_path / "lq", pm)
    assert path.name == "lq.npz"
    back = hocp.load_controller(path, pm)
    a, b = hocp.simulate(pm, lq), hocp.simulate(pm, back)
    assert np.array_equal(a.x, b.x) and back.label == "lq"
    with pytest.raises(SpecError, match="states"):               # a manipulator controller on the point mass
        hocp.load_controller(manip_run[0] / "controllers" / "optimal.npz", pm)
    (tmp_path / "junk.npz").write_bytes(b"not an npz")
    with pytest.raises(SpecError, match="not a saved hocp controller"):
        hocp.load_controller(tmp_path / "junk.npz", pm)
    with pytest.raises(SpecError, match="no saved controller"):
        hocp.load_controller(tmp_path / "missing.npz", pm)
    model = hocp.HighLevelModel.integrator(pm.task)
    mp = hocp.save_model(model, tmp_path / "m.npz")
    m2 = hocp.load_model(mp, pm.task)
    assert m2.name == "integrator" and m2.n_v == 1
    assert np.array_equal(np.array(m2.fG([0.3], pm.p)[1]), np.array(model.fG([0.3], pm.p)[1]))


def test_sweep_resume_keeps_finished_points(tmp_path, capsys):
    spec, out = PROBLEMS / "point_mass.yaml", tmp_path / "sw"
    args = ["sweep", str(spec), "--out", str(out), "--quiet", "--grid", "parameters.target=0.5,1.0",
            "--grid", "noise.sigma=0.1,0.2", "--set", "noise.rollouts=5"]
    assert main(args) == 0
    points = sorted(p for p in out.iterdir() if p.is_dir())
    assert [p.name for p in points] == ["000-target=0.5-sigma=0.1", "001-target=0.5-sigma=0.2",
                                        "002-target=1.0-sigma=0.1", "003-target=1.0-sigma=0.2"]
    rows = read_csv(out / "sweep.csv")
    assert len(rows) == 12 and rows[0]["parameters.target"] == 0.5 and rows[0]["noise.sigma"] == 0.1
    assert {r["status"] for r in rows} == {"optimal"} and all(r["cost"] > 0 for r in rows)
    s2 = json.loads((points[2] / "summary.json").read_text())
    assert s2["spec"]["parameters"]["target"] == 1.0 and s2["spec"]["noise"]["sigma"] == 0.1
    assert main(args) == 2 and "--resume" in capsys.readouterr().err      # refuses to overwrite
    stamp = {p.name: (p / "summary.json").stat().st_mtime_ns for p in points}
    import shutil
    shutil.rmtree(points[1])
    assert main(args + ["--resume"]) == 0
    assert (points[1] / "summary.json").is_file()
    assert all((p / "summary.json").stat().st_mtime_ns == stamp[p.name] for p in points if p != points[1])
    again = read_csv(out / "sweep.csv")
    assert [(r["point"], r["controller"], r["cost"], r["cost_noisy"]) for r in again] == \
        [(r["point"], r["controller"], r["cost"], r["cost_noisy"]) for r in rows]


@pytest.mark.parametrize("grid, match", [
    ("parameters.target", "expected key.path=v1,v2"),
    ("parameters.target=", "empty value"),
    ("parameters.target=1,,2", "empty value"),
    ("noise.sigmaa=0.1,0.2", "noise.sigmaa: unknown key"),
    ("9bad=1", "is not a key path"),
])
def test_sweep_bad_grid_is_exit_2(tmp_path, capsys, grid, match):
    code = main(["sweep", str(PROBLEMS / "point_mass.yaml"), "--out", str(tmp_path / "s"), "--grid", grid])
    assert code == 2 and match in capsys.readouterr().err and not (tmp_path / "s").exists()


def test_grid_values_with_commas_in_brackets():
    from hocp.sweep import parse_grid
    assert parse_grid(["x0=[0.1, 0.2],[0.3,0.4]", "a.b=1,'x,y'"]) == [
        ("x0", ["[0.1, 0.2]", "[0.3,0.4]"]), ("a.b", ["1", "'x,y'"])]
    with pytest.raises(SpecError, match="twice"):
        parse_grid(["a=1", "a=2"])


def test_gap_format_cannot_be_misread():
    assert format_gap(3.271) == "+327.1%" and format_gap(-0.25) == "-25.0%"
    assert format_gap(-5657.31887) == "-5.66e+05%" and format_gap(None) == "n/a"
    assert format_gap(float("nan")) == "n/a"
    text = format_rows([{"controller": "h", "cost": 1.0, "gap": 0.5, "gap_noisy": None},
                        {"controller": "optimal", "cost": 2.0, "gap": None, "gap_noisy": None}],
                       reference="optimal")
    lines = text.splitlines()
    assert lines[1].split() == ["h", "1", "+50.0%", "n/a"] and lines[2].split() == ["optimal", "2", "ref", "ref"]


def test_headline_tables_of_every_study():
    from hocp.studies import STUDIES
    from hocp.studies.headlines import HEADLINES, fig6_headline
    assert set(HEADLINES) == set(STUDIES)
    s6 = {"cost": {"y_p": 3.59e-5, "y_p_pd": 1.93e-5, "optimal": 8.4e-6},
          "cost_noisy": {"y_p": 4e-5, "y_p_pd": 2.1e-5, "optimal": 8.6e-6},
          "gap": {"y_p": 3.27, "y_p_pd": 1.30}, "gap_noisy": {"y_p": 3.66, "y_p_pd": 1.50},
          "final_error": {"y_p": 0.013, "y_p_pd": 0.003, "optimal": 0.0028}, "seconds": 47.0}
    rows = fig6_headline(s6)
    assert [r["controller"] for r in rows] == ["y_p", "y_p_pd", "optimal"]
    assert rows[0]["gap"] == 3.27 and rows[2]["gap"] is None and rows[1]["final_error"] == 0.003
    text = format_rows(rows, reference="optimal")
    assert "+327.0%" in text and "+150.0%" in text and "ref" in text
    assert results_table({"study_type": "fig6_arm_reaching", "study": s6}) == rows


def test_fig4_run_prints_headline_and_writes_results_csv(tmp_path, capsys):
    out = tmp_path / "f4"
    code = main(["run", str(PROBLEMS / "fig4_manipulators.yaml"), "--out", str(out), "--set", "study.ns=[2, 3, 4]",
                 "--set", "study.samples=500"])
    printed = capsys.readouterr().out
    assert code == 0
    rows = read_csv(out / "results.csv")
    study = json.loads((out / "summary.json").read_text())["study"]
    assert [r["controller"] for r in rows] == list(study["energy_median"])
    assert {"energy_median_n3", "energy_median_n4", "accel_error_median_n3", "accel_error_median_n4"} <= set(rows[0])
    assert rows[-1]["energy_median_n4"] == study["energy_median"][rows[-1]["controller"]]["4"]
    assert "hierarchical" in printed and "energy_median_n4" in printed


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bars_on_a_terminal_only(monkeypatch, tmp_path, capsys):
    from hocp.progress import Progress, as_progress, on_terminal
    buf = _Tty()
    with Progress("targets", total=2, file=buf) as p:
        with p.sub("controllers", 3) as c:
            c(3)
        p(2)
    assert "targets" in buf.getvalue() and "controllers" in buf.getvalue() and "2/2" in buf.getvalue()
    got = []
    q = as_progress(got.append)
    q(4)
    with q.sub("inner", 2) as inner:
        inner(1)                          # nested bars of a plain callable draw nothing
    assert got == [4]
    monkeypatch.setattr(sys, "stdout", _Tty())
    monkeypatch.setattr(sys, "stderr", _Tty())
    assert on_terminal() and not on_terminal(quiet=True)
    monkeypatch.setattr(sys, "stdout", io.StringIO())           # stdout piped: no bars
    assert not on_terminal()


def test_api_doc_covers_every_public_name():
    text = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    missing = [n for n in hocp.__all__ if n != "__version__" and f"`{n}" not in text]
    assert not missing, f"docs/api.md lacks {missing}"


@pytest.mark.slow      # 19 s; the spec-level Dask parity tests below stay in the default suite
def test_dask_fig6_study_identical_to_serial(cluster):
    """Figure 6's targets as units on two workers (each worker builds the setup and solvers
    once, from the options): the same numbers as the serial run, to the last bit."""
    from hocp.studies import STUDIES
    o6 = {**STUDIES["fig6_arm_reaching"].defaults, "n_targets": 2, "dt": 0.025, "rollouts": 2,
          "tuning_rollouts": 2, "warm_start_check": False, "figures": False, "optimum_restarts": False,
          "noise_aware": False, "cross_starts": False}
    a, b = (STUDIES["fig6_arm_reaching"].run(o6, None, executor=ex).study for ex in (None, cluster))
    assert set(a["timing"]) == set(b["timing"])
    a.pop("timing"), b.pop("timing")
    np.testing.assert_equal(_untimed(a), _untimed(b))      # NaN (an unused muscle's r) equals NaN
    assert a["gap"]["y_p_pd"] < 0.2

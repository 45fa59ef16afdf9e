"""YAML plants from model files (hocp.spec.models): paths confined to the spec's directory,
every bad model file / name / missing extra an exit-2 spec error naming the key and the
file, and the two shipped studies run at reduced size."""
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import TWO_SPEC, TWO_URDF
from hocp.cli import main
from hocp.plants import ModelPlant, modelfile
from hocp.spec import build_study, load_study
from hocp.errors import SpecError

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = ROOT / "problems"

URDF_SPEC = """name: t
plant: {{urdf: {path}, joints: [j1, j2, j3, j4, j5, j6, j7], frame: ee{extra}}}
task: {{h: {{px: ee_x, py: ee_y, pz: ee_z}}}}
cost: {{terminal: "(px - 0.5)**2 + py**2 + (pz - 0.4)**2", R: 1.0e-5}}
horizon: {{steps: 5, dt: 0.01}}
x0: [0, 0.5, 0, -1.6, 0, 0.8, 0, 0, 0, 0, 0, 0, 0, 0]
controllers: [hierarchical, {{type: optimal, label: optimal}}]
"""
BIOMOD_SPEC = """name: b
plant: {{biomod: {path}{extra}}}
task: {{h: {{px: hand_x, py: hand_y}}}}
cost: {{terminal: "px**2 + py**2", R: 1.0e-3}}
horizon: {{steps: 5, dt: 0.01}}
x0: [0.78, 1.57, 0, 0, 0, 0, 0, 0, 0, 0]
"""


@pytest.fixture
def specdir(tmp_path):
    """A spec directory with copies of the shipped models under models/."""
    d = tmp_path / "specs"
    (d / "models").mkdir(parents=True)
    for f in ("arm7.urdf", "arm6.bioMod"):
        shutil.copy(PROBLEMS / "models" / f, d / "models" / f)
    return d


def _validate(specdir, text, capsys):
    spec = specdir / "s.yaml"
    spec.write_text(text)
    code = main(["validate", str(spec)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def test_urdf_and_biomod_specs_load_with_joint_limits_for_the_optimum(specdir):
    (specdir / "u.yaml").write_text(URDF_SPEC.format(path="models/arm7.urdf", extra=""))
    st = load_study(specdir / "u.yaml")
    plant = st.problems[0].plant
    assert isinstance(plant, ModelPlant) and plant.n_x == 14
    opt = st.controllers[1].options
    np.testing.assert_allclose(opt["x_ub"][:2], np.deg2rad([170, 120]), rtol=1e-7)
    assert opt["x_ub"][7] == pytest.approx(np.deg2rad(85), rel=1e-7)
    (specdir / "u2.yaml").write_text(URDF_SPEC.format(path="models/arm7.urdf", extra=", joint_limits: false"))
    assert all(math.isinf(v) for v in load_study(specdir / "u2.yaml").controllers[1].options["x_ub"])
    (specdir / "b.yaml").write_text(BIOMOD_SPEC.format(path="models/arm6.bioMod", extra=", tau: 0.04"))
    assert load_study(specdir / "b.yaml").problems[0].plant.n_u == 6


@pytest.mark.parametrize("path, key, msg", [
    ("models/none.urdf", "plant.urdf", "not found"),
    ("/etc/passwd", "plant.urdf", "absolute paths are not allowed"),
    ("../outside.urdf", "plant.urdf", "resolves outside"),
    ("models/../../outside.urdf", "plant.urdf", "resolves outside"),
    ("models/link.urdf", "plant.urdf", "resolves outside"),           # a symlink out of the tree
    ("models/big.urdf", "plant.urdf", "larger than"),
    ("models/broken.urdf", "plant.urdf", "malformed XML"),
    ("models", "plant.urdf", "not a regular file"),
    ("''", "plant.urdf", "expected a file path"),
])
def test_model_paths_are_confined_and_checked(specdir, capsys, path, key, msg):
    (specdir.parent / "outside.urdf").write_text((PROBLEMS / "models" / "arm7.urdf").read_text())
    os.symlink(specdir.parent / "outside.urdf", specdir / "models" / "link.urdf")
    with open(specdir / "models" / "big.urdf", "wb") as fh:
        fh.truncate(5_000_000)
    (specdir / "models" / "broken.urdf").write_text("<robot name='x'><link name='a'>")
    code, err = _validate(specdir, URDF_SPEC.format(path=path, extra=""), capsys)
    assert code == 2 and key in err and msg in err, err


J7 = "joints: [j1, j2, j3, j4, j5, j6, j7]"


@pytest.mark.parametrize("body, key, msg", [
    (f"{J7}, frame: hand", "plant.frame", "unknown frame (link) 'hand'"),
    ("joints: [j1, j8], frame: ee", "plant.joints", "unknown joint 'j8'"),
    ("joints: j1, frame: ee", "plant.joints", "expected a list"),
    (f"{J7}", "plant.frame", "required key is missing"),
    (f"{J7}, frame: ee, gravity: [0, 0]", "plant.gravity", "3 numbers"),
    (f"{J7}, frame: ee, damping: bad", "plant.damping", "expected a number"),
    (f"{J7}, frame: ee, actuators: {{u1: {{j9: 1.0}}}}", "plant.actuators", "'j9' is not one of the joints"),
    (f"{J7}, frame: ee, colour: red", "plant.colour", "unknown key"),
    (f"{J7}, frame: ee, effort_limits: 1", "plant.effort_limits", "true or false"),
])
def test_bad_urdf_plant_keys_are_spec_errors(specdir, capsys, body, key, msg):
    text = URDF_SPEC.format(path="models/arm7.urdf", extra="").replace(f"{J7}, frame: ee", body)
    code, err = _validate(specdir, text, capsys)
    assert code == 2 and key in err and msg in err, err
    if key in ("plant.frame", "plant.joints", "plant.actuators") and "required" not in msg and "list" not in msg:
        assert "arm7.urdf" in err, err


@pytest.mark.parametrize("content, extra, key, msg", [
    (None, ", markers: [wrist]", "plant.markers", "unknown marker 'wrist'"),
    ("version 4\nsegment a\n    meshfile /dev/zero\n    rotations x\nendsegment\n", "", "plant.biomod", "meshfile"),
    ("version 4\nsegment a\n    rotations xyzw\nendsegment\n", "", "plant.biomod", "Wrong sequence"),
    (None, ", tau: -1", "plant.tau", "must be > 0"),
])
def test_bad_biomod_plants_are_spec_errors(specdir, capsys, content, extra, key, msg):
    path = "models/arm6.bioMod"
    if content is not None:
        (specdir / "models" / "bad.bioMod").write_text(content)
        path = "models/bad.bioMod"
    code, err = _validate(specdir, BIOMOD_SPEC.format(path=path, extra=extra), capsys)
    assert code == 2 and key in err and msg in err, err
    assert ".bioMod" in err or key == "plant.tau", err          # file errors name the file


@pytest.mark.parametrize("module, kind", [("adam", "urdf"), ("biorbd_casadi", "biomod")])
def test_missing_extra_is_exit_2_with_the_install_command(specdir, capsys, monkeypatch, module, kind):
    real = modelfile.importlib.import_module

    def fake(name, *args):
        if name.startswith(module):
            raise ImportError(f"No module named {module!r}")
        return real(name, *args)
    monkeypatch.setattr(modelfile.importlib, "import_module", fake)
    text = (URDF_SPEC.format(path="models/arm7.urdf", extra="") if kind == "urdf"
            else BIOMOD_SPEC.format(path="models/arm6.bioMod", extra=""))
    code, err = _validate(specdir, text, capsys)
    assert code == 2 and f"plant.{kind}" in err and 'pip install "hocp[models]"' in err, err


def test_build_study_without_a_spec_directory_refuses_model_files():
    import yaml
    doc = yaml.safe_load(URDF_SPEC.format(path="models/arm7.urdf", extra=""))
    with pytest.raises(SpecError, match="relative to the spec file's directory") as ei:
        build_study(doc)
    assert ei.value.path == "plant.urdf"


def _run(spec, out, capsys, *sets):
    args = ["run", str(PROBLEMS / spec), "--out", str(out), "--quiet"]
    for s in sets:
        args += ["--set", s]
    code = main(args)
    assert code == 0, capsys.readouterr().err
    return json.loads((out / "summary.json").read_text())


def test_arm7_reach_hierarchy_reduced(tmp_path, capsys):
    """Reduced arm7_reach: the reduced-LQ hierarchy reaches the target with bounded torques;
    under noise the state varies more along the redundant directions than along the task's
    (the uncontrolled manifold, the paper's Figures 2-3)."""
    s = _run("arm7_reach.yaml", tmp_path / "a7", capsys, "targets=[{tx: 0.577, ty: 0.2, tz: 0.404}]",
             "controllers=[{type: hierarchical, label: hier_lq, design: lq}]", "noise.rollouts=8")
    e = s["controllers"]["hier_lq"]
    assert e["status"] == "optimal" and not s["failed"]
    assert e["lowlevel"]["fallbacks"] == {} and e["lowlevel"]["max_constraint_residual"] < 1e-6
    assert e["final_error"] < 0.03                   # m and m/s at t = 0.5 s (measured 0.018)
    assert e["var_redundant"] > 10 * e["var_task"]   # measured ratio ~40
    # under noise the joints' speed limits are left (the noise acts after the low level), and
    # the entry says so: its count against the URDF's limits read here and the saved rollouts
    import xml.etree.ElementTree as ET
    joints = {j.get("name"): j.find("limit") for j in ET.parse(PROBLEMS / "models" / "arm7.urdf").getroot().iter("joint")}
    names = [f"j{i}" for i in range(1, 8)]
    lo = np.array([float(joints[n].get("lower")) for n in names] + [-float(joints[n].get("velocity")) for n in names])
    hi = np.array([float(joints[n].get("upper")) for n in names] + [float(joints[n].get("velocity")) for n in names])
    x = np.load(tmp_path / "a7" / "trajectories.npz")["hier_lq/x_noisy"]
    over = np.maximum(x - hi, 0) + np.maximum(lo - x, 0)
    outside = int((over > 1e-3 * np.maximum(np.abs(lo), np.abs(hi)) + 1e-9).any(axis=(1, 2)).sum())
    rec = e["noisy"]["state_limits"]
    assert rec["rollouts"] == 8 and rec["rollouts_outside"] == outside > 0
    assert rec["worst_excess"] == pytest.approx(over.max(), rel=1e-9) and 1 < rec["worst_ratio"] < 1.3
    assert any(w.startswith("under noise 'hier_lq' leaves the state limits in") for w in e["warnings"])


@pytest.mark.slow
def test_arm7_reach_hierarchy_vs_optimum_reduced(tmp_path, capsys):
    s = _run("arm7_reach.yaml", tmp_path / "a7", capsys, "targets=[{tx: 0.577, ty: 0.2, tz: 0.404}]",
             "noise.rollouts=4")
    c = s["controllers"]
    assert c["optimal"]["status"] == "optimal" and c["optimal_limits"]["status"] == "optimal"
    for label in ("hier_lq", "hier_trajopt"):
        assert c[label]["gap"] > -1e-6                # nothing beats the optimum under the same bounds
    # the joint ranges and velocity limits cost something
    assert c["optimal_limits"]["cost_total"] > c["optimal"]["cost_total"]


@pytest.mark.slow     # moved from the default suite to keep it under 5 minutes (2026-12-25)
def test_biomod_arm_reach_reduced(tmp_path, capsys):
    s = _run("biomod_arm_reach.yaml", tmp_path / "bm", capsys, "targets=[{tx: 0.1288, ty: 0.4455}]",
             "noise.rollouts=4", "controllers=[{type: hierarchical, label: hier_implicit, design: trajopt, "
             "trajopt: {max_iter: 60, ftol: 1.0e-4, cost_scale: 1.0e-5}}, {type: optimal, label: optimal, init: hier_implicit}]")
    c = s["controllers"]
    assert c["optimal"]["status"] == "optimal" and c["hier_implicit"]["status"] in ("optimal", "inaccurate")
    assert c["hier_implicit"]["lowlevel"]["fallbacks"] == {}    # the QP on the velocity rows is feasible
    assert -1e-6 < c["hier_implicit"]["gap"] < 0.6    # measured +28.4% for this target
    assert c["hier_implicit"]["gap_noisy"] > 0            # under noise the optimum's TVLQR does better


# --- where model files may come from: the spec's directory, an installed package, --models-dir ---

PANDA_FILE = "robots/panda_description/urdf/panda.urdf"
PANDA_SPEC = """name: panda
plant:
  urdf: {{package: {package}, file: {file}}}
  joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  frame: panda_hand_tcp
task: {{h: {{px: panda_hand_tcp_x, py: panda_hand_tcp_y, pz: panda_hand_tcp_z}}}}
cost: {{terminal: "(px - 0.5)**2 + py**2 + (pz - 0.4)**2", R: 1.0e-5}}
horizon: {{steps: 5, dt: 0.01}}
x0: [0, 0, 0, -1.5, 0, 1.5, 0, 0, 0, 0, 0, 0, 0, 0]
"""


def _robots_installed() -> bool:
    import importlib.metadata as md
    try:
        md.distribution("example-robot-data")
        return True
    except md.PackageNotFoundError:
        return False


needs_robots = pytest.mark.skipif(not _robots_installed(), reason='needs example-robot-data (pip install "hocp[robots]")')


@pytest.fixture
def robots(tmp_path):
    """tmp/robots/two.urdf (a --models-dir), tmp/elsewhere/two.urdf, a spec dir tmp/spec
    beside them, a symlink robots/out.urdf -> elsewhere, and a fake installed package
    (a .dist-info whose RECORD lists fake_robots/two.urdf and fake_robots/link.urdf, a
    symlink out of it) on sys.path."""
    for d in ("robots", "elsewhere", "spec", "site/fake_robots", "site/fake_robots-1.0.dist-info"):
        (tmp_path / d).mkdir(parents=True)
    for f in ("robots/two.urdf", "elsewhere/two.urdf", "site/fake_robots/two.urdf"):
        (tmp_path / f).write_text(TWO_URDF)
    os.symlink(tmp_path / "elsewhere" / "two.urdf", tmp_path / "robots" / "out.urdf")
    os.symlink(tmp_path / "elsewhere" / "two.urdf", tmp_path / "site" / "fake_robots" / "link.urdf")
    info = tmp_path / "site" / "fake_robots-1.0.dist-info"
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-robots\nVersion: 1.0\n")
    (info / "RECORD").write_text("fake_robots/two.urdf,,\nfake_robots/link.urdf,,\n../../escape.urdf,,\n"
                                 "fake_robots-1.0.dist-info/RECORD,,\n")
    return tmp_path


def _validate_two(robots, capsys, path, *extra):
    spec = robots / "spec" / "s.yaml"
    spec.write_text(TWO_SPEC.format(path=path))
    code = main(["validate", str(spec), *extra])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


@pytest.mark.parametrize("path, opt_in, msg", [
    ("{robots}/robots/two.urdf", None, "absolute paths are not allowed"),
    ("{robots}/robots/two.urdf", "spec", "outside the allowed --models-dir"),
    ("../robots/two.urdf", None, "resolves outside the spec file's directory"),
    ("../elsewhere/two.urdf", "robots", "resolves outside the spec file's directory"),
    ("{robots}/robots/out.urdf", "robots", "outside the allowed --models-dir"),        # a symlink out of DIR
    ("../robots/out.urdf", "robots", "resolves outside"),
    ("'~/two.urdf'", "robots", "'~' is not expanded"),
    ("{robots}/robots/none.urdf", "robots", "model file not found"),
])
def test_paths_outside_the_spec_need_the_opt_in_and_stay_in_it(robots, capsys, path, opt_in, msg):
    extra = ["--models-dir", str(robots / opt_in)] if opt_in else []
    code, err = _validate_two(robots, capsys, path.format(robots=robots), *extra)
    assert code == 2 and "plant.urdf" in err and msg in err, err
    if opt_in is None:
        assert "--models-dir" in err, err                  # the message says how to opt in


@pytest.mark.parametrize("path", ["{robots}/robots/two.urdf", "../robots/two.urdf", "../robots/../robots/two.urdf"])
def test_models_dir_allows_absolute_and_dotdot_paths_inside_it(robots, capsys, path):
    code, err = _validate_two(robots, capsys, path.format(robots=robots), "--models-dir", str(robots / "robots"))
    assert code == 0, err


def test_models_dir_must_be_a_directory(robots, capsys):
    code, err = _validate_two(robots, capsys, "two.urdf", "--models-dir", str(robots / "nowhere"))
    assert code == 2 and "--models-dir" in err and "not a directory" in err, err


def test_models_dir_on_run_show_sweep_and_read_back(robots, capsys):
    spec = robots / "spec" / "s.yaml"
    spec.write_text(TWO_SPEC.format(path=robots / "robots" / "two.urdf"))
    opt = ["--models-dir", str(robots / "robots")]
    out = robots / "out"
    assert main(["run", str(spec), "--out", str(out), "--quiet", *opt]) == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["models_dir"] == str((robots / "robots").resolve())
    import hocp
    run = hocp.load_run(out)
    assert run.problem().plant.n_x == 4                        # rebuilt with the recorded opt-in
    assert main(["show", str(spec), "--json", *opt]) == 0
    assert json.loads(capsys.readouterr().out)["n_x"] == 4
    grid = ["--grid", "horizon.steps=4,5"]
    assert main(["sweep", str(spec), "--out", str(robots / "sw"), "--quiet", *grid, *opt]) == 0, capsys.readouterr().err
    points = sorted(p for p in (robots / "sw").iterdir() if (p / "summary.json").is_file())
    assert len(points) == 2, points
    assert all(json.loads((p / "summary.json").read_text())["models_dir"] == summary["models_dir"] for p in points)
    assert main(["sweep", str(spec), "--out", str(robots / "sw2"), "--quiet", *grid]) == 2
    assert "absolute paths are not allowed" in capsys.readouterr().err
    assert main(["run", str(spec), "--out", str(robots / "o2"), "--quiet"]) == 2
    assert not (robots / "o2").exists()


def test_model_in_a_package_and_its_refusals(robots, capsys, monkeypatch):
    monkeypatch.syspath_prepend(str(robots / "site"))
    ok = "{package: fake-robots, file: fake_robots/two.urdf}"
    code, err = _validate_two(robots, capsys, ok)
    assert code == 0, err
    code, err = _validate_two(robots, capsys, "{package: fake_robots, file: two.urdf}")      # name spelled _ ; path's end
    assert code == 0, err
    for path, key, msg in [
            ("{package: fake-robots, file: fake_robots/link.urdf}", "plant.urdf.file", "symlink"),
            ("{package: fake-robots, file: escape.urdf}", "plant.urdf.file", "not a file of the installed package"),
            ("{package: fake-robots, file: ../../escape.urdf}", "plant.urdf.file", "no '..'"),
            ("{package: fake-robots, file: /etc/passwd}", "plant.urdf.file", "relative path inside the package"),
            ("{package: fake-robots, file: fake_robots/none.urdf}", "plant.urdf.file", "not a file of the installed"),
            ("{package: fake-robots}", "plant.urdf.file", "required key is missing"),
            ("{package: fake-robots, file: two.urdf, version: 2}", "plant.urdf.version", "unknown key"),
            ("{package: ../site, file: two.urdf}", "plant.urdf.package", "name of an installed Python distribution"),
            ("{package: no-such-robots-pkg, file: two.urdf}", "plant.urdf.package",
             "'no-such-robots-pkg' is not installed; install it with: pip install no-such-robots-pkg")]:
        code, err = _validate_two(robots, capsys, path)
        assert code == 2 and key in err and msg in err, (path, err)


def test_missing_example_robot_data_says_how_to_install(robots, capsys, monkeypatch):
    from hocp.spec import modelpaths

    def missing(name):
        raise modelpaths.metadata.PackageNotFoundError(name)
    monkeypatch.setattr(modelpaths.metadata, "distribution", missing)
    spec = robots / "spec" / "p.yaml"
    spec.write_text(PANDA_SPEC.format(package="example-robot-data", file=PANDA_FILE))
    assert main(["validate", str(spec)]) == 2
    err = capsys.readouterr().err
    assert "plant.urdf.package" in err and 'pip install "hocp[robots]"' in err, err


@needs_robots
def test_panda_from_example_robot_data_validates_quietly(robots, capfd):
    spec = robots / "spec" / "p.yaml"
    for package in ("example-robot-data", "example_robot_data"):
        spec.write_text(PANDA_SPEC.format(package=package, file=PANDA_FILE))
        assert main(["validate", str(spec)]) == 0
        out, err = capfd.readouterr()
        assert "ok (panda" in out and err == "" and "Unknown" not in out, (out, err)
    plant = load_study(spec).problems[0].plant
    assert plant.held_joints == ("panda_finger_joint1", "panda_finger_joint2") and plant.n_x == 14
    spec.write_text(PANDA_SPEC.format(package="example-robot-data", file="anymal.urdf"))
    assert main(["validate", str(spec)]) == 2
    assert "several files of example-robot-data end with this path" in capfd.readouterr().err


def test_schema_accepts_the_package_form():
    jsonschema = pytest.importorskip("jsonschema")
    import yaml
    from importlib import resources
    schema = json.loads(resources.files("hocp.spec").joinpath("schema.json").read_text())
    doc = yaml.safe_load(PANDA_SPEC.format(package="example-robot-data", file=PANDA_FILE))
    jsonschema.validate(doc, schema)
    doc["plant"]["urdf"] = {"package": "example-robot-data"}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(doc, schema)


@pytest.mark.slow
@needs_robots
def test_ur5_reach_default_design_stops_its_crawl_and_stays_near_the_optimum(tmp_path, capsys):
    """UR5 reach 0 (problems/ur5_reach.yaml, without noise): the plain trajopt stage of the
    default design crawled 280 steps at alpha ~1e-3 (100 s) for 3.7% of its cost; it now stops
    stalled and the null-space refinement from there ends where it ended before (1.848229e-3),
    within 30% of the optimum (the IPOPT NLP searched over its starts)."""
    s = _run("ur5_reach.yaml", tmp_path / "ur5", capsys, "targets=[{tx: 0.487, ty: 0.309, tz: 0.432}]",
             "noise.rollouts=0")
    c = s["controllers"]
    h, opt = c["hierarchical"], c["optimal"]
    assert opt["status"] == "optimal" and h["design"]["design"] == "nullspace"
    assert h["cost_total"] == pytest.approx(1.848229e-3, rel=1e-5)
    assert 0 <= h["gap"] < 0.30                        # measured +2.2% (docs/robots.md)

"""Output directories (hocp.outdir) and CLI robustness (issue 11, issue 14 part 4): every bad
--out is exit 2 before anything is computed, --force never deletes foreign data, a directory
that appears during the run is kept, the write is whole or nothing; bad --set values are
exit 2; bundled problem names work as SPEC; hocp list / show on paper studies. In process."""
import json
import os
from pathlib import Path

import pytest

from hocp import _interrupt
from hocp.cli import bundled_problems, main, resolve_spec
from hocp.errors import SpecError
from hocp.outdir import OutputDir, OutputMoved

ROOT = Path(__file__).resolve().parent.parent
PM = ROOT / "problems" / "point_mass.yaml"
FAST = ["--quiet", "--set", "noise.rollouts=3", "--set", "horizon.steps=20",
        "--set", "controllers=[{type: hierarchical, label: h}]"]
SLOW = ["--quiet"]


@pytest.fixture(autouse=True)
def no_computing_after_a_refusal(request, monkeypatch):
    """In the refusal tests nothing may be loaded or computed: --out is checked first."""
    if "refus" in request.node.name or "exit_2" in request.node.name:
        import hocp.cli.common
        import hocp.runner

        def boom(*a, **k):
            raise AssertionError("computed before --out was checked")
        monkeypatch.setattr(hocp.runner, "run_study", boom)
        if "bad_out" in request.node.name or "refus" in request.node.name:
            monkeypatch.setattr(hocp.cli.common, "load", boom)


def cli(args, capsys):
    code = main([str(a) for a in args])
    io = capsys.readouterr()
    assert "Traceback" not in io.err
    return code, io


def dots(folder: Path) -> list:
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


# --- bad --out: exit 2 at once, nothing created ---------------------------------------------
BAD_OUT = {
    "empty": lambda t: "",
    "blank": lambda t: "   ",
    "dot": lambda t: ".",
    "dotdot": lambda t: "..",
    "dot-slash": lambda t: "./",
    "sub-dotdot": lambda t: "sub/..",
    "root": lambda t: "/",
    "cwd-absolute": lambda t: str(t),
    "a-file": lambda t: (t / "f.txt").write_text("data") and str(t / "f.txt"),
    "under-a-file": lambda t: (t / "g.txt").write_text("data") and str(t / "g.txt" / "run"),
    "symlink-to-dir": lambda t: (t / "real").mkdir() or os.symlink(t / "real", t / "link") or str(t / "link"),
    "dangling-symlink": lambda t: os.symlink(t / "nowhere", t / "dl") or str(t / "dl"),
    "unwritable": lambda t: "/proc/hocp-test/run",
    "name-too-long": lambda t: "x" * 300,
    "nul": lambda t: "a\x00b",
    "existing-dir": lambda t: (t / "mine").mkdir() or (t / "mine" / "keep.txt").write_text("k") and "mine",
}


@pytest.mark.parametrize("case", sorted(BAD_OUT))
@pytest.mark.parametrize("force", [False, True], ids=["plain", "force"])
def test_bad_out_is_exit_2_before_computing(case, force, in_tmp, capsys):
    if case == "existing-dir" and force:
        pytest.skip("a foreign directory with --force: test_force_refuses_foreign_directories")
    out = BAD_OUT[case](in_tmp)
    before = sorted(p.name for p in in_tmp.iterdir())
    code, io = cli(["run", PM, "--out", out, *SLOW] + (["--force"] if force else []), capsys)
    assert code == 2, (case, io.err)
    assert "--out" in io.err and "spec error" in io.err
    assert sorted(p.name for p in in_tmp.iterdir()) == before and not dots(in_tmp)
    assert [d for d in dots(in_tmp.parent) if d != ".lock"] == []


@pytest.mark.parametrize("where", ["spec-dir", "spec-parent"])
def test_out_holding_the_spec_is_refused_even_with_force(where, in_tmp, capsys):
    d = in_tmp / "specs"
    d.mkdir()
    spec = d / "pm.yaml"
    spec.write_text(PM.read_text())
    (d / "summary.json").write_text("{}")         # even if it looks like a run directory
    out = d if where == "spec-dir" else in_tmp
    code, io = cli(["run", spec, "--out", out, "--force", *SLOW], capsys)
    assert code == 2 and ("spec file" in io.err or "current directory" in io.err)
    assert spec.read_text() == PM.read_text()


@pytest.mark.parametrize("content", ["file", "subdir", "hidden", "summary-as-dir"])
def test_force_refuses_foreign_directories(content, tmp_path, capsys):
    out = tmp_path / "data"
    out.mkdir()
    {"file": lambda: (out / "thesis.tex").write_text("x"),
     "subdir": lambda: (out / "d").mkdir(),
     "hidden": lambda: (out / ".git").mkdir(),
     "summary-as-dir": lambda: (out / "summary.json").mkdir()}[content]()
    before = sorted(p.name for p in out.iterdir())
    code, io = cli(["run", PM, "--out", out, "--force", *SLOW], capsys)
    assert code == 2 and "not a hocp run directory" in io.err
    assert sorted(p.name for p in out.iterdir()) == before


def test_force_replaces_a_run_directory_and_an_empty_one(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(["run", PM, "--out", out, *FAST], capsys)[0] == 0
    (out / "stale.txt").write_text("old")
    assert cli(["run", PM, "--out", out, "--force", *FAST, "--set", "parameters.target=2.0"], capsys)[0] == 0
    assert not (out / "stale.txt").exists()
    assert json.loads((out / "summary.json").read_text())["spec"]["parameters"]["target"] == 2.0
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli(["run", PM, "--out", empty, *FAST], capsys)[0] == 2          # exists: needs --force
    assert cli(["run", PM, "--out", empty, "--force", *FAST], capsys)[0] == 0
    assert (empty / "summary.json").is_file() and not dots(tmp_path)


def test_missing_parents_are_created_at_the_end(tmp_path, capsys):
    out = tmp_path / "a" / "b" / "run"
    assert cli(["run", PM, "--out", out, *FAST], capsys)[0] == 0
    assert (out / "summary.json").is_file() and not dots(out.parent)


# --- the write: whole or nothing; appeared during the run ------------------------------------
def _fill(tmp: Path) -> None:
    (tmp / "summary.json").write_text('{"new": true}')


@pytest.mark.parametrize("appeared", ["empty-dir", "foreign-dir", "run-dir", "file", "symlink"])
@pytest.mark.parametrize("force", [False, True], ids=["plain", "force"])
def test_out_appearing_during_the_run_is_left_untouched(appeared, force, tmp_path):
    out = tmp_path / "res"
    od = OutputDir(out, force=force)
    od.check()                                   # what hocp run does before computing
    if appeared == "symlink":
        os.symlink(tmp_path, out)
    elif appeared == "file":
        out.write_text("theirs")
    else:
        out.mkdir()
        if appeared != "empty-dir":
            (out / ("summary.json" if appeared == "run-dir" else "theirs.txt")).write_text("theirs")
    replaceable = force and appeared in ("empty-dir", "run-dir")
    if replaceable:
        assert od.write(_fill) == out and json.loads((out / "summary.json").read_text()) == {"new": True}
    else:
        with pytest.raises(OutputMoved) as e:
            od.write(_fill)
        assert e.value.written == tmp_path / "res.1" and "left untouched" in str(e.value)
        assert json.loads((tmp_path / "res.1" / "summary.json").read_text()) == {"new": True}
        if appeared in ("file", "foreign-dir", "run-dir"):
            theirs = out if appeared == "file" else out / ("summary.json" if appeared == "run-dir" else "theirs.txt")
            assert theirs.read_text() == "theirs"
        assert os.path.islink(out) == (appeared == "symlink")
    assert not dots(tmp_path)
    _interrupt.uninstall_cli()


@pytest.mark.parametrize("failure", [KeyboardInterrupt, OSError, ValueError])
def test_a_failed_or_interrupted_write_leaves_nothing(failure, tmp_path):
    out = tmp_path / "p" / "q" / "res"
    od = OutputDir(out)
    od.check()

    def fill(tmp):
        (tmp / "half.txt").write_text("x")
        raise failure("stop")

    with pytest.raises(failure):
        od.write(fill)
    assert list(tmp_path.iterdir()) == []         # no result, no temporary dir, no parents


def test_an_interrupt_recorded_before_the_rename_rolls_back(tmp_path):
    out = tmp_path / "res"
    od = OutputDir(out)

    def fill(tmp):
        _fill(tmp)
        _interrupt._requested = True              # what the signal handler records

    try:
        with pytest.raises(KeyboardInterrupt):
            od.write(fill)
    finally:
        _interrupt.reset()
    assert list(tmp_path.iterdir()) == []


def test_sibling_numbering_skips_taken_names(tmp_path):
    out = tmp_path / "res"
    od = OutputDir(out)
    od.check()
    for p in (out, tmp_path / "res.1", tmp_path / "res.2"):
        p.mkdir()
    with pytest.raises(OutputMoved) as e:
        od.write(_fill)
    assert e.value.written.name == "res.3"


# --- sweep directories ------------------------------------------------------------------------
SWEEP = ["sweep", PM, "--grid", "parameters.target=0.5", "--quiet"]


@pytest.mark.parametrize("case", ["empty", "dot", "file", "foreign-force", "foreign-resume", "foreign-plain",
                                  "unwritable", "symlink"])
def test_sweep_out_checks(case, in_tmp, capsys):
    (in_tmp / "f.txt").write_text("x")
    (in_tmp / "data").mkdir()
    (in_tmp / "data" / "x.txt").write_text("mine")
    os.symlink(in_tmp / "data", in_tmp / "ln")
    out, flags = {"empty": ("", []), "dot": (".", ["--force"]), "file": ("f.txt", []),
                  "foreign-force": ("data", ["--force"]), "foreign-resume": ("data", ["--resume"]),
                  "foreign-plain": ("data", []), "unwritable": ("/proc/hocp-test/sw", []),
                  "symlink": ("ln", ["--force"])}[case]
    code, io = cli([*SWEEP, "--out", out, *flags], capsys)
    assert code == 2 and "--out" in io.err
    assert (in_tmp / "data" / "x.txt").read_text() == "mine" and not dots(in_tmp)


# --- --set and other argument errors: exit 2, one line ---------------------------------------
BAD_SETS = ["x0[=1", "x0[", "=1", "x0", "[0]=1", "x0[abc]=1", "x0[-1]=1", "a..b=1", ".x0=1", "x0]=1",
            "x0[0][0]=1", "controllers[99].label=x", "x0=[1", "x0={a: [}", "noise.seed=*anchor",
            "horizon=[1, 2]", "plant=", "x0=!!python/object:os.system ls", "task.h.pos=__import__('os')",
            "horizon.steps=-5", "x0[99]=1", "name.first=x"]


def test_bad_set_values_are_exit_2(capsys):
    codes = {}
    for item in BAD_SETS:
        code, io = cli(["validate", PM, "--set", item], capsys)
        codes[item] = code
        assert io.err.startswith("hocp: spec error"), (item, io.err)
        assert len(io.err.strip().splitlines()) == 1, (item, io.err)
    assert set(codes.values()) == {2}, codes


@pytest.mark.parametrize("argv", [["run", "point_mass"], ["nope"], ["run"], ["run", "point_mass", "--out"],
                                  ["run", "point_mass", "--out", "x", "--workers", "two"], [],
                                  ["sweep", "point_mass", "--out", "x"], ["show", "no_such_problem"]])
def test_usage_errors_are_exit_2(argv, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(argv, capsys)[0] == 2
    assert list(tmp_path.iterdir()) == []


# --- bundled names, list, show ---------------------------------------------------------------
def test_every_listed_name_is_accepted_by_validate_and_show(capsys):
    code, io = cli(["list"], capsys)
    names = [ln.split()[0] for ln in io.out.splitlines()]
    assert code == 0 and set(names) == set(bundled_problems()) and "fig6_arm_reaching" in names
    for name in names:
        for form in (name, name + ".yaml"):
            code, io = cli(["validate", form], capsys)
            assert code == 0 and "ok" in io.out, (form, io.err)
    assert resolve_spec("point_mass") == str(PM)


def test_a_local_file_wins_over_a_bundled_name(in_tmp, capsys):
    (in_tmp / "point_mass").write_text(PM.read_text().replace("name: point_mass", "name: local_pm"))
    code, io = cli(["validate", "point_mass"], capsys)
    assert code == 0 and "local_pm" in io.out


@pytest.mark.parametrize("name", ["fig4_manipulators", "fig5_adaptation", "fig6_arm_reaching", "fig7_synergies"])
def test_show_prints_a_paper_studys_settings(name, capsys):
    code, io = cli(["show", name], capsys)
    assert code == 0 and "study_type" in io.out and "settings:" in io.out
    lines = io.out.splitlines()
    assert len(lines) > 6                          # one setting a line
    code, io = cli(["show", name, "--json"], capsys)
    d = json.loads(io.out)
    assert d["study_type"] == name and d["options"]


def test_list_is_robust_to_odd_descriptions(tmp_path, monkeypatch, capsys):
    import hocp.cli.common as cli_mod
    for stem, text in {"ok_one": "description: fine\nx: 1\n", "num": "description: 5\n", "lst": "description: [a, b]\n",
                       "mapping": "description: {a: 1}\n", "none": "x: 1\n", "broken": "description: [\n",
                       "toplist": "- 1\n- 2\n", "multi": "description: |\n  first line\n  second\n",
                       "bad name": "description: spaces\n"}.items():
        (tmp_path / f"{stem}.yaml").write_text(text)
    (tmp_path / "binary.yaml").write_bytes(b"\xff\xfe\x00")
    monkeypatch.setattr(cli_mod, "PROBLEMS_DIR", tmp_path)
    code, io = cli(["list"], capsys)
    rows = dict(ln.split(None, 1) if " " in ln else (ln, "") for ln in io.out.splitlines())
    assert code == 0 and "bad name" not in io.out and "bad" not in rows   # run could not take it
    assert rows["ok_one"] == "fine" and rows["multi"] == "first line"
    assert rows["num"] == rows["lst"] == rows["mapping"] == "(description is not text)"
    assert rows["broken"] == rows["binary"] == "(unreadable)" and rows["none"] == "" and rows["toplist"] == ""


# --- --codegen ----------------------------------------------------------------------------------
def test_codegen_options_reach_the_solvers(monkeypatch):
    from hocp import _codegen
    from hocp.cli.run import apply_codegen
    from hocp.spec import load_study
    monkeypatch.setattr(_codegen, "compiler", lambda: "cc")
    s6 = load_study(ROOT / "problems" / "fig6_arm_reaching.yaml")
    assert apply_codegen(s6, None) == "" and s6.codegen is True
    st = load_study(ROOT / "tests" / "specs" / "good" / "manipulator_fit_trajopt.yaml")
    assert apply_codegen(st, None) == ""
    traj = [c for c in st.controllers if c.options.get("design") == "trajopt"]
    assert traj and all(c.options["trajopt"]["codegen"] is True for c in traj)
    assert "Dask workers" in apply_codegen(load_study(ROOT / "tests" / "specs" / "good" / "manipulator_fit_trajopt.yaml"), 2)
    assert "nothing to compile" in apply_codegen(load_study(PM), None)
    monkeypatch.setattr(_codegen, "compiler", lambda: None)
    s6 = load_study(ROOT / "problems" / "fig6_arm_reaching.yaml")
    assert "no C compiler" in apply_codegen(s6, None) and s6.codegen is False


def test_codegen_flag_runs_with_a_note(tmp_path, capsys):
    lq_only = ["--quiet", "--set", "noise.rollouts=3",           # nothing to compile: a note, exit 0
               "--set", "controllers=[{type: hierarchical, label: h, design: lq, R_v: [[1.0]]}]"]
    code, io = cli(["run", PM, "--out", tmp_path / "cg", "--codegen", *lq_only], capsys)
    assert code == 0 and "--codegen" in io.err and (tmp_path / "cg" / "summary.json").is_file()


def test_in_process_main_restores_the_signal_handlers(tmp_path, capsys):
    import signal
    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    cli(["validate", PM], capsys)
    cli(["run", PM, "--out", "", "--quiet"], capsys)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert not _interrupt.requested()


def test_spec_error_class_is_exit_2_for_every_outdir_refusal():
    with pytest.raises(SpecError) as e:
        OutputDir("").check()
    assert e.value.path == "--out"


# --- permissions: the umask's, never tempfile's fixed 0700 / 0600 -----------------------------
def _modes(folder: Path) -> dict:
    out = {".": folder.stat().st_mode & 0o777}
    for p in folder.rglob("*"):
        out[str(p.relative_to(folder))] = p.stat().st_mode & 0o777
    return out


@pytest.mark.parametrize("umask", [0o022, 0o077], ids=["022", "077"])
def test_run_and_sweep_directories_follow_the_umask(umask, tmp_path, capsys):
    """Every directory and file hocp run / sweep writes (summary.json, results.csv,
    trajectories.npz, figures, controllers/*.npz, sweep.csv, point dirs) has the mode a plain
    mkdir / open gives under the umask; --force replacing a run keeps it so."""
    old = os.umask(umask)
    try:
        out = tmp_path / "run"
        assert cli(["run", PM, "--out", out, *FAST, "--save-controllers"], capsys)[0] == 0
        assert cli(["run", PM, "--out", out, "--force", *FAST, "--save-controllers"], capsys)[0] == 0
        sw = tmp_path / "sweep"
        assert cli([*SWEEP, "--out", sw, *FAST[1:]], capsys)[0] == 0
    finally:
        os.umask(old)
    want_dir, want_file = 0o777 & ~umask, 0o666 & ~umask
    for root in (out, sw):
        modes = _modes(root)
        for name, mode in modes.items():
            want = want_dir if (root / name).is_dir() else want_file
            assert mode == want, f"{root.name}/{name}: mode {mode:o}, the umask {umask:03o} gives {want:o}"
    names = set(_modes(out)) | {f"sweep/{k}" for k in _modes(sw)}
    for f in ("summary.json", "results.csv", "trajectories.npz", "comparison.png", "controllers/h.npz",
              "sweep/sweep.csv", "sweep/sweep.json"):
        assert f in names, sorted(names)
    assert any(n.startswith("sweep/000-") and n.endswith("point.json") for n in names)
    assert not dots(tmp_path)


def test_write_atomic_keeps_the_old_file_on_failure(tmp_path):
    from hocp.outdir import write_atomic
    f = tmp_path / "a.csv"
    write_atomic(f, lambda tmp: tmp.write_text("one"))
    assert f.read_text() == "one"

    def half(tmp):
        tmp.write_text("tw")
        raise OSError("disk full")
    with pytest.raises(OSError):
        write_atomic(f, half)
    assert f.read_text() == "one" and [p.name for p in tmp_path.iterdir()] == ["a.csv"]

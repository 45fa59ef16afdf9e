"""SIGINT / SIGTERM at any moment of ``hocp run`` / ``hocp sweep`` (issue 11): exit 130,
"interrupted; no output written", no traceback, no output, no ``.NAME.*`` temporary
directory, no stray worker process; a signal during the final rename either completes it
(exit 0, said so) or rolls it back. Also: output into a closed pipe ends quietly.

Each case is a subprocess (the point is the exit code and the signal). The larger delay
sweep is marked slow."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PM = str(ROOT / "problems" / "point_mass.yaml")
#: minutes of work, and little memory in its first seconds
LONG = ["--set", "horizon.steps=300000", "--set", "noise.rollouts=2"]
#: a few seconds of work
SMALL = ["--set", "noise.rollouts=400"]
MESSAGE = "interrupted; no output written"


def _env(**extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.update(extra)
    return env


def spawn(args, **env):
    return subprocess.Popen([sys.executable, "-m", "hocp", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env(**env), cwd=str(ROOT))


def finish(proc, timeout=30):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"no exit {timeout} s after the signal: {err[-2000:]}")
    return proc.returncode, out, err


def interrupted_cleanly(tmp_path, code, err, sig, *, first_instant=False):
    assert not [p for p in tmp_path.iterdir()], [p.name for p in tmp_path.iterdir()]
    if first_instant and code != 130:
        # the signal came before the interpreter ran hocp's first line (its own start-up,
        # `site` and the .pth files, ~40-60 ms after exec on a loaded machine): Python's or
        # the kernel's default (killed by the signal, or a KeyboardInterrupt in `site`);
        # nothing of hocp ran, so nothing was written
        assert code in (-sig, 1) and "hocp" not in err.replace("__editable___hocp", ""), (code, err)
        return
    assert "Traceback" not in err and "Error" not in err, err
    assert code == 130, (code, err)
    assert err.strip().splitlines()[-1] == f"hocp: {MESSAGE}", err


def run_and_signal(tmp_path, delay, sig, extra, *, second=None):
    out = tmp_path / "out"
    proc = spawn(["run", PM, "--out", out, "--quiet", *extra])
    time.sleep(delay)
    assert proc.poll() is None, "the run finished before the signal"
    proc.send_signal(sig)
    t0 = time.perf_counter()
    if second is not None:
        time.sleep(second)
        proc.send_signal(signal.SIGINT)
    code, _, err = finish(proc)
    return code, err, time.perf_counter() - t0


FAST_CASES = [(signal.SIGINT, 0.0), (signal.SIGTERM, 0.05), (signal.SIGINT, 0.2), (signal.SIGTERM, 0.5),
              (signal.SIGINT, 1.0), (signal.SIGTERM, 2.0)]


@pytest.mark.parametrize("sig,delay", FAST_CASES, ids=[f"{s.name}-{d}s" for s, d in FAST_CASES])
def test_signal_at_any_time_of_a_long_run(sig, delay, tmp_path):
    code, err, secs = run_and_signal(tmp_path, delay, sig, LONG)
    interrupted_cleanly(tmp_path, code, err, sig, first_instant=delay <= 0.05)
    assert secs < 10


@pytest.mark.slow
@pytest.mark.parametrize("spec", ["small", "long"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("delay", [0.0, 0.05, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0])
def test_signal_delay_sweep(spec, sig, delay, tmp_path):
    code, err, secs = run_and_signal(tmp_path, delay, sig, SMALL if spec == "small" else LONG)
    interrupted_cleanly(tmp_path, code, err, sig, first_instant=delay <= 0.05)
    assert secs < 10


@pytest.mark.parametrize("gap", [0.0, 0.3])
def test_double_ctrl_c(gap, tmp_path):
    code, err, _ = run_and_signal(tmp_path, 1.0, signal.SIGINT, LONG, second=gap)
    interrupted_cleanly(tmp_path, code, err, signal.SIGINT)


def _pause_at_swap(tmp_path, force: bool, sig, wait: float):
    """Run with the test hook that pauses between the renames; signal there."""
    out = tmp_path / "run"
    if force:
        out.mkdir()
        (out / "summary.json").write_text('{"old": true}')
    proc = spawn(["run", PM, "--out", out, "--quiet", "--set", "noise.rollouts=3", "--set", "horizon.steps=30",
                  "--set", "controllers=[{type: hierarchical, label: h}]"] + (["--force"] if force else []),
                 HOCP_TEST_PAUSE_AT_SWAP=str(wait))
    line = proc.stderr.readline()
    assert "pausing at the swap" in line, line + proc.stderr.read()
    proc.send_signal(sig)
    time.sleep(0.05)
    proc.send_signal(signal.SIGINT)                 # and a second one
    code, _, err = finish(proc)
    return out, code, err


@pytest.mark.parametrize("force", [True, False], ids=["force", "new"])
def test_signal_during_the_final_rename_completes_it(force, tmp_path):
    out, code, err = _pause_at_swap(tmp_path, force, signal.SIGTERM, 0.5)
    assert code == 0 and "Traceback" not in err and MESSAGE not in err
    assert "written completely" in err
    s = json.loads((out / "summary.json").read_text())
    assert "old" not in s and s["controllers"]["h"]["status"] == "optimal"
    assert [p.name for p in tmp_path.iterdir()] == ["run"]      # no .run.* / .run.old.* left


def test_workers_interrupted_leave_no_processes(tmp_path):
    psutil = pytest.importorskip("psutil")
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    proc = spawn(["run", PM, "--out", out, "--quiet", "--workers", "2", *LONG,
                  "--set", "targets=[{target: 0.5}, {target: 1.5}]"])
    parent = psutil.Process(proc.pid)
    kids = []
    t_end = time.time() + 25
    while time.time() < t_end and len(kids) < 2:     # the cluster's worker processes are up
        time.sleep(0.25)
        kids = parent.children(recursive=True)
    assert kids, "no Dask worker processes started"
    time.sleep(1.0)
    kids = parent.children(recursive=True)
    proc.send_signal(signal.SIGINT)
    code, _, err = finish(proc, timeout=40)
    interrupted_cleanly(tmp_path, code, err, signal.SIGINT)
    time.sleep(0.5)
    alive = [k for k in kids if k.is_running() and k.status() != psutil.STATUS_ZOMBIE]
    assert not alive, [k.cmdline() for k in alive]


def test_sweep_interrupted_then_resumed(tmp_path):
    out = tmp_path / "sw"
    grid = ["--grid", "parameters.target=0.5,1.5", "--set", "noise.rollouts=3", "--set", "horizon.steps=30",
            "--set", "controllers=[{type: hierarchical, label: h}]", "--quiet"]
    proc = spawn(["sweep", PM, "--out", out, *grid], HOCP_TEST_PAUSE_AT_SWAP="0.6")
    line = proc.stderr.readline()                   # the first point is being renamed into place
    assert "pausing at the swap" in line, line + proc.stderr.read()
    proc.send_signal(signal.SIGINT)
    code, _, err = finish(proc)
    assert code == 130 and "Traceback" not in err and "--resume" in err
    assert "1 point(s) finished in this run" in err     # the point being renamed completed
    assert sorted(p.name for p in out.iterdir()) == ["000-target=0.5", "sweep.json"]
    r = subprocess.run([sys.executable, "-m", "hocp", "sweep", PM, "--out", str(out), *grid, "--resume"],
                       capture_output=True, text=True, env=_env(), cwd=str(ROOT), timeout=120)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == ["000-target=0.5", "001-target=1.5", "sweep.csv", "sweep.json"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_sweep_interrupted_before_any_point_leaves_nothing(tmp_path):
    out = tmp_path / "sw"
    proc = spawn(["sweep", PM, "--out", out, "--grid", "parameters.target=0.5,1.0", *LONG, "--quiet"])
    time.sleep(1.5)
    proc.send_signal(signal.SIGTERM)
    code, _, err = finish(proc)
    interrupted_cleanly(tmp_path, code, err, signal.SIGTERM)


@pytest.mark.parametrize("argv", [["list"], ["show", "fig6_arm_reaching"]])
def test_closed_pipe_is_quiet(argv):
    """`hocp list | head -1`: the reader is gone before hocp writes."""
    proc = spawn(argv)
    proc.stdout.close()                              # the reading end is gone: EPIPE
    err = proc.stderr.read()
    proc.wait(timeout=60)
    assert proc.returncode == 0 and "BrokenPipe" not in err and "Traceback" not in err, err
    if argv == ["list"]:
        r = subprocess.run(f"{sys.executable} -m hocp list | head -1", shell=True, capture_output=True,
                           text=True, env=_env(), cwd=str(ROOT), timeout=60)
        assert len(r.stdout.splitlines()) == 1 and r.stderr == ""


@pytest.mark.slow
def test_signals_around_the_end_of_a_run_are_consistent(tmp_path):
    """Signals every 0.1 s across the end of a short run: each outcome is either 130 with
    nothing written or 0 with the complete results - never a mixture, never death by signal."""
    outcomes = set()
    for i in range(30):
        case = tmp_path / f"c{i}"
        case.mkdir()
        out = case / "o"
        proc = spawn(["run", PM, "--out", out, "--quiet", "--set", "noise.rollouts=3", "--set", "horizon.steps=30",
                      "--set", "controllers=[{type: hierarchical, label: h}]"])
        time.sleep(1.0 + 0.1 * i)
        proc.send_signal(signal.SIGINT if i % 2 else signal.SIGTERM)
        code, _, err = finish(proc)
        assert "Traceback" not in err
        if code == 130:
            assert list(case.iterdir()) == [] and MESSAGE in err
        else:
            assert code == 0 and [p.name for p in case.iterdir()] == ["o"] and (out / "summary.json").is_file()
        outcomes.add(code)
    assert outcomes <= {0, 130}

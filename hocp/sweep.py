"""A spec run over the Cartesian product of ``--grid`` values (``hocp sweep``: :mod:`hocp.cli.sweep`).

    hocp sweep SPEC --out DIR --grid key.path=v1,v2,... [--grid ...] [--set ...]
               [--workers N | --scheduler ADDRESS] [--models-dir DIR] [--resume] [--force] [--quiet]

Each point is a normal run directory ``DIR/NNN-key=value-...`` (summary.json with the
point's spec, results.csv, trajectories.npz, figures; plus point.json with the swept values
and the run's wall time), written whole or not at all as soon as the point finishes.
``DIR/sweep.csv`` has one row per point and controller: ``point``, the swept key paths,
then the point's rows of :func:`hocp.results.summary_rows` (a controller comparison: cost,
noisy cost, gap, noisy gap, final error, status, times, means over targets; a paper study:
its headline rows), and ``run_seconds``. Values are parsed as YAML, as with ``--set``; a
value holding commas goes in brackets (``--grid x0=[0.1,0.2],[0.3,0.4]``).

Points run one after another, or as units on Dask (``--workers``), each point in one worker
process, so every point's numbers equal those of ``hocp run`` with the same overrides.
``--resume`` keeps every finished point (a directory whose summary.json holds exactly the
point's spec) and runs the others; a point that fails is reported and left unfinished.
"""
from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

from . import _interrupt
from .errors import SpecError
from .status import INTERRUPTED

__all__ = ["parse_grid", "sweep_points", "run_sweep", "after_interrupt"]


def _split_values(text: str) -> list[str]:
    """Split on commas outside brackets and quotes."""
    out, depth, cur, quote = [], 0, "", None
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
            continue
        cur += ch
    out.append(cur.strip())
    return out


def parse_grid(items: list[str]) -> list[tuple[str, list[str]]]:
    """``key.path=v1,v2`` strings -> [(key, [raw values])]; SpecError on bad syntax."""
    if not items:
        raise SpecError("--grid", "give at least one --grid key.path=v1,v2,...")
    grid, seen = [], set()
    for item in items:
        if "=" not in item:
            raise SpecError("--grid", f"expected key.path=v1,v2,..., found {item!r}")
        key, raw = (s.strip() for s in item.split("=", 1))
        if not key or not re.fullmatch(r"[A-Za-z_][\w]*(\[\d+\])*(\.[A-Za-z_][\w]*(\[\d+\])*)*", key):
            raise SpecError("--grid", f"{key!r} is not a key path like study.noise_sigma or x0[1]")
        if key in seen:
            raise SpecError("--grid", f"{key} appears twice; give all its values in one --grid")
        values = _split_values(raw)
        if not raw or any(v == "" for v in values):
            raise SpecError("--grid", f"{item!r}: empty value (expected {key}=v1,v2,...)")
        seen.add(key)
        grid.append((key, values))
    return grid


def _slug(key: str, value: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", f"{key.split('.')[-1]}={value}")[:40]


def sweep_points(base: dict, sets: list[str], grid, base_dir: str | None = None,
                 models_dir: str | None = None) -> list[dict]:
    """Every point: name, swept values (parsed), and its spec (validated by building it;
    ``models_dir``: the ``--models-dir`` opt-in for its model files)."""
    from .spec import cached_study
    from .spec.loader import _yaml, apply_overrides
    points = []
    for i, combo in enumerate(itertools.product(*[vals for _, vals in grid])):
        over = [f"{k}={v}" for (k, _), v in zip(grid, combo)]
        spec = json.loads(json.dumps(apply_overrides(base, list(sets) + over), default=str))
        try:
            cached_study(spec, base_dir, models_dir)       # validated once; the run and the write reuse it
        except SpecError as exc:
            raise SpecError(exc.path, f"{exc.detail} (sweep point {', '.join(over)})") from None
        name = "-".join([f"{i:03d}"] + [_slug(k, v) for (k, _), v in zip(grid, combo)])
        points.append({"name": name, "values": {k: _yaml(v) for (k, _), v in zip(grid, combo)},
                       "spec": spec, "base_dir": base_dir, "models_dir": models_dir})
    return points


def _point_unit(_context, point: dict, progress=None) -> dict:
    """One point: a whole ``hocp run`` in this process; figures come back as file bytes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .spec import cached_study
    from .runner import run_study
    t0 = time.perf_counter()
    try:
        result = run_study(cached_study(point["spec"], point["base_dir"], point.get("models_dir")))
    except Exception as exc:  # noqa: BLE001 - the point is reported failed, the sweep goes on
        if _interrupt.is_interrupt(exc):
            raise KeyboardInterrupt from exc
        return {"error": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - t0}
    from .plotting import save_figure
    files = {}
    with tempfile.TemporaryDirectory() as tmp:     # the study's own figures, as hocp run writes them
        for name, fig in result.figures.items():
            for path in save_figure(fig, Path(tmp) / name):
                files[path.name] = path.read_bytes()
            plt.close(fig)
    result.figures = {}
    return {"result": result, "files": files, "seconds": time.perf_counter() - t0}


def _finished(folder: Path, point: dict) -> bool:
    f = folder / "summary.json"
    if not f.is_file():
        return False
    try:
        return json.loads(f.read_text(encoding="utf-8")).get("spec") == point["spec"]
    except (OSError, ValueError):
        return False


def _write_point(root: Path, point: dict, out: dict) -> None:
    """The point's run directory, written whole or not at all (:mod:`hocp.outdir`); a
    point directory of an earlier sweep is replaced."""
    from .results import versions, write_run
    from .outdir import OutputDir
    from .spec import cached_study
    result = out["result"]
    study = cached_study(point["spec"], point["base_dir"], point.get("models_dir"))
    result.summary.update({"versions": versions(), "seed": study.seed, "spec": point["spec"],
                           "spec_dir": point["base_dir"]})
    if point.get("models_dir") is not None:
        result.summary["models_dir"] = point["models_dir"]

    def fill(tmp: Path) -> None:
        write_run(tmp, study, result)
        for name, data in out["files"].items():
            (tmp / name).write_bytes(data)
        (tmp / "point.json").write_text(json.dumps({"values": point["values"], "run_seconds": out["seconds"]},
                                                   indent=2, default=str), encoding="utf-8")

    OutputDir(root / point["name"], force=True, marker="point.json", what="sweep point").write(fill, final=False)


def _csv_rows(root: Path, points: list[dict], failures: dict) -> list[dict]:
    from .results import load_run, summary_rows
    rows = []
    for pt in points:
        base = {"point": pt["name"], **pt["values"]}
        if pt["name"] in failures:
            rows.append({**base, "status": "error", "message": failures[pt["name"]]})
            continue
        folder = root / pt["name"]
        if not _finished(folder, pt):
            rows.append({**base, "status": "not run"})
            continue
        run = load_run(folder)
        secs = json.loads((folder / "point.json").read_text(encoding="utf-8")).get("run_seconds")
        for r in summary_rows(run.summary) or [{}]:
            rows.append({**base, **r, "failed": run.summary.get("failed"), "run_seconds": secs})
    return rows


MARKER = "sweep.json"


def sweep_dir(out, *, resume: bool = False, force: bool = False, spec=None):
    """The :class:`~hocp.outdir.OutputDir` of a sweep root, checked (exit 2 before any point
    runs): a new directory, an empty one, or - with ``--resume`` / ``--force`` - a sweep
    directory (``sweep.json`` or ``sweep.csv`` in it); never anyone else's data."""
    from .outdir import OutputDir
    root = OutputDir(out, force=force, spec=spec, marker=MARKER, what="sweep")
    if root.path is not None and (root.path / "sweep.csv").is_file():
        root.marker = "sweep.csv"          # a sweep of an earlier hocp, or one that finished
    empty = root.path is not None and root.path.is_dir() and not os.path.islink(root.path) \
        and not any(root.path.iterdir())
    try:
        root.check(exists_ok=resume or empty)
    except SpecError as exc:
        if root.path is not None and root.path.is_dir() and not (resume or force) and "--force" in exc.detail:
            raise SpecError("--out", f"{out} exists; pass --resume to keep its finished points or "
                                     "--force to start over") from None
        raise
    return root


def _start_root(root, spec_path, grid, force: bool) -> bool:
    """Create (or, with --force, empty) the sweep root; True if this call created it."""
    from .outdir import temp_dir
    path = root.path
    created = not path.exists()
    with _interrupt.deferred():
        if force and path.is_dir() and any(path.iterdir()):
            trash = temp_dir(f".{path.name}.old.", path.parent)
            os.replace(path, trash / path.name)
            created = True
        else:
            trash = None
        path.mkdir(parents=True, exist_ok=True)
        (path / MARKER).write_text(json.dumps({"spec": str(spec_path), "grid": grid}, indent=2), encoding="utf-8")
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)
    return created


def run_sweep(spec_path, out, grid: list[str], *, sets=(), executor=None, resume: bool = False,
              force: bool = False, progress=None, state: dict | None = None, points=None,
              models_dir: str | None = None) -> dict:
    """Run (or resume) a sweep; returns {"points", "ran", "kept", "failed": {name: message}}.
    ``state`` (optional dict) is filled as the sweep goes: ``root``, ``created`` (this call
    made the root), ``written`` (point names written so far) - what an interrupt leaves.
    ``points``: the :func:`sweep_points` of these arguments when the caller has them already;
    ``models_dir``: the ``--models-dir`` opt-in for the spec's model files."""
    from .parallel import SerialExecutor
    from .results import write_csv
    from .spec.loader import load_spec
    state = {} if state is None else state
    if points is None:
        points = sweep_points(load_spec(spec_path), list(sets), parse_grid(grid), str(Path(spec_path).resolve().parent),
                              models_dir)
    root_dir = sweep_dir(out, resume=resume, force=force, spec=spec_path)
    root = root_dir.path
    state.update(root=root, created=_start_root(root_dir, spec_path, grid, force), written=[])
    todo = [p for p in points if not (resume and _finished(root / p["name"], p))]
    ex = executor or SerialExecutor()
    failures: dict = {}
    if progress is not None and hasattr(progress, "reset"):
        progress.reset(len(todo), desc="sweep points", unit="point")

    def done(i: int, out: dict) -> None:
        if "error" in out:
            failures[todo[i]["name"]] = out["error"]
        else:
            _write_point(root, todo[i], out)
            state["written"].append(todo[i]["name"])

    ex.map(_point_unit, todo, names=[f"point {p['name']}" for p in todo], progress=progress, on_result=done)
    write_csv(_csv_rows(root, points, failures), root / "sweep.csv", columns=["point"] + [k for k, _ in parse_grid(grid)])
    solver_failed = [p["name"] for p in todo if p["name"] not in failures and _failed(root / p["name"])]
    return {"points": len(points), "ran": len(todo) - len(failures), "kept": len(points) - len(todo),
            "failed": failures, "solver_failed": solver_failed}


def _failed(folder: Path) -> bool:
    try:
        return bool(json.loads((folder / "summary.json").read_text(encoding="utf-8")).get("failed"))
    except (OSError, ValueError):
        return False


def after_interrupt(state: dict) -> str:
    """Tidy the sweep root after an interrupt; the (true) message of what is left."""
    root, written = state.get("root"), state.get("written", [])
    if root is None:
        return INTERRUPTED
    if not written and state.get("created"):
        try:
            if {p.name for p in root.iterdir()} <= {MARKER}:
                shutil.rmtree(root)
                return INTERRUPTED
        except OSError:
            pass
    kept = [p.name for p in root.iterdir() if (p / "point.json").is_file()] if root.is_dir() else []
    return (f"interrupted; {len(written)} point(s) finished in this run, {len(kept)} complete point(s) "
            f"in {root} (no partial point written; --resume runs the others)")

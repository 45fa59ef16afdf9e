"""Results read back: :func:`load_run` and the results table (``results.csv``).

``hocp run`` writes ``DIR/results.csv``: one row per controller and target with the
headline numbers (columns :data:`COLUMNS`; for a paper study, the rows of its headline
table). Numbers are written in full precision (``repr``), empty cells are missing values,
gaps are ratios (cost / cost_optimal - 1, not percentages); ``message`` carries the entry's
message and then its ``warnings`` (each prefixed ``warning:``).

``load_run(DIR)`` returns a :class:`Run`: ``summary`` (summary.json), ``spec`` (the spec as
run, every ``--set`` applied), ``table()`` (the rows of results.csv as dicts), ``labels``,
and ``run["optimal"]`` / ``run["optimal", target]`` a :class:`Trajectory` whose
``signal(name)`` returns any state, control, output — or, rebuilt from the spec, any named
signal of the plant (``hand_x`` of the manipulators and the arm).
"""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import SpecError

__all__ = ["load_run", "Run", "Trajectory", "results_table", "write_csv", "read_csv", "COLUMNS",
           "format_gap", "format_rows", "summary_rows", "write_run_extras", "reference_label", "json_safe"]

#: columns of results.csv for controller comparisons (a run's rows; sweeps add the swept keys)
COLUMNS = ("target", "controller", "status", "cost", "cost_noisy", "gap", "gap_noisy", "final_error",
           "final_error_noisy", "cost_state", "cost_control", "cost_terminal", "cost_noisy_std",
           "design_time_s", "rollout_time_s", "solve_time_s", "message")


def entry_row(label: str, e: dict) -> dict:
    """One controller's summary entry as a row of COLUMNS (without ``target``)."""
    noisy = e.get("noisy") if isinstance(e.get("noisy"), dict) else {}
    return {"controller": label, "status": e.get("status"), "cost": e.get("cost_total"),
            "cost_noisy": noisy.get("cost_total"), "gap": e.get("gap"), "gap_noisy": e.get("gap_noisy"),
            "final_error": e.get("final_error"), "final_error_noisy": noisy.get("final_error"),
            "cost_state": e.get("cost_state"), "cost_control": e.get("cost_control"),
            "cost_terminal": e.get("cost_terminal"), "cost_noisy_std": noisy.get("cost_total_std"),
            "design_time_s": e.get("design_time_s"), "rollout_time_s": e.get("rollout_time_s"),
            "solve_time_s": e.get("solve_time_s"),
            "message": "; ".join([e.get("message") or ""][:bool(e.get("message"))]
                                 + [f"warning: {w}" for w in e.get("warnings") or []]) or None}


def results_table(summary: dict) -> list[dict]:
    """Rows of headline numbers: per controller and target (``param.NAME`` columns give the
    target's parameters), or a paper study's headline rows."""
    if summary.get("study_type"):
        from .studies.headlines import headline_rows
        return headline_rows(summary["study_type"], summary.get("study") or {})
    if "targets" in summary:
        return [{"target": ti, **{f"param.{k}": v for k, v in t.get("params", {}).items()},
                 **entry_row(label, e)}
                for ti, t in enumerate(summary["targets"]) for label, e in t["controllers"].items()]
    return [{"target": 0, **entry_row(label, e)} for label, e in summary.get("controllers", {}).items()]


def format_gap(g) -> str:
    """A gap (cost / cost_optimal - 1) as a signed percentage: +327.1%, -0.0%, +5.66e+07%; n/a."""
    if g is None or (isinstance(g, float) and not math.isfinite(g)):
        return "n/a"
    pct = 100.0 * g
    return f"{pct:+.1f}%" if abs(pct) < 1e5 else f"{pct:+.2e}%"


_HEADERS = {"controller": "controller", "status": "status", "cost": "cost", "cost_noisy": "noisy cost",
            "gap": "gap", "gap_noisy": "noisy gap", "final_error": "final error", "solve_time_s": "time [s]",
            "seconds": "time [s]"}


def _fmt(col: str, v, ref: bool = False) -> str:
    if col.startswith("gap"):
        return "ref" if ref and v is None else format_gap(v)
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3f}" if col in ("solve_time_s", "seconds") else f"{v:.5g}"
    return str(v)


def format_rows(rows: list[dict], columns=None, reference: str | None = None) -> str:
    """A plain-text table of rows (gaps as signed percentages, missing values as n/a; the
    ``reference`` controller's gaps read ``ref``)."""
    if not rows:
        return ""
    cols = list(columns or [])
    if not cols:
        for r in rows:
            cols += [k for k in r if k not in cols]
    cells = [[_HEADERS.get(c, c) for c in cols]] + [[_fmt(c, r.get(c), r.get("controller") == reference)
                                                     for c in cols] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    lines = ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
             for row in cells]
    return "\n".join(lines)


#: columns ``hocp run`` prints for a controller comparison
PRINTED = ("controller", "status", "cost", "cost_noisy", "gap", "gap_noisy", "final_error", "solve_time_s")


def reference_label(summary: dict) -> str | None:
    """The controller gaps are measured against: the first ``optimal`` one (``optimal`` in a study)."""
    if summary.get("study_type"):
        return "optimal"
    for c in (summary.get("spec") or {}).get("controllers") or []:
        if c == "optimal" or (isinstance(c, dict) and c.get("type") == "optimal"):
            return "optimal" if isinstance(c, str) else c.get("label", "optimal")
    return None


def summary_rows(summary: dict) -> list[dict]:
    """The rows ``hocp run`` prints: per controller (means over targets), or a study's headline."""
    if summary.get("study_type"):
        return results_table(summary)
    return [entry_row(label, e) for label, e in summary.get("controllers", {}).items()]


def _cell(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def _atomic_text(path: Path, text: str) -> None:
    from .outdir import write_atomic
    write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8", newline=""))


def write_csv(rows: list[dict], path, columns=None) -> None:
    """Write rows (dicts) as CSV, whole or not at all; columns in first-seen order."""
    cols = list(columns or [])
    for r in rows:
        cols += [k for k in r if k not in cols]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    _atomic_text(Path(path), buf.getvalue())


def _parse(text: str):
    if text == "":
        return None
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def read_csv(path) -> list[dict]:
    """Rows of a CSV written by :func:`write_csv`, numbers parsed, empty cells None."""
    with open(path, encoding="utf-8", newline="") as fh:
        return [{k: _parse(v) for k, v in row.items()} for row in csv.DictReader(fh)]


@dataclass
class Trajectory:
    """One controller's rollouts for one target, signals by name."""

    label: str
    target: int
    t: np.ndarray
    x: np.ndarray                      # (N+1, n_x), deterministic
    u: np.ndarray                      # (N, n_u)
    y: np.ndarray                      # (N+1, n_y)
    state_names: tuple
    control_names: tuple
    output_names: tuple
    x_noisy: np.ndarray | None = None  # (R, N+1, n_x)
    u_noisy: np.ndarray | None = None
    y_noisy: np.ndarray | None = None
    entry: dict = field(default_factory=dict)   # the summary entry of this controller and target
    _plant_signal: object = field(default=None, repr=False)

    @property
    def names(self) -> tuple:
        return self.state_names + self.control_names + self.output_names

    def signal(self, name: str, noisy: bool = False) -> np.ndarray:
        """A state, control or output by name: (N+1,) or (N,); ``noisy``: (R, N+1) or (R, N).
        Other named plant signals (``hand_x``...) are evaluated on the states."""
        x, u, y = (self.x_noisy, self.u_noisy, self.y_noisy) if noisy else (self.x, self.u, self.y)
        if x is None:
            raise KeyError(f"{self.label}: this run has no noisy rollouts")
        for names, arr in ((self.state_names, x), (self.control_names, u), (self.output_names, y)):
            if name in names:
                return arr[..., names.index(name)]
        if self._plant_signal is not None:
            return self._plant_signal(name, x, self.target)
        raise KeyError(f"unknown signal {name!r}; have {', '.join(self.names)}")


class Run:
    """A run directory read back (module docstring)."""

    def __init__(self, path: Path, summary: dict, arrays: dict):
        self.path, self.summary, self.arrays = path, summary, arrays
        self.spec: dict = summary.get("spec", {})
        self.study_type: str | None = summary.get("study_type")
        self.study: dict = summary.get("study") or {}

    @property
    def labels(self) -> list[str]:
        return list(self.summary.get("controllers", {}))

    @property
    def n_targets(self) -> int:
        return len(self.summary["targets"]) if "targets" in self.summary else 1

    def table(self) -> list[dict]:
        """The rows of results.csv (:func:`results_table` of the summary)."""
        return results_table(self.summary)

    def entry(self, label: str, target: int = 0) -> dict:
        if "targets" in self.summary:
            return self.summary["targets"][target]["controllers"][label]
        return self.summary["controllers"][label]

    def __getitem__(self, key) -> Trajectory:
        label, target = key if isinstance(key, tuple) else (key, None)
        if self.study_type:
            raise KeyError(f"{self.path} holds the paper study {self.study_type}: its arrays are in "
                           f"run.arrays ({', '.join(sorted(self.arrays)[:8])}...), its numbers in run.study")
        if label not in self.labels:
            raise KeyError(f"no controller {label!r} in {self.path}; have {', '.join(self.labels)}")
        if target is None and self.n_targets > 1:
            raise KeyError(f"{self.path} has {self.n_targets} targets: ask for run[{label!r}, i]")
        target = target or 0
        prefix = f"target{target}/{label}" if self.n_targets > 1 else label
        a = self.arrays
        if f"{prefix}/x" not in a:
            raise KeyError(f"{label!r} (target {target}) has no trajectory (its design failed, or "
                           "outputs.trajectories is false)")
        names = lambda k: tuple(str(s) for s in a[k])  # noqa: E731
        return Trajectory(label, target, a["t"], a[f"{prefix}/x"], a[f"{prefix}/u"], a[f"{prefix}/y"],
                          names("state_names"), names("control_names"), names("output_names"),
                          a.get(f"{prefix}/x_noisy"), a.get(f"{prefix}/u_noisy"), a.get(f"{prefix}/y_noisy"),
                          entry=self.entry(label, target), _plant_signal=self._plant_signal)

    @cached_property
    def built(self):
        """The spec built again: a :class:`~hocp.spec.Study` (plants, problems, controllers),
        or a :class:`~hocp.spec.PaperStudy` for a ``study:`` spec (its type and options)."""
        from .spec.loader import build_study
        return build_study(json.loads(json.dumps(self.spec)), self.summary.get("spec_dir"),
                           models_dir=self.summary.get("models_dir"))

    def problem(self, label: str | None = None, target: int = 0):
        """The Problem a controller ran on (its own y map's problem for a task variant)."""
        st = self.built
        spec = next((c for c in st.controllers if c.label == label), None) if label else None
        return ((spec.problems or st.problems) if spec else st.problems)[target]

    def controller(self, label: str, target: int = 0, *, noisy: bool = False):
        """A controller saved by ``--save-controllers``, loaded onto its problem; ``noisy``:
        the one its noisy rollouts ran (an optimum's reference under noise, where it has one)."""
        from .persist import load_controller
        name = (f"target{target}/{label}" if self.n_targets > 1 else label)
        if noisy and (self.path / "controllers" / f"{name}.noisy.npz").is_file():
            name += ".noisy"
        path = self.path / "controllers" / f"{name}.npz"
        if not path.is_file():
            raise SpecError(str(path), "no saved controller here; run with --save-controllers")
        return load_controller(path, self.problem(label, target))

    def _plant_signal(self, name: str, x: np.ndarray, target: int) -> np.ndarray:
        import casadi as ca
        prob = self.built.problems[target]
        sig = prob.plant.signals
        if name not in sig:
            raise KeyError(f"unknown signal {name!r}; plant signals: {', '.join(sig)}")
        fn = ca.Function("sig", [prob.plant.sym.x, prob.plant.sym.p], [sig[name]])
        flat = x.reshape(-1, x.shape[-1])
        vals = np.array(fn.map(flat.shape[0])(flat.T, np.repeat(prob.p.reshape(-1, 1), flat.shape[0], 1)), float)
        return vals.reshape(x.shape[:-1])

    def __repr__(self) -> str:
        what = f"study {self.study_type}" if self.study_type else f"{len(self.labels)} controller(s)"
        return f"Run({str(self.path)!r}, {self.summary.get('problem')!r}, {what}, {self.n_targets} target(s))"


def write_run_extras(folder, result) -> None:
    """The files ``hocp run`` adds beside summary.json: results.csv (:func:`results_table`)
    and, with saved controllers, controllers/NAME.npz (:mod:`hocp.persist`)."""
    from .persist import write_payload
    folder = Path(folder)
    write_csv(results_table(result.summary), folder / "results.csv",
              columns=None if result.summary.get("study_type") else COLUMNS)
    for name, payload in (getattr(result, "controllers", None) or {}).items():
        write_payload(payload, folder / "controllers" / f"{name}.npz")


def versions() -> dict:
    """The versions of hocp and of the libraries that decide its numbers (summary.json ``versions``)."""
    import casadi
    import clarabel
    from . import __version__
    return {"hocp": __version__, "casadi": casadi.__version__, "clarabel": clarabel.__version__,
            "numpy": np.__version__}


def json_safe(obj):
    """A JSON-safe copy of a summary: numpy -> Python, non-finite floats -> None (summary.json
    is strict JSON: its readers need no NaN extension)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_run(folder, study, result) -> None:
    """A run directory's files into ``folder`` (the temporary directory :mod:`hocp.outdir`
    moves into place whole): summary.json, results.csv and saved controllers
    (:func:`write_run_extras`), trajectories.npz and the figures (PNG and PDF, the study's and
    :func:`hocp.run_plots.iter_run_figures`), as the study's ``outputs`` ask."""
    from . import _interrupt
    folder = Path(folder)
    with open(folder / "summary.json", "w", encoding="utf-8") as fh:
        json.dump(result.summary, fh, indent=2, allow_nan=False)
    write_run_extras(folder, result)
    if study.outputs.trajectories:
        np.savez_compressed(folder / "trajectories.npz", **result.arrays)
    if study.outputs.figures:
        import itertools
        import matplotlib.pyplot as plt
        from .plotting import save_figure
        from .run_plots import iter_run_figures
        for name, fig in itertools.chain(result.figures.items(), iter_run_figures(study, result)):
            _interrupt.check()
            save_figure(fig, folder / name)     # NAME.png and NAME.pdf, one figure at a time
            plt.close(fig)


def load_run(path) -> Run:
    """Read a directory written by ``hocp run`` (summary.json, trajectories.npz)."""
    p = Path(path)
    f = p / "summary.json"
    if not f.is_file():
        raise SpecError(str(p), "not a run directory (no summary.json); write one with hocp run SPEC --out DIR")
    try:
        summary = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SpecError(str(f), f"unreadable summary ({exc})") from None
    arrays: dict = {}
    if (p / "trajectories.npz").is_file():
        with np.load(p / "trajectories.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    return Run(p, summary, arrays)

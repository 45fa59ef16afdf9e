"""The checks every run entry passes, whatever its solver said (docs/outputs.md, "status"):
the verdict on the deterministic rollout (diverged or non-finite, R(x) not positive definite,
an output that misses its target, a state or control beyond the plant's limits), the noisy
rollouts against the state limits, the low level's fallback counts, and a controller that ends
below an optimum. Each takes an entry of summary.json and the rollouts and sets the entry's
status or appends warnings; :mod:`hocp.runner` calls them."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .model import Problem
from .simulate import Rollouts, describe_state, leaves_bounds
from .status import FAILED_STATUSES, UNREACHED_RTOL, join_messages

if TYPE_CHECKING:
    from .spec.loader import ControllerSpec

__all__ = ["verdict", "apply_verdict", "unreached", "limits_exceeded", "plant_limits", "state_limits",
           "excess", "noisy_state_limits", "noisy_prediction", "lowlevel_counts", "below_optimum", "indefinite_R",
           "UNREACHED_ATOL", "LIMIT_RTOL", "BELOW_OPTIMUM_RTOL", "PREDICTION_RTOL", "PREDICTION_SE"]

#: the reference's predicted E[J] is called off its Monte Carlo mean beyond this (relative) ...
PREDICTION_RTOL = 0.10
#: ... and beyond this many standard errors of that mean (what the sampling alone explains)
PREDICTION_SE = 3.0


def noisy_state_limits(entry: dict, noisy: Rollouts, problem: Problem, label: str, warnings: list,
                        x_bounds=None) -> None:
    """Where there are state limits (:func:`state_limits`: the plant's joint ranges and velocity
    limits, an optimum's own ``x_bounds``): how many finite noisy rollouts leave them by more than
    LIMIT_RTOL, and the worst excursion, in ``noisy.state_limits``; a warning when any does (the
    noise acts on the plant after the controller: neither level can stop it)."""
    lim, good = state_limits(problem, x_bounds), noisy.finite()
    if lim is None or good is None or not (np.isfinite(lim[0]).any() or np.isfinite(lim[1]).any()):
        return
    lb, ub = lim
    x = good.x                                             # (R, N+1, n_x)
    over, tol = excess(x, lb, ub)
    bad = over > tol
    outside = int(bad.any(axis=(1, 2)).sum())
    rec = {"rollouts_outside": outside, "rollouts": int(x.shape[0])}
    if outside:
        limit = np.broadcast_to(np.where(x > ub, ub, lb), x.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(bad & (limit != 0), np.abs(x / limit), 0.0)
        r, k, i = np.unravel_index(np.argmax(np.where(bad, over, 0.0)), x.shape)
        name = good.state_names[i]
        rec.update(worst_state=name, worst_excess=float(over[r, k, i]), worst_ratio=float(ratio.max()))
        warnings.append(f"under noise {label!r} leaves the state limits in {outside} of {x.shape[0]} rollouts "
                        f"(worst: {name} = {x[r, k, i]:.4g} at step {k} of rollout {r}, limit {limit[r, k, i]:.4g}; "
                        f"up to {ratio.max():.3g}x a limit)")
    entry["noisy"]["state_limits"] = rec


def noisy_prediction(entry: dict, noisy: Rollouts, reference: dict, label: str, warnings: list) -> None:
    """The reference under noise beside its own model: its predicted E[J] (the chosen
    candidate's, :class:`hocp.optimal.noise.NoisyReference`), the mean on its training draws
    (apart from the evaluation's) and the error of the prediction against the evaluation's
    Monte Carlo mean with its standard error (:func:`hocp.analysis.prediction_error`) in
    ``entry["noisy"]``; a warning when the prediction is off by more than PREDICTION_RTOL and
    PREDICTION_SE standard errors (the model of the noise does not match the simulator there,
    so the reference may not be the best policy under it)."""
    from .analysis import prediction_error
    chosen = reference.get("chosen")
    predicted = reference.get("predicted_cost", {}).get(chosen)
    rec = entry["noisy"]
    rec["predicted_cost"] = predicted
    rec["training_cost"] = reference.get("training_mean_cost", {}).get(chosen)
    err, se = prediction_error(predicted, noisy.cost_total)
    rec["prediction_error"], rec["prediction_error_se"] = err, se
    if err is not None and abs(err) > PREDICTION_RTOL and abs(err) > PREDICTION_SE * se:
        warnings.append(f"the reference under noise ({chosen}) predicts E[J] = {predicted:.4g}, {err:+.1%} off its "
                        f"Monte Carlo mean {predicted / (1 + err):.4g} (s.e. {se:.1%}): its model of the noise "
                        "does not match the simulator here")


def lowlevel_counts(entry: dict, det: Rollouts, warnings: list) -> None:
    """Low-level steps of the deterministic rollout that fell back (QP infeasible, rank-deficient
    X...): counted in ``lowlevel`` and, when any, warned about."""
    fb = det.diagnostics.get("fallbacks") or {}
    n_steps = sum((det.diagnostics.get("statuses") or {}).values())
    if not n_steps:
        return
    qp_bad = sum(n for why, n in fb.items() if why.startswith("qp "))
    entry["lowlevel"]["fallback_steps"] = int(sum(fb.values()))
    entry["lowlevel"]["qp_infeasible_steps"] = int(qp_bad)
    if qp_bad:
        warnings.append(f"the bounded low-level QP was infeasible or failed at {qp_bad} of {n_steps} steps "
                        "of the deterministic rollout; those steps used the penalty fallback (eq. 15), "
                        "so the task constraint X u = c holds only approximately there")
    elif fb:
        warnings.append(f"the low level fell back to the penalty form at {sum(fb.values())} of {n_steps} "
                        f"steps ({', '.join(f'{k}: {v}' for k, v in fb.items())})")


_COSTS = ("cost_total", "cost_state", "cost_control", "cost_terminal")


def verdict(entry: dict, det: Rollouts, problem: Problem, main_problem: Problem, y_target,
             label: str, warnings: list, tolerance: float = UNREACHED_RTOL, x_bounds=None) -> None:
    """The checks every entry passes, whatever its solver said (docs/outputs.md, "status"):
    a diverged or non-finite deterministic rollout (states, controls, outputs, costs; by
    :data:`~hocp.simulate.BLOWUP`), R(x) not positive definite along it (a negative control
    cost), an output that misses its target at the end (:func:`unreached`), a state or
    control beyond the plant's limits (:func:`limits_exceeded`; an optimum's states against
    its own ``x_bounds``, the spec's ``x_lb`` / ``x_ub``, which default to the plant's: where
    a spec relaxes them on purpose, passing the plant's is a warning naming where). The first
    that applies sets ``status`` and prefixes ``message``; a non-finite number in the entry
    never keeps an ok status."""
    verdict = None
    if det.divergence:
        d = det.divergence[0]
        status = "non_finite" if d["kind"] == "non_finite" else "diverged"
        verdict = (status, f"{label!r}: the deterministic rollout {'has non-finite values' if status == 'non_finite' else 'diverged'}"
                           f" at step {d['step']} (t = {d['t']:g}): {d['reason']}")
    if verdict is None:
        verdict = indefinite_R(det, problem, label)
    if verdict is None:
        bad = [k for k in _COSTS + ("final_error",) if entry.get(k) is not None and not np.isfinite(entry[k])]
        if bad:
            verdict = ("non_finite", f"{label!r}: {', '.join(bad)} not finite")
    if verdict is None:
        verdict = unreached(entry, det, main_problem, y_target, label, tolerance)
    if verdict is None:
        verdict = limits_exceeded(det, problem, label, x_bounds)
        if verdict is None and x_bounds is not None:
            relaxed = limits_exceeded(det, problem, label)
            if relaxed is not None:
                warnings.append(relaxed[1].replace("beyond the plant's limits", "beyond the plant's limits "
                                                   "(which its own x_lb / x_ub relax)", 1))
    if entry["cost_total"] is not None and np.isfinite(entry["cost_total"]) and entry["cost_total"] < 0:
        warnings.append(f"the total cost {entry['cost_total']:.6g} is negative (q or the terminal cost take "
                        "negative values); gaps to the optimum are not meaningful ratios")
    if verdict is not None:
        apply_verdict(entry, verdict)


def apply_verdict(entry: dict, verdict: tuple[str, str]) -> None:
    """A failed check sets the status of an entry that was ok (the solver's message kept after
    it), and is appended to the message of one that had already failed."""
    status, why = verdict
    if entry["status"] not in FAILED_STATUSES:
        entry["status"] = status
        entry["message"] = join_messages(why, entry["message"] and f"solver: {entry['message']}")
    else:
        entry["message"] = join_messages(entry["message"], why)


def indefinite_R(det: Rollouts, problem: Problem, label: str):
    """R(x_k) along the deterministic rollout: a negative eigenvalue makes the control cost
    unbounded below (a negative total cost is then no optimum)."""
    x = det.x[0, :-1]
    if not np.isfinite(x).all():
        return None
    N = x.shape[0]
    with np.errstate(all="ignore"):
        Rs = np.array(problem.cost.R.map(N)(x.T, np.repeat(problem.p.reshape(-1, 1), N, axis=1)), float)
    n_u = problem.plant.n_u
    Rs = Rs.reshape(n_u, N, n_u).transpose(1, 0, 2) if Rs.shape != (N, n_u, n_u) else Rs
    if not np.isfinite(Rs).all():
        k = int(np.argmax(~np.isfinite(Rs).reshape(N, -1).any(axis=1)))
        return ("non_finite", f"{label!r}: R(x) is not finite at step {k} (t = {k * problem.dt:g}; "
                              f"{describe_state(problem.plant.sym.states, x[k])})")
    Rsym = 0.5 * (Rs + Rs.transpose(0, 2, 1))
    eig = np.linalg.eigvalsh(Rsym)[:, 0]
    scale = np.abs(Rsym).max(axis=(1, 2)) + 1e-300
    bad = eig < -1e-12 * scale
    if not bad.any():
        return None
    k = int(np.argmax(bad))
    return ("indefinite_cost", f"{label!r}: R(x) is not positive definite along the rollout (from step {k}, "
                               f"t = {k * problem.dt:g}: smallest eigenvalue {eig[k]:.3g} at "
                               f"{describe_state(problem.plant.sym.states, x[k])}; {int(bad.sum())} of {N} steps): the control "
                               f"cost is unbounded below there (cost_control = {det.cost_control[0]:.6g})")


#: ``unreached``: an output ends farther from its target than this share of the task's scale
#: (the largest distance of any output from its target along the deterministic rollout, the
#: start included; a spec's ``task.tolerance``, by default :data:`hocp.status.UNREACHED_RTOL`) ...
#: ... and than this absolute floor (relative to 1 + |target|): an output that never moves off
#: its target is reached
UNREACHED_ATOL = 1e-6


def unreached(entry: dict, det: Rollouts, main_problem: Problem, y_target, label: str,
               rtol: float = UNREACHED_RTOL):
    """Outputs that miss their target at the end, judged on the final error whatever the start:
    |y_i(T) - y*_i| > rtol S (and > UNREACHED_ATOL (1 + |y*_i|)), S = max_{t, j}
    |y_j(t) - y*_j| along the deterministic rollout: the task's scale (the reach, or how far the
    motion went), so that an output that starts on its target and is driven off it counts and
    one that stays near it while another moves does not."""
    if y_target is None or not np.isfinite(det.x[0]).all():
        return None
    h, p = main_problem.task.h, main_problem.p
    N1 = det.x.shape[1]
    Y = np.array(h.map(N1)(det.x[0].T, np.repeat(p.reshape(-1, 1), N1, axis=1)), float).T
    yt = np.asarray(y_target, float).ravel()
    has = np.isfinite(yt)                          # outputs with a target (null: none)
    if not has.any():
        return None
    dev = np.where(has, np.abs(Y - np.where(has, yt, 0.0)), 0.0)
    scale, eN = float(dev.max()), dev[-1]
    bad = has & (eN > rtol * scale) & (eN > UNREACHED_ATOL * (1.0 + np.abs(np.where(has, yt, 0.0))))
    if not bad.any():
        return None
    names = main_problem.task.outputs
    which = ", ".join(f"{names[i]}: final error {eN[i]:.4g} (target {yt[i]:.4g})" for i in np.nonzero(bad)[0])
    moved = (eN < 0.999 * dev[0]) | (dev[0] <= UNREACHED_ATOL * (1.0 + np.abs(np.where(has, yt, 0.0))))
    hint = ("it did not move toward its target: can the controls reach the output?" if not moved[bad].all()
            else f"more than {rtol:.0%} of the task's scale ({scale:.4g}, the largest error along "
                 "the rollout) is left at the end")
    return ("unreached", f"{label!r}: the output misses its target ({which}); {hint}")


#: ``limits_exceeded``: a state or control beyond the plant's limit by more than this share of
#: the limit's magnitude (and 1e-9 absolute)
LIMIT_RTOL = 1e-3


def plant_limits(plant) -> dict:
    """{"x": (lb, ub), "u": (lb, ub)} of a plant: its control bounds and, where it has them
    (a URDF or bioMod plant: joint ranges and velocity limits), its state limits."""
    out = {"u": (plant.u_lb, plant.u_ub)}
    if getattr(plant, "x_lb", None) is not None and getattr(plant, "x_ub", None) is not None:
        out["x"] = (np.asarray(plant.x_lb, float), np.asarray(plant.x_ub, float))
    return out


def state_limits(problem: Problem, x_bounds=None) -> tuple[np.ndarray, np.ndarray] | None:
    """The states' limits (lb, ub): the plant's, or ``x_bounds`` (lb, ub), either None or a
    number or one per state, instead (an unset side keeps the plant's); None when neither has any."""
    base = plant_limits(problem.plant).get("x")
    if x_bounds is None or x_bounds == (None, None):
        return base
    n_x = problem.plant.n_x
    base = base or (np.full(n_x, -np.inf), np.full(n_x, np.inf))
    return tuple(b if v is None else np.broadcast_to(np.asarray(v, float), (n_x,)) for v, b in zip(x_bounds, base))


def excess(arr: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(how far ``arr`` lies beyond [lb, ub], the tolerance LIMIT_RTOL of the limit's magnitude
    + 1e-9 beyond which that counts)."""
    with np.errstate(invalid="ignore"):
        tol = LIMIT_RTOL * np.maximum(np.abs(np.where(np.isfinite(lb), lb, 0)),
                                      np.abs(np.where(np.isfinite(ub), ub, 0))) + 1e-9
        return np.maximum(arr - ub, 0) + np.maximum(lb - arr, 0), tol


def limits_exceeded(det: Rollouts, problem: Problem, label: str, x_bounds=None):
    """States (joint ranges, velocity limits) and commanded or applied controls (effort)
    beyond the plant's limits by more than LIMIT_RTOL of the limit along the deterministic
    rollout: the worst of each signal named, with the step and the limit. ``x_bounds``: the
    states' limits instead of the plant's (:func:`state_limits`)."""
    lim = {"u": (problem.plant.u_lb, problem.plant.u_ub)}
    xl = state_limits(problem, x_bounds)
    if xl is not None:
        lim["x"] = xl
    found = []
    for kind, arrs, names in (("x", (det.x[0],), det.state_names), ("u", (det.u[0], det.u_applied[0]), det.control_names)):
        if kind not in lim:
            continue
        lb, ub = lim[kind]
        for arr in arrs:
            over, tol = excess(arr, lb, ub)
            bad = over > tol
            for i in np.nonzero(bad.any(axis=0))[0]:
                k = int(np.argmax(over[:, i]))
                lim_i = ub[i] if arr[k, i] > ub[i] else lb[i]
                text = f"{names[i]} = {arr[k, i]:.4g} at step {k} (limit {lim_i:.4g}, {abs(arr[k, i] / lim_i) if lim_i else np.inf:.3g}x)"
                if text not in found:
                    found.append(text)
    if not found:
        return None
    return ("limits_exceeded", f"{label!r}: beyond the plant's limits: {'; '.join(found[:6])}"
                               + (f" and {len(found) - 6} more" if len(found) > 6 else ""))


#: a controller ends below an optimum when its cost is lower by more than this (relative)
BELOW_OPTIMUM_RTOL = 1e-6


def below_optimum(entries: dict, o: str, spec: ControllerSpec, dets: dict) -> None:
    """A controller cheaper than the optimum ``o`` is a bug in the optimum until shown
    otherwise: both entries are warned, naming the controller, the costs and, where its
    trajectory leaves the optimum's state bounds, that the two are not held to the same
    constraints."""
    ref = entries[o]
    for label, e in entries.items():
        if label == o or e["cost_total"] is None or e["status"] in FAILED_STATUSES:
            continue
        c, r = e["cost_total"], ref["cost_total"]
        if c < r - BELOW_OPTIMUM_RTOL * abs(r):
            why = outside_bounds(dets.get(label), spec)
            text = (f"{label!r} ends below the optimum {o!r} (cost {c:.6g} < {r:.6g}, {100 * (c / r - 1):+.3g}%)"
                    + (f"; its trajectory {why}, which the optimum is held to" if why else
                       "; the optimum is not the best known for this problem"))
            e.setdefault("warnings", []).append(text)
            ref.setdefault("warnings", []).append(text)
        n, nr = (e.get("noisy") or {}).get("cost_total"), (ref.get("noisy") or {}).get("cost_total")
        if n is not None and nr is not None and n < nr - BELOW_OPTIMUM_RTOL * abs(nr):
            se = e.get("gap_noisy_se")
            text = (f"under noise {label!r} is below the reference {o!r} (mean cost {n:.6g} < {nr:.6g}, "
                    f"{100 * (n / nr - 1):+.3g}%" + (f", paired s.e. {100 * se:.2g}%" if se is not None else "")
                    + "): the reference under noise is not the best known")
            e.setdefault("warnings", []).append(text)
            ref.setdefault("warnings", []).append(text)


def outside_bounds(det, spec: ControllerSpec) -> str:
    """How a deterministic rollout leaves the state bounds of an optimum's spec ('' if not)."""
    if det is None:
        return ""
    lb = np.asarray(spec.options.get("x_lb", -np.inf), float)
    ub = np.asarray(spec.options.get("x_ub", np.inf), float)
    return leaves_bounds(det.x[0], lb, ub, det.state_names, 1e-9)

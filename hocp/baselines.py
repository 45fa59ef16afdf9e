"""The comparison methods of the paper's Section 5.1 (Figure 4), vectorised over a batch.

Each method maps a desired end-effector acceleration pdd* at a state (q, qd) of a planar
manipulator (eq. 43, M qdd + n = tau) to a joint torque tau. Arrays carry a leading batch
axis: q, qd (batch, n), pdd* (batch, m), tau (batch, n), with m = 2 for the planar arms
(any robot whose Functions have the same interface works, e.g. a URDF robot's
:func:`hocp.plants.urdf_functions` with m = 3).

Dynamic methods (computed directly):

- operational space, eq. 45:  tau = J^T Lambda (pdd* - Jdot qd) + n, Lambda = (J M^-1 J^T)^-1
- hierarchical control, eq. 53 / 54:  tau = (J M^-1)^+ (pdd* - Jdot qd + J M^-1 n)

Kinematic methods, eq. 55-56, qd*(D) = J_W^+ pd*(D) (minimum of qd^T W qd / 2 subject to
J qd = pd*, eq. 9-10), used as in Section 5.1 through a velocity step of D = 0.01 s:
pd = J qd, pd*(D) = pd + D pdd*, qdd* = (qd*(D) - qd) / D, tau = M qdd* + n, with

- Moore-Penrose W = I,  dynamically consistent W = M,
- impedance control W = I - d/dq (J^T f), f = (J^T)^+ (q0 - q) (eq. 56).

Without noise these reach J qdd* = pd*(D)/D - J qd / D, so the achieved end-effector
acceleration J qdd + Jdot qd is pdd* + Jdot qd: the literal construction misses the
velocity-product term. ``jdot="compensate"`` (the default) aims the velocity step at
pd + D (pdd* - Jdot qd) instead, which makes the achieved acceleration exactly pdd*, as the
paper reports ("both kinematic and dynamic methods achieved the desired end-effector
acceleration in the absence of noise"); ``jdot="paper"`` is the literal construction.
Readings (docs/plants.md): q0 = 0, the straight pose of Figure 4(a). In W the literal total
derivative of J^T f(q) is taken (``impedance_reading="total"``); holding f fixed
(``"fixed_force"``, W = I - sum_k f_k d^2 k_k / dq^2, Mussa-Ivaldi & Hogan's stiffness) gives
the same qd*: the two differ by J^T df/dq, and W -> W + J^T X leaves J_W^+ unchanged (in the
KKT system [[W, J^T], [J, 0]] it only shifts the multiplier). The kinematic pseudo-inverses
are computed from that KKT system, valid for any invertible W; W of eq. 56 is not positive
definite on the null space of J at many random states, so its energies have heavy tails.

Noise study of Figure 4(b, c): tau_actual = (1 + sigma eps) tau element-wise, eps ~ N(0, 1);
energy ||tau||^2, error ||pdd(tau_actual) - pdd*||.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import casadi as ca
import numpy as np

from .errors import DimensionError
from .plants.manipulator import ManipulatorFunctions, evaluate_batch, manipulator_functions

__all__ = ["Batch", "make_batch", "sample_batch", "moore_penrose", "dynamically_consistent",
           "impedance", "operational_space", "hierarchical", "METHODS", "KINEMATIC",
           "torque", "achieved_acceleration", "EnergyError", "energy_and_error",
           "Figure4Result", "FIGURE4_STATISTICS", "figure4_study", "impedance_weight_function", "JDOT_MODES",
           "IMPEDANCE_READINGS", "DELTA", "compare_methods"]

DELTA = 0.01                      # s, the velocity step of Section 5.1
JDOT_MODES = ("compensate", "paper")
IMPEDANCE_READINGS = ("total", "fixed_force")


@dataclass(frozen=True)
class Batch:
    """A database of states and desired accelerations with the dynamics evaluated on it."""

    functions: ManipulatorFunctions = field(repr=False)
    q: np.ndarray = field(repr=False)
    qd: np.ndarray = field(repr=False)
    pdd_star: np.ndarray = field(repr=False)
    M: np.ndarray = field(repr=False)
    bias: np.ndarray = field(repr=False)
    J: np.ndarray = field(repr=False)
    Jdot_qd: np.ndarray = field(repr=False)

    @property
    def n(self) -> int:
        return self.functions.n

    @property
    def size(self) -> int:
        return self.q.shape[0]

    def __repr__(self) -> str:
        return f"Batch(n={self.n}, size={self.size})"


def make_batch(functions: ManipulatorFunctions, q, qd, pdd_star) -> Batch:
    """Evaluate M, n, J, Jdot qd of ``functions`` on the given samples."""
    q = np.atleast_2d(np.asarray(q, float))
    qd = np.atleast_2d(np.asarray(qd, float))
    pdd = np.atleast_2d(np.asarray(pdd_star, float))
    N, n = q.shape
    m = functions.J.size1_out(0)
    if n != functions.n or qd.shape != (N, n) or pdd.shape != (N, m):
        raise DimensionError(f"make_batch: expected q, qd of shape (batch, {functions.n}) and "
                             f"pdd_star (batch, {m}), got {q.shape}, {qd.shape}, {pdd.shape}")
    d = functions.batch(q, qd)
    return Batch(functions, q, qd, pdd, d["M"], d["bias"], d["J"], d["Jdot_qd"])


def sample_batch(n: int, size: int = 50_000, rng: np.random.Generator | None = None, *,
                 q_range: float = np.pi, qd_range: float = 1.0, pdd_range: float = 10.0,
                 functions: ManipulatorFunctions | None = None, **params) -> Batch:
    """The Section 5.1 database: q_i ~ U[-pi, pi], qd_i ~ U[-1, 1], pdd*_i ~ U[-10, 10]."""
    if rng is None:
        raise TypeError("sample_batch: pass a numpy Generator as rng (the seed is yours)")
    fns = functions if functions is not None else manipulator_functions(n, **params)
    if fns.n != n:
        raise DimensionError(f"sample_batch: functions are for n={fns.n}, asked for n={n}")
    q = rng.uniform(-q_range, q_range, (size, n))
    qd = rng.uniform(-qd_range, qd_range, (size, n))
    pdd = rng.uniform(-pdd_range, pdd_range, (size, fns.J.size1_out(0)))
    return make_batch(fns, q, qd, pdd)


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product."""
    return np.einsum("bij,bj->bi", A, x)


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched solve of A x = b for vector right-hand sides."""
    return np.linalg.solve(A, b[..., None])[..., 0]


def achieved_acceleration(batch: Batch, tau: np.ndarray) -> np.ndarray:
    """pdd = J M^-1 (tau - n) + Jdot qd, shape (batch, m)."""
    tau = np.asarray(tau, float)
    if tau.shape != (batch.size, batch.n):
        raise DimensionError(f"achieved_acceleration: expected tau of shape "
                             f"{(batch.size, batch.n)}, got {tau.shape}")
    return _mv(batch.J, _solve(batch.M, tau - batch.bias)) + batch.Jdot_qd


def _inverse_dynamics(batch: Batch, qdd: np.ndarray) -> np.ndarray:
    return _mv(batch.M, qdd) + batch.bias


def _velocity_step(batch: Batch, W: np.ndarray, delta: float, jdot: str) -> np.ndarray:
    """The Section 5.1 use of a kinematic method: qd*(D) = J_W^+ pd*(D), then eq. 43."""
    if jdot not in JDOT_MODES:
        raise ValueError(f"jdot: expected one of {JDOT_MODES}, got {jdot!r}")
    if not delta > 0:
        raise ValueError(f"delta: must be > 0, got {delta!r}")
    N, n, m = batch.size, batch.n, batch.J.shape[1]
    target = _mv(batch.J, batch.qd) + delta * batch.pdd_star
    if jdot == "compensate":
        target = target - delta * batch.Jdot_qd
    K = np.zeros((N, n + m, n + m))
    K[:, :n, :n] = W
    K[:, :n, n:] = batch.J.transpose(0, 2, 1)
    K[:, n:, :n] = batch.J
    rhs = np.concatenate([np.zeros((N, n)), target], axis=1)
    qd_star = _solve(K, rhs)[:, :n]
    return _inverse_dynamics(batch, (qd_star - batch.qd) / delta)


def moore_penrose(batch: Batch, *, delta: float = DELTA, jdot: str = "compensate") -> np.ndarray:
    """Kinematic method with W = I (minimum joint velocity), through the velocity step."""
    W = np.broadcast_to(np.eye(batch.n), (batch.size, batch.n, batch.n))
    return _velocity_step(batch, W, delta, jdot)


def dynamically_consistent(batch: Batch, *, delta: float = DELTA,
                           jdot: str = "compensate") -> np.ndarray:
    """Kinematic method with W = M (minimum kinetic energy), through the velocity step."""
    return _velocity_step(batch, batch.M, delta, jdot)


def impedance_weight_function(functions: ManipulatorFunctions, q0=None,
                              reading: str = "total") -> ca.Function:
    """W(q) = I - d/dq (J^T f), f = (J^T)^+ (q0 - q) (eq. 56) as a CasADi Function of q.

    ``total`` (literal): f(q) is differentiated too; ``fixed_force``: f is held constant,
    W = I - sum_k f_k d^2 k_k/dq^2 (symmetric). Both give the same J_W^+ (module docstring).
    q0 defaults to the straight pose.
    """
    if reading not in IMPEDANCE_READINGS:
        raise ValueError(f"impedance_reading: expected one of {IMPEDANCE_READINGS}, "
                         f"got {reading!r}")
    n = functions.n
    q0 = np.zeros(n) if q0 is None else np.asarray(q0, float).reshape(-1)
    if q0.shape != (n,):
        raise DimensionError(f"impedance q0: expected {n} joint angles, got {q0.size}")
    q = ca.SX.sym("q", n)
    J = functions.J(q)
    f = ca.SX.sym("f", J.shape[0])
    f_bar = ca.solve(ca.mtimes(J, J.T), ca.mtimes(J, q0 - q))      # (J^T)^+ (q0 - q)
    if reading == "fixed_force":
        W = ca.SX.eye(n) - ca.substitute(ca.jacobian(ca.mtimes(J.T, f), q), f, f_bar)
    else:
        W = ca.SX.eye(n) - ca.jacobian(ca.mtimes(J.T, f_bar), q)
    return ca.Function("W_impedance", [q], [W], ["q"], ["W"])


def impedance(batch: Batch, *, q0=None, delta: float = DELTA, jdot: str = "compensate",
              impedance_reading: str = "total") -> np.ndarray:
    """Kinematic method with the impedance-control weight of eq. 56, through the step."""
    Wf = impedance_weight_function(batch.functions, q0, impedance_reading)
    W = evaluate_batch(Wf, [batch.q])[0].transpose(0, 2, 1)
    return _velocity_step(batch, W, delta, jdot)


def operational_space(batch: Batch) -> np.ndarray:
    """Eq. 45: tau = J^T (J M^-1 J^T)^-1 (pdd* - Jdot qd) + n."""
    Jt = batch.J.transpose(0, 2, 1)
    Lam_inv = batch.J @ np.linalg.solve(batch.M, Jt)
    return _mv(Jt, _solve(Lam_inv, batch.pdd_star - batch.Jdot_qd)) + batch.bias


def hierarchical(batch: Batch) -> np.ndarray:
    """Eq. 53: tau = (J M^-1)^+ (pdd* - Jdot qd + J M^-1 n), the minimum-norm torque.

    With Y = M^-1 J^T = Q R (thin QR), (J M^-1)^+ = Y (Y^T Y)^-1 = Q R^-T.
    """
    Y = np.linalg.solve(batch.M, batch.J.transpose(0, 2, 1))
    c = batch.pdd_star - batch.Jdot_qd + np.einsum("bji,bj->bi", Y, batch.bias)
    Q, R = np.linalg.qr(Y)
    return _mv(Q, _solve(R.transpose(0, 2, 1), c))


METHODS: dict[str, Callable[..., np.ndarray]] = {
    "moore_penrose": moore_penrose,
    "dynamically_consistent": dynamically_consistent,
    "impedance": impedance,
    "operational_space": operational_space,
    "hierarchical": hierarchical,
}
KINEMATIC = ("moore_penrose", "dynamically_consistent", "impedance")


def torque(method: str, batch: Batch, **options) -> np.ndarray:
    """tau of a method by name; kinematic options (delta, jdot, q0, ...) pass through."""
    if method not in METHODS:
        raise KeyError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    if options and method not in KINEMATIC:
        raise TypeError(f"{method}: takes no options, got {', '.join(sorted(options))}")
    return METHODS[method](batch, **options)


@dataclass(frozen=True)
class EnergyError:
    """Per-sample results of one method on one batch (Figure 4 b, c)."""

    method: str
    energy: np.ndarray = field(repr=False)        # ||tau||^2
    error: np.ndarray = field(repr=False)         # ||pdd(tau_actual) - pdd*||
    residual: np.ndarray = field(repr=False)      # ||pdd(tau) - pdd*||, without noise

    def summary(self) -> dict[str, float]:
        return {"energy": float(self.energy.mean()), "error": float(self.error.mean()),
                "residual": float(self.residual.max())}


def energy_and_error(method: str, batch: Batch, noise_sigma: float = 0.1,
                     rng: np.random.Generator | None = None, *, eps: np.ndarray | None = None,
                     **options) -> EnergyError:
    """Control energy and end-effector error under tau_actual = (1 + sigma eps) tau.

    eps ~ N(0, 1) is drawn from ``rng`` unless given (shape (batch, n)); passing the same
    ``eps`` to every method gives common random numbers, as in :func:`figure4_study`.
    """
    if not noise_sigma >= 0:
        raise ValueError(f"noise_sigma: must be >= 0, got {noise_sigma!r}")
    tau = torque(method, batch, **options)
    if eps is None:
        if rng is None:
            raise TypeError("energy_and_error: pass a numpy Generator as rng (or eps)")
        eps = rng.standard_normal(tau.shape)
    elif np.shape(eps) != tau.shape:
        raise DimensionError(f"energy_and_error: eps must have shape {tau.shape}, "
                             f"got {np.shape(eps)}")
    pdd_clean = achieved_acceleration(batch, tau)
    pdd_noisy = pdd_clean + noise_sigma * _mv(batch.J, _solve(batch.M, eps * tau))
    return EnergyError(method, np.sum(tau**2, axis=1),
                       np.linalg.norm(pdd_noisy - batch.pdd_star, axis=1),
                       np.linalg.norm(pdd_clean - batch.pdd_star, axis=1))


#: the statistics of Figure 4 per quantity, method and n (the medians and quartiles are the
#: headline: energy and error are heavy-tailed near singular postures)
FIGURE4_STATISTICS = ("median", "q25", "q75", "mean")


@dataclass(frozen=True)
class Figure4Result:
    """Every statistic of each database: ``statistics[quantity][statistic][m]`` (quantity
    ``energy`` or ``error``, statistic one of :data:`FIGURE4_STATISTICS`) for method m, an
    array over ``ns``; ``energy`` / ``error`` the means and ``energy_median`` / ``error_median``
    the medians (the impedance method's heavy tails make its means unstable); ``seconds`` the
    wall time of the whole study.
    """

    ns: tuple[int, ...]
    statistics: dict
    seconds: float

    @property
    def energy(self) -> dict[str, np.ndarray]:
        return self.statistics["energy"]["mean"]

    @property
    def error(self) -> dict[str, np.ndarray]:
        return self.statistics["error"]["mean"]

    @property
    def energy_median(self) -> dict[str, np.ndarray]:
        return self.statistics["energy"]["median"]

    @property
    def error_median(self) -> dict[str, np.ndarray]:
        return self.statistics["error"]["median"]

    def table(self) -> str:
        rows = [f"{'n':>3} " + " ".join(f"{m[:14]:>15}" for m in self.energy)]
        for i, n in enumerate(self.ns):
            rows.append(f"{n:>3} " + " ".join(f"{self.energy[m][i]:>7.3g}/{self.error[m][i]:<7.3g}"
                                              for m in self.energy))
        return "\n".join(rows)


def _advance_database(rng: np.random.Generator, n: int, size: int) -> None:
    """Draw exactly what one n of :func:`figure4_study` draws (sample_batch's three uniforms,
    then the noise), without evaluating anything: the next n's generator state."""
    rng.random((size, n))
    rng.random((size, n))
    rng.random((size, 2))
    rng.standard_normal((size, n))


def _figure4_unit(ctx: dict, item: tuple, progress=None) -> dict:
    """One manipulator of Figure 4 from its generator state: {quantity: {statistic: {method:
    value}}} (quantities ``energy``, ``error``; :data:`FIGURE4_STATISTICS`). Checks that it
    drew exactly what the serial loop draws."""
    n, state, next_state, q0 = item
    rng = np.random.Generator(getattr(np.random, state["bit_generator"])())
    rng.bit_generator.state = state
    batch = sample_batch(n, ctx["size"], rng)
    eps = rng.standard_normal((ctx["size"], n))
    if rng.bit_generator.state != next_state:
        raise DimensionError(f"figure4_study: the draws of n = {n} are out of step with _advance_database")
    out: dict = {q: {s: {} for s in FIGURE4_STATISTICS} for q in ("energy", "error")}
    for m in ctx["methods"]:
        opts: dict = {}
        if m in KINEMATIC:
            opts = {"delta": ctx["delta"], "jdot": ctx["jdot"]}
        if m == "impedance":
            opts.update(q0=q0, impedance_reading=ctx["impedance_reading"])
        r = energy_and_error(m, batch, ctx["noise_sigma"], eps=eps, **opts)
        for q, v in (("energy", r.energy), ("error", r.error)):
            q25, med, q75 = np.percentile(v, [25, 50, 75])
            for st, val in zip(FIGURE4_STATISTICS, (med, q25, q75, v.mean())):
                out[q][st][m] = val
    if progress is not None:
        progress(1)
    return out


def figure4_study(rng: np.random.Generator, ns: Sequence[int] = range(2, 11),
                  size: int = 50_000, methods: Sequence[str] = tuple(METHODS),
                  noise_sigma: float = 0.1, *, delta: float = DELTA, jdot: str = "compensate",
                  q0=None, impedance_reading: str = "total", executor=None,
                  progress=None) -> Figure4Result:
    """The Section 5.1 study: one database per n, every method, energy and error (means,
    medians and quartiles; the registered study ``fig4_manipulators`` reports them).

    The methods share each database and its noise draw (common random numbers). ``q0``
    (impedance only) is a function of n or None (straight pose). ``executor``
    (:mod:`hocp.parallel`; default serial) runs the link counts as independent units: each
    starts from the generator state the serial loop would have, so the numbers are the same.
    ``progress(1)`` is called per finished n.
    """
    from .parallel import SerialExecutor
    start = time.perf_counter()
    items = []
    for n in ns:
        state = rng.bit_generator.state
        _advance_database(rng, n, size)
        items.append((n, state, rng.bit_generator.state, None if q0 is None else q0(n)))
    ctx = {"size": size, "methods": list(methods), "noise_sigma": noise_sigma, "delta": delta, "jdot": jdot,
           "impedance_reading": impedance_reading}
    ex = executor if executor is not None else SerialExecutor()
    per_n = ex.map(_figure4_unit, items, context=ctx, names=[f"n = {n}" for n in ns], progress=progress)
    stats = {q: {st: {m: np.array([p[q][st][m] for p in per_n]) for m in methods} for st in FIGURE4_STATISTICS}
             for q in ("energy", "error")}
    return Figure4Result(tuple(ns), stats, seconds=time.perf_counter() - start)


def compare_methods(batch: Batch, noise_sigma: float = 0.1, rng: np.random.Generator | None = None, *,
                    methods: Sequence[str] = tuple(METHODS), q0=None, delta: float = DELTA,
                    jdot: str = "compensate") -> dict[str, dict[str, float]]:
    """The Section 5.1 comparison on one database (any robot, e.g. a URDF arm's batch):
    method -> mean / median energy ||tau||^2 and error ||pdd - pdd*|| under tau (1 + sigma eps),
    one noise draw shared by all methods (common random numbers), and the noise-free residual."""
    if rng is None:
        raise TypeError("compare_methods: pass a numpy Generator as rng (the seed is yours)")
    eps = rng.standard_normal((batch.size, batch.n))
    out = {}
    for m in methods:
        opts: dict = {"delta": delta, "jdot": jdot} if m in KINEMATIC else {}
        if m == "impedance":
            opts["q0"] = q0
        r = energy_and_error(m, batch, noise_sigma, eps=eps, **opts)
        out[m] = {"energy": float(r.energy.mean()), "energy_median": float(np.median(r.energy)),
                  "error": float(r.error.mean()), "error_median": float(np.median(r.error)),
                  "residual": float(r.residual.max())}
    return out

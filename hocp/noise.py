"""The noise model: what the plant actually receives (one object for the simulator, the
optimum and the hierarchy alike).

Control-multiplicative noise (the paper's Section 2.1 and 5.2): the commanded control u is
delivered as

    u_tilde = clip(u * (1 + sigma * eps), lb, ub),      eps ~ N(0, I) per control and step,

the clipping to the plant's bounds being what an actuator does (``clip=False``: no clipping,
u_tilde = u (1 + sigma eps)). The cost is charged on the commanded u.

Per control, z = u (1 + sigma eps) is Gaussian with mean mu = u and standard deviation
s = sigma |u|; clipped to [a, b] its mean and variance are (alpha = (a - mu)/s,
beta = (b - mu)/s, Phi and phi the standard normal CDF and density)

    m   = a Phi(alpha) + b (1 - Phi(beta)) + mu P + s Dphi,
    M2  = a^2 Phi(alpha) + b^2 (1 - Phi(beta)) + (mu^2 + s^2) P + 2 mu s Dphi
          + s^2 (alpha phi(alpha) - beta phi(beta)),            var = M2 - m^2,

with P = Phi(beta) - Phi(alpha) and Dphi = phi(alpha) - phi(beta). Their derivatives follow
from d/dmu E[g(clip z)] = E[g'(clip z) 1{a < z < b}] and d/ds E[g(clip z)] = E[g'(clip z)
1{a < z < b} xi] (z = mu + s xi), chained through mu = u, s = sigma |u|
(:meth:`ControlNoise.moments` gives m, var and their first and second derivatives in u).
At 100% noise on a muscle (a = 0, b = 1) the mean delivered activation is 1.08 u for small u,
but 0.56 at u = 0.6 and 0.68 at u = 1: a plan that commands the bound gets two thirds of it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from .errors import DimensionError

__all__ = ["ControlNoise", "Moments", "MAX_SIGMA"]

#: the largest noise level hocp accepts (a spec's noise.sigma, a design's noise_sigma)
MAX_SIGMA = 100.0
_SQRT_2PI = np.sqrt(2.0 * np.pi)
#: below this |u| the clipped moments' derivatives are taken at +-SMALL_U (see _clipped_moments)
SMALL_U = 1e-9


def _phi(z: np.ndarray) -> np.ndarray:
    """Standard normal density, 0 at +-inf."""
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        return np.where(np.isfinite(z), np.exp(-0.5 * np.square(z)) / _SQRT_2PI, 0.0)


def _times_phi(power: int, z: np.ndarray, phiz: np.ndarray) -> np.ndarray:
    """z^power phi(z), 0 at +-inf."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.where(np.isfinite(z), z ** power * phiz, 0.0)


@dataclass(frozen=True)
class Moments:
    """Mean and variance of the delivered control per entry, with their derivatives in u."""

    mean: np.ndarray
    var: np.ndarray
    dmean: np.ndarray       # d mean / du (entrywise: the controls are independent)
    dvar: np.ndarray
    d2mean: np.ndarray
    d2var: np.ndarray


@dataclass(frozen=True)
class ControlNoise:
    """u_tilde = clip(u (1 + sigma eps), lb, ub) (module docstring); ``lb`` / ``ub`` (n_u,)
    may hold +-inf (no bound on that side)."""

    sigma: float
    lb: np.ndarray
    ub: np.ndarray
    clip: bool = True

    def __post_init__(self):
        if not (np.isfinite(self.sigma) and 0 <= self.sigma <= MAX_SIGMA):
            raise DimensionError(f"noise sigma: must be a finite number in [0, {MAX_SIGMA:g}], got {self.sigma}")
        lb, ub = np.asarray(self.lb, float).reshape(-1), np.asarray(self.ub, float).reshape(-1)
        if lb.shape != ub.shape or np.isnan(lb).any() or np.isnan(ub).any() or (lb > ub).any():
            raise DimensionError(f"noise bounds: need lb <= ub of one shape, got {lb} and {ub}")
        object.__setattr__(self, "lb", lb)
        object.__setattr__(self, "ub", ub)
        object.__setattr__(self, "sigma", float(self.sigma))

    @classmethod
    def for_plant(cls, plant, sigma: float, clip: bool = True) -> "ControlNoise":
        """The noise of ``plant``'s controls, clipped to its control bounds."""
        return cls(float(sigma), plant.u_lb, plant.u_ub, bool(clip))

    @property
    def n_u(self) -> int:
        return self.lb.size

    @property
    def clipped(self) -> bool:
        """Whether clipping can act (clip on and some bound finite)."""
        return self.clip and bool(np.isfinite(self.lb).any() or np.isfinite(self.ub).any())

    # -- sampling ------------------------------------------------------------------------
    def draws(self, rng: np.random.Generator, rollouts: int, steps: int) -> np.ndarray:
        """eps (rollouts, steps, n_u), in the order the simulator uses them (rollout by
        rollout, step by step): the same numbers as one ``standard_normal(n_u)`` per step."""
        return rng.standard_normal((rollouts, steps, self.n_u))

    def deliver(self, u: np.ndarray, eps: np.ndarray | None) -> np.ndarray:
        """The control the plant receives for commands ``u`` and draws ``eps`` (same shape;
        None: no noise, only the clipping)."""
        ua = u if eps is None or self.sigma == 0 else u * (1.0 + self.sigma * eps)
        return np.clip(ua, self.lb, self.ub) if self.clip else ua

    # -- moments -------------------------------------------------------------------------
    def moments(self, u) -> Moments:
        """Exact mean and variance of the delivered control for commands ``u`` (any shape
        ending in n_u) and their first and second derivatives in u (module docstring)."""
        u = np.asarray(u, float)
        sig = self.sigma
        lb, ub = np.broadcast_to(self.lb, u.shape), np.broadcast_to(self.ub, u.shape)
        if sig == 0:
            inside = ((u > lb) & (u < ub)) if self.clip else np.ones(u.shape, bool)
            zero = np.zeros(u.shape)
            return Moments(np.clip(u, lb, ub) if self.clip else u.copy(), zero, inside.astype(float),
                           zero, zero, zero.copy())
        if not self.clipped:        # no clipping, or no finite bound to clip to
            return Moments(u.copy(), sig ** 2 * u ** 2, np.ones(u.shape), 2 * sig ** 2 * u,
                           np.zeros(u.shape), np.full(u.shape, 2 * sig ** 2))
        return _clipped_moments(u, sig, lb, ub)

    def expected_control(self, u) -> np.ndarray:
        """E[u_tilde] for commands ``u``."""
        return self.moments(u).mean

    def mean_expr(self, u, sigma=None):
        """E[u_tilde] as a CasADi expression of the commands ``u`` (n_u x 1) and the noise level
        ``sigma`` (a symbol or number; default this noise's): the same formula as
        :meth:`moments` (tests hold the two equal), for compiled rollouts of the mean model."""
        return self.moments_expr(u, sigma)[0]

    def moments_expr(self, u, sigma=None):
        """(E[u_tilde], Var[u_tilde]) as CasADi expressions (:meth:`mean_expr`)."""
        import casadi as ca
        sig = self.sigma if sigma is None else sigma
        if not self.clipped:
            return u, sig ** 2 * u * u
        Phi = lambda z: 0.5 * (1.0 + ca.erf(z / np.sqrt(2.0)))  # noqa: E731
        phi = lambda z: ca.exp(-0.5 * z * z) / _SQRT_2PI  # noqa: E731
        means, variances = [], []
        for i in range(self.n_u):
            a, b, mu = float(self.lb[i]), float(self.ub[i]), u[i]
            s = ca.fmax(sig * ca.fabs(mu), 1e-150)     # > 0: sigma = 0 or u = 0 give clip(u)
            m = M2 = 0
            P, Dphi, E2t = 1.0, 0, 0                   # E2t: alpha phi(alpha) - beta phi(beta)
            if np.isfinite(a):
                al = (a - mu) / s
                Pa, fa = Phi(al), phi(al)
                m, M2, P, Dphi, E2t = m + a * Pa, M2 + a * a * Pa, P - Pa, Dphi + fa, E2t + al * fa
            if np.isfinite(b):
                be = (b - mu) / s
                Pb, fb = 1.0 - Phi(be), phi(be)
                m, M2, P, Dphi, E2t = m + b * Pb, M2 + b * b * Pb, P - Pb, Dphi - fb, E2t - be * fb
            m = m + mu * P + s * Dphi
            M2 = M2 + (mu * mu + s * s) * P + 2 * mu * s * Dphi + s * s * E2t
            means.append(m)
            variances.append(ca.fmax(M2 - m * m, 0))
        return ca.vertcat(*means), ca.vertcat(*variances)


def _clipped_moments(u: np.ndarray, sig: float, a: np.ndarray, b: np.ndarray) -> Moments:
    """:meth:`ControlNoise.moments` with clipping. Near u = 0 the Gaussian degenerates
    (s = sigma |u| -> 0) and the second derivatives' terms cancel: below |u| = ``SMALL_U`` the
    derivatives are those at u = +-SMALL_U (toward the inside of the bounds), exact to O(SMALL_U);
    at u = 0 itself the mean is clip(0) and the variance 0."""
    toward = np.where(a >= 0, 1.0, np.where(b <= 0, -1.0, np.where(u < 0, -1.0, 1.0)))
    small = np.abs(u) < SMALL_U
    u_eff = np.where(small, toward * SMALL_U, u)
    sgn = np.sign(u_eff)
    mu, s = u_eff, sig * np.abs(u_eff)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
        al, be = (a - mu) / s, (b - mu) / s
        al = np.where(np.isfinite(a), al, -np.inf)
        be = np.where(np.isfinite(b), be, np.inf)
        Pa, Pb = ndtr(al), ndtr(be)
        fa, fb = _phi(al), _phi(be)
        P, Dphi = Pb - Pa, fa - fb
        a1, b1 = _times_phi(1, al, fa), _times_phi(1, be, fb)
        a2, b2 = _times_phi(2, al, fa), _times_phi(2, be, fb)
        a3, b3 = _times_phi(3, al, fa), _times_phi(3, be, fb)
        aPa = np.where(np.isfinite(a), a * Pa, 0.0)
        bPb = np.where(np.isfinite(b), b * (1.0 - Pb), 0.0)
        a2Pa = np.where(np.isfinite(a), a * a * Pa, 0.0)
        b2Pb = np.where(np.isfinite(b), b * b * (1.0 - Pb), 0.0)
        E2 = P + a1 - b1                                   # E[xi^2 1{alpha < xi < beta}]
        I1 = mu * P + s * Dphi                             # E[z 1{a < z < b}]
        m = aPa + bPb + I1
        M2 = a2Pa + b2Pb + mu * mu * P + 2 * mu * s * Dphi + s * s * E2
        # first derivatives in (mu, s)
        m_mu, m_s = P, Dphi
        M2_mu, M2_s = 2 * I1, 2 * (mu * Dphi + s * E2)
        # second derivatives in (mu, s)
        m_mumu, m_mus, m_ss = Dphi / s, (a1 - b1) / s, (a2 - b2) / s
        M2_mumu = 2 * (P + mu * Dphi / s + (a1 - b1))
        M2_mus = 2 * (mu * (a1 - b1) / s + Dphi + (a2 - b2))
        M2_ss = 2 * (mu * (a2 - b2) / s + E2 + (a3 - b3))
    ds = sig * sgn
    m_u = m_mu + ds * m_s
    M2_u = M2_mu + ds * M2_s
    m_uu = m_mumu + 2 * ds * m_mus + ds * ds * m_ss
    M2_uu = M2_mumu + 2 * ds * M2_mus + ds * ds * M2_ss
    var = np.maximum(M2 - m * m, 0.0)
    var_u = M2_u - 2 * m * m_u
    var_uu = M2_uu - 2 * m_u * m_u - 2 * m * m_uu
    m = np.where(small, np.where(u == 0, np.clip(0.0, a, b), m * np.abs(u) / SMALL_U), m)
    var = np.where(small, var * (u / SMALL_U) ** 2, var)
    return Moments(m, var, m_u, var_u, m_uu, var_uu)

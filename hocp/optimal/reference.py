"""The yardstick of a run: the deterministic optimum searched over several starts
(:func:`hocp.optimal.search.search_optimum`) with its TVLQR feedback, and under noise the best
noise-aware feedback law (:func:`hocp.optimal.noise.noise_aware_reference`). The runner and the
paper's studies build their reference with :func:`design_reference`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..controllers import StateFeedback
from ..noise import ControlNoise
from .feedback import optimal_feedback
from .nlp import OptimalControl
from .noise import NoisyReference, noise_aware_reference
from .search import DEFAULT_STARTS, GlobalOptimum, search_optimum

__all__ = ["Reference", "design_reference"]


@dataclass
class Reference:
    """``controller``: TVLQR around the deterministic optimum (its noise-free rollout is the
    optimum); ``noisy_controller``: the reference under noise (None without noise: the same
    controller serves)."""

    optimum: GlobalOptimum
    controller: StateFeedback | None
    noisy_controller: StateFeedback | None = None
    noisy: NoisyReference | None = None
    noisy_design_s: float = 0.0

    @property
    def under_noise(self) -> StateFeedback | None:
        return self.noisy_controller if self.noisy_controller is not None else self.controller


def design_reference(ocp: OptimalControl, starts: dict | None = None, *, builtin=DEFAULT_STARTS,
                     noise: ControlNoise | None = None, training_eps: np.ndarray | None = None,
                     label: str = "optimal", gains_sigma: float = 0.0, random: int = 0, hops: int = 0,
                     windings: int = 0, seed=0, optimum: GlobalOptimum | None = None,
                     codegen: bool = False) -> Reference:
    """The reference of ``ocp``'s problem: the optimum over ``builtin`` starts and the named
    trajectories ``starts``; with ``noise`` (sigma > 0) and ``training_eps`` also the
    reference under noise, its iLQG started from the optimum, rest and the same ``starts``.
    ``gains_sigma`` > 0 gives the deterministic controller the classical iLQG gains for that
    sigma instead of the TVLQR's (the old ``noise_aware`` gains). ``codegen``: the iLQG's
    Functions compiled to C."""
    best = optimum if optimum is not None else search_optimum(ocp, starts, builtin=builtin, random=random,
                                                              hops=hops, windings=windings, seed=seed)
    res = best.result
    if not (np.isfinite(res.x).all() and np.isfinite(res.u).all()):
        return Reference(best, None)
    problem = ocp.problem
    ctrl = optimal_feedback(problem, res, noise_sigma=gains_sigma, label=label)
    ctrl.info["optimum"] = best.summary()
    if noise is None or noise.sigma <= 0 or training_eps is None:
        return Reference(best, ctrl)
    t0 = time.perf_counter()
    noisy, rec = noise_aware_reference(problem, noise, res, starts, training_eps=training_eps, label=label,
                                       x_bounds=(ocp.x_lb, ocp.x_ub), codegen=codegen)
    return Reference(best, ctrl, noisy, rec, time.perf_counter() - t0)

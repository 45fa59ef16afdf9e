"""The reference optimum (Section 5.2): the full optimal-control NLP (:mod:`.nlp`) and
the locally optimal feedback around it (:mod:`.feedback`), so that it can be simulated under
noise like every other controller."""
from __future__ import annotations

from .feedback import TrajectoryLQ, active_bounds, optimal_feedback, trajectory_lq
from .noise import (NoiseAwareResult, noise_aware_feedback, noise_aware_optimum,
                    noise_tuned_feedback)
from .nlp import (DEFAULT_IPOPT, IPOPT_STATUS, OK_STATUSES, OptimalControl, OptimalResult, classify_ipopt,
                  ipopt_defaults, solve_optimal)

__all__ = ["OptimalControl", "OptimalResult", "TrajectoryLQ", "IPOPT_STATUS", "DEFAULT_IPOPT",
           "active_bounds", "ipopt_defaults", "optimal_feedback", "solve_optimal", "trajectory_lq",
           "OK_STATUSES", "classify_ipopt", "NoiseAwareResult", "noise_aware_optimum", "noise_aware_feedback", "noise_tuned_feedback"]

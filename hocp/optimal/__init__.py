"""The reference optimum (Section 5.2): the full optimal-control NLP (:mod:`.nlp`: the stage-wise
transcription :mod:`.transcription`, IPOPT or fatrop :mod:`.solvers`) searched from
several starts (:mod:`.search`), the locally optimal feedback around it (:mod:`.feedback`), and
the reference under noise: an iLQG on the simulator's noise model (:mod:`.ilqg`), the best of
its starts on training draws (:mod:`.noise`)."""
from __future__ import annotations

from .feedback import TrajectoryLQ, active_bounds, optimal_feedback, trajectory_lq
from .ilqg import ILQGResult, NoiseAwareILQG
from .nlp import (DEFAULT_FATROP, DEFAULT_IPOPT, DEFAULT_SOLVER, FATROP_STATUS, IPOPT_STATUS, OK_STATUSES, SOLVERS,
                  OptimalControl, OptimalResult, classify_ipopt, ipopt_defaults, solve_optimal)
from .noise import NoisyReference, noise_aware_reference
from .search import GlobalOptimum, StartRecord, rest_controls, search_optimum

__all__ = ["OptimalControl", "OptimalResult", "TrajectoryLQ", "IPOPT_STATUS", "DEFAULT_IPOPT", "FATROP_STATUS",
           "DEFAULT_FATROP", "SOLVERS", "DEFAULT_SOLVER",
           "active_bounds", "ipopt_defaults", "optimal_feedback", "solve_optimal", "trajectory_lq",
           "OK_STATUSES", "classify_ipopt", "ILQGResult", "NoiseAwareILQG", "NoisyReference",
           "noise_aware_reference", "GlobalOptimum", "StartRecord", "rest_controls", "search_optimum"]

"""The low level of the hierarchy (Section 3.1-3.2): u(v, x) solved at every step, in closed
form (eq. 11, 13-14), by the penalty form (eq. 15) or as a bounded QP (eq. 7), with the
plant's state bounds kept one step ahead (:mod:`.limits`), and the exact derivatives of its
solution (:mod:`.sensitivity`) that the high level's optimiser uses."""
from __future__ import annotations

from .controller import FORMS, LowLevelController, LowLevelStep
from .limits import StateLimits, state_limits
from .sensitivity import LowLevelSensitivity, Sensitivity, lowlevel_sensitivity
from .solvers import (CLARABEL_STATUS, chol_rank_ok_batch, kkt_residuals, penalty_solve,
                      potential_solve, weighted_pinv_solve)

__all__ = ["LowLevelController", "LowLevelStep", "FORMS", "StateLimits", "state_limits",
           "LowLevelSensitivity", "Sensitivity",
           "lowlevel_sensitivity", "CLARABEL_STATUS", "chol_rank_ok_batch", "kkt_residuals",
           "penalty_solve", "potential_solve", "weighted_pinv_solve"]

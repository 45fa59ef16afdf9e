"""Every status hocp reports, and the exit codes of the ``hocp`` command, in one place.

A controller's entry in summary.json has one ``status``: the solver's verdict (``optimal``,
``inaccurate``, ``optimal_inaccurate``, ``max-iterations``, ``infeasible``, ``error``) or,
whatever the solver said, the verdict of the checks every entry passes afterwards
(``diverged``, ``non_finite``, ``indefinite_cost``, ``unreached``, ``limits_exceeded``;
hocp.verdicts). docs/cli.md lists what each means.
"""
from __future__ import annotations

__all__ = ["OK_STATUSES", "CHECK_STATUSES", "FAILED_STATUSES", "SEVERITY", "UNREACHED_RTOL", "worst", "join_messages",
           "EXIT_OK", "EXIT_INTERNAL", "EXIT_SPEC", "EXIT_SOLVER", "EXIT_INTERRUPTED", "INTERRUPTED"]

#: statuses of a usable solve (``OptimalResult.success``; best-of selections keep them)
OK_STATUSES = ("optimal", "inaccurate", "optimal_inaccurate")
#: the verdicts of the checks every entry passes after its solve (they mark it failed)
CHECK_STATUSES = ("diverged", "non_finite", "indefinite_cost", "unreached", "limits_exceeded")
#: statuses that mark a run failed (exit code 3): a solver's failure or a check's verdict
FAILED_STATUSES = ("infeasible", "max-iterations", "error") + CHECK_STATUSES
#: every status from best to worst (the mean entry over targets keeps the worst)
SEVERITY = ("optimal", "optimal_inaccurate", "inaccurate", "max-iterations", "infeasible", "limits_exceeded",
            "unreached", "indefinite_cost", "non_finite", "diverged", "error")


#: ``unreached``: by default an output may end this share of the task's scale from its target
#: (a spec's ``task.tolerance``; hocp.verdicts' check)
UNREACHED_RTOL = 0.05


def worst(statuses) -> str:
    """The worst of ``statuses`` by :data:`SEVERITY` (an unknown status counts as worst)."""
    return max(statuses, key=lambda st: SEVERITY.index(st) if st in SEVERITY else len(SEVERITY))


def join_messages(*parts) -> str:
    """The non-empty parts of an entry's message, joined by '; '."""
    return "; ".join(p for p in parts if p)


#: the exit codes of the ``hocp`` command (docs/cli.md)
EXIT_OK, EXIT_INTERNAL, EXIT_SPEC, EXIT_SOLVER, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
#: what an interrupted command says (``hocp/__main__.py`` spells it out: it runs before imports)
INTERRUPTED = "interrupted; no output written"

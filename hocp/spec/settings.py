"""A spec's run-wide settings sections as typed values whose fields are the spec's keys
(docs/spec.md): ``noise:`` (:class:`NoiseSettings`), ``outputs:`` (:class:`OutputSettings`),
``analysis:`` (:class:`AnalysisSettings`). The loader validates the YAML and builds them; the
runner, the results writer and users read them as attributes (``study.noise.sigma``)."""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["NoiseSettings", "OutputSettings", "AnalysisSettings"]


@dataclass(frozen=True)
class NoiseSettings:
    """``noise:``: control-multiplicative noise u (1 + sigma eps) on every rollout."""

    sigma: float = 0.0          # the noise level (0: no noisy rollouts)
    rollouts: int = 0           # noisy rollouts per controller and target
    seed: int = 0               # the run's seed (noise draws, training draws, the optimum's search)
    clip: bool = True           # the delivered control clipped to the plant's bounds

    @property
    def active(self) -> bool:
        """Whether the run has noisy rollouts."""
        return self.sigma > 0 and self.rollouts > 0


@dataclass(frozen=True)
class OutputSettings:
    """``outputs:``: which files a run writes besides summary.json and results.csv."""

    figures: bool = True        # the run's figures (PNG and PDF)
    trajectories: bool = True   # trajectories.npz


@dataclass(frozen=True)
class AnalysisSettings:
    """``analysis:``: optional analyses of the noisy rollouts."""

    ucm: bool = False           # variance in task and redundant directions (uncontrolled manifold)

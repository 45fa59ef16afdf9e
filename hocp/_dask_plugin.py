"""The Dask worker plugin of ``--models-dir`` (imported only when Dask runs the units): every
worker, also one joining later, rebuilds studies with the user's model directory opt-in."""
from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["ModelsDir"]


class ModelsDir(WorkerPlugin):
    """Call ``setter(models_dir)`` on each worker at set-up and ``setter(None)`` at teardown
    (the setter is :func:`hocp.parallel.set_worker_models_dir`, pickled by reference)."""

    def __init__(self, models_dir: str, setter):
        self.models_dir, self.setter = models_dir, setter

    def setup(self, worker) -> None:
        self.setter(self.models_dir)

    def teardown(self, worker) -> None:
        self.setter(None)

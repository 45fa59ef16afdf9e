"""The Dask worker plugin of ``--models-dir`` (imported only when Dask runs the units): every
worker, also one joining later, rebuilds studies with the user's model directory opt-in."""
from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["ModelsDir"]


class ModelsDir(WorkerPlugin):
    """Set :func:`hocp.parallel.set_worker_models_dir` on each worker."""

    def __init__(self, models_dir: str):
        self.models_dir = models_dir

    def setup(self, worker) -> None:
        from .parallel import set_worker_models_dir
        set_worker_models_dir(self.models_dir)

    def teardown(self, worker) -> None:
        from .parallel import set_worker_models_dir
        set_worker_models_dir(None)

"""Run independent work units serially or on Dask: targets, (controller, target) pairs of a
spec, the link counts of Figure 4, sweep points.

An executor maps a unit function over items and returns the results **in item order**,
whatever order the units finish in. The unit function is a module-level function
``fn(context, item, progress)``: ``context`` is data shared by every unit (shipped once to
each worker), ``item`` the unit's own data, ``progress`` a callable advancing the progress
bar from inside the unit (in process only; ``None`` on a Dask worker, where the bar instead
advances by the unit's ``weight`` when it finishes).

Workers receive data, never CasADi objects: a unit rebuilds what it needs from the spec
(:func:`hocp.spec.cached_study`, :func:`cached`), once per worker process. Every unit runs even when
another fails; failures are then raised together, each named (``controller 'optimal',
target 3: SolverError: ...``), as :class:`UnitError` (or :class:`~hocp.errors.SpecError`
when the first failure was one).

- :class:`SerialExecutor` — in this process, in order (the default of every study).
- :class:`DaskExecutor` — a ``dask.distributed`` LocalCluster of N worker processes on the
  loopback interface (``workers=N``), or an existing cluster (``scheduler="tcp://host:8786"``,
  whose workers must have the same hocp installed).

:func:`open_executor` picks one from the CLI options. Dask is optional: ``pip install
"hocp[dask]"``.
"""
from __future__ import annotations

import hashlib
import json
import time
import traceback
import uuid
from collections import OrderedDict
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Sequence

from . import _interrupt
from .errors import HocpError, SpecError

__all__ = ["Executor", "SerialExecutor", "DaskExecutor", "UnitError", "open_executor", "cached",
           "set_worker_models_dir", "worker_models_dir", "spec_key", "INSTALL_HINT", "remember"]

INSTALL_HINT = 'pip install "hocp[dask]"'
#: objects a worker keeps built (studies, setups), least recently used dropped first
CACHE_SIZE = 8
_CACHE: OrderedDict[str, Any] = OrderedDict()


class UnitError(HocpError):
    """One or more work units failed; ``failures`` lists (unit name, error type, message)."""

    def __init__(self, failures: list[tuple[str, str, str]], total: int):
        self.failures = failures
        lines = "; ".join(f"{name}: {typ}: {msg}" for name, typ, msg in failures)
        super().__init__(f"{len(failures)} of {total} work unit(s) failed (the others finished): {lines}")


def spec_key(data) -> str:
    """A stable key of JSON-like data (sorted keys), for the per-worker cache."""
    text = json.dumps(data, sort_keys=True, default=repr, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def cached(key: str, build: Callable[[], Any]) -> Any:
    """``build()`` once per process and key (at most CACHE_SIZE kept)."""
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    obj = build()
    _CACHE[key] = obj
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return obj


def remember(key: str, obj: Any) -> None:
    """Put an object built here into the cache (the serial path reuses the caller's study)."""
    _CACHE[key] = obj
    _CACHE.move_to_end(key)
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)


#: the ``--models-dir`` opt-in of this worker process (set on Dask workers by
#: :class:`hocp._dask_plugin.ModelsDir`; None elsewhere): :func:`hocp.spec.cached_study`'s default
_WORKER_MODELS_DIR: str | None = None


def set_worker_models_dir(models_dir: str | None) -> None:
    """Set this process's default ``models_dir`` of :func:`hocp.spec.cached_study` (a Dask worker's)."""
    global _WORKER_MODELS_DIR
    _WORKER_MODELS_DIR = models_dir


def worker_models_dir() -> str | None:
    """This process's ``--models-dir`` opt-in (a Dask worker's; None elsewhere)."""
    return _WORKER_MODELS_DIR


def _failure(exc: BaseException) -> dict:
    kind = "spec" if isinstance(exc, SpecError) else "hocp" if isinstance(exc, HocpError) else "other"
    return {"kind": kind, "type": type(exc).__name__, "message": str(exc),
            "path": getattr(exc, "path", "") if kind == "spec" else "",
            "detail": getattr(exc, "detail", str(exc)), "traceback": traceback.format_exc()}


def _call(fn: Callable, context, item, progress=None) -> tuple[str, Any, float]:
    """Run one unit; exceptions come back as data (no exception object crosses processes)."""
    t0 = time.perf_counter()
    try:
        return "ok", fn(context, item, progress), time.perf_counter() - t0
    except Exception as exc:  # noqa: BLE001 - reported with the unit's name by the caller
        if _interrupt.is_interrupt(exc):     # CasADi's SystemError of a Ctrl-C: not a failure
            raise KeyboardInterrupt from exc
        return "error", _failure(exc), time.perf_counter() - t0


def _raise_failures(failures: list[tuple[str, dict]], total: int) -> None:
    if not failures:
        return
    name, first = failures[0]
    if first["kind"] == "spec":
        raise SpecError(first["path"], f"{first['detail']} ({name})")
    rows = [(n, f["type"], f["message"]) for n, f in failures]
    err: Exception = UnitError(rows, total)
    if all(f["kind"] == "other" for _, f in failures):      # bugs, not hocp's own errors
        err = RuntimeError(str(err))
    err.tracebacks = {n: f["traceback"] for n, f in failures}   # type: ignore[attr-defined]
    raise err


class Executor:
    """Maps ``fn(context, item, progress)`` over ``items``; results in item order."""

    workers: int = 1
    #: seconds each unit spent running (wall clock in its process), of the last map
    unit_seconds: list[float]

    def map(self, fn: Callable, items: Sequence, *, context=None, names: Sequence[str] | None = None,
            progress: Callable[[int], None] | None = None, weights: Sequence[int] | None = None,
            on_result: Callable[[int, Any], None] | None = None) -> list:
        """Results of ``fn(context, item, progress)`` in item order. ``on_result(i, value)``
        is called here, in the calling process, as each unit succeeds (in completion order)."""
        raise NotImplementedError

    def close(self) -> None:
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _names(names, n: int) -> list[str]:
    return list(names) if names is not None else [f"unit {i}" for i in range(n)]


class SerialExecutor(Executor):
    """Every unit in this process, in order; ``progress`` is handed to the units."""

    def __init__(self):
        self.unit_seconds = []

    def map(self, fn, items, *, context=None, names=None, progress=None, weights=None,
            on_result=None) -> list:
        items, names = list(items), _names(names, len(items))
        results, failures, self.unit_seconds = [], [], []
        for i, (item, name) in enumerate(zip(items, names)):
            _interrupt.check()
            status, value, secs = _call(fn, context, item, progress)
            self.unit_seconds.append(secs)
            results.append(value if status == "ok" else None)
            if status != "ok":
                failures.append((name, value))
            elif on_result is not None:
                on_result(i, value)
        _raise_failures(failures, len(items))
        return results

    def __repr__(self) -> str:
        return "SerialExecutor()"


class DaskExecutor(Executor):
    """Units on a dask.distributed cluster: a LocalCluster of ``workers`` processes (one
    thread each, loopback only, no dashboard) or the scheduler at ``scheduler``.
    ``models_dir``: the ``--models-dir`` opt-in, set on every worker by a worker plugin
    (removed again at :meth:`close` from a cluster this executor did not start)."""

    _PLUGIN = "hocp-models-dir"

    def __init__(self, workers: int | None = None, scheduler: str | None = None, *, timeout: float = 30.0,
                 models_dir: str | None = None):
        try:
            import distributed
        except ImportError:
            raise SpecError("--scheduler" if scheduler else "--workers",
                            f"parallel runs need Dask, which is not installed: {INSTALL_HINT}") from None
        import logging
        self.cluster = None
        self.unit_seconds = []
        self._scattered: dict = {}
        self._plugin = False
        if scheduler is not None:
            try:
                self.client = distributed.Client(scheduler, timeout=timeout)
            except (OSError, TimeoutError, ValueError) as exc:
                raise SpecError("--scheduler", f"cannot connect to the Dask scheduler at {scheduler!r}: {exc}") from None
            self.workers = max(1, len(self.client.scheduler_info().get("workers", {})))
            self._models_dir(models_dir)
            return
        if workers is None or workers < 1:
            raise SpecError("--workers", f"expected a number of worker processes >= 1, found {workers!r}")
        self.workers = int(workers)
        try:
            # an interrupt during the start-up (a few seconds) waits for it to finish, so
            # that the cluster can be shut down whole: no orphaned worker processes. Dask's
            # own logs are silenced up to CRITICAL: a unit's failure reaches the user through
            # map's results, and the heartbeats a loaded machine's workers miss while the
            # cluster shuts down after an interrupt are logged by Dask as ERROR tracebacks
            with _interrupt.deferred():
                self.cluster = distributed.LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                                        host="127.0.0.1", dashboard_address=None,
                                                        silence_logs=logging.CRITICAL)
                self.client = distributed.Client(self.cluster)
        except (RuntimeError, OSError, TimeoutError) as exc:
            raise SpecError("--workers", f"cannot start a local Dask cluster of {self.workers} worker(s) ({exc}); "
                            "in a Python script, start it under `if __name__ == \"__main__\":` (the "
                            "workers are new processes that import the script)") from None
        if _interrupt.requested():
            self.close(timeout=1)
            _interrupt.check()
        self._models_dir(models_dir)

    def _models_dir(self, models_dir: str | None) -> None:
        """The ``--models-dir`` opt-in on every worker (now and joining later), which rebuild
        the study from the spec."""
        if models_dir is not None:
            from ._dask_plugin import ModelsDir
            self.client.register_plugin(ModelsDir(str(models_dir), set_worker_models_dir), name=self._PLUGIN)
            self._plugin = True

    def map(self, fn, items, *, context=None, names=None, progress=None, weights=None,
            on_result=None) -> list:
        from distributed import as_completed
        items, names = list(items), _names(names, len(items))
        ctx = self._scatter(context)
        tag = uuid.uuid4().hex[:8]
        futures = [self.client.submit(_call, fn, ctx, item, key=f"hocp-{tag}-{i}", pure=False)
                   for i, item in enumerate(items)]
        index = {f.key: i for i, f in enumerate(futures)}
        outcome: list = [None] * len(items)
        for fut in as_completed(futures):
            i = index[fut.key]
            if fut.status == "finished":
                outcome[i] = fut.result()
            else:      # the worker process died or the task was lost
                exc = fut.exception()
                outcome[i] = ("error", {"kind": "hocp", "type": type(exc).__name__,
                                        "message": f"the Dask worker failed: {exc}", "path": "",
                                        "detail": str(exc), "traceback": ""}, 0.0)
            if on_result is not None and outcome[i][0] == "ok":
                on_result(i, outcome[i][1])
            if progress is not None:
                progress(int(weights[i]) if weights is not None else 1)
        self.unit_seconds = [o[2] for o in outcome]
        failures = [(names[i], o[1]) for i, o in enumerate(outcome) if o[0] != "ok"]
        _raise_failures(failures, len(items))
        return [o[1] if o[0] == "ok" else None for o in outcome]

    def _scatter(self, context):
        """Ship ``context`` to every worker once per executor (kept until close)."""
        if context is None:
            return None
        key = spec_key(context)
        if key not in self._scattered:
            self._scattered[key] = self.client.scatter([context], broadcast=True, hash=False)[0]
        return self._scattered[key]

    def close(self, timeout: float | None = None) -> None:
        """Close the client and a local cluster (``timeout`` seconds each: after an
        interrupt the CLI does not wait for running units; it ends the workers)."""
        self._scattered.clear()
        kw = {} if timeout is None else {"timeout": timeout}
        try:
            if self._plugin and self.cluster is None:      # someone else's cluster: leave it as found
                self._plugin = False
                self.client.unregister_worker_plugin(self._PLUGIN)
            self.client.close(**kw)
        except Exception:  # noqa: BLE001 - closing after an interrupt: the cluster goes next
            if timeout is None:
                raise
        finally:
            if self.cluster is not None:
                try:
                    self.cluster.close(**kw)
                except Exception:  # noqa: BLE001
                    if timeout is None:
                        raise

    def __repr__(self) -> str:
        where = self.client.scheduler.address if self.client.scheduler else "?"
        return f"DaskExecutor(workers={self.workers}, scheduler={where!r})"


@contextmanager
def open_executor(workers: int | None = None, scheduler: str | None = None, *,
                  models_dir: str | None = None) -> Iterator[Executor]:
    """The executor the CLI options ask for (serial without either); closed on exit.
    ``models_dir``: the ``--models-dir`` opt-in, passed on to Dask workers."""
    if workers is not None and scheduler is not None:
        raise SpecError("--scheduler", "give either --workers N (a local cluster) or --scheduler ADDRESS, not both")
    ex: Executor = (SerialExecutor() if workers is None and scheduler is None
                    else DaskExecutor(workers, scheduler, models_dir=models_dir))
    try:
        yield ex
    except BaseException as exc:
        if isinstance(ex, DaskExecutor) and _interrupt.is_interrupt(exc):
            ex.close(timeout=1)            # interrupted: do not wait for the running units
        else:
            ex.close()
        raise
    ex.close()

"""Parallel runs on a dask.distributed LocalCluster (issue 12): serial, 1 worker and 2
workers, back to back in one process, so that the load other processes put on the machine
is as alike as it can be for the three.

- ``overhead``: ``units`` empty units (each returns at once) on a 2-worker cluster: the cost
  per unit of shipping, scheduling and gathering; and the cluster start-up.
- ``fig4``: the Figure 4 study (problems/fig4_manipulators.yaml defaults: n = 2..10, 50,000
  samples), units = link counts, figures included (``hocp run ... --workers N`` does this).
- ``fig6``: the per-target part of the Figure 6 study (8 targets; everything
  ``hocp.studies.fig6.reach_target`` does: NLP and restarts, both hierarchies, rollouts,
  checks), units = targets, with the recipe docs/api.md gives for wiring fig6 to an
  executor; the assembly of the study dict and the figures (serial, a few seconds) is not
  timed. Every parallel result is checked equal to the serial one.

- ``fig6_alternating``: the same units, solvers already built, serial and 2 workers
  alternating twice.

    python benchmarks/parallel_studies.py overhead fig4 fig6 fig6_alternating
"""
from __future__ import annotations

import platform
import sys
import time

import numpy as np


def _empty(ctx, item, progress=None):
    return item


def _fig6_unit(o: dict, i: int, progress=None):
    """One fig6 target as data: reach_target without the controller objects."""
    from hocp.parallel import cached, spec_key
    from hocp.studies import fig6
    setup, solvers = cached("fig6:" + spec_key(o), lambda: _fig6_build(o))
    return fig6.reach_target(o, i, setup, solvers).data_only()


def _fig6_build(o: dict):
    from hocp.studies import fig6
    setup = fig6.reaching_setup(o)
    return setup, fig6.build_solvers(o, setup)


def _executors():
    from hocp.parallel import DaskExecutor, SerialExecutor
    yield "serial", SerialExecutor(), 0.0
    for n in (1, 2):
        t0 = time.perf_counter()
        ex = DaskExecutor(workers=n)
        yield f"{n} worker{'s' if n > 1 else ''}", ex, time.perf_counter() - t0
        ex.close()


def overhead(units: int = 400) -> None:
    from hocp.parallel import DaskExecutor
    t0 = time.perf_counter()
    ex = DaskExecutor(workers=2)
    start = time.perf_counter() - t0
    ex.map(_empty, range(20), context={"x": 1})          # warm-up
    t0 = time.perf_counter()
    out = ex.map(_empty, range(units), context={"x": 1})
    wall = time.perf_counter() - t0
    ex.close()
    assert out == list(range(units))
    print(f"| overhead | 2 workers | {units} empty units | {1e3 * wall / units:.2f} ms per unit | "
          f"cluster start {start:.1f} s |")


def fig4() -> None:
    from hocp.studies import STUDIES
    st = STUDIES["fig4_manipulators"]
    o = dict(st.defaults)
    ref, t_serial = None, None
    for name, ex, start in _executors():
        t0 = time.perf_counter()
        res = st.run(o, None, executor=None if name == "serial" else ex)
        wall = time.perf_counter() - t0
        import matplotlib.pyplot as plt
        plt.close("all")
        s = {k: v for k, v in res.study.items() if k != "seconds"}
        ref = s if ref is None else ref
        t_serial = wall if t_serial is None else t_serial
        print(f"| fig4 | {name} | {wall:.1f} s | {t_serial / wall:.2f}x | start {start:.1f} s | "
              f"identical: {s == ref} |")


def fig6() -> None:
    from hocp.studies import STUDIES
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    ref, t_serial = None, None
    for name, ex, start in _executors():
        t0 = time.perf_counter()
        per = ex.map(_fig6_unit, range(o["n_targets"]), context=o, names=[f"target {i}" for i in range(o["n_targets"])])
        wall = time.perf_counter() - t0
        costs = [[p.runs[c].cost for c in ("y_p", "y_p_pd", "optimal")]
                 + list(np.mean(p.runs["optimal"].cost_noisy, keepdims=True)) for p in per]
        ref = costs if ref is None else ref
        t_serial = wall if t_serial is None else t_serial
        units = ", ".join(f"{s:.1f}" for s in ex.unit_seconds)
        print(f"| fig6 targets | {name} | {wall:.1f} s | {t_serial / wall:.2f}x | start {start:.1f} s | "
              f"identical: {costs == ref} | unit seconds: {units} |")


def fig6_alternating(repeats: int = 2) -> None:
    """fig6 targets serial and on 2 workers, alternating, so that slow drifts of the load
    other processes put on the machine hit both alike."""
    from hocp.parallel import DaskExecutor, SerialExecutor
    from hocp.studies import STUDIES
    o = dict(STUDIES["fig6_arm_reaching"].defaults)
    names = [f"target {i}" for i in range(o["n_targets"])]
    ex2 = DaskExecutor(workers=2)
    ex2.map(_fig6_unit, [0, 1], context=o)                  # each worker builds its solvers once
    SerialExecutor().map(_fig6_unit, [0], context=o)        # and so does this process
    for r in range(repeats):
        for name, ex in (("serial", SerialExecutor()), ("2 workers", ex2)):
            t0 = time.perf_counter()
            ex.map(_fig6_unit, range(o["n_targets"]), context=o, names=names)
            wall = time.perf_counter() - t0
            print(f"| fig6 targets, warm | {name} | {wall:.1f} s | sum of unit times {sum(ex.unit_seconds):.1f} s | "
                  f"load {open('/proc/loadavg').read().split()[0]} |")
            sys.stdout.flush()
    ex2.close()


if __name__ == "__main__":
    import casadi
    import distributed
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, python {platform.python_version()}, "
          f"casadi {casadi.__version__}, distributed {distributed.__version__}, {time.strftime('%Y-%m-%d %H:%M')}")
    for what in sys.argv[1:] or ["overhead", "fig4", "fig6"]:
        {"overhead": overhead, "fig4": fig4, "fig6": fig6, "fig6_alternating": fig6_alternating}[what]()
        sys.stdout.flush()

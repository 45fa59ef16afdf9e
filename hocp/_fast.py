"""Low-overhead evaluation of CasADi Functions on the per-step hot path.

``casadi.Function.__call__`` costs ~30 us per call from Python (argument conversion);
``Function.buffer()`` evaluates in about 1 us into preallocated numpy arrays.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["FastFunction"]


class FastFunction:
    """Wrap a Function of dense vector inputs; calls return dense 2-D numpy outputs (copies)."""

    def __init__(self, fn: ca.Function):
        dense = all(fn.sparsity_out(k).is_dense() for k in range(fn.n_out())) and \
            all(fn.sparsity_in(k).is_dense() for k in range(fn.n_in()))
        if not dense:    # wrap once so that every input and output is dense
            ins = [ca.SX.sym(f"i{k}", fn.size1_in(k), fn.size2_in(k)) for k in range(fn.n_in())]
            fn = ca.Function(fn.name() + "_dense", ins, [ca.densify(o) for o in fn.call(ins)])
        self.fn = fn
        self.shapes = [fn.size_out(k) for k in range(fn.n_out())]
        self._in = [np.zeros(fn.numel_in(k)) for k in range(fn.n_in())]
        self._out = [np.zeros(fn.numel_out(k)) for k in range(fn.n_out())]
        self._buf, self._eval = self.fn.buffer()
        for k, a in enumerate(self._in):
            self._buf.set_arg(k, memoryview(a))
        for k, a in enumerate(self._out):
            self._buf.set_res(k, memoryview(a))

    def __call__(self, *args) -> list[np.ndarray]:
        for dst, src in zip(self._in, args):
            dst[:] = np.ravel(src, order="F")
        self._eval()
        return [o.reshape(s, order="F").copy() for o, s in zip(self._out, self.shapes)]

"""Optional C code generation for the hot CasADi Functions, cached on disk by content hash.

:func:`compiled_function` generates C for a Function (``casadi.CodeGenerator``), compiles it
with the system compiler (``cc``/``gcc``, ``-O1``: the generated code is long straight-line
arithmetic, where higher levels cost compile time and gain little) into a shared library and
loads it with ``casadi.external``. :func:`compiled_nlpsol` does the same for the functions an
NLP solver evaluates (constraints, objective gradient, constraint Jacobian, Lagrangian
Hessian) and loads the solver from the library. A library is cached under the directory
named by the environment variable ``HOCP_CACHE_DIR`` (default ``~/.cache/hocp``), keyed by a
hash of what it was generated from, so it is compiled once per machine. Any failure (no
compiler, a compile error, an unwritable cache) falls back to the CasADi virtual machine
with a warning: results are the same to round-off either way.

This is opt-in (``codegen=True`` in the Python API, ``--codegen`` on the command line): a
spec file cannot switch it on, so a spec never makes hocp write outside ``--out``.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Callable

import casadi as ca

__all__ = ["compiled_function", "compiled_if", "compiled_nlpsol", "cache_dir", "compiler"]

_ERRORS = (OSError, subprocess.SubprocessError, RuntimeError)


def cache_dir() -> Path:
    """Where compiled libraries are kept: $HOCP_CACHE_DIR or ~/.cache/hocp."""
    return Path(os.environ.get("HOCP_CACHE_DIR") or Path.home() / ".cache" / "hocp")


def compiler() -> str | None:
    """The C compiler used ($CC, else cc or gcc on PATH), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return name
    return None


def _library(stem: str, key: bytes, cc: str, flags: tuple[str, ...],
             write_source: Callable[[Path], Path]) -> Path:
    """The cached library ``stem_<hash>.so`` for ``key``; on a miss ``write_source(tmpdir)``
    writes the C file, which is compiled. Raises on failure."""
    digest = hashlib.sha256(key + " ".join((cc,) + flags).encode() + ca.__version__.encode())
    lib = cache_dir() / f"{stem}_{digest.hexdigest()[:20]}.so"
    if lib.exists():
        return lib
    with tempfile.TemporaryDirectory() as tmp:
        src = write_source(Path(tmp))
        lib.parent.mkdir(parents=True, exist_ok=True)
        part = lib.with_suffix(f".{os.getpid()}.part")
        subprocess.run([cc, "-shared", "-fPIC", *flags, str(src), "-o", str(part), "-lm"],
                       check=True, capture_output=True, timeout=900)
        os.replace(part, lib)          # atomic: a concurrent run never loads a half file
    return lib


def _generate(name: str, functions: list[ca.Function], tmp: Path) -> Path:
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for fn in functions:
        cg.add(fn)
    cg.generate(str(tmp) + os.sep)
    return tmp / f"{name}.c"


def compiled_function(fn: ca.Function, *, flags: tuple[str, ...] = ("-O1",)) -> ca.Function:
    """``fn`` compiled to C and loaded, or ``fn`` itself (the VM) when that is not possible."""
    cc = compiler()
    if cc is None:
        warnings.warn("hocp codegen: no C compiler found; using the CasADi VM", stacklevel=2)
        return fn
    try:
        with tempfile.TemporaryDirectory() as tmp:
            code = _generate(fn.name(), [fn], Path(tmp)).read_bytes()
        lib = _library(fn.name(), code, cc, flags, lambda d: _write(d / f"{fn.name()}.c", code))
        return ca.external(fn.name(), str(lib))
    except _ERRORS as exc:
        warnings.warn(f"hocp codegen: compiling {fn.name()!r} failed ({exc!s:.200}); "
                      "using the CasADi VM", stacklevel=2)
        return fn


def compiled_if(fn: ca.Function, codegen: bool) -> ca.Function:
    """:func:`compiled_function` of ``fn`` with ``codegen``, else ``fn`` (the VM)."""
    return compiled_function(fn) if codegen else fn


def _write(path: Path, code: bytes) -> Path:
    path.write_bytes(code)
    return path


def compiled_nlpsol(name: str, plugin: str, nlp: dict, options: dict, *, key: str = "",
                    flags: tuple[str, ...] = ("-O1",)) -> ca.Function | None:
    """``casadi.nlpsol(name, plugin, nlp, options)`` with the NLP's functions compiled to C
    (the ones the solver evaluates, as ``generate_dependencies`` lists them), or None when
    that is not possible (with a warning; the caller builds the VM solver).

    The cache key is the serialized NLP (an MX graph: keep it unexpanded, so the code stays
    small) with the plugin and ``key`` (say which solver options change the functions the
    solver creates, e.g. IPOPT's hessian_approximation): a problem rebuilt with other
    parameter values or bounds finds its library without generating any code.
    """
    cc = compiler()
    if cc is None:
        warnings.warn("hocp codegen: no C compiler found; using the CasADi VM", stacklevel=2)
        return None
    opts = {k: v for k, v in options.items() if k != "expand"}
    oracle = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]], ["x", "p"], ["f", "g"])

    def write(tmp: Path) -> Path:
        vm = ca.nlpsol(name, plugin, nlp, {**opts, "expand": False})
        funcs = [vm.oracle()] + [vm.get_function(n) for n in vm.get_function()]
        return _generate(f"nlp_{plugin}", funcs, tmp)

    try:
        lib = _library(f"nlp_{plugin}", (oracle.serialize() + plugin + key).encode(), cc, flags, write)
        return ca.nlpsol(name, plugin, str(lib), opts)
    except _ERRORS as exc:
        warnings.warn(f"hocp codegen: compiling the NLP of {name!r} failed ({exc!s:.200}); "
                      "using the CasADi VM", stacklevel=2)
        return None

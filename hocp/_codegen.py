"""Optional C code generation for the hot CasADi Functions, cached on disk by content hash.

:func:`compiled_function` generates C for a Function (``casadi.CodeGenerator``), compiles it
with the system compiler (``cc``/``gcc``, ``-O1``: the generated code is long straight-line
arithmetic, where higher levels cost compile time and gain little) into a shared library and
loads it with ``casadi.external``. The library is cached under the directory named by the
environment variable ``HOCP_CACHE_DIR`` (default ``~/.cache/hocp``), keyed by a hash of the
generated source, so a Function is compiled once per machine. Any failure (no compiler, a
compile error, an unwritable cache) falls back to the CasADi virtual machine with a warning:
results are the same to round-off either way.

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

import casadi as ca

__all__ = ["compiled_function", "cache_dir", "compiler"]


def cache_dir() -> Path:
    """Where compiled libraries are kept: $HOCP_CACHE_DIR or ~/.cache/hocp."""
    return Path(os.environ.get("HOCP_CACHE_DIR") or Path.home() / ".cache" / "hocp")


def compiler() -> str | None:
    """The C compiler used ($CC, else cc or gcc on PATH), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return name
    return None


def compiled_function(fn: ca.Function, *, flags: tuple[str, ...] = ("-O1",)) -> ca.Function:
    """``fn`` compiled to C and loaded, or ``fn`` itself (the VM) when that is not possible."""
    cc = compiler()
    if cc is None:
        warnings.warn("hocp codegen: no C compiler found; using the CasADi VM", stacklevel=2)
        return fn
    try:
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / f"{fn.name()}.c"
            cg = ca.CodeGenerator(src.name, {"with_header": False})
            cg.add(fn)
            cg.generate(str(Path(tmp)) + os.sep)
            code = src.read_bytes()
            key = hashlib.sha256(code + " ".join((cc,) + flags).encode() + ca.__version__.encode())
            lib = cache_dir() / f"{fn.name()}_{key.hexdigest()[:20]}.so"
            if not lib.exists():
                lib.parent.mkdir(parents=True, exist_ok=True)
                part = lib.with_suffix(f".{os.getpid()}.part")
                subprocess.run([cc, "-shared", "-fPIC", *flags, str(src), "-o", str(part), "-lm"],
                               check=True, capture_output=True, timeout=900)
                os.replace(part, lib)          # atomic: a concurrent run never loads a half file
        return ca.external(fn.name(), str(lib))
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        warnings.warn(f"hocp codegen: compiling {fn.name()!r} failed ({exc!s:.200}); "
                      "using the CasADi VM", stacklevel=2)
        return fn

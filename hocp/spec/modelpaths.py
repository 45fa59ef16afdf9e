"""Where a spec's model file is read from. The spec is untrusted input, and so is every path
in it: a spec may read a model file only

- relative to the spec file's directory, resolving (symlinks followed) inside it:
  ``urdf: models/arm7.urdf``;
- inside an installed package, as one of the files the package installed (its RECORD), with
  no symlink on the way: ``urdf: {package: example-robot-data, file: robots/panda_description/urdf/panda.urdf}``
  (``file`` is the end of the installed path: example-robot-data installs its robots under
  ``cmeel.prefix/share/example-robot-data/robots/``);
- inside a directory the user allows explicitly, outside the spec (``hocp run SPEC
  --models-dir DIR``; ``models_dir=`` of :func:`hocp.spec.load_study`): an absolute path, or a
  relative one leaving the spec's directory, must then resolve inside DIR.

Anything else is a :class:`~hocp.errors.SpecError` naming the YAML key, what was found and
how to fix it.
"""
from __future__ import annotations

import importlib.metadata as metadata
import os
import re
from pathlib import Path, PurePosixPath

from ..errors import SpecError
from .safeyaml import brief

__all__ = ["resolve_model_path", "package_model_path", "check_models_dir", "model_label", "INSTALL_HINTS"]

#: how to install the packages of robot models hocp knows (others: pip install NAME)
INSTALL_HINTS = {"example-robot-data": 'pip install "hocp[robots]"'}
_DIST_NAME = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9._-]{0,98}[A-Za-z0-9])?")
_OPT_IN = ("name a file of an installed package (urdf: {package: NAME, file: PATH}), or allow a "
           "directory explicitly with --models-dir DIR (hocp run / validate / show / sweep; "
           "models_dir= in Python)")


def model_label(raw) -> str:
    """A model reference as the messages show it: the path, or ``package:file``."""
    if isinstance(raw, dict):
        return f"{raw.get('package')}:{raw.get('file')}"
    return str(raw)


def check_models_dir(models_dir, key: str = "--models-dir") -> Path | None:
    """The resolved, existing directory of an explicit opt-in (None stays None)."""
    if models_dir is None:
        return None
    raw = os.fspath(models_dir)
    if not raw or "\x00" in raw:
        raise SpecError(key, f"expected a directory, found {brief(raw)}")
    try:
        d = Path(raw).expanduser().resolve()
    except (OSError, RuntimeError) as exc:
        raise SpecError(key, f"{raw}: cannot resolve the directory ({exc})"[:300]) from None
    if not d.is_dir():
        raise SpecError(key, f"{raw}: not a directory (give the directory holding the model files)")
    return d


def _absolute(raw: str) -> bool:
    return Path(raw).is_absolute() or raw.startswith(("~", "\\")) or (len(raw) > 1 and raw[1] == ":")


def _resolve(p: Path, raw: str, key: str) -> Path:
    try:
        return p.resolve()
    except (OSError, RuntimeError) as exc:        # a symlink loop
        raise SpecError(key, f"{raw}: cannot resolve the path ({exc})"[:300]) from None


def resolve_model_path(raw, base_dir: str | Path | None, key: str, models_dir: str | Path | None = None) -> Path:
    """The model file of ``raw`` (a path string or ``{package, file}``), refused unless it is
    in the spec's directory ``base_dir``, the package, or the opted-in ``models_dir``."""
    if isinstance(raw, dict):
        return package_model_path(raw, key)
    if not isinstance(raw, str) or not raw.strip() or "\x00" in raw:
        raise SpecError(key, f"expected a file path relative to the spec file, or {{package: NAME, file: PATH}}, "
                        f"found {brief(raw)}")
    allowed = check_models_dir(models_dir)
    if raw.startswith("~"):
        raise SpecError(key, f"{raw}: '~' is not expanded in a spec; give the path relative to the spec "
                        "file's directory, or the absolute path together with --models-dir DIR naming "
                        "a directory that holds it")
    if _absolute(raw):
        if allowed is None:
            raise SpecError(key, f"{raw}: absolute paths are not allowed; give the path relative to the spec "
                            f"file's directory, or {_OPT_IN}")
        resolved = _resolve(Path(raw), raw, key)
        if not resolved.is_relative_to(allowed):
            raise SpecError(key, f"{raw}: resolves to {resolved}, outside the allowed --models-dir {allowed} "
                            "(symlinks are followed; the file must lie inside it)")
    else:
        if base_dir is None:
            raise SpecError(key, "a model file is found relative to the spec file's directory: load the "
                            "spec with hocp.load_study(path) (or pass base_dir to build_study)")
        base = Path(base_dir).resolve()
        resolved = _resolve(base / raw, raw, key)
        inside = resolved.is_relative_to(base) or (allowed is not None and resolved.is_relative_to(allowed))
        if not inside:
            where = f" or the allowed --models-dir {allowed}" if allowed is not None else ""
            raise SpecError(key, f"{raw}: resolves outside the spec file's directory ({base}){where}; model "
                            f"files must lie inside it (no '..' escapes or symlinks out); to use a file "
                            f"elsewhere, {_OPT_IN}")
    if not resolved.exists():
        raise SpecError(key, f"{raw}: model file not found (looked for {resolved})")
    return resolved


def _install_hint(name: str) -> str:
    norm = re.sub(r"[-_.]+", "-", name).lower()
    return INSTALL_HINTS.get(norm, f"pip install {norm}")


def _package_keys(raw: dict, key: str) -> tuple[str, str]:
    unknown = sorted(str(k) for k in raw if k not in ("package", "file"))
    if unknown:
        raise SpecError(f"{key}.{unknown[0]}", "unknown key; a model in a package is {package: NAME, file: PATH}")
    for k in ("package", "file"):
        if k not in raw:
            raise SpecError(f"{key}.{k}", "required key is missing; a model in a package is "
                            "{package: NAME, file: PATH}")
    name, file = raw["package"], raw["file"]
    if not isinstance(name, str) or not _DIST_NAME.fullmatch(name):
        raise SpecError(f"{key}.package", f"expected the name of an installed Python distribution "
                        f"(e.g. example-robot-data), found {brief(name)}")
    if not isinstance(file, str) or not file.strip() or "\x00" in file or "\\" in file or _absolute(file):
        raise SpecError(f"{key}.file", f"expected a relative path inside the package (e.g. "
                        f"robots/panda_description/urdf/panda.urdf), found {brief(file)}")
    parts = PurePosixPath(file).parts
    if ".." in parts or any(p in ("", ".") for p in file.split("/")):
        raise SpecError(f"{key}.file", f"{file}: expected a plain relative path inside the package "
                        "(no '..', '.' or empty parts)")
    return name, file


def package_model_path(raw: dict, key: str) -> Path:
    """The file ``raw['file']`` of the installed distribution ``raw['package']``: one of the
    files its RECORD lists whose path ends with ``file``, with no symlink between the
    installation directory and the file."""
    name, file = _package_keys(raw, key)
    try:
        dist = metadata.distribution(name)
    except metadata.PackageNotFoundError:
        raise SpecError(f"{key}.package", f"the package {name!r} is not installed; install it with: "
                        f"{_install_hint(name)}") from None
    files = [f for f in (dist.files or []) if ".." not in f.parts]
    want = PurePosixPath(file).parts
    hits = [f for f in files if tuple(f.parts[-len(want):]) == want]
    if not hits:
        base = PurePosixPath(file).name
        near = [str(f) for f in files if f.name == base][:5]
        hint = f"; files named {base}: {', '.join(near)}" if near else ""
        listed = "" if dist.files else " (its installation lists no files)"
        raise SpecError(f"{key}.file", f"{file}: not a file of the installed package {name} "
                        f"{dist.version}{listed}{hint}"[:600])
    if len(hits) > 1:
        raise SpecError(f"{key}.file", f"{file}: several files of {name} end with this path "
                        f"({', '.join(str(h) for h in hits[:5])}); give a longer path"[:600])
    root = Path(dist.locate_file("")).resolve()
    path = root / Path(*hits[0].parts)
    resolved = _resolve(path, file, f"{key}.file")
    if resolved != path:
        raise SpecError(f"{key}.file", f"{file}: the installed file {path} is (or lies under) a symlink; "
                        "package model files are read only where the package installed them")
    if not resolved.is_file():
        raise SpecError(f"{key}.file", f"{file}: the package {name} lists it, but {path} is not a regular file "
                        f"(a broken installation? reinstall with: {_install_hint(name)})")
    return resolved

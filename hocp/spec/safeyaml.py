"""Reading untrusted YAML: bounded in time and memory, YAML 1.2 core-schema scalars.

A spec file is untrusted input. :func:`read_yaml_file` checks the file's size with
``os.stat`` before reading a byte (a 10 GB sparse file is refused at once), reads at most
:data:`MAX_SPEC_BYTES`, and parses with libyaml (``yaml.CSafeLoader``) where available,
else PyYAML's pure-Python safe parser. Before any Python object is built, the parsed node
graph is measured: the number of nodes *after alias expansion* (a "billion laughs" alias
bomb is refused in microseconds, without expanding anything), the nesting depth, the
length of every list and mapping, self-referencing (recursive) aliases and duplicate
mapping keys are all checked. Everything is a :class:`~hocp.errors.SpecError`.

Scalars follow the YAML 1.2 core schema (what docs/spec.md promises): ``true``/``false``
are the only booleans (``yes``, ``no``, ``on``, ``off`` stay strings), integers are
decimal, ``0o`` octal or ``0x`` hex, floats include ``1e-5``, ``.inf`` and ``.nan``; YAML
1.1 forms that would silently change meaning (sexagesimal ``1:40``, ``1_000``, ``0b101``,
timestamps) are plain strings, so a key that needs a number reports a type error. An
integer with a leading zero (``020``: 16 in YAML 1.1, 20 in YAML 1.2) is refused as
ambiguous. Tags outside the core schema (``!!binary``, ``!!set``, ``!!timestamp``,
``!!python/...``) are refused.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

import yaml

from ..errors import SpecError

__all__ = ["MAX_SPEC_BYTES", "MAX_NODES", "MAX_NESTING", "MAX_COLLECTION", "MAX_SCALAR_CHARS",
           "parse_yaml", "read_yaml_file", "brief"]

#: largest spec file read (bytes), checked with os.stat before reading
MAX_SPEC_BYTES = 2_000_000
#: nodes of a document after alias expansion (a billion-laughs document has ~1e9)
MAX_NODES = 200_000
#: nesting depth of lists and mappings
MAX_NESTING = 64
#: entries of one list or mapping
MAX_COLLECTION = 20_000
#: characters of one scalar (an expression is at most 20,000; a description may be longer)
MAX_SCALAR_CHARS = 200_000


def brief(value, limit: int = 80) -> str:
    """``repr(value)`` cut to about ``limit`` characters, computed without formatting the
    whole value (safe on huge, deeply shared or self-referencing containers)."""
    out: list[str] = []
    budget = [limit]

    def emit(s: str) -> bool:
        out.append(s[:max(budget[0], 0)])
        budget[0] -= len(s)
        return budget[0] > 0

    def walk(v, depth: int, seen: frozenset) -> bool:
        if isinstance(v, (list, tuple, dict)):
            if id(v) in seen or depth > 8:
                return emit("...")
            seen = seen | {id(v)}
            if isinstance(v, dict):
                if not emit("{"):
                    return False
                for i, (k, e) in enumerate(v.items()):
                    if (i and not emit(", ")) or not walk(k, depth + 1, seen) or not emit(": ") \
                            or not walk(e, depth + 1, seen):
                        return False
                return emit("}")
            o, c = ("[", "]") if isinstance(v, list) else ("(", ")")
            if not emit(o):
                return False
            for i, e in enumerate(v):
                if (i and not emit(", ")) or not walk(e, depth + 1, seen):
                    return False
            return emit(c)
        if isinstance(v, str):
            return emit(repr(v[:limit + 2]) if len(v) <= limit + 2 else repr(v[:limit + 2])[:-1])
        try:
            r = repr(v)
        except Exception:  # noqa: BLE001 - any object; never fail while reporting
            r = f"<{type(v).__name__}>"
        return emit(r[:limit + 2])

    complete = walk(value, 0, frozenset())
    text = "".join(out)
    return text if complete else text[:limit] + "..."


# ---------------------------------------------------------------- YAML 1.2 core schema resolver

_T = "tag:yaml.org,2002:"
_STR, _SEQ, _MAP, _INT, _FLOAT, _BOOL, _NULL, _MERGE = (_T + t for t in
                                                      ("str", "seq", "map", "int", "float", "bool", "null", "merge"))
_CORE = [
    (_BOOL, r"^(?:true|True|TRUE|false|False|FALSE)$", "tTfF"),
    (_NULL, r"^(?:~|null|Null|NULL)$", "~nN"),
    (_INT, r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", "-+0123456789"),
    (_FLOAT, r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
             r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$", "-+0123456789."),
    (_MERGE, r"^<<$", "<"),
]
_IMPLICIT: dict[str, list] = {}
for _tag, _rx, _first in _CORE:
    for _ch in _first:
        _IMPLICIT.setdefault(_ch, []).append((_tag, re.compile(_rx)))


class _Resolver(yaml.resolver.BaseResolver):
    """Implicit tags of the YAML 1.2 core schema (plus ``<<`` merge keys); no path resolvers."""

    _count = 0

    def resolve(self, kind, value, implicit):
        self._count += 1                  # once per parsed node: stop a huge document early
        if self._count > MAX_NODES:
            raise SpecError("", f"the document has more than {MAX_NODES:,} values (limit)")
        if kind is yaml.ScalarNode:
            if implicit[0]:
                if value == "":
                    return _NULL
                for tag, rx in _IMPLICIT.get(value[0], ()):
                    if rx.match(value):
                        return tag
            return _STR
        return _SEQ if kind is yaml.SequenceNode else _MAP

    def descend_resolver(self, current_node, current_index):
        return None

    def ascend_resolver(self):
        return None


_CORE_TAGS = {_STR, _SEQ, _MAP, _INT, _FLOAT, _BOOL, _NULL, _MERGE}
_AMBIGUOUS_INT = re.compile(r"^[-+]?0[0-9]+$")
_INF = {".inf": math.inf, "+.inf": math.inf, "-.inf": -math.inf}


try:
    from yaml.cyaml import CParser as _CParser
except ImportError:  # pragma: no cover - PyYAML without libyaml
    _CParser = None

if _CParser is not None:
    class _Loader(_CParser, _Resolver):
        def __init__(self, stream):
            _CParser.__init__(self, stream)
            _Resolver.__init__(self)
else:  # pragma: no cover - PyYAML without libyaml
    class _Loader(yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser, yaml.composer.Composer,
                  _Resolver):
        def __init__(self, stream):
            yaml.reader.Reader.__init__(self, stream)
            yaml.scanner.Scanner.__init__(self)
            yaml.parser.Parser.__init__(self)
            yaml.composer.Composer.__init__(self)
            _Resolver.__init__(self)


def _where(node, where: str) -> str:
    m = getattr(node, "start_mark", None)
    return f"{where} (line {m.line + 1}, column {m.column + 1})" if m is not None else where


def _scalar_problem(node) -> str | None:
    v, tag = node.value, node.tag
    if len(v) > MAX_SCALAR_CHARS:
        return f"a value of {len(v):,} characters (limit {MAX_SCALAR_CHARS:,})"
    if tag not in _CORE_TAGS or tag in (_SEQ, _MAP):
        return f"the tag {brief(tag, 60)} is not allowed in a spec (plain YAML values only)"
    if tag == _INT:
        if _AMBIGUOUS_INT.match(v):
            return (f"ambiguous integer {v!r} (YAML 1.1 reads a leading 0 as octal, YAML 1.2 as decimal): "
                    "write it without the leading zero, or 0o... for octal")
        if len(v) > 400:
            return f"an integer of {len(v):,} digits (limit 400)"
    elif tag == _FLOAT and len(v) > 400:
        return f"a number of {len(v):,} characters (limit 400)"
    return None


def _check_nodes(root, where: str) -> None:
    """Measure the node graph (aliases are shared nodes): expanded size, depth, collection
    lengths, cycles (recursive aliases), duplicate keys and scalar forms, without expanding
    anything. Paths are formatted only for an error."""
    Scalar, Seq = yaml.ScalarNode, yaml.SequenceNode
    size: dict[int, int] = {}      # id -> expanded node count
    height: dict[int, int] = {}
    state: dict[int, int] = {}     # 1 = on the stack (an ancestor), 2 = done

    def fail(node, path, msg):
        return SpecError(path, f"{_where(node, where)}: {msg}")

    def child_path(path, node, i):
        if node.__class__ is Seq:
            return f"{path}[{i}]"
        k = node.value[i // 2][0]
        name = k.value[:60] if k.__class__ is Scalar else brief(k.value, 40)
        return path if i % 2 == 0 else (f"{path}.{name}" if path else name)

    recursive = "a recursive alias (a list or mapping that contains itself) is not allowed"
    if root.__class__ is Scalar:
        msg = _scalar_problem(root)
        if msg:
            raise fail(root, "", msg)
        return
    stack = [(root, False, "")]
    while stack:
        node, post, path = stack.pop()
        nid = id(node)
        children = node.value if node.__class__ is Seq else [c for kv in node.value for c in kv]
        if post:
            s, h = 1, 0
            for c in children:
                if c.__class__ is Scalar:
                    s += 1
                else:
                    s += size[id(c)]
                    h = max(h, height[id(c)])
            if s > MAX_NODES:
                raise fail(node, path, f"the document expands to more than {MAX_NODES:,} values (YAML aliases "
                           "repeating a large value, a 'billion laughs' document?)")
            size[nid], height[nid], state[nid] = s, h + 1, 2
            if h + 1 > MAX_NESTING:
                raise fail(node, path, f"lists and mappings nested deeper than {MAX_NESTING} levels")
            continue
        st = state.get(nid)
        if st == 2:
            continue
        if st == 1:
            raise fail(node, path, recursive)
        if node.tag not in (_SEQ, _MAP):
            raise fail(node, path, f"the tag {brief(node.tag, 60)} is not allowed in a spec (plain YAML values only)")
        if len(node.value) > MAX_COLLECTION:
            raise fail(node, path, f"a list or mapping of {len(node.value):,} entries (limit {MAX_COLLECTION:,})")
        if node.__class__ is not Seq:
            seen: dict = {}
            for k, _ in node.value:
                if k.__class__ is not Scalar or k.tag == _MERGE:
                    continue
                kid = (k.tag, k.value)
                if kid in seen:
                    kname = k.value[:60]
                    raise fail(k, f"{path}.{kname}" if path else kname,
                               f"duplicate key {brief(k.value, 60)} (first at line {seen[kid] + 1}); each key "
                               "may appear once in a mapping")
                seen[kid] = k.start_mark.line if k.start_mark is not None else -1
        state[nid] = 1
        stack.append((node, True, path))
        for i, c in enumerate(children):
            if c.__class__ is Scalar:
                if len(c.value) > 400 or c.tag is not _STR:
                    msg = _scalar_problem(c)
                    if msg:
                        raise fail(c, child_path(path, node, i), msg)
                continue
            cst = state.get(id(c))
            if cst == 1:
                raise fail(c, child_path(path, node, i), recursive)
            if cst != 2:
                stack.append((c, False, child_path(path, node, i)))


def _scalar(node):
    v, tag = node.value, node.tag
    if tag is _STR or tag == _STR:
        return v
    if tag == _INT:
        sign, body = (-1, v[1:]) if v[:1] == "-" else (1, v[1:] if v[:1] == "+" else v)
        if body.startswith("0o"):
            return sign * int(body[2:], 8)
        if body.startswith("0x"):
            return sign * int(body[2:], 16)
        return sign * int(body)
    if tag == _FLOAT:
        low = v.lower()
        if low in _INF:
            return _INF[low]
        if low == ".nan":
            return math.nan
        return float(v)
    if tag == _BOOL:
        return v.lower() == "true"
    if tag == _NULL:
        return None
    if tag == _MERGE:
        return "<<"
    raise ValueError(f"the tag {tag!r} is not allowed")   # refused by _check_nodes already


def _construct(root, where: str):
    """Python values of a checked node graph (iterative; a shared node is one object)."""
    Scalar, Seq = yaml.ScalarNode, yaml.SequenceNode

    def scalar(n):
        try:
            return _scalar(n)
        except (ValueError, OverflowError):
            raise SpecError("", f"{_where(n, where)}: {brief(n.value, 60)} is not a valid {n.tag.rsplit(':', 1)[-1]}") \
                from None

    if root.__class__ is Scalar:
        return scalar(root)
    memo: dict[int, object] = {}
    stack = [(root, False)]
    while stack:
        node, post = stack.pop()
        nid = id(node)
        if not post:
            if nid in memo:
                continue
            stack.append((node, True))
            kids = node.value if node.__class__ is Seq else [c for kv in node.value for c in kv]
            for c in kids:
                if c.__class__ is not Scalar and id(c) not in memo:
                    stack.append((c, False))
            continue
        if nid in memo:
            continue
        val = (lambda c: scalar(c) if c.__class__ is Scalar else memo[id(c)])
        if node.__class__ is Seq:
            memo[nid] = [val(c) for c in node.value]
            continue
        merged: dict = {}
        own: dict = {}
        for k, v in node.value:
            if k.__class__ is Scalar and k.tag == _MERGE:
                srcs = [v] if v.__class__ is not Seq else list(v.value)
                for src in reversed(srcs):           # earlier mappings take precedence
                    if src.__class__ is Scalar or src.__class__ is Seq:
                        raise SpecError("", f"{_where(src, where)}: a merge key '<<' needs a mapping (or a list of mappings)")
                    merged.update(memo[id(src)])
                continue
            key = val(k)
            if isinstance(key, (list, dict)):
                raise SpecError("", f"{_where(k, where)}: a mapping key must be a plain value, not a list or mapping")
            own[key] = val(v)
        memo[nid] = {**merged, **own} if merged else own
    return memo[id(root)]


def parse_yaml(text: str | bytes, where: str = "spec"):
    """Parse one YAML document with the bounded YAML 1.2 loader; errors are SpecError."""
    if len(text) > MAX_SPEC_BYTES:
        raise SpecError("", f"{where}: larger than {MAX_SPEC_BYTES:,} bytes")
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node, where)
        return _construct(node, where)
    except SpecError:
        raise
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        at = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        raise SpecError("", f"{where}: malformed YAML{at}: {exc.problem or exc.context}") from None
    except yaml.YAMLError as exc:
        raise SpecError("", f"{where}: malformed YAML: {brief(str(exc), 200)}") from None
    except (RecursionError, MemoryError):
        raise SpecError("", f"{where}: YAML nested too deeply or too large") from None
    except (ValueError, OverflowError, TypeError) as exc:
        raise SpecError("", f"{where}: malformed YAML value: {brief(str(exc), 200)}") from None
    finally:
        loader.dispose()


def read_yaml_file(path: str | Path):
    """Read and parse a spec file: size checked with os.stat before reading."""
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError:
        raise SpecError("", f"spec file not found: {p}") from None
    import stat as _stat
    if not _stat.S_ISREG(st.st_mode):
        raise SpecError("", f"{p}: not a regular file")
    if st.st_size > MAX_SPEC_BYTES:
        raise SpecError("", f"{p}: spec larger than {MAX_SPEC_BYTES // 1_000_000} MB ({st.st_size:,} bytes)")
    try:
        with open(p, "rb") as fh:
            raw = fh.read(MAX_SPEC_BYTES + 1)
    except OSError as exc:
        raise SpecError("", f"cannot read {p}: {exc}") from None
    if len(raw) > MAX_SPEC_BYTES:
        raise SpecError("", f"{p}: spec larger than {MAX_SPEC_BYTES // 1_000_000} MB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SpecError("", f"cannot read {p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return parse_yaml(text, str(p))

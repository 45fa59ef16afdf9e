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
MAX_NODES = 1_000_000
#: nesting depth of lists and mappings
MAX_NESTING = 64
#: entries of one list or mapping
MAX_COLLECTION = 100_000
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

class _Resolver(yaml.resolver.Resolver):
    """Implicit tags of the YAML 1.2 core schema (plus ``<<`` merge keys)."""


_Resolver.yaml_implicit_resolvers = {}
_CORE = [
    ("tag:yaml.org,2002:bool", r"^(?:true|True|TRUE|false|False|FALSE)$", list("tTfF")),
    ("tag:yaml.org,2002:null", r"^(?:~|null|Null|NULL|)$", ["~", "n", "N", ""]),
    ("tag:yaml.org,2002:int", r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$", list("-+0123456789")),
    ("tag:yaml.org,2002:float", r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
                                r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$", list("-+0123456789.")),
    ("tag:yaml.org,2002:merge", r"^<<$", ["<"]),
]
for _tag, _rx, _first in _CORE:
    _Resolver.add_implicit_resolver(_tag, re.compile(_rx), _first)

_CORE_TAGS = {"tag:yaml.org,2002:" + t for t in ("str", "int", "float", "bool", "null", "seq", "map", "merge")}
_AMBIGUOUS_INT = re.compile(r"^[-+]?0[0-9]+$")


class _Constructor(yaml.constructor.SafeConstructor):
    """SafeConstructor with YAML 1.2 core int / float / bool; other tags refused."""

    def construct_yaml_int(self, node):
        text = self.construct_scalar(node)
        if _AMBIGUOUS_INT.match(text):
            raise yaml.constructor.ConstructorError(
                None, None, f"ambiguous integer {text!r} (YAML 1.1 reads a leading 0 as octal, YAML 1.2 "
                "as decimal): write it without the leading zero, or 0o... for octal", node.start_mark)
        sign = -1 if text.startswith("-") else 1
        body = text.lstrip("+-")
        if len(body) > 400:
            raise yaml.constructor.ConstructorError(None, None, "integer with more than 400 digits",
                                                    node.start_mark)
        if body.startswith("0o"):
            return sign * int(body[2:], 8)
        if body.startswith("0x"):
            return sign * int(body[2:], 16)
        return sign * int(body)

    def construct_yaml_float(self, node):
        text = self.construct_scalar(node).lower()
        if text.lstrip("+-") == ".inf":
            return float("-inf") if text.startswith("-") else float("inf")
        if text == ".nan":
            return float("nan")
        if len(text) > 400:
            raise yaml.constructor.ConstructorError(None, None, "number with more than 400 characters",
                                                    node.start_mark)
        return float(text)

    def construct_yaml_bool(self, node):
        return self.construct_scalar(node).lower() == "true"

    def construct_refused(self, node):
        raise yaml.constructor.ConstructorError(
            None, None, f"the tag {node.tag!r} is not allowed in a spec (plain YAML values only)",
            node.start_mark)


_Constructor.yaml_constructors = dict(yaml.constructor.SafeConstructor.yaml_constructors)
for _t in ("timestamp", "binary", "set", "omap", "pairs"):
    _Constructor.yaml_constructors.pop("tag:yaml.org,2002:" + _t, None)
_Constructor.add_constructor("tag:yaml.org,2002:int", _Constructor.construct_yaml_int)
_Constructor.add_constructor("tag:yaml.org,2002:float", _Constructor.construct_yaml_float)
_Constructor.add_constructor("tag:yaml.org,2002:bool", _Constructor.construct_yaml_bool)
_Constructor.add_constructor(None, _Constructor.construct_refused)


try:
    from yaml.cyaml import CParser as _CParser
except ImportError:  # pragma: no cover - PyYAML without libyaml
    _CParser = None

if _CParser is not None:
    class _Loader(_CParser, _Constructor, _Resolver):
        def __init__(self, stream):
            _CParser.__init__(self, stream)
            _Constructor.__init__(self)
            _Resolver.__init__(self)
else:  # pragma: no cover - PyYAML without libyaml
    class _Loader(yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser, yaml.composer.Composer,
                  _Constructor, _Resolver):
        def __init__(self, stream):
            yaml.reader.Reader.__init__(self, stream)
            yaml.scanner.Scanner.__init__(self)
            yaml.parser.Parser.__init__(self)
            yaml.composer.Composer.__init__(self)
            _Constructor.__init__(self)
            _Resolver.__init__(self)


def _where(node, where: str) -> str:
    m = getattr(node, "start_mark", None)
    return f"{where} (line {m.line + 1}, column {m.column + 1})" if m is not None else where


def _key_id(node):
    if isinstance(node, yaml.ScalarNode):
        return (node.tag, node.value)
    return None          # complex keys are not used in specs; the loader rejects them later


def _check_nodes(root, where: str) -> None:
    """Measure the node graph (aliases are shared nodes): expanded size, depth, collection
    lengths, cycles (recursive aliases) and duplicate keys, without expanding anything."""
    size: dict[int, int] = {}      # id -> expanded node count
    height: dict[int, int] = {}
    state: dict[int, int] = {}     # 1 = on the stack, 2 = done
    stack = [(root, False, "")]

    def fail(node, path, msg):
        return SpecError(path, f"{_where(node, where)}: {msg}")

    recursive = "a recursive alias (a list or mapping that contains itself) is not allowed"
    while stack:
        node, post, path = stack.pop()
        nid = id(node)
        if isinstance(node, yaml.ScalarNode):
            if len(node.value) > MAX_SCALAR_CHARS:
                raise fail(node, path, f"a value of {len(node.value):,} characters (limit {MAX_SCALAR_CHARS:,})")
            if node.tag not in _CORE_TAGS:
                raise fail(node, path, f"the tag {brief(node.tag, 60)} is not allowed in a spec (plain YAML "
                           "values only)")
            if node.tag == "tag:yaml.org,2002:int":
                if _AMBIGUOUS_INT.match(node.value):
                    raise fail(node, path, f"ambiguous integer {node.value!r} (YAML 1.1 reads a leading 0 as octal, "
                               "YAML 1.2 as decimal): write it without the leading zero, or 0o... for octal")
                if len(node.value) > 400:
                    raise fail(node, path, f"an integer of {len(node.value):,} digits (limit 400)")
            if node.tag == "tag:yaml.org,2002:float" and len(node.value) > 400:
                raise fail(node, path, f"a number of {len(node.value):,} characters (limit 400)")
            size[nid], height[nid], state[nid] = 1, 0, 2
            continue
        if isinstance(node, yaml.SequenceNode):
            children = [(c, f"{path}[{i}]") for i, c in enumerate(node.value)]
        else:
            children = []
            for k, v in node.value:
                name = brief(k.value, 40) if not isinstance(k, yaml.ScalarNode) else k.value[:60]
                children += [(k, path), (v, f"{path}.{name}" if path else name)]
        if post:
            s = 1 + sum(size[id(c)] for c, _ in children)
            if s > MAX_NODES:
                raise fail(node, path, f"the document expands to more than {MAX_NODES:,} values (YAML "
                           "aliases repeating a large value, a 'billion laughs' document?)")
            size[nid] = s
            height[nid] = 1 + max((height[id(c)] for c, _ in children), default=0)
            if height[nid] > MAX_NESTING:
                raise fail(node, path, f"lists and mappings nested deeper than {MAX_NESTING} levels")
            state[nid] = 2
            continue
        st = state.get(nid)
        if st == 2:
            continue
        if st == 1:
            raise fail(node, path, recursive)
        if node.tag not in _CORE_TAGS:
            raise fail(node, path, f"the tag {brief(node.tag, 60)} is not allowed in a spec (plain YAML "
                       "values only)")
        if len(node.value) > MAX_COLLECTION:
            raise fail(node, path, f"a list or mapping of {len(node.value):,} entries (limit {MAX_COLLECTION:,})")
        if isinstance(node, yaml.MappingNode):
            seen: dict = {}
            for k, _ in node.value:
                kid = _key_id(k)
                if kid is None or kid[0] == "tag:yaml.org,2002:merge":
                    continue
                kpath = f"{path}.{k.value[:60]}" if path else k.value[:60]
                if kid in seen:
                    raise fail(k, kpath, f"duplicate key {brief(k.value, 60)} (first at line {seen[kid] + 1}); "
                               "each key may appear once in a mapping")
                seen[kid] = k.start_mark.line if k.start_mark is not None else -1
        state[nid] = 1
        stack.append((node, True, path))
        for c, cpath in children:
            cst = state.get(id(c))
            if cst == 1:
                raise fail(c, cpath, recursive)
            if cst != 2:
                stack.append((c, False, cpath))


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
        return loader.construct_document(node)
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

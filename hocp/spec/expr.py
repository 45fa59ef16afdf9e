"""The safe expression language of problem specs: Python syntax parsed with ``ast`` and
translated into CasADi through a whitelist. Nothing is ever evaluated by Python.

Allowed: numbers, declared names (states, controls, parameters, plant signals, task
outputs, ``t``, ``pi``), ``+ - * / **``, unary ``-``/``+``, calls of the functions in
:data:`FUNCTIONS`, comparisons only as the first argument of ``if_else``, and
``name[i]`` indexing of a declared vector with an integer literal. Anything else is a
:class:`~hocp.errors.SpecError` naming the key path and the offending token.
"""
from __future__ import annotations

import ast
import math
from typing import Mapping

import casadi as ca

from ..errors import SpecError

__all__ = ["parse_expr", "FUNCTIONS", "MAX_LENGTH", "MAX_DEPTH"]

MAX_LENGTH = 20000    # characters in one expression
MAX_DEPTH = 200       # nesting depth of the syntax tree (a sum of n terms has depth n)
MAX_ABS_CONSTANT = 1e300

_UNARY = {"sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "asin": ca.asin, "acos": ca.acos,
          "atan": ca.atan, "sinh": ca.sinh, "cosh": ca.cosh, "tanh": ca.tanh, "exp": ca.exp,
          "log": ca.log, "sqrt": ca.sqrt, "abs": ca.fabs}
_BINARY = {"atan2": ca.atan2, "fmin": ca.fmin, "fmax": ca.fmax}
FUNCTIONS = tuple(sorted([*_UNARY, *_BINARY, "if_else"]))
_BINOPS = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b,
           ast.Mult: lambda a, b: a * b, ast.Div: lambda a, b: a / b,
           ast.Pow: lambda a, b: a ** b}
_CMPOPS = {ast.Lt: lambda a, b: a < b, ast.LtE: lambda a, b: a <= b,
           ast.Gt: lambda a, b: a > b, ast.GtE: lambda a, b: a >= b,
           ast.Eq: lambda a, b: a == b, ast.NotEq: lambda a, b: a != b}
_OPNAMES = {ast.MatMult: "@", ast.Mod: "%", ast.FloorDiv: "//", ast.BitAnd: "&",
            ast.BitOr: "|", ast.BitXor: "^", ast.LShift: "<<", ast.RShift: ">>",
            ast.Not: "not", ast.Invert: "~"}


def _token(node: ast.AST) -> str:
    try:
        return ast.unparse(node)[:60]
    except Exception:  # pragma: no cover - unparse of odd nodes
        return type(node).__name__


class _Translator:
    def __init__(self, names: Mapping[str, ca.SX], path: str):
        self.names, self.path = names, path

    def fail(self, msg: str) -> SpecError:
        return SpecError(self.path, msg)

    def visit(self, node: ast.AST, depth: int = 0, allow_compare: bool = False) -> ca.SX:
        out = self._visit(node, depth, allow_compare)
        if not isinstance(node, (ast.Constant, ast.Name, ast.Subscript)) and out.is_constant():
            v = float(ca.evalf(out))       # a constant part, folded: finite and in range wherever it sits
            if not math.isfinite(v):
                raise self.fail(f"the constant part {_token(node)!r} evaluates to a non-finite number ({v:g})")
            if abs(v) > MAX_ABS_CONSTANT:
                raise self.fail(f"the constant part {_token(node)!r} evaluates to {v:g}, too large "
                                f"(limit {MAX_ABS_CONSTANT:g})")
        return out

    def _visit(self, node: ast.AST, depth: int, allow_compare: bool) -> ca.SX:
        if depth > MAX_DEPTH:
            raise self.fail(f"expression nested deeper than {MAX_DEPTH} levels")
        if isinstance(node, ast.Constant):
            return self.constant(node)
        if isinstance(node, ast.Name):
            return self.name(node.id)
        if isinstance(node, ast.BinOp):
            op = _BINOPS.get(type(node.op))
            if op is None:
                raise self.fail(f"operator {_OPNAMES.get(type(node.op), type(node.op).__name__)!r} "
                                "is not allowed; use + - * / **")
            return op(self.visit(node.left, depth + 1), self.visit(node.right, depth + 1))
        if isinstance(node, ast.UnaryOp):
            if isinstance(node.op, ast.USub):
                return -self.visit(node.operand, depth + 1)
            if isinstance(node.op, ast.UAdd):
                return self.visit(node.operand, depth + 1)
            raise self.fail(f"operator {_OPNAMES.get(type(node.op), '?')!r} is not allowed")
        if isinstance(node, ast.Call):
            return self.call(node, depth)
        if isinstance(node, ast.Compare):
            if not allow_compare:
                raise self.fail(f"comparison {_token(node)!r} is only allowed as the first "
                                "argument of if_else(condition, then, else)")
            if len(node.ops) != 1:
                raise self.fail(f"chained comparison {_token(node)!r} is not allowed")
            op = _CMPOPS[type(node.ops[0])] if type(node.ops[0]) in _CMPOPS else None
            if op is None:
                raise self.fail(f"comparison {_token(node)!r} is not allowed")
            return op(self.visit(node.left, depth + 1), self.visit(node.comparators[0], depth + 1))
        if isinstance(node, ast.Subscript):
            return self.subscript(node, depth)
        if isinstance(node, ast.Attribute):
            raise self.fail(f"attribute access {_token(node)!r} is not allowed")
        raise self.fail(f"{type(node).__name__.lower()} {_token(node)!r} is not allowed in an expression")

    def constant(self, node: ast.Constant) -> ca.SX:
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(f"constant {v!r} is not a number")
        try:
            f = float(v)
        except OverflowError:            # an integer beyond the float range
            f = math.inf
        if not math.isfinite(f) or abs(f) > MAX_ABS_CONSTANT:
            raise self.fail(f"number {_token(node)!r} is too large: expected a finite number "
                            f"within +-{MAX_ABS_CONSTANT:g}")
        return ca.SX(f)

    def name(self, ident: str) -> ca.SX:
        if ident.startswith("__"):
            raise self.fail(f"name {ident!r} is not allowed")
        if ident == "pi" and "pi" not in self.names:
            return ca.SX(math.pi)
        if ident in self.names:
            return self.names[ident]
        if ident in FUNCTIONS:
            raise self.fail(f"function {ident!r} used without calling it")
        declared = ", ".join(self.names) or "(none)"
        raise self.fail(f"unknown name {ident!r}; declared: {declared}")

    def call(self, node: ast.Call, depth: int) -> ca.SX:
        if not isinstance(node.func, ast.Name):
            raise self.fail(f"call {_token(node)!r} is not allowed; only {', '.join(FUNCTIONS)}")
        fn = node.func.id
        if fn not in FUNCTIONS:
            raise self.fail(f"function {fn!r} is not allowed; allowed: {', '.join(FUNCTIONS)}")
        if node.keywords:
            raise self.fail(f"keyword arguments in {fn}() are not allowed")
        arity = 1 if fn in _UNARY else 2 if fn in _BINARY else 3
        if len(node.args) != arity or any(isinstance(a, ast.Starred) for a in node.args):
            raise self.fail(f"{fn}() takes {arity} argument(s), got {len(node.args)}")
        if fn == "if_else":
            cond = self.visit(node.args[0], depth + 1, allow_compare=True)
            return ca.if_else(cond, self.visit(node.args[1], depth + 1), self.visit(node.args[2], depth + 1))
        args = [self.visit(a, depth + 1) for a in node.args]
        return (_UNARY[fn] if arity == 1 else _BINARY[fn])(*args)

    def subscript(self, node: ast.Subscript, depth: int) -> ca.SX:
        if not isinstance(node.value, ast.Name):
            raise self.fail(f"subscript {_token(node)!r} is not allowed; only name[integer]")
        base = self.name(node.value.id)
        idx = node.slice
        if not (isinstance(idx, ast.Constant) and isinstance(idx.value, int) and not isinstance(idx.value, bool)):
            raise self.fail(f"subscript {_token(node)!r}: index must be an integer literal")
        if not 0 <= idx.value < base.numel():
            raise self.fail(f"subscript {_token(node)!r}: index out of range (size {base.numel()})")
        return base[idx.value]


def parse_expr(value, names: Mapping[str, ca.SX], path: str) -> ca.SX:
    """Translate a spec value (number or expression string) into a scalar CasADi SX."""
    if isinstance(value, bool):
        raise SpecError(path, f"expected a number or an expression, found boolean {value}")
    if isinstance(value, (int, float)):
        return _Translator(names, path).constant(ast.Constant(value))
    if not isinstance(value, str):
        raise SpecError(path, f"expected a number or an expression string, found {type(value).__name__}")
    if len(value) > MAX_LENGTH:
        raise SpecError(path, f"expression longer than {MAX_LENGTH} characters")
    if not value.strip():
        raise SpecError(path, "empty expression")
    try:
        tree = ast.parse(value.strip(), mode="eval")
    except SyntaxError as exc:
        raise SpecError(path, f"syntax error in expression {value[:200]!r}: {exc.msg}") from None
    except (RecursionError, MemoryError, ValueError):
        raise SpecError(path, "expression too deeply nested or too large") from None
    try:
        out = _Translator(names, path).visit(tree.body)
    except RecursionError:
        raise SpecError(path, "expression too deeply nested") from None
    return out      # every constant part was checked where it folded (_Translator.visit)

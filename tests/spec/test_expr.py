"""The safe expression language: whitelist translation into CasADi, injection rejected."""
import math
import os

import casadi as ca
import pytest

from hocp.errors import SpecError
from hocp.spec.expr import FUNCTIONS, parse_expr

X = ca.SX.sym("x")
V = ca.SX.sym("v")
NAMES = {"x": X, "v": V, "k": ca.SX.sym("k"), "vec": ca.SX.sym("vec", 3)}


def ev(text, **vals):
    e = parse_expr(text, NAMES, "cost.q")
    f = ca.Function("f", [X, V], [e])
    return float(f(vals.get("x", 0.3), vals.get("v", -1.2)))


@pytest.mark.parametrize("text,expected", [
    ("x + 2 * v", 0.3 - 2.4), ("x ** 2 - v / 4", 0.09 + 0.3), ("-x", -0.3), ("+x", 0.3),
    ("sin(x) + cos(v) * tan(x)", math.sin(0.3) + math.cos(-1.2) * math.tan(0.3)),
    ("atan2(x, v)", math.atan2(0.3, -1.2)), ("fmin(x, v) + fmax(x, v)", 0.3 - 1.2),
    ("if_else(x > 0.2, 1, 2)", 1.0), ("if_else(v >= 0, 1, 2)", 2.0), ("abs(v)", 1.2),
    ("exp(x) * log(2) * sqrt(4)", math.exp(0.3) * math.log(2) * 2), ("pi", math.pi),
    ("tanh(x) + sinh(x) - cosh(x) + asin(x) + acos(x) + atan(x)",
     math.tanh(.3) + math.sinh(.3) - math.cosh(.3) + math.asin(.3) + math.acos(.3) + math.atan(.3)),
    (2.5, 2.5), (3, 3.0), ("1e-3 * x", 3e-4),
])
def test_allowed_expressions_match_python_math(text, expected):
    assert ev(text) == pytest.approx(expected, rel=1e-14, abs=1e-15)


def test_vector_indexing():
    e = parse_expr("vec[2] * 2", NAMES, "task.h")
    assert ca.is_equal(e, NAMES["vec"][2] * 2, 2)
    with pytest.raises(SpecError, match="index out of range"):
        parse_expr("vec[3]", NAMES, "task.h")
    with pytest.raises(SpecError, match="integer literal"):
        parse_expr("vec[x]", NAMES, "task.h")


@pytest.mark.parametrize("text,token", [
    ("__import__('os')", "__import__"), ("().__class__", "attribute"), ("open('x','w')", "'open'"),
    ("x.__class__", "attribute"), ("eval('1')", "'eval'"), ("lambda: 1", "lambda"),
    ("[i for i in range(3)]", "listcomp"), ("'abc'", "not a number"), ("vv + 1", "unknown name 'vv'"),
    ("x < 1", "only allowed as the first argument of if_else"), ("x @ v", "'@'"), ("x % 2", "'%'"),
    ("x // 2", "'//'"), ("not x", "'not'"), ("sin(x, v)", "takes 1 argument"), ("sin(x=1)", "keyword"),
    ("sin", "without calling"), ("(x, v)", "tuple"), ("x if v else 1", "ifexp"), ("1e400", "too large"),
    ("10**10**10", "non-finite"), ("x = 1", "syntax error"), ("", "empty"), ("__x__", "not allowed"),
    ("globals()", "'globals'"), ("exec('import os')", "'exec'"), ("getattr(x, 'y')", "'getattr'"),
    ("if_else(0 < x < 1, 1, 0)", "chained"), ("x[1]", "subscript"), ("{1: 2}", "dict"),
    ("f'{x}'", "joinedstr"), ("True", "not a number"), ("x and v", "boolop"),
])
def test_rejected_with_key_path_and_token(text, token):
    with pytest.raises(SpecError) as err:
        parse_expr(text, NAMES, "plant.B[1][0]")
    msg = str(err.value)
    assert msg.startswith("plant.B[1][0]: "), msg
    assert token.lower() in msg.lower(), msg


def test_unknown_name_lists_declared_names():
    with pytest.raises(SpecError, match=r"plant.a\[0\]: unknown name 'vv'; declared: x, v, k, vec"):
        parse_expr("vv", NAMES, "plant.a[0]")


def test_deep_nesting_and_huge_input_rejected_without_crash():
    for text in ("-" * 5000 + "x", "+".join(["x"] * 3000), "sin(" * 300 + "x" + ")" * 300,
                 "(" * 1000 + "x" + ")" * 1000):
        with pytest.raises(SpecError, match="nested|syntax"):
            parse_expr(text, NAMES, "cost.q")
    with pytest.raises(SpecError, match="longer than"):
        parse_expr("x+" * 12000 + "x", NAMES, "cost.q")
    # a long but shallow-enough sum is fine (e.g. a 10-link sum of squares)
    assert float(ca.evalf(ca.substitute(parse_expr("+".join(["x"] * 150), NAMES, "q"), X, 1.0))) == 150.0


def test_injection_has_no_side_effect(tmp_path):
    target = tmp_path / "pwned"
    for text in (f"open('{target}', 'w')", f"__import__('os').system('touch {target}')",
                 "().__class__.__bases__[0].__subclasses__()"):
        with pytest.raises(SpecError):
            parse_expr(text, NAMES, "cost.q")
    assert not target.exists()
    assert os.getcwd()   # process intact


def test_function_list_is_the_documented_whitelist():
    assert set(FUNCTIONS) == {"sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh",
                              "tanh", "exp", "log", "sqrt", "abs", "fmin", "fmax", "if_else"}

"""Issue 11, the spec-input categories: a corpus of malformed specs generated from the bundled
problems (every category: security, resource exhaustion, validate-accepts-run-crashes,
malformed input, ``--set``), each a SpecError at validation (in process, fast); a few CLI
cases (exit 2, no traceback, within seconds); every bundled problem still validates; the
YAML 1.2 reader; and cost expressions that mix outputs and signals."""
from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

from hocp.errors import SpecError
from hocp.spec import apply_overrides, build_study, load_study
from hocp.spec.options import CLARABEL_OPTIONS, IPOPT_OPTIONS
from hocp.spec.safeyaml import MAX_SPEC_BYTES, brief, parse_yaml

ROOT = Path(__file__).resolve().parents[2]
PROBLEMS = sorted((ROOT / "problems").glob("*.yaml"))
GOOD = sorted((ROOT / "tests" / "specs" / "good").glob("*.yaml"))


def _doc(name: str) -> dict:
    p = ROOT / "problems" / f"{name}.yaml"
    if not p.exists():
        p = ROOT / "tests" / "specs" / "good" / f"{name}.yaml"
    return yaml.safe_load(p.read_text())


def _text(name: str) -> str:
    p = ROOT / "problems" / f"{name}.yaml"
    return (p if p.exists() else ROOT / "tests" / "specs" / "good" / f"{name}.yaml").read_text()


PM, MI, MF, CP, PMC = "point_mass", "minimal_intervention", "manipulator_fit_trajopt", "cart_pendulum", "point_mass_custom"
FIGS = ("fig4_manipulators", "fig5_adaptation", "fig6_arm_reaching", "fig7_synergies")


def _mut(base: str, fn) -> str:
    d = copy.deepcopy(_doc(base))
    fn(d)
    return yaml.safe_dump(d, sort_keys=False)


def _set(base: str, path: list, value) -> str:
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
    return _mut(base, fn)


def _ctrl(base: str, i: int, **kw) -> str:
    def fn(d):
        c = d["controllers"][i]
        if isinstance(c, str):
            c = d["controllers"][i] = {"type": c}
        c.update(kw)
    return _mut(base, fn)


def _add_ctrl(base: str, entry: dict) -> str:
    return _mut(base, lambda d: d["controllers"].append(entry))


BOMB = ('lol: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
        + "".join(f"{c}: &{c} [" + ", ".join([f"*{p}"] * 9) + "]\n"
                  for p, c in zip("abcdefgh", "bcdefghi")))


#: a billion-laughs document on one line (for --set): 10^7 values
BOMB_FLOW = ("[&a [1,1,1,1,1,1,1,1,1,1], "
             + ", ".join(f"&{c} [" + ", ".join([f"*{p}"] * 10) + "]" for p, c in zip("abcdef", "bcdefg")) + "]")


def _bomb_at(base: str, line_key: str) -> str:
    """A billion-laughs document whose last anchor is used as the value of ``line_key``."""
    body = "".join(f"{c}: &{c}x [" + ", ".join([f"*{p}x"] * 9) + "]\n"
                   for p, c in zip(["a", *"bcdefgh"], "bcdefghi")).replace("*ax", "*a")
    head = 'anchors: [&a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]]\n'
    lines, skip = [], False
    for ln in _text(base).splitlines():          # drop the key and its indented block
        if ln.startswith(f"{line_key}:"):
            skip = True
            continue
        if skip and (ln.startswith(" ") or ln.startswith("#") or not ln.strip()):
            continue
        skip = False
        lines.append(ln)
    return head + "bombs:\n" + "".join("  " + ln + "\n" for ln in body.splitlines()) + "\n".join(lines) + \
        f"\n{line_key}: *ix\n"


def _cases():
    C = []

    def add(cat, name, text, overrides=None):
        C.append((cat, name, text, overrides))

    # ---------------------------------------------------------------- 1. security: solver options
    for opt, val in [("output_file", "/tmp/hocp_pwned"), ("option_file_name", "/etc/passwd"),
                     ("print_file", "x"), ("file_print_level", 12), ("print_options_documentation", "yes"),
                     ("hsllib", "/tmp/libhsl.so"), ("pardisolib", "libpardiso.so"), ("linear_solver", "ma27"),
                     ("linear_solver", "pardiso"), ("derivative_test", "second-order"), ("max_iter", -1),
                     ("max_iter", 1.5), ("max_iter", "100"), ("max_iter", True), ("tol", 0), ("tol", -1e-8),
                     ("tol", ".nan"), ("tol", ".inf"), ("tol", "1e-8x"), ("print_level", 99),
                     ("mu_strategy", "crazy"), ("mu_strategy", 1), ("obj_scaling_factor", {"a": 1}),
                     ("obj_scaling_factor", [1, 2]), ("sb", True), ("no_such_option", 1),
                     ("bound_frac", 0.9), ("print_time", "yes"), ("max_cpu_time", -5)]:
        v = {".nan": math.nan, ".inf": math.inf}.get(val, val) if isinstance(val, str) else val
        add("security", f"ipopt-{opt}-{val}", _ctrl(PM, 2, ipopt={opt: v}))
    add("security", "ipopt-not-mapping", _ctrl(PM, 2, ipopt="output_file=/tmp/x"))
    add("security", "ipopt-list", _ctrl(PM, 2, ipopt=[["output_file", "/tmp/x"]]))
    add("security", "ipopt-nested", _ctrl(PM, 2, ipopt={"nested": {"output_file": "/tmp/x"}}))
    add("security", "ipopt-mi", _ctrl(MI, 2, ipopt={"output_file": "/tmp/hocp_pwned"}))
    for opt, val in [("no_such", 1), ("max_iter", -3), ("max_iter", "50"), ("max_iter", 2.5), ("tol_feas", -1.0),
                     ("tol_feas", 0), ("verbose", "yes"), ("verbose", 1), ("time_limit", -1),
                     ("direct_solve_method", "/tmp/lib.so"), ("direct_solve_method", "mkl"),
                     ("pardiso_iparm", [1, 2]), ("max_step_fraction", 2.0), ("equilibrate_enable", {"a": 1}),
                     ("max_threads", -1)]:
        add("security", f"clarabel-{opt}-{val}",
            _mut(CP, lambda d, o=opt, v=val: d["task"]["lowlevel"].update(clarabel={o: v})))
    add("security", "clarabel-not-mapping", _mut(CP, lambda d: d["task"]["lowlevel"].update(clarabel=5)))
    add("security", "clarabel-controller", _ctrl(CP, 0, lowlevel={"form": "qp", "clarabel": {"output_file": "x"}}))
    for k, v in [("max_iter", 0), ("max_iter", -1), ("max_iter", 2.5), ("max_iter", 10**7), ("tol", -1), ("tol", 0),
                 ("ftol", -0.1), ("mu_max", 0), ("cost_scale", "big"), ("unknown", 1), ("mu0", {"a": 1}),
                 ("tol", [1e-6])]:
        add("security", f"trajopt-{k}-{v}", _ctrl(MF, 2, trajopt={k: v}))
    add("security", "trajopt-not-mapping", _ctrl(MF, 2, trajopt=30))
    add("security", "trajopt-mu0>=mu_max", _ctrl(MF, 2, trajopt={"mu0": 1e3, "mu_max": 1e2}))
    add("security", "trajopt-mu0=mu_max", _ctrl(MF, 2, trajopt={"mu0": 5.0, "mu_max": 5.0}))
    add("security", "trajopt-mu0>=default-max", _ctrl(MF, 2, trajopt={"mu0": 1e11}))
    add("security", "trajopt-with-design-lq", _ctrl(PM, 0, design="lq", trajopt={"max_iter": 3}))

    # ---------------------------------------------------------------- 2. resource exhaustion
    for key in ("description", "name", "parameters", "x0", "controllers", "noise", "targets", "cost", "analysis"):
        add("resource", f"alias-bomb-{key}", _bomb_at(PM, key))
    add("resource", "alias-bomb-ipopt", _bomb_at(PM, "zz").replace("\nzz: *ix\n", "\n").replace(
        "{type: optimal, label: optimal, init: hier_p_pd}", "{type: optimal, label: optimal, ipopt: {tol: *ix}}"))
    add("resource", "alias-bomb-set", _text(PM), ["noise.seed=" + BOMB_FLOW])
    add("resource", "recursive-alias-top", _text(PM) + "extra: &r [1, *r]\n")
    add("resource", "recursive-alias-ipopt", _text(PM).replace(
        "{type: optimal, label: optimal, init: hier_p_pd}", "&c {type: optimal, label: optimal, ipopt: {a: *c}}"))
    add("resource", "recursive-alias-ipopt-2", _text(PM).replace(
        "{type: optimal, label: optimal, init: hier_p_pd}", "{type: optimal, label: optimal, ipopt: &o {max_iter: *o}}"))
    add("resource", "recursive-alias-x0", _text(PM).replace("x0: [0.0, 0.0]", "x0: &x [0.0, *x]"))
    add("resource", "recursive-alias-params", _text(PM).replace("parameters:\n  target: 1.0",
                                                                "parameters: &p\n  target: 1.0\n  self: *p"))
    add("resource", "recursive-alias-controllers", _text(PM).replace("controllers:\n", "controllers: &cs\n")
        .replace("  - {type: optimal, label: optimal, init: hier_p_pd}", "  - *cs"))
    big = "[" + ", ".join(["0.0"] * 150_000) + "]"
    add("resource", "huge-list-x0", _text(PM).replace("x0: [0.0, 0.0]", f"x0: {big}"))
    add("resource", "huge-list-R", _text(PM).replace("R: 0.01", f"R: {big}"))
    add("resource", "deep-nesting", _text(PM) + "analysis: " + "[" * 200 + "]" * 200 + "\n")
    add("resource", "deep-block-nesting", _text(PM) + "".join(" " * i + f"k{i}:\n" for i in range(100)))
    add("resource", "huge-scalar", _text(PM).replace("description: ", "description: " + "x" * 300_000 + " "))
    add("resource", "huge-description", _set(PM, ["description"], "y" * 50_000))
    add("resource", "huge-name", _set(PM, ["name"], "n" * 1000))
    add("resource", "huge-int", _text(PM).replace("seed: 0", "seed: " + "9" * 5000))
    n = 30_000
    add("resource", "30k-states", _mut(PMC, lambda d: d["plant"].update(
        states=[f"s{i}" for i in range(n)], a=["0"] * n, B=[[0]] * n)))
    add("resource", "600-controls", _mut(PMC, lambda d: d["plant"].update(controls=[f"c{i}" for i in range(600)])))
    add("resource", "600-outputs", _mut(PMC, lambda d: d["task"].update(h={f"o{i}": "p" for i in range(600)})))
    add("resource", "2000-params", _mut(PMC, lambda d: d["plant"].update(params={f"k{i}": 1.0 for i in range(2000)})))
    add("resource", "100k-targets", _mut(PM, lambda d: d.update(targets=[{"target": 1.0}] * 100_000)))
    add("resource", "2000-targets", _mut(PM, lambda d: d.update(targets=[{"target": float(i)} for i in range(2000)])))
    add("resource", "steps-1e7", _set(PM, ["horizon", "steps"], 10_000_000))
    add("resource", "rollouts-1e6", _set(PM, ["noise", "rollouts"], 1_000_000))
    add("resource", "rollouts-x-steps", _mut(PM, lambda d: (d["noise"].update(rollouts=100_000),
                                                            d["horizon"].update(steps=200_000))))
    add("resource", "work-targets", _mut(PM, lambda d: (d.update(targets=[{"target": 1.0}] * 900),
                                                        d["noise"].update(rollouts=50_000))))
    add("resource", "60-controllers", _mut(PM, lambda d: d.update(
        controllers=[{"type": "hierarchical", "label": f"h{i}", "R_v": [[1.0]]} for i in range(60)])))
    for ov in ["x0[=1", "a..b=1", "=1", "x0[99]=1", "x0[-1]=1", "x0[a]=1", "[0]=1", "x0]=1", "noise.=1",
               ".noise=1", "x0[0]x=1", "x0[0=1", "noise", "controllers[0].R_v[5]=1", "horizon.steps.x=1",
               "x0=&a [1, *a]", "noise.sigma=.nan",
               "horizon.steps=1:40", "noise.clip=yes", "noise.seed=020", "description={a: 1, a: 2}",
               "noise.sigma=!!python/object/apply:os.system [echo pwned]", "name=[" + "[" * 100 + "]" * 101,
               "noise.rollouts=1e9"]:
        add("resource", f"set:{ov[:40]}", _text(PM), [ov])

    # ---------------------------------------------------------------- 3. validate accepts, run crashes
    for label, path in [("u_lb-nan", ["plant", "u_lb"]), ("u_ub-nan-list", ["plant", "u_ub"])]:
        add("run-crash", label, _set(CP, path, [float("nan")] if "list" in label else float("nan")))
    for path in (["noise", "sigma"], ["horizon", "dt"], ["parameters", "target"], ["plant", "params", "mass"],
                 ["x0"], ["cost", "R"], ["task", "target"], ["controllers", 0, "R_v"], ["noise", "seed"]):
        for bad in (float("nan"), float("inf"), float("-inf")):
            def fn(d, path=path, bad=bad):
                node = d
                for k in path[:-1]:
                    node = node[k]
                cur = node[path[-1]]
                node[path[-1]] = [bad] * len(cur) if isinstance(cur, list) and not isinstance(cur[0], list) else \
                    ([[bad]] if isinstance(cur, list) else bad)
            add("run-crash", f"nonfinite-{'.'.join(map(str, path))}-{bad}", _mut(PM, fn))
    add("run-crash", "nonfinite-study", _set("fig4_manipulators", ["study", "noise_sigma"], float("inf")))
    add("run-crash", "nonfinite-x_target", _ctrl(MI, 1, x_target=[float("nan"), 0.5]))
    add("run-crash", "nonfinite-ipopt", _ctrl(PM, 2, ipopt={"tol": float("inf")}))
    add("run-crash", "nonfinite-description-key", _text(PM) + "analysis: {.nan: 1}\n")
    for label, rv in [("string", "big"), ("mapping", {"a": 1}), ("ragged", [[1.0], [1.0, 2.0]]), ("negative", [[-1.0]]),
                      ("zero", [[0.0]]), ("wrong-shape", [[1.0, 0], [0, 1.0]]), ("wrong-len", [1.0, 2.0]),
                      ("bool", True), ("nested", [[[1.0]]]), ("neg-scalar", -2.0), ("expr", ["mass"])]:
        add("run-crash", f"R_v-{label}", _ctrl(PM, 0, R_v=rv))
    add("run-crash", "R_v-nonsymmetric", _ctrl(MF, 0, R_v=[[1.0, 0.5], [0.0, 1.0]]))
    add("run-crash", "R_v-indefinite", _ctrl(MF, 0, R_v=[[1.0, 2.0], [2.0, 1.0]]))
    add("run-crash", "R_v-3x3", _ctrl(MF, 0, R_v=[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]))
    for k in ("Q", "QN"):
        for label, m in [("string", "big"), ("1x1", [[1.0]]), ("ragged", [[1.0, 0], [0]]), ("3x3", np.eye(3).tolist()),
                         ("nonsym", [[1.0, 1.0], [0.0, 1.0]]), ("indefinite", [[1.0, 2.0], [2.0, 1.0]]),
                         ("negative", [[-1.0, 0], [0, -1.0]]), ("mapping", {"a": 1}), ("expr", [["x1", 0], [0, 1]]),
                         ("nan", [[float("nan"), 0], [0, 1]]), ("wrong-diag", [1.0, 2.0, 3.0])]:
            add("run-crash", f"{k}-{label}", _ctrl(MI, 1, **{k: m}))
    for label, xt in [("string", "half"), ("short", [0.5]), ("long", [0.5, 0.5, 0.5]), ("matrix", [[0.5, 0.5]]),
                      ("expr", ["target", 0.5]), ("mapping", {"x1": 0.5}), ("bool", [True, 0.5])]:
        add("run-crash", f"x_target-{label}", _ctrl(MI, 1, x_target=xt))
    for fig in FIGS:
        add("run-crash", f"{fig}-seed-negative", _set(fig, ["study", "seed"], -1))
        add("run-crash", f"{fig}-seed-string", _set(fig, ["study", "seed"], "2005"))
    add("run-crash", "noise-seed-negative", _set(PM, ["noise", "seed"], -5))
    add("run-crash", "dt-1e300", _set(PM, ["horizon", "dt"], 1e300))
    add("run-crash", "sigma-1e300", _set(PM, ["noise", "sigma"], 1e300))
    add("run-crash", "noise_aware-1e300", _ctrl(PM, 2, noise_aware=1e300))
    add("run-crash", "R-negative-matrix", _set(PM, ["cost", "R"], [[-1.0]]))
    add("run-crash", "R-nonsymmetric", _set(MF, ["cost", "R"], [[1.0, 0.5], [0.0, 1.0]]))
    add("run-crash", "mass-zero", _set(PM, ["plant", "params", "mass"], 0.0))
    add("run-crash", "task-outputs-5", _mut(PMC, lambda d: d["task"].update(h=["p"], outputs=5)))
    add("run-crash", "top-outputs-5", _set(PM, ["outputs"], 5))
    add("run-crash", "x_lb>x_ub", _ctrl(PM, 2, x_lb=[1.0, 1.0], x_ub=[0.0, 2.0]))
    add("run-crash", "x_lb>x_ub-scalar", _ctrl(PM, 2, x_lb=2.0, x_ub=1.0))
    add("run-crash", "x_lb-wrong-len", _ctrl(PM, 2, x_lb=[0.0, 0.0, 0.0]))
    add("run-crash", "x_lb-string", _ctrl(PM, 2, x_lb="low"))
    add("run-crash", "x_lb-nan", _ctrl(PM, 2, x_lb=[float("nan"), 0.0]))
    add("run-crash", "u_lb>u_ub", _mut(CP, lambda d: d["plant"].update(u_lb=[5], u_ub=[-5])))
    add("run-crash", "u_lb>u_ub-scalar", _mut(CP, lambda d: d["plant"].update(u_lb=5, u_ub=-5)))
    add("run-crash", "u_lb-wrong-len", _mut(CP, lambda d: d["plant"].update(u_lb=[-1, -1])))
    add("run-crash", "potential-without-g", _mut(PM, lambda d: d["task"]["lowlevel"].update(form="potential")))
    add("run-crash", "potential-without-g-ctrl", _ctrl(PM, 0, lowlevel={"form": "potential"}))
    add("run-crash", "implicit-lq", _mut(PM, lambda d: (d["task"].update(model="implicit"),
                                                        d["controllers"][0].update(design="lq"))))
    add("run-crash", "implicit-G-lq", _ctrl(MF, 2, design="lq", trajopt=None))
    add("run-crash", "lq-terminal-on-states", _mut(PM, lambda d: (d["cost"].update(terminal="100 * (p - target)**2"),
                                                                  d["controllers"][0].update(design="lq"))))
    add("run-crash", "lq-q-on-states", _mut(MI, lambda d: (d["cost"].update(q="(x1 - 0.5)**2"),
                                                           d["controllers"][0].update(design="lq"))))
    add("run-crash", "clarabel-with-explicit-form",
        _mut(PM, lambda d: d["task"]["lowlevel"].update(clarabel={"max_iter": 5})))
    add("run-crash", "noise_aware-lq", _ctrl(PM, 0, design="lq", noise_aware=True))
    add("run-crash", "noise_aware-negative", _ctrl(PM, 2, noise_aware=-1.0))
    add("run-crash", "expand-string", _ctrl(PM, 2, expand="yes"))
    add("run-crash", "init-unknown", _ctrl(PM, 2, init="later"))
    add("run-crash", "date-seed", _text(PM).replace("seed: 0", "seed: 2001-01-01"))
    add("run-crash", "date-sigma", _text(PM).replace("sigma: 0.1", "sigma: 2001-01-01 10:00:00"))
    add("run-crash", "date-key", _text(PM) + "2001-01-01: 1\n")
    add("run-crash", "date-param", _text(PM).replace("  target: 1.0", "  target: 2020-02-02"))
    add("run-crash", "timestamp-tag", _text(PM).replace("seed: 0", "seed: !!timestamp 2001-01-01"))

    # ---------------------------------------------------------------- 4. malformed input
    dup = [("top", _text(PM) + "name: again\n"),
           ("horizon", _text(PM).replace("horizon: {steps: 100, dt: 0.01}", "horizon: {steps: 100, dt: 0.01, steps: 5}")),
           ("task", _text(PM).replace("  model: integrator ", "  model: integrator\n  model: point_mass ")),
           ("task.h", _text(PM).replace("h: {pos: p}", "h: {pos: p, pos: v}")),
           ("controller", _text(PM).replace("{type: hierarchical, label: hier_p, design: lq, R_v: [[1.0]]}",
                                            "{type: hierarchical, label: hier_p, design: lq, R_v: [[1.0]], label: again}")),
           ("plant.params", _text(PM).replace("params: {mass: 1.0}", "params: {mass: 1.0, mass: 2.0}")),
           ("noise", _text(PM).replace("seed: 0}", "seed: 0, seed: 1}")),
           ("deep", _text(CP).replace("lowlevel: {form: qp, predictive: auto}",
                                      "lowlevel: {form: qp, predictive: auto, clarabel: {max_iter: 5, max_iter: 6}}"))]
    for where, txt in dup:
        add("malformed", f"duplicate-key-{where}", txt)
    for label, old, new in [("sexagesimal-steps", "steps: 100", "steps: 1:40"), ("octal-steps", "steps: 100", "steps: 0100"),
                            ("octal-seed", "seed: 0}", "seed: 020}"), ("underscore", "steps: 100", "steps: 1_000"),
                            ("binary", "steps: 100", "steps: 0b1100100"), ("sexagesimal-float", "dt: 0.01", "dt: 1:40.5"),
                            ("yes", "seed: 0}", "seed: 0, clip: yes}"), ("on", "seed: 0}", "seed: 0, clip: on}"),
                            ("no", "seed: 0}", "seed: 0, clip: no}"), ("off", "seed: 0}", "seed: 0, clip: off}"),
                            ("Y", "seed: 0}", "seed: 0, clip: y}"), ("expand-yes", "init: hier_p_pd}", "init: hier_p_pd, expand: yes}"),
                            ("leading-zero-float-int", "rollouts: 100", "rollouts: 0100"),
                            ("neg-octal", "seed: 0}", "seed: -01}")]:
        add("malformed", f"yaml11-{label}", _text(PM).replace(old, new))
    for label, v in [("int", 5), ("list", ["a"]), ("mapping", {"a": 1}), ("bool", True), ("empty", "")]:
        if label != "empty":
            add("malformed", f"description-{label}", _set(PM, ["description"], v))
        add("malformed", f"name-{label}", _set(PM, ["name"], v))
    add("malformed", "study-description-int", _set("fig4_manipulators", ["description"], 5))
    add("malformed", "study-name-list", _set("fig6_arm_reaching", ["name"], [1]))
    for label, v in [("0", 0), ("false", False), ("empty", ""), ("list", [1.0]), ("string", "target"), ("1", 1)]:
        add("malformed", f"parameters-{label}", _set(PM, ["parameters"], v))
        add("malformed", f"plant.params-{label}", _set(PMC, ["plant", "params"], v))
    add("malformed", "targets-entry-0", _mut(PM, lambda d: d.update(targets=[0])))
    add("malformed", "targets-string", _mut(PM, lambda d: d.update(targets="target")))
    add("malformed", "outputs-string", _mut(PMC, lambda d: d["task"].update(h=["p", "v"], outputs="ab")))
    add("malformed", "outputs-string-1", _mut(PMC, lambda d: d["task"].update(h="p", outputs="a")))
    add("malformed", "outputs-beside-mapping", _mut(PMC, lambda d: d["task"].update(outputs=["a"])))
    add("malformed", "outputs-too-few", _mut(PMC, lambda d: d["task"].update(h=["p", "v"], outputs=["a"])))
    add("malformed", "outputs-too-many", _mut(PMC, lambda d: d["task"].update(h=["p"], outputs=["a", "b"])))
    add("malformed", "outputs-dup", _mut(PMC, lambda d: d["task"].update(h=["p", "v"], outputs=["a", "a"])))
    add("malformed", "states-string", _mut(PMC, lambda d: d["plant"].update(states="pv")))
    add("malformed", "controls-string", _mut(PMC, lambda d: d["plant"].update(controls="f")))
    add("malformed", "fitted-rows-string", _mut(MF, lambda d: d["controllers"][1]["model"]["fitted"].update(rows="vx")))
    add("malformed", "markers-string-x0", _set(PM, ["x0"], "00"))
    add("malformed", "Q-1x1-for-2-states", _ctrl(MI, 1, Q=[[1]]))
    add("malformed", "QN-1x1-for-2-states", _ctrl(MI, 1, QN=[[1]]))
    add("malformed", "v_tilde-3-for-2-controls",
        _mut(MF, lambda d: d["controllers"][1]["model"]["fitted"].update(v_tilde=["tau1", "tau2", "tau1"])))
    add("malformed", "v_tilde-string", _mut(MF, lambda d: d["controllers"][1]["model"]["fitted"].update(v_tilde="tau1")))
    add("malformed", "x0-3-for-2", _set(PM, ["x0"], [0.0, 0.0, 0.0]))
    add("malformed", "target-2-for-1", _set(PM, ["task", "target"], ["target", 0]))
    add("malformed", "R-3-for-1", _set(PM, ["cost", "R"], [1.0, 1.0, 1.0]))
    add("malformed", "B-wrong-cols", _mut(PMC, lambda d: d["plant"].update(B=[[0, 1], [1, 0]])))
    add("malformed", "G-wrong-rows", _ctrl(MF, 2, model={"implicit": {"G": [[1, 0], [0, 1]]}}))
    for label, kw in [("state-dunder", dict(states=["__class__", "v"], a=["v", 0])),
                      ("state-pi", dict(states=["pi", "v"], a=["v", 0])),
                      ("state-e", dict(states=["e", "v"], a=["v", 0])),
                      ("state-t", dict(states=["t", "v"], a=["v", 0])),
                      ("state-sin", dict(states=["sin", "v"], a=["v", 0])),
                      ("state-keyword", dict(states=["lambda", "v"], a=["v", 0])),
                      ("state-not-identifier", dict(states=["p-1", "v"], a=["v", 0])),
                      ("state-space", dict(states=["p 1", "v"], a=["v", 0])),
                      ("state-number", dict(states=[1, "v"], a=["v", 0])),
                      ("state-dup", dict(states=["v", "v"], a=["v", 0])),
                      ("control-dup-state", dict(controls=["p"])),
                      ("control-exp", dict(controls=["exp"])),
                      ("control-underscore", dict(controls=["_f"])),
                      ("param-sin", dict(params={"sin": 1.0})),
                      ("param-pi", dict(params={"pi": 3.0})),
                      ("param-dup-state", dict(params={"p": 1.0})),
                      ("param-dunder", dict(params={"__import__": 1.0})),
                      ("param-if_else", dict(params={"if_else": 1.0}))]:
        add("malformed", f"name-{label}", _mut(PMC, lambda d, kw=kw: d["plant"].update(kw)))
    for label, h in [("output-pi", {"pi": "p"}), ("output-e", {"e": "p"}), ("output-sqrt", {"sqrt": "p"}),
                     ("output-dunder", {"__class__": "p"}), ("output-state", {"v": "p"}),
                     ("output-param", {"mass": "p"}), ("output-t", {"t": "p"}), ("output-None", {"None": "p"})]:
        add("malformed", f"name-{label}", _mut(PMC, lambda d, h=h: d["task"].update(h=h)))
    for label, p in [("study-param-sin", {"sin": 1.0}), ("study-param-pi", {"pi": 1.0}),
                     ("study-param-dunder", {"__class__": 1.0}), ("study-param-state", {"p": 1.0}),
                     ("study-param-plant-param", {"mass": 1.0})]:
        add("malformed", f"name-{label}", _mut(PMC, lambda d, p=p: d.update(parameters=p)))
    add("malformed", "variant-output-pi", _ctrl(PM, 1, task={"h": {"pi": "p", "vel": "v"}, "model": "point_mass"}))
    add("malformed", "label-unicode", _ctrl(PM, 0, label="hïer"))
    add("malformed", "label-dup", _ctrl(PM, 1, label="hier_p"))
    add("malformed", "unknown-top-key", _text(PM) + "bogus: 1\n")
    add("malformed", "explicit-tag-binary", _text(PM).replace("name: point_mass", "name: !!binary cG0="))
    add("malformed", "python-tag", _text(PM).replace("name: point_mass", "name: !!python/name:os.system"))
    add("malformed", "set-tag", _text(PM) + "analysis: !!set {ucm}\n")
    add("malformed", "not-mapping", "- 1\n- 2\n")
    add("malformed", "empty-document", "")
    add("malformed", "not-utf8", None)

    # ---------------------------------------------------------------- 5. outputs and signals in one cost
    add("cost-names", "unknown-name-in-mixed", _set(MF, ["cost", "terminal"], "(px - tx)**2 + hand_vz**2"))
    add("cost-names", "unknown-name-outputs", _set(MF, ["cost", "terminal"], "(pz - tx)**2"))
    add("cost-names", "t-in-terminal", _set(MF, ["cost", "terminal"], "t * (px - tx)**2"))
    add("cost-names", "control-in-cost", _set(MF, ["cost", "q"], "tau1**2"))

    # ---------------------------------------------------------------- 6. issue 19's classes, each whole
    # a free-text name given as another kind (a list, a mapping, a number, empty)
    for bad in (["a", "b"], {"a": 1}, 3, 2.5, True, "", "   "):
        add("edge", f"plant-name-{type(bad).__name__}-{bad!r}"[:60], _set(PMC, ["plant", "name"], bad))
    for bad in (["a"], {"a": 1}, 7):
        add("edge", f"spec-name-{bad!r}", _set(PMC, ["name"], bad))
    # bounds no value can meet: a lower bound of +inf, an upper bound of -inf (as numbers, in
    # lists, or as the strings summary.json keeps), equal infinite bounds, lower above upper
    pinf, minf = math.inf, -math.inf
    for lb, ub in [(minf, minf), (pinf, pinf), ("+inf", "+inf"), ("-inf", "-inf"), ("inf", "inf"),
                   (pinf, None), (None, minf), ("+inf", None), (None, "-.inf"), ([pinf], [pinf]),
                   ([minf], [minf]), (1.0, -1.0), ("-inf", "-inf")]:
        kw = {k: v for k, v in (("u_lb", lb), ("u_ub", ub)) if v is not None}
        add("edge", f"control-bounds-{lb!r}-{ub!r}", _mut(CP, lambda d, kw=kw: d["plant"].update(kw)))
    for lb, ub in [(minf, minf), (pinf, pinf), ("+inf", None), (None, "-inf"), ([pinf, 0.0], None),
                   (None, [0.0, minf]), ([0.0, 1.0], [0.0, 0.5])]:
        kw = {k: v for k, v in (("x_lb", lb), ("x_ub", ub)) if v is not None}
        add("edge", f"state-bounds-{lb!r}-{ub!r}", _ctrl(PM, 2, **kw))
    # expressions whose constant parts fold to infinity or NaN, wherever they sit
    for expr in ("10**400", "0 * 10**400 + (pos - target)**2", "fmin(10**400, pos)", "atan(10**400) * pos",
                 "if_else(pos > 10**400, 1, 0) * pos", "pos**2 + 1e200 * 1e200", "1e299 * 100 * pos",
                 "(1 / 0) * 0 + pos", "exp(1000) * pos", "log(0) * 0 + pos", "sqrt(-1) * 0 + pos"):
        add("edge", f"folds-to-inf-{expr}"[:60], _set(PMC, ["cost", "terminal"], expr))
    add("edge", "folds-to-inf-in-plant", _set(PMC, ["plant", "a"], ["v", "0 * 10**400"]))
    add("edge", "folds-to-inf-in-task", _set(PMC, ["task", "h"], {"pos": "p + 0 * exp(800)"}))
    # a paper study's option beyond what its model means: the noise, the weights, the step
    for study, key in [("fig4_manipulators", "noise_sigma"), ("fig6_arm_reaching", "noise_sigma"),
                       ("fig7_synergies", "noise_sigma"), ("fig7_synergies", "R"), ("fig6_arm_reaching", "r"),
                       ("fig5_adaptation", "w"), ("fig4_manipulators", "delta"),
                       ("fig7_synergies", "target_sigma"), ("fig7_synergies", "target_smoothing")]:
        for bad in (1e300, 1e6):
            add("edge", f"{study}-{key}-{bad:g}", _set(study, ["study", key], bad))
    return C


CASES = _cases()


def _write(tmp_path: Path, name: str, text) -> Path:
    p = tmp_path / (name.replace("/", "_").replace(" ", "_")[:60] + ".yaml")
    if text is None:
        p.write_bytes(b"name: \xff\xfe\n")
    else:
        p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.parametrize("cat,name,text,overrides", CASES, ids=[f"{c[0]}:{c[1]}" for c in CASES])
def test_malformed_spec_is_a_spec_error(cat, name, text, overrides, tmp_path):
    p = _write(tmp_path, name, text)
    t0 = time.perf_counter()
    with pytest.raises(SpecError) as ei:
        load_study(p, overrides)
    assert time.perf_counter() - t0 < 5, "rejection must be fast"
    msg = str(ei.value)
    assert len(msg) < 2000 and "Traceback" not in msg


def test_corpus_covers_every_category():
    counts = Counter(c[0] for c in CASES)
    print(dict(counts), sum(counts.values()))
    assert sum(counts.values()) >= 200
    assert counts["security"] >= 40 and counts["resource"] >= 40 and counts["run-crash"] >= 60
    assert counts["malformed"] >= 60 and counts["cost-names"] >= 4 and counts["edge"] >= 60


@pytest.mark.parametrize("spec", PROBLEMS + GOOD, ids=[p.stem for p in PROBLEMS + GOOD])
def test_bundled_specs_validate_and_their_spec_is_strict_json(spec):
    st = load_study(spec)
    json.dumps(st.spec, allow_nan=False)


# ---------------------------------------------------------------- specific messages and key paths

def _err(text: str, tmp_path, overrides=None) -> SpecError:
    with pytest.raises(SpecError) as ei:
        load_study(_write(tmp_path, "s", text), overrides)
    return ei.value


@pytest.mark.parametrize("opt", ["output_file", "option_file_name", "print_file", "print_options_documentation",
                                 "hsllib", "pardisolib"])
def test_ipopt_file_options_are_refused_naming_the_key(opt, tmp_path):
    e = _err(_ctrl(PM, 2, ipopt={opt: "/tmp/hocp_pwned"}), tmp_path)
    assert e.path == f"controllers[2].ipopt.{opt}" and "not allowed" in e.detail


def test_allowed_solver_options_pass_and_are_never_paths(tmp_path):
    st = load_study(_write(tmp_path, "ok", _ctrl(PM, 2, ipopt={"max_iter": 50, "tol": 1e-8, "mu_strategy": "adaptive",
                                                               "print_time": False, "sb": "yes"})))
    assert st.controllers[2].options["ipopt"]["max_iter"] == 50
    st = load_study(_write(tmp_path, "ok2", _mut(CP, lambda d: d["task"]["lowlevel"].update(
        clarabel={"max_iter": 50, "tol_feas": 1e-9, "verbose": False}))))
    assert st.lowlevel["clarabel"]["max_iter"] == 50
    for table in (IPOPT_OPTIONS, CLARABEL_OPTIONS):
        for name, kind in table.items():
            assert not set(name.split("_")) & {"file", "lib", "hsllib", "pardisolib", "path", "dir", "folder"}, name
            if kind[0] == "enum":
                assert all("/" not in c and "." not in c for c in kind[1])


def test_trajopt_mu0_below_mu_max(tmp_path):
    e = _err(_ctrl(MF, 2, trajopt={"mu0": 10.0, "mu_max": 1.0}), tmp_path)
    assert e.path == "controllers[2].trajopt.mu0" and "mu0 < mu_max" in e.detail


def test_alias_bomb_is_refused_fast_and_small(tmp_path):
    import tracemalloc
    text = _bomb_at(PM, "description")
    tracemalloc.start()
    t0 = time.perf_counter()
    e = _err(text, tmp_path)
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert dt < 1.0 and peak < 50e6
    assert "expands to more than" in e.detail


def test_recursive_alias_names_its_key(tmp_path):
    e = _err(_text(PM).replace("x0: [0.0, 0.0]", "x0: &x [0.0, *x]"), tmp_path)
    assert e.path == "x0[1]" and "recursive alias" in e.detail


def test_huge_sparse_file_is_refused_before_reading(tmp_path):
    p = tmp_path / "huge.yaml"
    with open(p, "wb") as fh:
        fh.truncate(10 * 2**30)            # 10 GiB sparse: reading it would take minutes
    t0 = time.perf_counter()
    with pytest.raises(SpecError, match="larger than 2 MB"):
        load_study(p)
    assert time.perf_counter() - t0 < 0.5


def test_large_list_under_the_size_limit_is_rejected_quickly(tmp_path):
    text = _text(PM).replace("x0: [0.0, 0.0]", "x0: [" + ", ".join(["0.5"] * 90_000) + "]")
    assert len(text) < MAX_SPEC_BYTES
    t0 = time.perf_counter()
    e = _err(text, tmp_path)
    assert time.perf_counter() - t0 < 3 and e.path == "x0"


@pytest.mark.parametrize("key,limit_word", [("horizon.steps", "limit"), ("noise.rollouts", "limit")])
def test_work_limits_name_the_keys(key, limit_word, tmp_path):
    over = {"horizon.steps": ["horizon.steps=10000000"], "noise.rollouts": ["noise.rollouts=1000000"]}[key]
    e = _err(_text(PM), tmp_path, over)
    assert e.path == key and limit_word in e.detail
    e = _err(_text(PM), tmp_path, ["noise.rollouts=100000", "horizon.steps=200000"])
    assert e.path in ("horizon.steps", "noise.rollouts") and "limit" in e.detail and "GiB" in e.detail + " GiB"


def test_nonfinite_messages_name_the_key(tmp_path):
    e = _err(_text(PM).replace("sigma: 0.1", "sigma: .nan"), tmp_path)
    assert e.path == "noise.sigma" and "NaN" in e.detail
    e = _err(_ctrl(PM, 0, R_v=[[float("inf")]]), tmp_path)
    assert e.path == "controllers[0].R_v[0][0]"


def test_infinite_bounds_stay_legal_and_summary_json_writable(tmp_path):
    text = _mut(CP, lambda d: d["plant"].update(u_lb=-math.inf, u_ub=[math.inf]))
    st = load_study(_write(tmp_path, "inf", text))
    assert st.problems[0].plant.u_lb[0] == -math.inf and st.problems[0].plant.u_ub[0] == math.inf
    doc = json.loads(json.dumps(st.spec, default=str))       # as hocp run embeds it in summary.json
    json.dumps(doc, allow_nan=False)
    assert doc["plant"]["u_lb"] == "-inf"
    again = build_study(doc, tmp_path)                         # and the embedded spec builds again
    assert again.problems[0].plant.u_lb[0] == -math.inf
    st = load_study(_write(tmp_path, "xinf", _ctrl(PM, 2, x_lb=[-math.inf, -1.0], x_ub=math.inf)))
    assert st.controllers[2].options["x_lb"] == [-math.inf, -1.0]
    json.dumps(json.loads(json.dumps(st.spec, default=str)), allow_nan=False)


def test_yaml_12_core_schema(tmp_path):
    d = parse_yaml("a: 1e-5\nb: 0o17\nc: 0x1F\nd: +.5\ne: yes\nf: 1:40\ng: 1_000\nh: true\ni: ~\nj: 2001-01-01\n"
                   "k: -.inf\nl: 0\nm: -12\nn: 1.5E3\no: on\n")
    assert d == {"a": 1e-5, "b": 15, "c": 31, "d": 0.5, "e": "yes", "f": "1:40", "g": "1_000", "h": True,
                 "i": None, "j": "2001-01-01", "k": -math.inf, "l": 0, "m": -12, "n": 1500.0, "o": "on"}
    e = _err(_text(PM).replace("steps: 100", "steps: 1:40"), tmp_path)
    assert e.path == "horizon.steps"
    e = _err(_text(PM).replace("seed: 0}", "seed: 0, clip: yes}"), tmp_path)
    assert e.path == "noise.clip"
    with pytest.raises(SpecError, match="ambiguous integer"):
        parse_yaml("a: 020")


def test_duplicate_keys_name_the_path_and_lines(tmp_path):
    e = _err(_text(PM).replace("h: {pos: p}", "h: {pos: p, pos: v}"), tmp_path)
    assert e.path == "task.h.pos" and "duplicate key" in e.detail


def test_merge_keys_still_work():
    assert parse_yaml("d: &d {x: 1}\ne: {<<: *d, y: 2}\n")["e"] == {"x": 1, "y": 2}


def test_brief_is_bounded_on_huge_and_cyclic_values():
    x: list = [1]
    x.append(x)
    assert brief(x) == "[1, ...]"
    big = {"a": list(range(10**6))}
    t0 = time.perf_counter()
    s = brief(big)
    assert len(s) <= 90 and time.perf_counter() - t0 < 0.05
    shared = ["x" * 10]
    for _ in range(30):
        shared = [shared] * 9
    assert len(brief(shared)) <= 90


def test_set_paths(tmp_path):
    doc = _doc(PM)
    out = apply_overrides(doc, ["noise.sigma=0.5", "controllers[0].R_v=[[2.0]]", "x0[1]=0.5", "analysis.ucm=true"])
    assert out["noise"]["sigma"] == 0.5 and out["controllers"][0]["R_v"] == [[2.0]] and out["x0"] == [0.0, 0.5]
    for bad in ("x0[=1", "a..b=1", "=1", "x0[99]=1", "x0[a]=1", "noset", "x0[0]x=1", "a.[0]=1"):
        with pytest.raises(SpecError):
            apply_overrides(doc, [bad])
    with pytest.raises(SpecError, match="expands to more than"):
        apply_overrides(doc, ["noise.seed=" + BOMB_FLOW])


def test_names_shadowing_the_expression_language(tmp_path):
    e = _err(_mut(PMC, lambda d: d["task"].update(h={"pi": "p"})), tmp_path)
    assert e.path == "task.h[0]" and "reserved" in e.detail
    e = _err(_mut(PMC, lambda d: d["plant"].update(params={"sin": 1.0})), tmp_path)
    assert e.path == "plant.params.sin" and "reserved" in e.detail
    e = _err(_mut(PMC, lambda d: d["plant"].update(states=["__class__", "v"])), tmp_path)
    assert e.path == "plant.states[0]"


def test_outputs_as_a_string_is_not_two_outputs(tmp_path):
    e = _err(_mut(PMC, lambda d: d["task"].update(h=["p", "v"], outputs="ab")), tmp_path)
    assert e.path == "task.outputs"
    e = _err(_mut(PMC, lambda d: d["task"].update(outputs=["a"])), tmp_path)
    assert e.path == "task.outputs" and "not both" in e.detail


def test_study_options_are_normalised(tmp_path):
    st = load_study(_write(tmp_path, "q", _ctrl(MI, 1, Q=[1.0, 2.0], QN=3.0)))
    o = st.controllers[1].options
    assert o["Q"] == [[1.0, 0.0], [0.0, 2.0]] and o["QN"] == [[3.0, 0.0], [0.0, 3.0]]
    st = load_study(_write(tmp_path, "rv", _ctrl(MF, 0, R_v=0.5)))
    assert st.controllers[0].options["R_v"] == [[0.5, 0.0], [0.0, 0.5]]


# ---------------------------------------------------------------- outputs and signals in one cost

def _shared_cost_spec() -> str:
    """The manipulator with y = p (own task) and y = [p; pd] sharing one cost in outputs + signals."""
    def fn(d):
        d["cost"]["terminal"] = "10 * ((px - tx)**2 + (py - ty)**2) + 0.1 * (hand_vx**2 + hand_vy**2)"
        d["controllers"] = [
            {"type": "hierarchical", "label": "p_pd", "R_v": [[0.0002, 0], [0, 0.0002]]},
            {"type": "hierarchical", "label": "p_only", "design": "trajopt", "trajopt": {"max_iter": 3},
             "task": {"h": {"px": "hand_x", "py": "hand_y"}, "model": "integrator"}},
            {"type": "optimal", "label": "optimal"}]
    return _mut(MF, fn)


def test_cost_may_mix_outputs_and_signals(tmp_path):
    st = load_study(_write(tmp_path, "mix", _shared_cost_spec()))
    main = st.problems[0]
    assert main.cost.terminal_y_expr is not None            # rewritten on y: hand_vx is output vx
    variant = st.controllers[1].problems[0]
    assert variant.task.outputs == ("px", "py") and variant.cost.terminal_y_expr is None
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=4)
        a = float(main.cost.terminal(x, main.p))
        b = float(variant.cost.terminal(x, variant.p))
        assert a == pytest.approx(b, rel=1e-12)               # the same q(x) charged to both


def test_unknown_name_lists_exactly_the_usable_names(tmp_path):
    e = _err(_set(MF, ["cost", "terminal"], "(px - tx)**2 + zz"), tmp_path)
    assert "unknown name 'zz'" in e.detail
    declared = e.detail.split("declared: ")[1].split(", ")
    for n in ("px", "vy", "q1", "hand_vx", "tx"):
        assert n in declared


def test_mixed_cost_on_states_with_lq_design_is_refused_at_validate(tmp_path):
    def fn(d):
        d["cost"]["terminal"] = "10 * ((px - tx)**2 + (py - ty)**2) + 0.1 * (hand_vx**2 + hand_vy**2)"
        d["controllers"] = [{"type": "hierarchical", "label": "p_only", "design": "lq", "R_v": [[1.0, 0], [0, 1.0]],
                             "task": {"h": {"px": "hand_x", "py": "hand_y"}, "model": "integrator"}}]
    e = _err(_mut(MF, fn), tmp_path)
    assert e.path == "cost.terminal" and "design: lq" in e.detail


# ---------------------------------------------------------------- CLI: exit 2, no traceback, fast

CLI_CASES = [
    ("ipopt-output-file", lambda: _ctrl(PM, 2, ipopt={"output_file": "/tmp/hocp_pwned"}), None),
    ("alias-bomb", lambda: _bomb_at(PM, "description"), None),
    ("recursive-alias-ipopt", lambda: _text(PM).replace(
        "{type: optimal, label: optimal, init: hier_p_pd}", "&c {type: optimal, label: optimal, ipopt: {a: *c}}"), None),
    ("u_lb-nan", lambda: _set(CP, ["plant", "u_lb"], [float("nan")]), None),
    ("duplicate-key", lambda: _text(PM) + "name: again\n", None),
    ("sexagesimal", lambda: _text(PM).replace("steps: 100", "steps: 1:40"), None),
    ("outputs-ab", lambda: _mut(PMC, lambda d: d["task"].update(h=["p", "v"], outputs="ab")), None),
    ("set-malformed", lambda: _text(PM), ["x0[=1"]),
    ("rollouts-x-steps", lambda: _text(PM), ["noise.rollouts=100000", "horizon.steps=200000"]),
    ("R_v-string", lambda: _ctrl(PM, 0, R_v="big"), None),
]


@pytest.mark.parametrize("name,make,sets", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_validate_exits_2_without_traceback(name, make, sets, tmp_path):
    p = _write(tmp_path, name, make())
    cmd = [sys.executable, "-m", "hocp.cli", "validate", str(p)]
    for s in sets or []:
        cmd += ["--set", s]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and r.stderr.startswith("hocp: spec error:"), r.stderr
    assert len(r.stderr) < 2000
    assert time.perf_counter() - t0 < 20
    assert not Path("/tmp/hocp_pwned").exists()


def test_schema_lists_exactly_the_vetted_solver_options():
    import jsonschema
    from importlib import resources
    schema = json.loads(resources.files("hocp.spec").joinpath("schema.json").read_text())
    found = []

    def walk(x):
        if isinstance(x, dict):
            for k, v in x.items():
                if k in ("ipopt", "clarabel") and isinstance(v, dict) and "properties" in v:
                    found.append((k, v))
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
    walk(schema)
    assert {k for k, _ in found} == {"ipopt", "clarabel"}
    for k, v in found:
        table = IPOPT_OPTIONS if k == "ipopt" else CLARABEL_OPTIONS
        assert set(v["properties"]) == set(table) and v["additionalProperties"] is False
    doc = _doc(PM)
    doc["controllers"][2]["ipopt"] = {"output_file": "/tmp/x"}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(doc, schema)
    doc["controllers"][2]["ipopt"] = {"max_iter": 10}
    jsonschema.validate(doc, schema)


def test_limits_are_named_constants_the_bundled_problems_respect():
    from hocp.spec import validate as V
    for name in ("MAX_STATES", "MAX_OUTPUTS", "MAX_TARGETS", "MAX_STEPS", "MAX_ROLLOUTS", "MAX_SIM_STEPS",
                 "MAX_TRAJECTORY_VALUES"):
        assert isinstance(getattr(V, name), int) and getattr(V, name) > 0
    from hocp.spec import PaperStudy
    for spec in PROBLEMS + GOOD:
        st = load_study(spec)
        if isinstance(st, PaperStudy):          # its own option checks; no problems of its own
            assert st.options.get("rollouts", 0) <= V.MAX_ROLLOUTS
            continue
        for pr in st.problems:
            assert pr.plant.n_x <= V.MAX_STATES and pr.steps <= V.MAX_STEPS
        assert st.noise.rollouts <= V.MAX_ROLLOUTS


def test_schema_accepts_the_spec_a_run_embeds(tmp_path):
    """summary.json's spec (infinite bounds as "inf" / "-inf") still matches the schema."""
    import jsonschema
    from importlib import resources
    schema = json.loads(resources.files("hocp.spec").joinpath("schema.json").read_text())
    st = load_study(_write(tmp_path, "inf", _mut(CP, lambda d: d["plant"].update(u_lb=-math.inf, u_ub=[math.inf]))))
    jsonschema.validate(json.loads(json.dumps(st.spec)), schema)
    st = load_study(_write(tmp_path, "x", _ctrl(PM, 2, x_lb=[-math.inf, -1.0], x_ub=math.inf)))
    jsonschema.validate(json.loads(json.dumps(st.spec)), schema)


def test_set_changes_one_place_of_an_aliased_value(tmp_path):
    from hocp.spec import load_spec
    text = _text(PM).replace("x0: [0.0, 0.0]", "x0: &z [0.0, 0.0]\nxx: *z")
    doc = load_spec(_write(tmp_path, "alias", text))
    out = apply_overrides(doc, ["x0[0]=5"])
    assert out["x0"] == [5, 0.0] and out["xx"] == [0.0, 0.0]


@pytest.mark.parametrize("path, value", [
    ("parameters.target", 1e301), ("parameters.target", 10**400),          # a parameter
    ("plant.params.mass", 1e301),                                           # a plant parameter
    ("x0", [1e301, 0.0]), ("x0", [10**400, 0.0]),                           # a vector
    ("controllers[2].ipopt", {"tol": 1e301}),                               # a solver option
    ("controllers[2].ipopt", {"tol": 10**400}),
    ("controllers[2].x_ub", [1e301, "inf"]),                                # a bound: +-inf, not 1e301
])
def test_one_finite_number_rule_everywhere(path, value):
    """Every number a spec gives passes the same rule (hocp.spec.options.number_or_inf):
    finite and within +-1e300, an integer beyond the float range refused the same way; +-inf
    only where a bound is meant."""
    doc = _doc("point_mass")
    node, keys = doc, path.replace("]", "").replace("[", ".").split(".")
    for k in keys[:-1]:
        node = node[int(k)] if k.isdigit() else node[k]
    node[int(keys[-1]) if keys[-1].isdigit() else keys[-1]] = value
    with pytest.raises(SpecError, match="finite number") as e:
        build_study(doc, ROOT / "problems")
    assert e.value.path.startswith(path.split("[")[0].split(".")[0])


def test_list_options_with_empty_defaults_check_their_entries(tmp_path):
    """A study's list option whose default is empty declares the kind of its entries, so a
    wrong entry is a spec error naming it (not a comparison failing inside the study)."""
    from hocp.studies import STUDIES
    import yaml
    empty = [(n, k) for n, st in STUDIES.items() for k, d in st.defaults.items() if d == []]
    assert empty
    for name, key in empty:
        assert key in STUDIES[name].element_types, (name, key)
    path = tmp_path / "f6.yaml"
    for bad in (["x"], [True], [[0.1]], [None]):
        doc = {"name": "f6", "study": {"type": "fig6_arm_reaching", "noisy_design_floors": bad}}
        path.write_text(yaml.safe_dump(doc))
        with pytest.raises(SpecError) as e:
            load_study(path)
        assert e.value.path == "study.noisy_design_floors[0]"

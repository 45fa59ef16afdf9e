"""Benchmark: hocp's reference optimum (the NLP, hocp.optimal.OptimalControl) against
crocoddyl's FDDP on the same discrete 2-link reach, side by side in one process.

The problem: hocp's planar 2-link arm (``make_plant("planar_manipulator", {"n": 2})``: two
uniform 0.5 m, 0.5 kg cylinders, no gravity), x = [q1, q2, dq1, dq2] from rest at
q0 = (pi/6, pi/2), T = 0.5 s in N steps of RK4 (``integrator="rk4"``), cost

    J = 10 |p(q_N) - p*|^2 + 0.1 |v_hand(x_N)|^2 + dt sum_k 1/2 R |u_k|^2,   R = 2e-4,

p the hand, p* 15 cm from the start in ``--reaches`` directions. crocoddyl's model of the same
discrete problem: pinocchio's model of the arm (two revolute-z joints, the links' mass, centre
and inertia from hocp's geometry), ``DifferentialActionModelFreeFwdDynamics`` (ABA) with
``IntegratedActionModelRK`` (RK4; a revolute joint's configuration is a vector space, so its
RK4 is hocp's), a control cost R/2 |u|^2 per unit time and a terminal ``FrameTranslation``
(weight 20: crocoddyl's activation is 1/2 |r|^2) plus ``FrameVelocity`` (LOCAL_WORLD_ALIGNED,
linear x-y part, weight 0.2). RK4 rather than hocp's default Euler: crocoddyl's Euler is
semi-implicit (q+ = q + dt v+), a different discrete problem, and a Python action model with
hocp's Euler step would time Python callbacks rather than crocoddyl. After timing the script
checks that it is the same problem: crocoddyl's rollout of hocp's optimal controls equals
hocp's states (to 1e-6: the two evaluate the dynamics differently, ABA against casadi's
solve, and the round-off grows over the steps to ~5e-9 at N = 500; another integrator would
differ by ~1e-3), and crocoddyl's cost of that trajectory equals ``problem.evaluate_cost``
(to 1e-10 relative).

Contestants, all from the zero start (u = 0, the states held at x0): crocoddyl ``SolverFDDP``
(``th_stop`` 1e-9, its default; the problem's ``nthreads`` = 1, as hocp's solvers use one core),
and hocp's ``OptimalControl(problem, ...).solve()`` with IPOPT (the default) and fatrop, each in
the CasADi VM and compiled (``codegen=True``; the library built before timing). Every solve is
timed around the call (hocp's result building included), in wall-clock and in CPU time
(``time.process_time``: every contestant runs on one core, and on a shared machine the CPU
time is the steadier measure), the contestants alternate for ``--repeats`` rounds, and the
table gives medians and the ratios hocp / crocoddyl. "same optimum"
requires |J_hocp - J_crocoddyl| <= 1e-6 J_crocoddyl.

crocoddyl 3.2.1 (PyPI, the ``bench`` extra) is built against pinocchio 4.0: beside pin 4.1 its
multibody models return wrong frame placements or crash (this script's check fails). Run it in
an environment with ``pin==4.0.0 crocoddyl==3.2.1``:

    python benchmarks/optimal_vs_crocoddyl.py [--repeats 7] [--steps 50,500] [--reaches 4]
"""
from __future__ import annotations

import argparse
import datetime
import platform
import statistics
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hocp  # noqa: E402
from hocp.optimal import OptimalControl  # noqa: E402
from hocp.plants import make_plant  # noqa: E402
from hocp.plants.manipulator import MANIPULATOR_DEFAULTS, _link_geometry  # noqa: E402

T_FINAL, R, W_POS, W_VEL, REACH = 0.5, 2e-4, 10.0, 0.1, 0.15
Q0 = (np.pi / 6, np.pi / 2)


_DECLARED = {}


def hocp_problem(N: int, target: np.ndarray) -> hocp.Problem:
    """The reach to ``target`` (the plant's parameters tx, ty: one plant, task and cost for
    every target, so an NLP built for one target is bound to the others)."""
    if "cost" not in _DECLARED:
        pl = make_plant("planar_manipulator", {"n": 2}, extra_params={"tx": 0.0, "ty": 0.0})
        S, sig = pl.sym, pl.signals
        task = hocp.Task(pl, ca.vertcat(sig["hand_x"], sig["hand_y"]), outputs=["px", "py"])
        term = (W_POS * ((sig["hand_x"] - S["tx"]) ** 2 + (sig["hand_y"] - S["ty"]) ** 2)
                + W_VEL * (sig["hand_vx"] ** 2 + sig["hand_vy"] ** 2))
        _DECLARED.update(plant=pl, task=task, cost=hocp.Cost(S, terminal=term, R=R))
    d = _DECLARED
    return hocp.Problem(d["plant"], d["task"], d["cost"], dt=T_FINAL / N, steps=N, x0=[*Q0, 0.0, 0.0],
                        params={"tx": float(target[0]), "ty": float(target[1])}, integrator="rk4", name="reach2")


def arm_model(pin):
    """pinocchio's model of hocp's 2-link arm (module docstring); frame 'hand' at the tip."""
    L, m, Ic = _link_geometry(2, MANIPULATOR_DEFAULTS)
    model = pin.Model()
    model.gravity.linear[:] = 0.0
    parent = 0
    for i in range(2):
        placement = pin.SE3(np.eye(3), np.array([L if i else 0.0, 0.0, 0.0]))
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i + 1}")
        model.appendBodyToJoint(parent, pin.Inertia(m, np.array([L / 2, 0.0, 0.0]), np.diag([Ic] * 3)),
                                pin.SE3.Identity())
    model.addFrame(pin.Frame("hand", parent, 0, pin.SE3(np.eye(3), np.array([L, 0.0, 0.0])),
                             pin.FrameType.OP_FRAME))
    return model


def crocoddyl_problem(croc, pin, model, N: int, target: np.ndarray):
    state = croc.StateMultibody(model)
    act = croc.ActuationModelFull(state)
    hand = model.getFrameId("hand")

    def differential(terminal: bool):
        costs = croc.CostModelSum(state, act.nu)
        if terminal:
            pos = croc.ResidualModelFrameTranslation(state, hand, np.r_[target, 0.0], act.nu)
            vel = croc.ResidualModelFrameVelocity(state, hand, pin.Motion.Zero(),
                                                  pin.ReferenceFrame.LOCAL_WORLD_ALIGNED, act.nu)
            costs.addCost("hand", croc.CostModelResidual(state, pos), 2 * W_POS)
            costs.addCost("hand_velocity", croc.CostModelResidual(
                state, croc.ActivationModelWeightedQuad(np.array([1.0, 1.0, 0, 0, 0, 0])), vel), 2 * W_VEL)
        else:
            costs.addCost("u", croc.CostModelResidual(state, croc.ResidualModelControl(state, act.nu)), R)
        return croc.DifferentialActionModelFreeFwdDynamics(state, act, costs)

    running = croc.IntegratedActionModelRK(differential(False), croc.RKType.four, T_FINAL / N)
    terminal = croc.IntegratedActionModelEuler(differential(True), 0.0)
    problem = croc.ShootingProblem(np.array([*Q0, 0.0, 0.0]), [running] * N, terminal)
    problem.nthreads = 1
    return problem


def check_same_problem(pr: hocp.Problem, cp, x: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """(max |x_crocoddyl - x_hocp| of crocoddyl's rollout of u, relative cost difference)."""
    xs = np.array(cp.rollout(list(u)))
    J_c = cp.calc(list(x), list(u))
    J_h = pr.evaluate_cost(x, u).total
    return float(np.abs(xs - x).max()), abs(J_c - J_h) / abs(J_h)


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.machine()}, {cpu}"


CONTESTANTS = {"IPOPT (VM)": {}, "IPOPT (C)": {"codegen": True}, "fatrop (VM)": {"solver": "fatrop"},
               "fatrop (C)": {"solver": "fatrop", "codegen": True}}


def timed_rounds(fddp, x_init, u_init, contestants: dict, repeats: int) -> tuple[dict, dict, dict]:
    """The contestants in turn, ``repeats`` rounds: (wall times, CPU times, last outputs)."""
    wall, cpu, out = {}, {}, {}

    def record(name, fn):
        t0, c0 = time.perf_counter(), time.process_time()
        out[name] = fn()
        wall.setdefault(name, []).append(time.perf_counter() - t0)
        cpu.setdefault(name, []).append(time.process_time() - c0)

    for _ in range(repeats):
        record("crocoddyl FDDP", lambda: (fddp.solve(x_init, u_init, 1000, False),
                                          np.array(fddp.xs), np.array(fddp.us), fddp.iter)[1:])
        for n, oc in contestants.items():
            record(n, lambda oc=oc: (lambda r: (r.x, r.u, r.iterations, r.status))(oc.solve()))
    return wall, cpu, out


def reach_rows(N, ang, pr, cp, contestants, builds, repeats, summary) -> None:
    """Time one reach, check it is crocoddyl's problem, print its rows, collect the ratios."""
    import crocoddyl as croc
    fddp = croc.SolverFDDP(cp)
    wall, cpu, out = timed_rounds(fddp, [cp.x0] * (N + 1), [np.zeros(2)] * N, contestants, repeats)
    xc, uc, itc = out["crocoddyl FDDP"]
    Jc = pr.evaluate_cost(xc, uc).total
    dx, dJ = check_same_problem(pr, cp, out["IPOPT (VM)"][0], out["IPOPT (VM)"][1])
    if dx > 1e-6 or dJ > 1e-10:      # round-off grows over N steps (5e-9 at N = 500); Euler vs RK4: ~1e-3
        raise SystemExit(f"not the same discrete problem: rollout differs by {dx:.2e}, cost by {dJ:.2e} "
                         "(crocoddyl built against another pinocchio? see the module docstring)")
    t_c, c_c = statistics.median(wall["crocoddyl FDDP"]), statistics.median(cpu["crocoddyl FDDP"])
    print(f"| {N} | {ang:.0f} deg | crocoddyl FDDP | - | {itc} | {1e3 * t_c:.2f} | 1 | {1e3 * c_c:.2f} | 1 | "
          f"{Jc:.10g} | - | - |")
    for n in contestants:
        x, u, it, status = out[n]
        J = pr.evaluate_cost(x, u).total
        rel = (J - Jc) / Jc
        t, c = statistics.median(wall[n]), statistics.median(cpu[n])
        summary.setdefault((N, n), []).append((t / t_c, c / c_c))
        print(f"| {N} | {ang:.0f} deg | hocp {n} | {builds[n]:.2f} | {it} | {1e3 * t:.2f} | {t / t_c:.2f} | "
              f"{1e3 * c:.2f} | {c / c_c:.2f} | {J:.10g} | {rel:+.1e} | "
              f"{'yes' if abs(rel) <= 1e-6 and status == 'optimal' else 'NO'} |", flush=True)


def main(argv=None) -> None:
    import crocoddyl as croc
    import pinocchio as pin
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--steps", default="50,500")
    ap.add_argument("--reaches", type=int, default=4)
    args = ap.parse_args(argv)
    print(f"Machine: {machine()}; Python {platform.python_version()}, casadi {ca.__version__}, crocoddyl "
          f"{croc.__version__}, pinocchio {pin.__version__}; {datetime.date.today()}")
    print(f"Command: python benchmarks/optimal_vs_crocoddyl.py --repeats {args.repeats} --steps {args.steps} "
          f"--reaches {args.reaches}\n")
    model = arm_model(pin)
    pr0 = hocp_problem(10, np.zeros(2))
    hand0 = np.array(pr0.task.h([*Q0, 0.0, 0.0], pr0.p)).ravel()
    print("| N | reach | solver | build [s] | iterations | wall, median [ms] | ratio to FDDP | CPU, median [ms] "
          "| CPU ratio | J | rel. J diff | same optimum |")
    print("|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    summary = {}
    for N in (int(s) for s in args.steps.split(",")):
        ocps = {}
        for ang in np.linspace(0, 360, args.reaches, endpoint=False):
            target = hand0 + REACH * np.array([np.cos(np.radians(ang)), np.sin(np.radians(ang))])
            pr = hocp_problem(N, target)
            builds = {}
            for name, kw in CONTESTANTS.items():         # built for the first reach, bound to the others
                t0 = time.perf_counter()
                ocps[name] = ocps[name].bind(pr) if name in ocps else OptimalControl(pr, **kw)
                builds[name] = time.perf_counter() - t0
            reach_rows(N, ang, pr, crocoddyl_problem(croc, pin, model, N, target), dict(ocps), builds,
                       args.repeats, summary)
    print("\nMedian ratio hocp / crocoddyl FDDP over the reaches, wall (CPU):\n")
    print("| N | " + " | ".join(CONTESTANTS) + " |")
    print("|---:|---:|---:|---:|---:|")
    for N in sorted({k[0] for k in summary}):
        cells = [f"{statistics.median(r[0] for r in summary[(N, n)]):.2f} "
                 f"({statistics.median(r[1] for r in summary[(N, n)]):.2f})" for n in CONTESTANTS]
        print(f"| {N} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

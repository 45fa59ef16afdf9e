"""The default hierarchy against the optimum on the arms of example-robot-data beyond the two
bundled specs (problems/ur5_reach.yaml, panda_reach.yaml): one spec per arm, written as a user
would write it, run by ``hocp run``.

Per arm: the joints listed (every other joint held at 0), the hand frame, gravity, armature
0.1 kg m^2 per joint, the URDF's effort limits as torque bounds and its joint ranges and
velocity limits as the optimum's state bounds (and the hierarchy's low-level rows); the start
pose q0 at rest (a bent pose away from the joint limits, the UR arms' usual one; the middle of
each joint's range where none is given), a reach of ``--distance`` m along +y (and the other directions of
``--directions``) in 0.5 s, y = hand position and velocity (the velocities without a target, as in
problems/arm7_reach.yaml), the cost of problems/ur5_reach.yaml.
Reports per arm and reach: both statuses, the deterministic gap of the hierarchy to the optimum,
the design that won, every limit or target warning, and the run's time.

    python benchmarks/robot_arms.py --out /tmp/arms [--arms ur3,ur10] [--directions y,z] [--noise 20]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import yaml

UR = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
UR_Q0 = [0, -1.57, 1.57, -1.57, -1.57, 0]
#: name -> (file below robots/, joints, frame, q0 or None for the middle of the ranges)
ARMS = {
    "ur3": ("ur_description/urdf/ur3_robot.urdf", UR, "tool0", UR_Q0),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", UR, "tool0", UR_Q0),
    "xarm7": ("xarm_description/urdf/xarm7.urdf", [f"joint{i}" for i in range(1, 8)], "link_eef",
              [0, -0.3, 0, 0.8, 0, 1.1, 0]),
    "z1": ("z1_description/urdf/z1.urdf", [f"joint{i}" for i in range(1, 7)], "gripperMover",
           [0, 1.0, -1.2, 0.2, 0, 0]),
    "kinova": ("kinova_description/robots/kinova.urdf", [f"j2s6s200_joint_{i}" for i in range(1, 7)],
               "j2s6s200_end_effector", [0, 2.9, 1.3, -2.07, 1.4, 0]),
    "tiago": ("tiago_description/robots/tiago_no_hand.urdf", [f"arm_{i}_joint" for i in range(1, 8)],
              "arm_tool_link", [0.2, -0.3, -0.2, 1.5, -1.5, 0.5, 0]),
    "talos_left_arm": ("talos_data/robots/talos_left_arm.urdf", [f"arm_left_{i}_joint" for i in range(2, 8)],
                       "gripper_left_fingertip_1_link", [0.3, 0.0, -1.2, 0.0, 0.0, 0.0]),
}
DIRECTIONS = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1), "-x": (-1, 0, 0), "-y": (0, -1, 0), "-z": (0, 0, -1)}


def _urdf(rel: str) -> Path:
    """The installed file robots/REL of example-robot-data (hocp's own package lookup)."""
    from hocp.spec.modelpaths import package_model_path
    return package_model_path({"package": "example-robot-data", "file": "robots/" + rel}, "plant.urdf")


def spec_for(name: str, distance: float, directions: list[str], noise: int) -> dict:
    """The spec document of one arm (module docstring)."""
    from hocp.plants import from_urdf
    rel, joints, frame, q0 = ARMS[name]
    plant = from_urdf(_urdf(rel), joints, frame, gravity=[0, 0, -9.81], armature=0.1)
    n = len(joints)
    lo, hi = plant.x_lb[:n], plant.x_ub[:n]
    if q0 is None:
        q0 = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
    x0 = np.concatenate([np.asarray(q0, float), np.zeros(n)])
    sig = {s: plant.signals[f"{frame}_{s}"] for s in ("x", "y", "z")}
    import casadi as ca
    p0 = np.array(ca.Function("p", [plant.sym.x], [ca.vertcat(*sig.values())])(x0), float).ravel()
    targets = [dict(zip(("tx", "ty", "tz"), (p0 + distance * np.array(DIRECTIONS[d])).round(4).tolist()))
               for d in directions]
    js = [j.replace(".", "_") for j in joints]
    doc = {
        "name": f"{name}_reach",
        "description": f"{name} (example-robot-data) reaching {distance} m in 0.5 s: the default hierarchy vs the optimum",
        "plant": {"urdf": {"package": "example-robot-data", "file": "robots/" + rel}, "joints": joints,
                  "frame": frame, "gravity": [0, 0, -9.81], "armature": 0.1},
        "parameters": targets[0], "targets": targets,
        "task": {"h": {"px": f"{frame}_x", "py": f"{frame}_y", "pz": f"{frame}_z",
                       "vx": f"{frame}_vx", "vy": f"{frame}_vy", "vz": f"{frame}_vz"},
                 "target": ["tx", "ty", "tz", None, None, None], "g": "1.0e-4 * kinetic_energy"},
        "cost": {"q": "if_else(t > 0.4, 1000, 0) * ((px - tx)**2 + (py - ty)**2 + (pz - tz)**2)",
                 "terminal": "0.01 * (" + " + ".join(f"dq_{j}**2" for j in js) + ")", "R": 1.0e-5},
        "horizon": {"steps": 50, "dt": 0.01},
        "x0": x0.round(6).tolist(),
        "controllers": [{"type": "hierarchical", "label": "hierarchical"}, {"type": "optimal", "label": "optimal"}],
    }
    if noise:
        doc["noise"] = {"sigma": 0.2, "rollouts": noise, "seed": 13}
    return doc


def run_arm(name: str, out: Path, distance: float, directions: list[str], noise: int) -> dict:
    from hocp.cli import main
    doc = spec_for(name, distance, directions, noise)
    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    spec = d / f"{name}_reach.yaml"
    spec.write_text(yaml.safe_dump(doc, sort_keys=False))
    t0 = time.perf_counter()
    code = main(["run", str(spec), "--out", str(d / "run"), "--force", "--quiet"])
    wall = time.perf_counter() - t0
    (d / "run_info.json").write_text(json.dumps({"exit": code, "wall_s": wall}))
    return {"rows": rows_of(name, d, directions), "spec": doc}


def rows_of(name: str, d: Path, directions: list[str]) -> list[dict]:
    """The table rows of one arm's run directory ``d`` (written by :func:`run_arm`)."""
    info = json.loads((d / "run_info.json").read_text()) if (d / "run_info.json").exists() else {}
    code, wall = info.get("exit"), info.get("wall_s")
    s = json.loads((d / "run" / "summary.json").read_text()) if (d / "run" / "summary.json").exists() else {}
    rows = []
    for i, t in enumerate(s.get("targets", [{"controllers": s.get("controllers", {})}])):
        c = t["controllers"]
        h, o = c.get("hierarchical", {}), c.get("optimal", {})
        warn = [w for e in (h, o) for w in e.get("warnings", [])
                if any(k in w for k in ("limit", "unreached", "below the optimum", "below the reference", "infeasible"))]
        rows.append({"arm": name, "reach": directions[i] if i < len(directions) else str(i), "exit": code,
                     "hierarchy": h.get("status"), "optimum": o.get("status"), "gap": h.get("gap"),
                     "gap_noisy": h.get("gap_noisy"), "design": (h.get("design") or {}).get("design"),
                     "optimum_start": (o.get("optimum") or {}).get("start"),
                     "qp_infeasible_steps": (h.get("lowlevel") or {}).get("qp_infeasible_steps"),
                     "warnings": warn, "wall_s": wall})
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--directions", default="y")
    ap.add_argument("--distance", type=float, default=0.1)
    ap.add_argument("--noise", type=int, default=0, help="noisy rollouts at 20%% noise (0: none)")
    ap.add_argument("--report", action="store_true", help="only tabulate the run directories already in --out")
    args = ap.parse_args(argv)
    out = Path(args.out)
    dirs = args.directions.split(",")
    rows = []
    for name in args.arms.split(","):
        try:
            rows += (rows_of(name, out / name, dirs) if args.report else
                     run_arm(name, out, args.distance, dirs, args.noise)["rows"])
        except Exception as exc:  # noqa: BLE001 - a study that cannot be built is a row too
            rows.append({"arm": name, "reach": "-", "exit": "error", "hierarchy": None, "optimum": None,
                         "gap": None, "gap_noisy": None, "design": None, "optimum_start": None, "qp_infeasible_steps": None,
                         "warnings": [f"{type(exc).__name__}: {exc}"], "wall_s": None})
        (out / "rows.json").write_text(json.dumps(rows, indent=1))
    fmt = lambda g: "-" if g is None else f"{100 * g:+.1f}%"  # noqa: E731
    print("| arm | reach | exit | hierarchy | optimum | gap | gap under noise | design | optimum's start | "
          "low-level QP infeasible (steps) | run [s] | warnings |")
    print("|---|---|---|---|---|---:|---:|---|---|---:|---:|---|")
    for r in rows:
        print(f"| {r['arm']} | {r['reach']} | {r['exit']} | {r['hierarchy']} | {r['optimum']} | {fmt(r['gap'])} | "
              f"{fmt(r['gap_noisy'])} | {r['design']} | {r['optimum_start']} | {r.get('qp_infeasible_steps')} | "
              f"{'-' if r['wall_s'] is None else round(r['wall_s'])} | {'; '.join(r['warnings'])[:300]} |")


if __name__ == "__main__":
    main()

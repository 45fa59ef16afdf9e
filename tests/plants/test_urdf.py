"""Plants from URDF (hocp.plants.from_urdf, adam-robotics) against pinocchio, an independent
implementation of the same rigid-body algorithms: M, bias forces, forward kinematics,
frame Jacobian, Jdot qd and the resulting qdd, to 1e-9 on random states."""
import os
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from hocp.plants import MissingDependencyError, ModelFileError, ModelPlant, from_urdf, urdf_functions
from hocp.plants import modelfile

ROOT = Path(__file__).resolve().parents[2]
ARM7 = ROOT / "problems" / "models" / "arm7.urdf"
JOINTS = [f"j{i}" for i in range(1, 8)]
TOL = 1e-9

# revolute joints with rotated origins and an oblique axis, a continuous joint, an unlisted
# joint held at 0, a branch and a fixed frame with an offset: more than the serial arm has
SMALL = """<?xml version="1.0"?>
<robot name="small">
  <link name="base"/>
  <joint name="a" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0.1 0 0.2" rpy="0.3 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1.5" effort="30" velocity="2"/><dynamics damping="0.2"/></joint>
  <link name="l1"><inertial><origin xyz="0 0.05 0.1" rpy="0.1 0.2 0"/><mass value="2"/>
    <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.03" iyz="0.002" izz="0.01"/></inertial></link>
  <joint name="b" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.3" rpy="0 0.4 0"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-0.2" upper="0.3" effort="100" velocity="1"/></joint>
  <link name="l2"><inertial><origin xyz="0.1 0 0" rpy="0 0 0"/><mass value="1.5"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
  <joint name="c" type="continuous"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.2 0 0" rpy="0 0 0.5"/><axis xyz="0 0 1"/></joint>
  <link name="l3"><inertial><origin xyz="0.1 0.02 0" rpy="0 0 0"/><mass value="0.8"/>
    <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.006"/></inertial></link>
  <joint name="d" type="revolute"><parent link="l3"/><child link="l4"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="5" velocity="3"/></joint>
  <link name="l4"><inertial><origin xyz="0.05 0 0" rpy="0 0 0"/><mass value="0.3"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <joint name="tool_fixed" type="fixed"><parent link="l3"/><child link="tool"/>
    <origin xyz="0.15 0.05 -0.02" rpy="0.2 0.1 0.3"/></joint>
  <link name="tool"/>
</robot>
"""


def _pin_model(text: str, joints: list[str]):
    """pinocchio's model with every joint not in ``joints`` locked at 0."""
    full = pin.buildModelFromXML(text)
    lock = [full.getJointId(n) for n in full.names[1:] if n not in joints]
    model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
    assert [model.names[i] for i in range(1, model.njoints)] == joints
    return model, model.createData()


def _pin_quantities(model, data, frame: str, q, qd, gravity):
    model.gravity.linear = np.asarray(gravity, float)
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    bias = pin.rnea(model, data, q, qd, np.zeros(model.nv))
    fid = model.getFrameId(frame)
    pin.forwardKinematics(model, data, q, qd, np.zeros(model.nv))
    pin.updateFramePlacements(model, data)
    p = data.oMf[fid].translation.copy()
    J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
    pin.forwardKinematics(model, data, q, qd, np.zeros(model.nv))
    jdot = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear.copy()
    return M, bias, p, J, jdot


def _pin_q(model, q):
    """pinocchio's configuration of joint angles q (a continuous joint is (cos, sin))."""
    out = []
    for j in range(1, model.njoints):
        qj = q[model.joints[j].idx_v]
        out += [np.cos(qj), np.sin(qj)] if model.joints[j].nq == 2 else [qj]
    return np.array(out)


def _random_states(rng, lo, hi, n, count=20):
    lo = np.where(np.isfinite(lo), lo, -np.pi)
    hi = np.where(np.isfinite(hi), hi, np.pi)
    return [(rng.uniform(lo, hi), rng.uniform(-2, 2, n)) for _ in range(count)]


@pytest.mark.parametrize("case", ["arm7", "small"])
def test_dynamics_and_kinematics_match_pinocchio(case, tmp_path):
    if case == "arm7":
        path, joints, frame, gravity = ARM7, JOINTS, "ee", (0.0, 0.0, -9.81)
    else:
        path = tmp_path / "small.urdf"
        path.write_text(SMALL)
        joints, frame, gravity = ["a", "b", "c"], "tool", (1.0, -2.0, -9.0)
    text = Path(path).read_text()
    F = urdf_functions(path, joints, frame, gravity=gravity, damping=0.0)
    model, data = _pin_model(text, joints)
    rng = np.random.default_rng(13)
    plant = from_urdf(path, joints, frame, gravity=gravity, damping=0.0)
    worst = dict.fromkeys(["M", "bias", "p", "J", "Jdot_qd"], 0.0)
    for q, qd in _random_states(rng, plant.x_lb[:len(joints)], plant.x_ub[:len(joints)], len(joints)):
        ref = _pin_quantities(model, data, frame, _pin_q(model, q), qd, gravity)
        mine = [np.array(F.M(q)), np.array(F.bias(q, qd)).ravel(), np.array(F.fk(q)).ravel(),
                np.array(F.J(q)), np.array(F.Jdot_qd(q, qd)).ravel()]
        for k, a, b in zip(worst, mine, ref):
            worst[k] = max(worst[k], float(np.abs(a - b).max()))
    assert max(worst.values()) < TOL, worst


def test_plant_qdd_matches_pinocchio_aba_with_damping_and_armature():
    """x' = a(x) + B(x) u: qdd = (M + I_a)^-1 (tau - h - D qd), pinocchio's ABA with armature."""
    damping, armature = 0.3, np.linspace(0.1, 0.7, 7)
    plant = from_urdf(ARM7, JOINTS, "ee", damping=damping, armature=armature)
    model, data = _pin_model(ARM7.read_text(), JOINTS)
    model.armature = armature
    model.gravity.linear = np.array([0.0, 0.0, -9.81])
    rng = np.random.default_rng(2)
    worst = 0.0
    for q, qd in _random_states(rng, plant.x_lb[:7], plant.x_ub[:7], 7):
        tau = rng.uniform(-50, 50, 7)
        xdot = np.array(plant.f(np.r_[q, qd], tau, [])).ravel()
        qdd = pin.aba(model, data, q, qd, tau - damping * qd)
        assert np.allclose(xdot[:7], qd, atol=0, rtol=0)
        worst = max(worst, float(np.abs(xdot[7:] - qdd).max()))
    assert worst < TOL


def test_names_signals_and_bounds_from_the_urdf():
    plant = from_urdf(ARM7, JOINTS, "ee")
    assert isinstance(plant, ModelPlant) and plant.n_x == 14 and plant.n_u == 7
    assert plant.sym.states[:2] == ("q_j1", "q_j2") and plant.sym.states[7] == "dq_j1"
    assert plant.sym.controls[0] == "tau_j1"
    assert set(plant.signals) == {"ee_x", "ee_y", "ee_z", "ee_vx", "ee_vy", "ee_vz", "kinetic_energy"}
    u = plant.units          # revolute joints: rad, rad/s; torques N m; the frame m, m/s
    assert {u[f"q_{j}"] for j in JOINTS} == {"rad"} and {u[f"dq_{j}"] for j in JOINTS} == {"rad/s"}
    assert {u[f"tau_{j}"] for j in JOINTS} == {"N m"} and u["kinetic_energy"] == "J"
    assert [u[f"ee_{c}"] for c in ("x", "vz")] == ["m", "m/s"]
    assert isinstance(plant.a_expr, ca.SX) and isinstance(plant.B_expr, ca.SX)
    # data sheet values written into arm7.urdf: +-170 / +-120 deg, 320 ... 40 N m, 85 deg/s
    np.testing.assert_allclose(plant.x_ub[:2], np.deg2rad([170, 120]), rtol=1e-7)
    np.testing.assert_allclose(plant.u_ub, [320, 320, 176, 176, 110, 40, 40])
    np.testing.assert_allclose(plant.x_ub[7], np.deg2rad(85), rtol=1e-7)
    np.testing.assert_allclose(plant.x_lb, -plant.x_ub)
    F = urdf_functions(ARM7, JOINTS, "ee")
    rng = np.random.default_rng(0)
    q, qd = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)
    sig = ca.Function("s", [plant.sym.x], [ca.vertcat(*plant.signals.values())])
    s = np.array(sig(np.r_[q, qd])).ravel()
    np.testing.assert_allclose(s[:3], np.array(F.fk(q)).ravel(), atol=1e-12)
    np.testing.assert_allclose(s[3:6], np.array(F.J(q)) @ qd, atol=1e-12)
    np.testing.assert_allclose(s[6], 0.5 * qd @ np.array(F.M(q)) @ qd, rtol=1e-12)
    # J is the derivative of the position signal
    p = ca.vertcat(plant.signals["ee_x"], plant.signals["ee_y"], plant.signals["ee_z"])
    Jfd = np.array(ca.Function("J", [plant.sym.x], [ca.jacobian(p, plant.sym.x)])(np.r_[q, qd]))[:, :7]
    np.testing.assert_allclose(Jfd, np.array(F.J(q)), atol=1e-12)


def test_continuous_joint_is_unbounded_and_actuator_map(tmp_path):
    path = tmp_path / "small.urdf"
    path.write_text(SMALL)
    plant = from_urdf(path, ["a", "b", "c"], "tool",
                      actuators={"u_ab": {"a": 1.0, "b": -0.5}, "u_c": {"c": 2.0}})
    assert plant.sym.controls == ("u_ab", "u_c")
    assert "u_ab" not in plant.units and plant.units["q_c"] == "rad"    # an actuator's unit is not known
    assert np.isinf(plant.x_lb[2]) and np.isinf(plant.x_ub[2]) and plant.x_ub[0] == 1.5
    assert not plant.bounded                       # effort limits apply to joint torques only
    F = urdf_functions(path, ["a", "b", "c"], "tool")
    S = np.array([[1.0, 0.0], [-0.5, 0.0], [0.0, 2.0]])
    x = np.r_[0.2, 0.1, -0.4, 0.3, -0.2, 0.5]
    B = np.array(plant.B(x, []))
    np.testing.assert_allclose(B[3:], np.linalg.solve(np.array(F.M(x[:3])), S), atol=1e-12)
    np.testing.assert_allclose(B[:3], 0.0)


def test_bad_model_files_and_names_raise_model_file_error(tmp_path):
    good = ARM7.read_text()
    (tmp_path / "prismatic.urdf").write_text(SMALL.replace('name="a" type="revolute"', 'name="a" type="prismatic"'))
    cases = {
        "missing": (tmp_path / "nope.urdf", JOINTS, "ee", "path", "not found"),
        "unknown joint": (ARM7, ["j1", "j9"], "ee", "joints", "unknown joint 'j9'"),
        "fixed joint": (ARM7, ["j1", "ee_fixed"], "ee", "joints", "is fixed"),
        "prismatic": (tmp_path / "prismatic.urdf", ["a"], "l1", "joints", "prismatic"),
        "unknown frame": (ARM7, JOINTS, "hand", "frame", "unknown frame"),
    }
    bad = {"malformed.urdf": (good[:500], "malformed XML"),
           "entity.urdf": ('<?xml version="1.0"?><!DOCTYPE r [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
                           "<robot name='r'><link name='a'/></robot>", "entity"),
           "notrobot.urdf": ("<model name='m'/>", "expected <robot>"),
           "badlimit.urdf": (good.replace('lower="-2.9670597"', 'lower="abc"', 1), "not a number"),
           "binary.urdf": (b"\xff\xfe\x00robot", "UTF-8")}
    for name, (content, msg) in bad.items():
        f = tmp_path / name
        f.write_bytes(content) if isinstance(content, bytes) else f.write_text(content)
        cases[name] = (f, JOINTS, "ee", "path", msg)
    for what, (path, joints, frame, key, msg) in cases.items():
        with pytest.raises(ModelFileError) as ei:
            from_urdf(path, joints, frame)
        assert ei.value.key == key and msg in str(ei.value), (what, str(ei.value))


def test_special_and_oversized_files_are_refused_before_reading(tmp_path):
    big = tmp_path / "big.urdf"
    with open(big, "wb") as fh:               # sparse: 3 GB of nothing, never read
        fh.truncate(3_000_000_000)
    with pytest.raises(ModelFileError, match="larger than"):
        from_urdf(big, JOINTS, "ee")
    fifo = tmp_path / "fifo.urdf"
    os.mkfifo(fifo)                           # reading it would block forever
    with pytest.raises(ModelFileError, match="not a regular file"):
        from_urdf(fifo, JOINTS, "ee")
    with pytest.raises(ModelFileError, match="not a regular file"):
        from_urdf(tmp_path, JOINTS, "ee")


def test_missing_adam_says_how_to_install(monkeypatch):
    real = modelfile.importlib.import_module

    def fake(name, *args):
        if name.startswith("adam"):
            raise ImportError("No module named 'adam'")
        return real(name, *args)
    monkeypatch.setattr(modelfile.importlib, "import_module", fake)
    with pytest.raises(MissingDependencyError, match=r'pip install "hocp\[models\]"'):
        from_urdf(ARM7, JOINTS, "ee")


def test_section_5_1_methods_on_the_7dof_arm():
    """The comparison of Section 5.1 (eq. 54-56) on the URDF arm's database (joint angles in
    the URDF ranges, qd in [-1, 1], pdd* in [-10, 10]^3, no gravity as in Figure 4): every
    method achieves pdd* without noise; the hierarchical method (eq. 54) needs the least
    energy and the dynamic methods less than the kinematic ones (measured at 20,000
    samples: 3841 / 4497 vs 13280 / 16870 / 1.2e8; docs/plants.md)."""
    from hocp.baselines import compare_methods, make_batch
    F = urdf_functions(ARM7, JOINTS, "ee", gravity=0.0, armature=0.5)
    plant = from_urdf(ARM7, JOINTS, "ee")
    rng = np.random.default_rng(2005)
    N = 3000
    batch = make_batch(F, rng.uniform(plant.x_lb[:7], plant.x_ub[:7], (N, 7)), rng.uniform(-1, 1, (N, 7)),
                       rng.uniform(-10, 10, (N, 3)))
    res = compare_methods(batch, 0.1, rng, q0=np.array([0, 0.5, 0, -1.6, 0, 0.8, 0]))
    assert max(r["residual"] for r in res.values()) < 1e-8
    e = {m: r["energy"] for m, r in res.items()}
    assert min(e, key=e.get) == "hierarchical"
    assert max(e["hierarchical"], e["operational_space"]) < min(e["moore_penrose"], e["dynamically_consistent"],
                                                                  e["impedance"])

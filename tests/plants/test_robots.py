"""URDFs as they are found: every fixed-base arm of example-robot-data (``hocp[robots]``) as a
hocp plant, against pinocchio's reduced model (the same unlisted joints locked at 0): M
(CRBA), bias forces with gravity (RNEA, zero acceleration), the frame's position and linear
Jacobian (LOCAL_WORLD_ALIGNED) and qdd = a(x) + B(x) u with the URDF's damping (ABA), to
1e-9 at random states. Also hand-written URDFs for what the robots rely on: a two-joint arm
whose hand hangs on fixed joints from links without inertia (adam 0.5 cannot form its
Jacobian; J = dp/dq), and unlisted prismatic / continuous joints held fixed."""
import importlib.metadata as metadata
from pathlib import Path, PurePosixPath

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from hocp.plants import ModelFileError, from_urdf, urdf_functions
from hocp.plants.urdf import parse_urdf

TOL = 1e-9
STATES = 5


def _robot_files() -> dict[str, Path]:
    """{path below robots/: file} of every URDF example-robot-data installed ({} without it)."""
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        return {}
    out = {}
    for f in dist.files or []:
        parts = f.parts
        if f.suffix == ".urdf" and "robots" in parts:
            out[str(PurePosixPath(*parts[parts.index("robots") + 1:]))] = Path(dist.locate_file(f))
    return out


ROBOTS = _robot_files()
UR = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
SO_ARM = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
PANDA = [f"panda_joint{i}" for i in range(1, 8)]
TIAGO = [f"arm_{i}_joint" for i in range(1, 8)]
TIAGO_LEFT = [f"arm_left_{i}_joint" for i in range(1, 8)]
PR2_RIGHT = ["r_shoulder_pan_joint", "r_shoulder_lift_joint", "r_upper_arm_roll_joint", "r_elbow_flex_joint",
             "r_forearm_roll_joint", "r_wrist_flex_joint", "r_wrist_roll_joint"]
BAXTER_RIGHT = ["right_s0", "right_s1", "right_e0", "right_e1", "right_w0", "right_w1", "right_w2"]
ALLEGRO = [f"joint_{i}.0" for i in range(16)]
BRAVO = [f"joint{i}" for i in range(1, 7)]

#: the fixed-base manipulators: (state joints, hand frame); every other moving joint (fingers,
#: grippers, a mobile base's wheels and torso, the other arm, the head) is held fixed at 0
ARMS = {
    "panda_description/urdf/panda.urdf": (PANDA, "panda_hand_tcp"),             # prismatic fingers held
    "panda_description/urdf/panda_collision.urdf": (PANDA, "panda_hand_tcp"),
    "ur_description/urdf/ur3_robot.urdf": (UR, "tool0"),
    "ur_description/urdf/ur3_joint_limited_robot.urdf": (UR, "tool0"),
    "ur_description/urdf/ur3_gripper.urdf": (UR, "tool0"),
    "ur_description/urdf/ur5_robot.urdf": (UR, "tool0"),
    "ur_description/urdf/ur5_joint_limited_robot.urdf": (UR, "tool0"),
    "ur_description/urdf/ur5_gripper.urdf": (UR, "tool0"),
    "ur_description/urdf/ur10_robot.urdf": (UR, "tool0"),
    "ur_description/urdf/ur10_joint_limited_robot.urdf": (UR, "tool0"),
    "kinova_description/robots/kinova.urdf": ([f"j2s6s200_joint_{i}" for i in range(1, 7)],   # 3 continuous
                                              "j2s6s200_end_effector"),
    "xarm_description/urdf/xarm7.urdf": ([f"joint{i}" for i in range(1, 8)], "link_eef"),
    "z1_description/urdf/z1.urdf": ([f"joint{i}" for i in range(1, 7)], "gripperMover"),
    "talos_data/robots/talos_left_arm.urdf": ([f"arm_left_{i}_joint" for i in range(2, 8)],
                                              "gripper_left_fingertip_1_link"),
    # so100 / so101: the jaw is a state too (pinocchio cannot reduce these files: a joint and a
    # link are both named "gripper", and buildReducedModel stops at the ambiguous frame name)
    "so_arm_description/urdf/so100.urdf": (SO_ARM, "jaw"),
    "so_arm_description/urdf/so101.urdf": (SO_ARM, "gripper_frame_link"),
    "double_pendulum_description/urdf/double_pendulum.urdf": (["joint1", "joint2"], "link2"),
    "double_pendulum_description/urdf/double_pendulum_continuous.urdf": (["joint1", "joint2"], "link2"),
    "double_pendulum_description/urdf/double_pendulum_simple.urdf": (["joint1", "joint2"], "link3"),
    "asr_twodof_description/urdf/TwoDofs.urdf": (["J1", "J2"], "Tip"),
    "finger_edu_description/robots/finger_edu.urdf": (["finger_base_to_upper_joint", "finger_upper_to_middle_joint",
                                                       "finger_middle_to_lower_joint"], "finger_tip_link"),
    "allegro_hand_description/urdf/allegro_left_hand.urdf": (ALLEGRO, "link_3.0_tip"),     # a tree: 4 fingers
    "allegro_hand_description/urdf/allegro_right_hand.urdf": (ALLEGRO, "link_15.0_tip"),
    "baxter_description/urdf/baxter.urdf": (BAXTER_RIGHT, "right_gripper"),                 # on a fixed pedestal
    # mobile manipulators: one arm, the base (wheels), the prismatic torso and the rest held fixed
    "tiago_description/robots/tiago.urdf": (TIAGO, "arm_tool_link"),
    "tiago_description/robots/tiago_no_hand.urdf": (TIAGO, "arm_tool_link"),
    "tiago_description/robots/tiago_dual.urdf": (TIAGO_LEFT, "arm_left_tool_link"),
    "tiago_pro_description/robots/tiago_pro.urdf": (TIAGO_LEFT, "arm_left_tool_link"),
    "pr2_description/urdf/pr2.urdf": (PR2_RIGHT, "r_gripper_tool_frame"),
    # example-robot-data 5 (the version crocoddyl 3.2 pins): the Reach Bravo 7 arm, alone and on
    # two underwater vehicles (their hulls held fixed)
    "bravo7_description/urdf/bravo7_no_ee.urdf": (BRAVO, "contact_point"),
    "bravo7_description/urdf/bravo7_gripper.urdf": (BRAVO, "grasping_poing"),    # sic
    "falcon_description/urdf/falcon_bravo7_no_ee.urdf": (BRAVO, "contact_point"),
    "falcon_description/urdf/falcon_bravo7_gripper.urdf": (BRAVO, "grasping_poing"),
    "bluevolta_description/urdf/bluevolta_bravo7_no_ee.urdf": (BRAVO, "contact_point"),
    "bluevolta_description/urdf/bluevolta_bravo7_gripper.urdf": (BRAVO, "grasping_poing"),
}
_LEGGED = "a floating-base legged robot; from_urdf builds fixed-base plants (its base would be bolted to the world)"
_HUMANOID = "a floating-base humanoid; from_urdf builds fixed-base plants (its pelvis would be bolted to the world)"
_AERIAL = "a floating-base aerial robot; from_urdf builds fixed-base plants"
_VEHICLE = "an underwater vehicle without an arm (a floating base); from_urdf builds fixed-base plants"
SKIPPED = {
    **dict.fromkeys(["falcon_description/urdf/falcon.urdf", "bluevolta_description/urdf/bluevolta.urdf"], _VEHICLE),
    **dict.fromkeys(["a1_description/urdf/a1.urdf", "anymal_b_simple_description/robots/anymal.urdf",
                     "anymal_b_simple_description/robots/anymal-kinova.urdf", "anymal_c_simple_description/urdf/anymal.urdf",
                     "b1_description/urdf/b1.urdf", "b1_description/urdf/b1-z1.urdf", "bolt_description/robots/bolt.urdf",
                     "go1_description/urdf/go1.urdf", "go2_description/urdf/go2.urdf",
                     "hyq_description/robots/hyq_no_sensors.urdf", "laikago_description/urdf/laikago.urdf",
                     "quadruped_description/urdf/quadruped.urdf", "solo_description/robots/solo.urdf",
                     "centauro_description/urdf/centauro.urdf",
                     "solo_description/robots/solo12.urdf"], _LEGGED),
    **dict.fromkeys(["alex_description/urdf/alex_nub_hands.urdf", "alex_description/urdf/alex_psyonic_hands.urdf",
                     "alex_description/urdf/alex_sake_hands.urdf", "alexander_description/urdf/alexander_v1.lowerBodyOnly.urdf",
                     "g1_description/urdf/g1_29dof_rev_1_0.urdf",
                     "g1_description/urdf/g1_29dof_with_hand_rev_1_0.urdf", "human_description/robots/human.urdf",
                     "icub_description/robots/icub.urdf", "icub_description/robots/icub_reduced.urdf",
                     "romeo_description/urdf/romeo.urdf", "romeo_description/urdf/romeo_laas_small.urdf",
                     "romeo_description/urdf/romeo_small.urdf", "simple_humanoid_description/urdf/simple_humanoid.urdf",
                     "simple_humanoid_description/urdf/simple_humanoid_classical.urdf",
                     "talos_data/robots/talos_full_v2.urdf", "talos_data/robots/talos_full_v2_box.urdf",
                     "talos_data/robots/talos_reduced.urdf", "talos_data/robots/talos_reduced_box.urdf",
                     "talos_data/robots/talos_reduced_corrected.urdf"], _HUMANOID),
    **dict.fromkeys(["borinot_description/urdf/borinot_flying_arm_2.urdf", "hextilt_description/urdf/hextilt_flying_arm_5.urdf",
                     "hector_description/robots/quadrotor_base.urdf", "iris_description/robots/iris.urdf",
                     "iris_description/robots/iris_simple.urdf"], _AERIAL),
    "ur_description/urdf/ur3.urdf": "declares no link (an empty xacro output); the UR3 is ur3_robot.urdf "
                                    "(test_empty_ur3_urdf_is_a_clear_error)",
}


def _pin_reduced(path: Path, joints: list[str]):
    """pinocchio's model of the URDF with every joint not in ``joints`` locked at 0."""
    full = pin.buildModelFromUrdf(str(path))
    lock = [full.getJointId(n) for n in full.names[1:] if n not in joints]
    model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
    assert sorted(model.names[1:]) == sorted(joints)
    return model, model.createData()


def _pin_state(model, joints, q, qd):
    """pinocchio's (q, v) of hocp's joint angles and rates (a continuous joint is (cos, sin)),
    and the index of each hocp joint in pinocchio's v."""
    qp, vp, iv = pin.neutral(model), np.zeros(model.nv), []
    for k, name in enumerate(joints):
        jm = model.joints[model.getJointId(name)]
        if jm.nq == 2:
            qp[jm.idx_q:jm.idx_q + 2] = np.cos(q[k]), np.sin(q[k])
        else:
            qp[jm.idx_q] = q[k]
        vp[jm.idx_v] = qd[k]
        iv.append(jm.idx_v)
    return qp, vp, iv


def _reference(model, data, frame, qp, vp, iv, tau, damping):
    M = pin.crba(model, data, qp)
    M = (np.triu(M) + np.triu(M, 1).T)[np.ix_(iv, iv)]
    bias = pin.rnea(model, data, qp, vp, np.zeros(model.nv))[iv]
    fid = model.getFrameId(frame)
    pin.forwardKinematics(model, data, qp)
    pin.updateFramePlacements(model, data)
    p = data.oMf[fid].translation.copy()
    J = pin.computeFrameJacobian(model, data, qp, fid, pin.LOCAL_WORLD_ALIGNED)[:3, iv]
    tp = np.zeros(model.nv)
    tp[iv] = tau - damping * vp[iv]
    qdd = pin.aba(model, data, qp, vp, tp)[iv]
    return {"M": M, "bias": bias, "p": p, "J": J, "qdd": qdd}


def _worst_errors(path: Path, joints: list[str], frame: str, seed: int = 0, gravity=(0.0, 0.0, -9.81)) -> dict:
    """Max error of hocp vs pinocchio over random states: relative to max(1, |ref|) for M,
    bias and qdd, absolute (m, m/rad) for the position and the Jacobian."""
    F = urdf_functions(path, joints, frame, gravity=gravity, damping=0.0)
    plant = from_urdf(path, joints, frame, gravity=gravity)
    desc = parse_urdf(Path(path).read_text(), path)
    damping = np.array([desc.joints[j].damping for j in joints])
    model, data = _pin_reduced(path, joints)
    model.gravity.linear = np.asarray(gravity, float)
    n = len(joints)
    lo, hi = plant.x_lb[:n], plant.x_ub[:n]
    lo, hi = np.where(np.isfinite(lo), lo, -np.pi), np.where(np.isfinite(hi), hi, np.pi)
    rng = np.random.default_rng(seed)
    worst = dict.fromkeys(["M", "bias", "p", "J", "qdd"], 0.0)
    for _ in range(STATES):
        q, qd, tau = rng.uniform(lo, hi), rng.uniform(-2, 2, n), rng.uniform(-5, 5, n)
        ref = _reference(model, data, frame, *_pin_state(model, joints, q, qd), tau, damping)
        xdot = np.array(plant.f(np.r_[q, qd], tau, [])).ravel()
        assert np.array_equal(xdot[:n], qd)
        mine = {"M": np.array(F.M(q)), "bias": np.array(F.bias(q, qd)).ravel(), "p": np.array(F.fk(q)).ravel(),
                "J": np.array(F.J(q)), "qdd": xdot[n:]}
        for k in worst:
            scale = max(1.0, float(np.abs(ref[k]).max())) if k in ("M", "bias", "qdd") else 1.0
            worst[k] = max(worst[k], float(np.abs(mine[k] - ref[k]).max()) / scale)
    return worst


def test_every_urdf_of_the_package_is_classified():
    """Each URDF example-robot-data installs is an arm compared below or skipped for a stated
    reason; a release adding robots fails here until they are classified."""
    if not ROBOTS:
        pytest.skip('example-robot-data is not installed (pip install "hocp[robots]")')
    unknown = sorted(set(ROBOTS) - set(ARMS) - set(SKIPPED))
    assert not unknown, f"classify these URDFs of example-robot-data (ARMS or SKIPPED): {unknown}"
    assert {"panda_description/urdf/panda.urdf", "ur_description/urdf/ur3_robot.urdf",
            "ur_description/urdf/ur5_robot.urdf", "ur_description/urdf/ur10_robot.urdf"} <= set(ROBOTS)


@pytest.mark.parametrize("name", sorted(set(ARMS) | set(SKIPPED)))
def test_robot_matches_pinocchio(name):
    if name not in ROBOTS:
        pytest.skip(f"{name} is not in the installed example-robot-data" if ROBOTS else
                    'example-robot-data is not installed (pip install "hocp[robots]")')
    if name in SKIPPED:
        pytest.skip(f"{name}: {SKIPPED[name]}")
    joints, frame = ARMS[name]
    worst = _worst_errors(ROBOTS[name], joints, frame)
    assert max(worst.values()) < TOL, (name, worst)


def test_panda_fingers_are_held_and_its_parser_warnings_kept_not_printed(capfd, caplog):
    if "panda_description/urdf/panda.urdf" not in ROBOTS:
        pytest.skip('example-robot-data is not installed (pip install "hocp[robots]")')
    caplog.set_level("DEBUG", logger="hocp.plants")
    plant = from_urdf(ROBOTS["panda_description/urdf/panda.urdf"], PANDA, "panda_hand_tcp")
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out, err)
    assert plant.held_joints == ("panda_finger_joint1", "panda_finger_joint2")
    assert plant.n_x == 14 and plant.joints == tuple(PANDA)
    # the Panda's <dynamics D K mu_coulomb mu_viscous> (7 joints x 4), unknown to urdf_parser_py
    assert sum("Unknown attribute" in m for m in plant.messages) == 28, plant.messages
    assert any('"mu_coulomb"' in m for m in plant.messages)
    assert sum("Unknown attribute" in r.getMessage() for r in caplog.records) == 28


def test_empty_ur3_urdf_is_a_clear_error():
    if "ur_description/urdf/ur3.urdf" not in ROBOTS:
        pytest.skip('example-robot-data is not installed (pip install "hocp[robots]")')
    with pytest.raises(ModelFileError, match="declares no <link>"):
        from_urdf(ROBOTS["ur_description/urdf/ur3.urdf"], UR, "tool0")


def _link(name: str, mass: float | None, com: str = "0 0 0.1") -> str:
    if mass is None:
        return f'<link name="{name}"/>'
    return (f'<link name="{name}"><inertial><origin xyz="{com}" rpy="0.1 0 0.2"/><mass value="{mass}"/>'
            f'<inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.03" iyz="0.002" izz="0.01"/></inertial></link>')


def _joint(name: str, typ: str, parent: str, child: str, xyz: str, rpy: str = "0 0 0", axis: str | None = "0 1 0",
           extra: str = "") -> str:
    ax = f'<axis xyz="{axis}"/>' if axis else ""
    return (f'<joint name="{name}" type="{typ}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/>{ax}{extra}</joint>')


LIM = '<limit lower="-2" upper="2" effort="10" velocity="3"/>'
# two joints; the first link and the hand's parents have no <inertial>; the hand frame
# hangs on two fixed joints; meshes named that do not exist (never read)
TWO_LINK = "\n".join([
    '<?xml version="1.0"?>', '<robot name="two_link">', _link("world", None),
    _joint("j1", "revolute", "world", "upper", "0 0 0.3", extra=LIM), _link("upper", None),
    _joint("j2", "revolute", "upper", "fore", "0 0 0.4", "0.2 0 0", extra=LIM),
    _link("fore", 1.5).replace("</link>", '<visual><geometry><mesh filename="package://nowhere/fore.stl"/>'
                                         "</geometry></visual></link>"),
    _joint("wrist_fixed", "fixed", "fore", "wrist", "0 0.05 0.35", "0 0.3 0", axis=None), _link("wrist", None),
    _joint("hand_fixed", "fixed", "wrist", "hand", "0.02 0 0.08", "0.1 0.2 0.3", axis=None), _link("hand", None),
    "</robot>"])
# an arm with unlisted joints of every moving kind: a prismatic slide with a rotated origin
# and an oblique axis carrying mass, a continuous roll, a revolute finger; a joint without
# <origin> and <axis> (URDF defaults: identity, x)
HELD = "\n".join([
    '<?xml version="1.0"?>', '<robot name="held">', _link("base", 3.0),
    _joint("slide", "prismatic", "base", "carriage", "0.1 0 0.2", "0.3 0.2 0", "0.6 0 0.8",
           '<limit lower="-0.1" upper="0.5" effort="100" velocity="1"/>'), _link("carriage", 2.0),
    _joint("a", "revolute", "carriage", "l1", "0 0.1 0.3", "0 0.4 0", extra=LIM), _link("l1", 1.2),
    _joint("roll", "continuous", "l1", "l2", "0 0 0.3", "0 0 0.5", "0 0 1"), _link("l2", 0.8),
    '<joint name="b" type="revolute"><parent link="l2"/><child link="l3"/>'
    '<limit lower="-1" upper="1" effort="5" velocity="3"/></joint>', _link("l3", 0.6, "0.1 0 0"),
    _joint("c", "continuous", "l3", "l4", "0.25 0 0", axis="0 0 1"), _link("l4", 0.4),
    _joint("finger", "revolute", "l4", "tip", "0.1 0 0", extra=LIM), _link("tip", 0.1),
    '<transmission name="t"><type>transmission_interface/SimpleTransmission</type></transmission>',
    "</robot>"])


def test_two_link_arm_with_the_hand_on_fixed_joints_from_massless_links(tmp_path, capfd):
    path = tmp_path / "two_link.urdf"
    path.write_text(TWO_LINK)
    F = urdf_functions(path, ["j1", "j2"], "hand")
    assert F.J_source.startswith("casadi")           # adam 0.5 cannot concatenate a 2-joint Jacobian
    for frame in ("hand", "wrist", "fore"):
        worst = _worst_errors(path, ["j1", "j2"], frame, gravity=(0.5, -1.0, -9.81))
        assert max(worst.values()) < TOL, (frame, worst)
    assert capfd.readouterr() == ("", "")


def test_unlisted_joints_of_every_kind_are_held_at_zero(tmp_path, capfd):
    path = tmp_path / "held.urdf"
    path.write_text(HELD)
    plant = from_urdf(path, ["a", "b", "c"], "tip")
    assert plant.held_joints == ("slide", "roll", "finger") and plant.n_x == 6
    assert urdf_functions(path, ["a", "b", "c"], "tip").J_source == "adam"
    worst = _worst_errors(path, ["a", "b", "c"], "tip", seed=3, gravity=(1.0, -2.0, -9.0))
    assert max(worst.values()) < TOL, worst
    assert capfd.readouterr() == ("", "")
    with pytest.raises(ModelFileError, match=r"joint 'slide' is prismatic: .*12 rows") as ei:
        from_urdf(path, ["slide", "a"], "tip")
    assert ei.value.key == "joints"

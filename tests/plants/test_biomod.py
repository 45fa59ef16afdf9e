"""Plants from bioMod files (hocp.plants.from_biomod, biorbd-casadi expanded to SX) against
biorbd's own numeric (Eigen, double precision) build of the same model: muscle joint
torques, forward dynamics and markers to 1e-9; the shipped arm's skeleton against the
closed form of the paper's arm (Section 5.2)."""
from pathlib import Path

import locale

import casadi as ca
import numpy as np
import pytest

biorbd = pytest.importorskip("biorbd")

from hocp.plants import MissingDependencyError, ModelFileError, ModelPlant, biomod_functions, from_biomod
from hocp.plants import modelfile

ROOT = Path(__file__).resolve().parents[2]
ARM6 = ROOT / "problems" / "models" / "arm6.bioMod"
VISC = np.array([[0.05, 0.025], [0.025, 0.05]])
TOL = 1e-9

TORQUE_ONLY = """version 4
gravity 0 -9.81 0
segment base
endsegment
segment link1
    parent base
    rotations z
    rangesQ -2 2
    mass 1.2
    com 0.2 0.01 0
    inertia
        0.001 0 0
        0 0.02 0
        0 0 0.02
endsegment
segment link2
    parent link1
    RT 0 0 0 xyz 0.4 0 0
    rotations xz
    mass 0.7
    com 0.15 0 0.01
    inertia
        0.001 0 0
        0 0.01 0
        0 0 0.01
endsegment
marker tip
    parent link2
    position 0.3 0 0
endmarker
"""


@pytest.fixture(autouse=True)
def _keep_locale():
    """biorbd's model reader sets LC_ALL to "C" and keeps it (which makes Python's default
    text encoding ASCII); hocp restores it, and so must these tests after biorbd.Model."""
    saved = locale.setlocale(locale.LC_ALL)
    yield
    locale.setlocale(locale.LC_ALL, saved)


def test_loading_a_biomod_keeps_the_locale():
    before = locale.setlocale(locale.LC_ALL)
    from_biomod(ARM6)
    assert locale.setlocale(locale.LC_ALL) == before


def _numeric(model, q, qd, act, tau):
    states = model.stateSet()
    for k, s in enumerate(states):
        s.setActivation(float(act[k]))
    tm = model.muscularJointTorque(states, q, qd).to_array() if model.nbMuscles() else np.zeros(len(q))
    return tm, model.ForwardDynamics(q, qd, tm + tau).to_array()


def test_muscle_torques_dynamics_and_markers_match_numeric_biorbd():
    F = biomod_functions(ARM6)
    ref = biorbd.Model(str(ARM6))
    rng = np.random.default_rng(5)
    worst = {"tau_muscle": 0.0, "qdd": 0.0, "markers": 0.0}
    for _ in range(30):
        q, qd = rng.uniform([-0.3, 0.1], [2.8, 2.6]), rng.uniform(-4, 4, 2)
        act, tau = rng.uniform(0, 1, 6), rng.uniform(-3, 3, 2)
        tm, qdd = _numeric(ref, q, qd, act, tau)
        mk = np.array([m.to_array() for m in ref.markers(q)]).T
        worst["tau_muscle"] = max(worst["tau_muscle"], np.abs(np.array(F.tau_muscle(q, qd, act)).ravel() - tm).max())
        worst["qdd"] = max(worst["qdd"], np.abs(np.array(F.qdd(q, qd, act, tau)).ravel() - qdd).max())
        worst["markers"] = max(worst["markers"], np.abs(np.array(F.marker_positions(q)) - mk).max())
    assert max(worst.values()) < TOL, worst


def test_plant_is_control_affine_in_the_excitations_with_activation_dynamics():
    """x = [q; qd; a]: qdd = FD(q, qd, tau_m(a) - D qd), ad = (u - a) / tau, B = [0; 0; I / tau]."""
    tau_act = 0.04
    plant = from_biomod(ARM6, tau=tau_act, damping=VISC)
    assert isinstance(plant, ModelPlant) and (plant.n_x, plant.n_u) == (10, 6)
    assert plant.sym.controls == ("u_SF", "u_SX", "u_EF", "u_EX", "u_BF", "u_BX")
    assert plant.sym.states[4:] == ("a_SF", "a_SX", "a_EF", "a_EX", "a_BF", "a_BX")
    np.testing.assert_array_equal(plant.u_lb, 0.0)
    np.testing.assert_array_equal(plant.u_ub, 1.0)
    assert isinstance(plant.a_expr, ca.SX) and not ca.depends_on(plant.B_expr, plant.sym.x)
    ref = biorbd.Model(str(ARM6))
    rng = np.random.default_rng(9)
    for _ in range(10):
        q, qd, act, u = rng.uniform(0.2, 2.4, 2), rng.uniform(-3, 3, 2), rng.uniform(0, 1, 6), rng.uniform(0, 1, 6)
        xdot = np.array(plant.f(np.r_[q, qd, act], u, [])).ravel()
        _, qdd = _numeric(ref, q, qd, act, -VISC @ qd)
        np.testing.assert_allclose(xdot[:2], qd, rtol=0, atol=0)
        assert np.abs(xdot[2:4] - qdd).max() < TOL
        np.testing.assert_allclose(xdot[4:], (u - act) / tau_act, rtol=1e-12)


def test_shipped_arm_skeleton_is_the_papers():
    """M(q) = [[a1 + 2 a2 cos q2, a3 + a2 cos q2], [a3 + a2 cos q2, a3]], a1 = I1 + I2 + m2 l1^2,
    a2 = m2 l1 s2, a3 = I2 with l1 = 0.30, s2 = 0.16, m2 = 1.0, I1 = 0.025, I2 = 0.045 (Section 5.2)."""
    ref = biorbd.Model(str(ARM6))
    a1, a2, a3 = 0.025 + 0.045 + 1.0 * 0.3**2, 1.0 * 0.3 * 0.16, 0.045
    for q2 in np.linspace(0, 2.5, 6):
        c = np.cos(q2)
        M = ref.massMatrix(np.array([0.3, q2])).to_array()
        np.testing.assert_allclose(M, [[a1 + 2 * a2 * c, a3 + a2 * c], [a3 + a2 * c, a3]], atol=1e-12)
    hand = ref.markers(np.array([np.pi / 4, np.pi / 2]))[1].to_array()
    np.testing.assert_allclose(hand[:2], [0.3 / np.sqrt(2) - 0.33 / np.sqrt(2), 0.63 / np.sqrt(2)], atol=1e-12)


def test_marker_signals_and_state_bounds():
    plant = from_biomod(ARM6, markers=["hand"])
    assert set(plant.signals) == {f"hand_{c}" for c in ("x", "y", "z", "vx", "vy", "vz")}
    u = plant.units
    assert (u["q_upperarm_RotZ"], u["dq_forearm_RotZ"], u["hand_x"], u["hand_vy"]) == ("rad", "rad/s", "m", "m/s")
    assert u["a_SF"] == "activation, 0-1" and u["u_BX"] == "excitation, 0-1"
    np.testing.assert_allclose(plant.x_lb[:2], [-0.5236, 0.0])
    np.testing.assert_allclose(plant.x_ub[:2], [3.1416, 2.7925])
    np.testing.assert_array_equal(plant.x_ub[4:], 1.0)
    sig = ca.Function("s", [plant.sym.x], [ca.vertcat(plant.signals["hand_vx"], plant.signals["hand_vy"])])
    q, qd = np.array([0.7, 1.2]), np.array([0.4, -0.9])
    h = 1e-6
    F = biomod_functions(ARM6)
    fd = (np.array(F.marker_positions(q + h * qd))[:2, 1] - np.array(F.marker_positions(q - h * qd))[:2, 1]) / (2 * h)
    np.testing.assert_allclose(np.array(sig(np.r_[q, qd, np.zeros(6)])).ravel(), fd, atol=1e-8)


def test_torque_driven_biomod_uses_generalised_forces(tmp_path):
    path = tmp_path / "torque.bioMod"
    path.write_text(TORQUE_ONLY)
    plant = from_biomod(path)
    assert plant.sym.controls == ("tau_link1_RotZ", "tau_link2_RotX", "tau_link2_RotZ")
    assert plant.units["tau_link2_RotX"] == "N m" and plant.units["q_link1_RotZ"] == "rad"
    ref = biorbd.Model(str(path))
    rng = np.random.default_rng(1)
    for _ in range(10):
        q, qd, tau = rng.uniform(-1, 1, 3), rng.uniform(-2, 2, 3), rng.uniform(-5, 5, 3)
        xdot = np.array(plant.f(np.r_[q, qd], tau, [])).ravel()
        assert np.abs(xdot[3:] - ref.ForwardDynamics(q, qd, tau).to_array()).max() < TOL


def test_bad_biomod_files_raise_model_file_error(tmp_path):
    good = ARM6.read_text()
    files = {
        "mesh.bioMod": (good.replace("segment upperarm\n", "segment upperarm\n    meshfile /etc/passwd\n"), "meshfile"),
        "prefix.bioMod": ("mesh_folder_prefix ../..\n" + good, "mesh_folder_prefix"),
        "garbage.bioMod": ("version 4\nsegment a\n    rotations xyzw\nendsegment\n", "Wrong sequence"),
        "nogroup.bioMod": ("version 4\nsegment a\n    rotations x\nendsegment\nmuscle m\n    type hill\nendmuscle\n",
                           "biorbd could not read the model"),
        "empty.bioMod": ("version 4\n", "no segment"),
        "nodof.bioMod": ("version 4\nsegment base\nendsegment\n", "no degree of freedom"),
    }
    for name, (text, msg) in files.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ModelFileError) as ei:
            from_biomod(tmp_path / name)
        assert msg in str(ei.value), (name, str(ei.value))
    with pytest.raises(ModelFileError, match="not found"):
        from_biomod(tmp_path / "none.bioMod")
    with pytest.raises(ModelFileError, match="unknown marker 'wrist'") as ei:
        from_biomod(ARM6, markers=["wrist"])
    assert ei.value.key == "markers"


def test_missing_biorbd_casadi_says_how_to_install(monkeypatch):
    real = modelfile.importlib.import_module

    def fake(name, *args):
        if name.startswith("biorbd_casadi"):
            raise ImportError("libbiorbd_casadi.so: cannot open shared object file")
        return real(name, *args)
    monkeypatch.setattr(modelfile.importlib, "import_module", fake)
    with pytest.raises(MissingDependencyError, match=r'biorbd-casadi.*pip install "hocp\[models\]"'):
        from_biomod(ARM6)

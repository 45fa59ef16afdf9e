"""The interface between the two levels (Figure 1): the high level's model of the task
dynamics y' = f(y) + G(y) v (eq. 6) that the low level realises, and the high level's affine
policy v = v_bar - K (y - y_bar). Both levels build on it: the low level reads the model's G
(what v means), the high level designs on it; it sits below both.

Models: ``integrator`` (y = p: f = 0, G = I), ``point_mass`` (y = [p; pd]: eq. 51),
``prescribed`` (user-given f, G) and ``implicit`` (eq. 37: f is not modelled, the high level
receives H a online). The fitted model of eq. 32-34 / 58 lives beside these.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import DimensionError
from .model import Task, _as_sx, _check_free, _check_shape

__all__ = ["HighLevelModel", "AffinePolicy"]


class HighLevelModel:
    """y' = f(y) + G(y) v on a task's outputs. ``implicit`` means f is supplied online."""

    def __init__(self, task: Task, f, G, *, implicit: bool = False, name: str = "prescribed"):
        y, p = task.y, task.plant.sym.p
        n_y = task.n_y
        self.task, self.name, self.implicit = task, name, bool(implicit)
        f = _check_shape(_as_sx(f, "f"), (n_y, 1), "high-level f(y)")
        G = _as_sx(G, "G")
        if G.shape[0] != n_y or G.shape[1] < 1:
            raise DimensionError(f"high-level G(y): expected {n_y} rows and >= 1 column, got {G.shape}")
        _check_free(f, [y, p], "high-level f(y)")
        _check_free(G, [y, p], "high-level G(y)")
        self.f_expr, self.G_expr = f, G
        self.n_v = G.shape[1]
        self.fG = ca.Function("fG", [y, p], [f, G], ["y", "p"], ["f", "G"])
        self.linear = (not ca.depends_on(G, y)) and ca.is_linear(f, y)

    @classmethod
    def integrator(cls, task: Task) -> "HighLevelModel":
        """y' = v: f = 0, G = I (the y = p model of Section 4.3)."""
        n = task.n_y
        return cls(task, ca.SX.zeros(n, 1), ca.SX.eye(n), name="integrator")

    @classmethod
    def point_mass(cls, task: Task) -> "HighLevelModel":
        """y = [p; pd], pdd = v: f = [pd; 0], G = [0; I] (eq. 51)."""
        n = task.n_y
        if n % 2:
            raise DimensionError(f"point_mass high-level model: needs y = [p; pd] (even n_y), got n_y = {n}")
        m = n // 2
        f = ca.vertcat(task.y[m:], ca.SX.zeros(m, 1))
        G = ca.vertcat(ca.SX.zeros(m, m), ca.SX.eye(m))
        return cls(task, f, G, name="point_mass")

    @classmethod
    def implicit_model(cls, task: Task, G=None) -> "HighLevelModel":
        """Eq. 37: the constraint is H B u = G v; H a is handed to the high level online."""
        n = task.n_y
        G = ca.SX.eye(n) if G is None else G
        return cls(task, ca.SX.zeros(n, 1), G, implicit=True, name="implicit")

    @classmethod
    def automatic(cls, task: Task, dt: float, x_ref, p=None) -> "HighLevelModel":
        """The model the low level can realise when the spec names none: one command per output
        that is not the derivative of another one (for y = [p; pd]: G = [0; I], v the hand
        acceleration; the implied rows p' = pd left out, eq. 52), and

        - where H B has full rank on those rows (a torque-driven arm): the explicit kinematic
          model, f_i = y_j for an implied output (y_i' = y_j) and 0 for the commanded ones: the
          low level cancels H a (gravity, Coriolis) within the step, as the operational-space
          formulation does (eq. 54), and the high level sees a chain of integrators (the point
          mass of eq. 51 for y = [p; pd]);
        - where it does not (the control acts on y only through prediction, H B~: a muscle arm,
          Section 5.2): the implicit model (eq. 37), H a handed to the high level online.

        (The measurements behind the choice: docs/reproduction.md, section 10.) ``name`` says
        which model and outputs."""
        from .derive import Derivation, numeric_rank
        x_ref = np.asarray(x_ref, float)
        d = Derivation(task, dt, x_ref=x_ref, p_ref=p)
        implied = d.implied_outputs(x_ref, p)
        kept = [i for i in range(task.n_y) if i not in implied]
        G = ca.SX(np.eye(task.n_y)[:, kept])
        on = ", ".join(task.outputs[i] for i in kept)
        HB = d.numeric(x_ref, p)["HB"][kept, :]
        if kept and numeric_rank(HB) == len(kept):
            f = ca.vertcat(*[task.y[implied[i]] if i in implied else ca.SX(0) for i in range(task.n_y)])
            return cls(task, f, G, name=f"kinematic (automatic: v on {on}, H a cancelled)")
        model = cls.implicit_model(task, G)
        model.name = f"implicit (automatic: v on {on})"
        return model

    def linearization(self, y0, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """F, f0, G with f(y) ~ F y + f0 and G(y) ~ G at y0 (exact for a linear model)."""
        y = self.task.y
        jac = ca.Function("jf", [y, self.task.plant.sym.p], [ca.jacobian(self.f_expr, y)])
        F = np.array(jac(y0, p), float)
        f, G = (np.array(v, float) for v in self.fG(y0, p))
        return F, f.reshape(-1) - F @ np.asarray(y0, float), G

    def __repr__(self) -> str:
        return f"HighLevelModel({self.name!r}, n_y={self.task.n_y}, n_v={self.n_v}, implicit={self.implicit})"


@dataclass(frozen=True)
class AffinePolicy:
    """Time-varying affine high-level policy v_k = v_bar[k] - K[k] (y - y_bar[k])."""

    v_bar: np.ndarray   # (N, n_v)
    K: np.ndarray       # (N, n_v, n_y)
    y_bar: np.ndarray   # (N, n_y)

    def __post_init__(self):
        N, n_v = self.v_bar.shape
        if self.K.shape[:2] != (N, n_v) or self.y_bar.shape != (N, self.K.shape[2]):
            raise DimensionError(f"AffinePolicy: inconsistent shapes v_bar {self.v_bar.shape}, "
                                 f"K {self.K.shape}, y_bar {self.y_bar.shape}")

    @property
    def steps(self) -> int:
        return self.v_bar.shape[0]

    def __call__(self, k: int, y: np.ndarray) -> np.ndarray:
        k = min(k, self.steps - 1)
        return self.v_bar[k] - self.K[k] @ (y - self.y_bar[k])

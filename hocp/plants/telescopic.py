"""The linear "telescopic arm" of the paper's Section 5.3 (Figure 7), docs/plants.md, telescopic_arm.

Two point masses E ("elbow", position q1) and H ("hand", position q1 + q2) on a line, driven
by three actuators that push their ends apart: actuator 1 from the base to E (length q1),
actuator 2 from E to H (length q2), actuator 3 from the base to H (length q3 = q1 + q2).
Actuator i exerts F_i = a_i - b qd_i - k (q_i - rest_length * one), so

    m_E qdd_E = F1 - F2,      m_H qdd_H = F2 + F3,      qdd1 = qdd_E, qdd2 = qdd_H - qdd_E,
    ad_i = (u_i - a_i) / tau,   one' = 0,   p_star' = 0,

with x = [q1, q2, dq1, dq2, a1, a2, a3, one, p_star] (the constant 1 carries the spring rest
length; the target p* is a Brownian motion in the paper, so its drift is 0). The plant is
linear: x' = A x + B u with constant A, B. The task is y = H x = q1 + q2 - p* (eq. 61).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..model import Plant, symbols
from .basic import merge_params

__all__ = ["telescopic_arm", "telescopic_task_row", "TELESCOPIC_DEFAULTS", "TELESCOPIC_STATES"]

TELESCOPIC_STATES = ("q1", "q2", "dq1", "dq2", "a1", "a2", "a3", "one", "p_star")

#: docs/plants.md, telescopic_arm (paper Section 5.3): b = k = 10, rest length 0.3, tau = 40 ms, unit masses.
TELESCOPIC_DEFAULTS: dict[str, float] = {
    "damping": 10.0,        # b, N s/m
    "stiffness": 10.0,      # k, N/m
    "rest_length": 0.3,     # m, q_bar_i
    "tau": 0.04,            # s, activation time constant
    "mass_E": 1.0,          # kg
    "mass_H": 1.0,          # kg
}


def telescopic_task_row() -> np.ndarray:
    """The paper's H = [1, 1, 0, 0, 0, 0, 0, 0, -1]: y = q1 + q2 - p* (eq. 61)."""
    return np.array([1.0, 1, 0, 0, 0, 0, 0, 0, -1])


def telescopic_arm(extra_params: dict | None = None, **params) -> Plant:
    """The Section 5.3 telescopic arm as a linear control-affine plant (9 states, 3 controls).

    Parameters (CasADi): damping, stiffness, rest_length, tau, mass_E, mass_H (see
    :data:`TELESCOPIC_DEFAULTS`). Controls u1..u3 are unbounded (the actuators push and
    pull). Signals: hand (q1 + q2), elbow (q1), tracking_error (q1 + q2 - p_star).
    """
    prm = merge_params(TELESCOPIC_DEFAULTS, params, extra_params, "telescopic_arm")
    S = symbols(TELESCOPIC_STATES, ["u1", "u2", "u3"], prm)
    q1, q2, dq1, dq2 = S["q1"], S["q2"], S["dq1"], S["dq2"]
    act = ca.vertcat(S["a1"], S["a2"], S["a3"])
    b, k, rest = S["damping"], S["stiffness"], S["rest_length"]
    lengths = ca.vertcat(q1, q2, q1 + q2)
    rates = ca.vertcat(dq1, dq2, dq1 + dq2)
    F = act - b * rates - k * (lengths - rest * S["one"])
    acc_E = (F[0] - F[1]) / S["mass_E"]
    acc_H = (F[1] + F[2]) / S["mass_H"]
    a = ca.vertcat(dq1, dq2, acc_E, acc_H - acc_E, -act / S["tau"], 0, 0)
    B = ca.vertcat(ca.SX.zeros(4, 3), ca.SX.eye(3) / S["tau"], ca.SX.zeros(2, 3))
    signals = {"hand": q1 + q2, "elbow": q1, "tracking_error": q1 + q2 - S["p_star"]}
    return Plant(S, a, B, name="telescopic_arm", signals=signals)

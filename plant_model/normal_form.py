"""The flexible joint in normal-form coordinates ``zeta = (y, y', y'', y''')``.

``zeta4' = alpha(zeta) + beta(zeta) u`` (the small ``d/r x4`` feedthrough of ``u`` into ``y'''`` is
neglected, as in the controller's structure). Used for the exact-model baseline (the same observer
and controller given the true plant functions) and for plots of identified against true functions.
"""
from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

from .flexible_joint import FlexibleJointParams, _normal_form, derivatives

__all__ = ["to_normal_form", "from_normal_form", "exact_model"]


def to_normal_form(x, p: FlexibleJointParams) -> np.ndarray:
    """``zeta = (x1, x2, x2', grad(x2') . x')`` with ``u`` = 0 (shape (4,))."""
    x = np.asarray(x, dtype=float)
    xd = derivatives(x, 0.0, p)
    G = (p.m_l * p.a + p.m_p * p.b) * p.g
    grad = np.array([-p.k - G * math.cos(x[0]), -(p.c_l + p.d), p.k / p.r, p.d / p.r]) / p.M
    return np.array([x[0], x[1], xd[1], grad @ xd])


def from_normal_form(zeta, p: FlexibleJointParams) -> np.ndarray:
    """Inverse of :func:`to_normal_form`: ``zeta3, zeta4`` are affine in ``(x3, x4)`` given x1, x2."""
    z1, z2, z3, z4 = (float(v) for v in zeta)
    base = to_normal_form([z1, z2, 0.0, 0.0], p)
    e3 = to_normal_form([z1, z2, 1.0, 0.0], p) - base
    e4 = to_normal_form([z1, z2, 0.0, 1.0], p) - base
    A = np.array([[e3[2], e4[2]], [e3[3], e4[3]]])
    x34 = np.linalg.solve(A, [z3 - base[2], z4 - base[3]])
    return np.array([z1, z2, x34[0], x34[1]])


def exact_model(p: FlexibleJointParams):
    """``model(zeta) -> (drift, beta)`` of the normal form: drift ``(zeta2, zeta3, zeta4, alpha)``.

    The arithmetic of :func:`from_normal_form` and ``flexible_joint._normal_form`` written out on
    floats (the same quantities to rounding, about 20 times faster: the exact-model anchor calls it
    a few dozen times per sample). ``beta`` does not depend on the state.

    The model declares ``kernel_plant = ("flexible_joint", {parameter: value})``: the compiled
    kernel (``fmu_src/core/_kernel.c``) has this arithmetic too, and the controller then runs it
    there, told these parameters (fmu_src.core.kernel.KernelModel).
    """
    k, d, r, M, J = p.k, p.d, p.r, p.M, p.J_eq
    G = (p.m_l * p.a + p.m_p * p.b) * p.g
    c = p.c_l + d
    kr, dr, kr2, c4 = k / r, d / r, k / r ** 2, p.c_m + d / r ** 2
    g2, g3, g4 = -c / M, kr / M, dr / M                 # grad(x2') but its first entry
    j3, j4 = -kr2 / J, -c4 / J                          # d x4' / d x3, d x4'
    # x3, x4 from zeta3, zeta4: [[kr, dr], [g4 j3, g3 + g4 j4]] [x3, x4] = [R1, R2]
    a11, a12, a21, a22 = kr, dr, g4 * j3, g3 + g4 * j4
    det = a11 * a22 - a12 * a21
    # beta = gradF2 . (jac @ e4) / J with jac @ e4 = [0, dr/M, 1, -c4/J] (see _normal_form)
    beta = (g2 * (dr / M) + g3 * 1.0 + g4 * j4) / J
    sin, cos = math.sin, math.cos

    def model(zeta):
        z1, z2, z3, z4 = float(zeta[0]), float(zeta[1]), float(zeta[2]), float(zeta[3])
        s1, c1 = sin(z1), cos(z1)
        g1 = (-k - G * c1) / M
        R1 = M * z3 + k * z1 + G * s1 + c * z2
        R2 = z4 - g1 * z2 - g2 * z3 - g4 * (kr * z1 + dr * z2) / J
        x3 = (R1 * a22 - a12 * R2) / det
        x4 = (a11 * R2 - a21 * R1) / det
        # xd = x'(u = 0); alpha = (G sin x1 / M) x2 xd1 + gradF2 . (jac @ xd)
        xd2 = (-k * z1 - G * s1 - c * z2 + kr * x3 + dr * x4) / M
        xd4 = (kr * z1 + dr * z2 - kr2 * x3 - c4 * x4) / J
        f2 = g1 * z2 + g2 * xd2 + g3 * x4 + g4 * xd4      # gradF2 . xd (row 2 of jac @ xd)
        r4 = (kr * z2 + dr * xd2 - kr2 * x4 - c4 * xd4) / J
        alpha = (G * s1 / M) * z2 * z2 + g1 * xd2 + g2 * f2 + g3 * xd4 + g4 * r4
        return np.array([z2, z3, z4, alpha]), beta
    model.kernel_plant = ("flexible_joint", {f.name: getattr(p, f.name) for f in fields(p)})
    return model

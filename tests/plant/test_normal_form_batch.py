"""``normal_form_batch``: alpha and beta of ``true_functions`` for many states at once (the
figures evaluate them at every sample of a run)."""
from __future__ import annotations

import numpy as np
import pytest

from plant_model.flexible_joint import (FlexibleJointParams, derivatives, normal_form_batch,
                                        true_functions)

EPS = np.finfo(float).eps


@pytest.mark.parametrize("m_p", [0.0, 1.0, 4.0])
def test_the_batch_gives_the_values_of_true_functions_to_rounding(m_p):
    rng = np.random.default_rng(11)
    p = FlexibleJointParams().with_(m_p=m_p)
    x = rng.normal(size=(4, 500)) * np.array([[1.5], [4.0], [8.0], [40.0]])
    alpha, beta = normal_form_batch(x, p)
    ref = [true_functions(x[:, k], p) for k in range(x.shape[1])]
    # alpha = h x2 xd_1 + g . (Jac xd), summed in another order than true_functions does: each
    # result within a few roundings of the sum of its terms' magnitudes, recomputed here
    G = (p.m_l * p.a + p.m_p * p.b) * p.g
    xd = np.abs(derivatives(x, 0.0, p, sin=np.sin))
    g = np.abs(np.vstack([(-p.k - G * np.cos(x[0])) / p.M,
                          np.full(x.shape[1], (p.c_l + p.d) / p.M),
                          np.full(x.shape[1], p.k / p.r / p.M),
                          np.full(x.shape[1], p.d / p.r / p.M)]))
    j4 = np.abs(np.array([p.k / p.r, p.d / p.r, -p.k / p.r**2, -(p.c_m + p.d / p.r**2)]) / p.J_eq)
    jac_xd = np.vstack([xd[1], (g * xd).sum(axis=0), xd[3], j4 @ xd])
    scale = np.abs(G * np.sin(x[0]) / p.M * x[1]) * xd[0] + (g * jac_xd).sum(axis=0)
    assert np.all(np.abs(alpha - [r["alpha"] for r in ref]) <= 64 * EPS * scale)
    np.testing.assert_allclose(beta, [r["beta"] for r in ref], rtol=16 * EPS, atol=0)


def test_the_batch_wants_columns_of_states():
    with pytest.raises(ValueError, match=r"shape \(4, N\)"):
        normal_form_batch(np.zeros(4), FlexibleJointParams())

"""Levenberg-Marquardt's guards against non-finite energies and gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from ahs.fit.lm import LMConfig, levenberg_marquardt


def _rosenbrock(nan_beyond: float):
    """Rosenbrock's residuals [10 (y - x^2), 1 - x]; NaN (residuals and Jacobian) where
    |x| or |y| exceeds ``nan_beyond``, as an energy that breaks down far from the data."""

    def evaluate(state, jac):
        x, y = state
        if max(abs(x), abs(y)) > nan_beyond:
            r = np.full(2, np.nan)
            J = sp.csr_matrix(np.full((2, 2), np.nan))
        else:
            r = np.array([10 * (y - x * x), 1 - x])
            J = sp.csr_matrix(np.array([[-20 * x, 10.0], [-1.0, 0.0]]))
        return {"r": r, "J": J} if jac else {"r": r}

    return evaluate


def test_non_finite_trial_steps_are_rejected_and_the_fit_recovers():
    # From (-1.2, 1) with almost no damping the first Gauss-Newton step jumps far
    # outside |x|, |y| <= 1.5, where the energy is NaN.
    res = levenberg_marquardt(_rosenbrock(1.5), lambda s, d: s + d, np.array([-1.2, 1.0]),
                              LMConfig(max_iterations=200, mu0=1e-12, ftol=0, xtol=1e-14), callback=None)
    rejected_nan = [h for h in res.history if not h["accepted"] and not math.isfinite(h.get("trial_energy", math.nan))]
    assert rejected_nan, "the test should exercise a non-finite trial"
    assert math.isfinite(res.energy) and res.energy < 1e-12
    np.testing.assert_allclose(res.state, [1.0, 1.0], atol=1e-6)
    assert all(math.isfinite(h["energy"]) for h in res.history)


def test_a_non_finite_start_is_a_clear_error():
    with pytest.raises(FloatingPointError, match="starting energy is not finite"):
        levenberg_marquardt(_rosenbrock(1.5), lambda s, d: s + d, np.array([3.0, 0.0]), LMConfig(), callback=None)

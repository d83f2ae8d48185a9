"""The summaries' statistics: Student-t intervals of the mean over subjects."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from ahs.study.summary import mean_ci


def test_mean_ci_known_case():
    c = mean_ci([1, 2, 3, 4, 5])
    # s = sqrt(2.5), se = s / sqrt(5) = 0.70711, t(0.975, 4) = 2.776445.
    assert (c["mean"], c["n"]) == (3.0, 5)
    assert c["lo"] == pytest.approx(3.0 - 2.776445 * 0.7071068, abs=1e-5)
    assert c["hi"] == pytest.approx(3.0 + 2.776445 * 0.7071068, abs=1e-5)
    assert mean_ci([1, 2, 3, 4, 5], level=0.5)["hi"] < c["hi"]


def test_mean_ci_matches_scipy_and_ignores_missing_values(rng):
    x = rng.normal(10.0, 2.0, 12)
    ref = stats.t.interval(0.9, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    c = mean_ci([*x, float("nan"), None], level=0.9)
    np.testing.assert_allclose([c["mean"], c["lo"], c["hi"]], (x.mean(), *ref), rtol=1e-12)
    assert c["n"] == 12
    assert mean_ci([4.0, float("nan")]) == {"mean": 4.0, "lo": 4.0, "hi": 4.0, "n": 1}
    assert mean_ci([None]) == {"mean": None, "lo": None, "hi": None, "n": 0}
    with pytest.raises(ValueError):
        mean_ci([1.0, 2.0], level=1.0)

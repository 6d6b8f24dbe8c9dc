"""vorslam.chi2: the chi-square quantiles the gates use, without importing scipy.stats."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from vorslam.chi2 import chi2_ppf


def test_chi2_ppf_is_scipy_stats_bit_for_bit() -> None:
    """Every gate probability the configuration allows and the dof the gates use (1-200),
    the same float as scipy.stats.chi2.ppf (the association's decisions hang on them)."""
    probabilities = [*np.linspace(0.5, 0.999999, 60), 0.025, 0.975, 0.99, 0.999, 0.9973]
    for p in probabilities:
        for dof in range(1, 201):
            assert chi2_ppf(float(p), dof) == float(chi2.ppf(p, dof)), (p, dof)


def test_chi2_ppf_known_values() -> None:
    """Table values: chi²(3) at 0.99 is 11.345, chi²(2) at 0.999 is 13.816."""
    assert abs(chi2_ppf(0.99, 3) - 11.3449) < 1e-4
    assert abs(chi2_ppf(0.999, 2) - 13.8155) < 1e-4

"""Chi-square quantiles without ``scipy.stats``.

``scipy.stats.chi2.ppf(p, k)`` is ``2 · gammaincinv(k / 2, p)`` (its ``_ppf``, then scaled
by 1 and shifted by 0, which changes no bit), so :func:`chi2_ppf` gives its very values.
Importing ``scipy.stats`` for it costs 34 MB of resident memory and about 1.5 s of CPU per
run, and the distribution's generic ``ppf`` ~0.3 ms a call, which the association paid
about twice per scan; the quantiles are cached.
"""

from __future__ import annotations

import functools

from scipy.special import gammaincinv


@functools.lru_cache(maxsize=1024)
def chi2_ppf(probability: float, dof: float) -> float:
    """The ``probability`` quantile of the chi-square distribution with ``dof`` degrees of
    freedom (``scipy.stats.chi2.ppf``'s value, bit for bit)."""
    return float(2.0 * gammaincinv(dof / 2, probability))

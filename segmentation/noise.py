"""Laser range noise models: the range std ``sigma(r)`` per beam and the usable range.

* ``urg04lx`` (the paper's Hokuyo URG-04LX): sigma = 10 mm for r < 1 m, 1 % of r
  beyond; ranges outside [0.02, 4.0] m are not points.
* ``sick`` (SICK LMS of the 180° FLASER logs): sigma ≈ 10 mm at every range, usable up
  to 80 m.

The numbers are the fields of :class:`~segmentation.config.SegmentationConfig`.
"""

from __future__ import annotations

import numpy as np

from segmentation.config import SegmentationConfig

SENSORS = ("urg04lx", "sick")


def resolve_model(config: SegmentationConfig, sensor: str | None) -> str:
    """The noise model to use: ``config.noise_model``, or for ``"auto"`` the scan's sensor.

    A scan without a sensor name (raw arrays) gets the paper's ``urg04lx``; an unknown
    sensor name is an error rather than a silent guess.
    """
    if config.noise_model != "auto":
        return config.noise_model
    if sensor is None or sensor == "":
        return "urg04lx"
    if sensor not in SENSORS:
        raise ValueError(f"unknown laser sensor {sensor!r} for noise_model 'auto'; "
                         f"expected one of {', '.join(SENSORS)} (or set noise_model)")
    return sensor


def range_limits(config: SegmentationConfig, model: str) -> tuple[float, float]:
    """``(min_range, max_range)`` in m of the usable ranges of ``model``."""
    if model == "urg04lx":
        return config.urg_min_range, config.urg_max_range
    if model == "sick":
        return config.sick_min_range, config.sick_max_range
    raise ValueError(f"unknown noise model {model!r}; expected one of {', '.join(SENSORS)}")


def range_sigma(ranges: np.ndarray, config: SegmentationConfig, model: str) -> np.ndarray:
    """The range std (m) of each beam, ``(N,)``, for ranges ``(N,)`` in m."""
    ranges = np.asarray(ranges, dtype=float)
    if model == "urg04lx":
        return np.where(ranges < config.urg_near_range, config.urg_sigma_near,
                        config.urg_sigma_fraction * ranges)
    if model == "sick":
        return np.full(ranges.shape, config.sick_sigma)
    raise ValueError(f"unknown noise model {model!r}; expected one of {', '.join(SENSORS)}")


def censoring_limit(config: SegmentationConfig, model: str, longest: float,
                    sigmas: float) -> float:
    """The longest range ``r`` (m) with ``r + sigmas * sigma(r) < longest``.

    Where noise can push a return beyond the longest reported range, only the short
    returns come back, so the returns that close to it are biased short and are left out.
    """
    if model == "urg04lx":
        beyond = longest / (1.0 + sigmas * config.urg_sigma_fraction)
        if beyond >= config.urg_near_range:
            return beyond
        return longest - sigmas * config.urg_sigma_near
    if model == "sick":
        return longest - sigmas * config.sick_sigma
    raise ValueError(f"unknown noise model {model!r}; expected one of {', '.join(SENSORS)}")

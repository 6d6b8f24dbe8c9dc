"""Compiled ray marking of the occupancy grid (:class:`vorslam.mapping.OccupancyGridBuilder`).

The same arithmetic as the array code it replaces, one ray sample at a time: sample ``k`` of
ray ``r`` lies at ``t = k · step`` and falls in cell ``floor((origin + t · unit[r]) /
resolution)`` per axis (a product, a sum and a quotient, each rounded as numpy rounds it:
no fast-math, so no fused multiply-add), so the marked cells are those of the array code.
The array code built ~10⁵ samples per scan in temporaries (``repeat``, ``arange``, the
floors) and was ~0.9 ms per Intel scan, 4 % of a whole-log run.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def mark_free(origin_x: float, origin_y: float, unit: np.ndarray, samples: np.ndarray,
              step: float, resolution: float, low_x: int, low_y: int, box_width: int,
              free_mark: np.ndarray) -> None:
    """Set ``free_mark`` (the scan's box of cells, row-major from ``(low_x, low_y)``, rows of
    ``box_width``) at the cell of every ray sample: ray ``r`` along ``unit[r]`` ``(N, 2)``
    from the origin (world frame, m), samples ``k · step`` for ``k < samples[r]``."""
    for r in range(len(samples)):
        ux = unit[r, 0]
        uy = unit[r, 1]
        for k in range(samples[r]):
            t = float(k) * step
            cx = int(math.floor((origin_x + t * ux) / resolution))
            cy = int(math.floor((origin_y + t * uy) / resolution))
            cell = (cy - low_y) * box_width + (cx - low_x)
            if 0 <= cell < len(free_mark):  # always, the box bounding every ray
                free_mark[cell] = True

"""Parameters of corner extraction (docs/method.md step 2).

Every field carries its unit, meaning and valid range (``segmentation/_params.py``). The
thresholds of the line fit are in units of the laser range noise ``sigma(r)`` of the
configured sensor model, not in metres, so the same configuration works for the paper's
URG-04LX (sigma = 10 mm .. 40 mm) and for 180° SICK logs (sigma ≈ 10 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from segmentation._params import check_section, param

NOISE_MODELS = ("auto", "urg04lx", "sick")


@dataclass(frozen=True)
class SegmentationConfig:
    """Corner extraction: laser noise model, line fitting and corner detection."""

    noise_model: str = param(
        "auto", unit="", choices=NOISE_MODELS,
        doc="laser range noise model: 'urg04lx' (the paper's), 'sick' (180° FLASER logs), "
            "'auto' = the scan's own sensor attribute (urg04lx when it has none)")
    urg_sigma_near: float = param(
        0.010, unit="m", min=1e-6,
        doc="URG-04LX: range std below urg_near_range (paper: 10 mm)")
    urg_near_range: float = param(
        1.0, unit="m", min=0.0,
        doc="URG-04LX: range below which the std is constant (paper: 1 m)")
    urg_sigma_fraction: float = param(
        0.01, unit="m/m", min=1e-6,
        doc="URG-04LX: range std as a fraction of the range beyond urg_near_range "
            "(paper: 1 %)")
    urg_min_range: float = param(
        0.02, unit="m", min=0.0,
        doc="URG-04LX: shortest range that is a point (paper: 20 mm)")
    urg_max_range: float = param(
        4.0, unit="m", min=0.01,
        doc="URG-04LX: longest range that is a point (paper: 4 m)")
    sick_sigma: float = param(
        0.010, unit="m", min=1e-6,
        doc="SICK: range std, constant over the range (LMS 2xx: about 1 cm; CARMEN logs "
            "also round to 1 cm)")
    sick_min_range: float = param(
        0.02, unit="m", min=0.0, doc="SICK: shortest range that is a point")
    sick_max_range: float = param(
        80.0, unit="m", min=0.01,
        doc="SICK: longest range that is a point (LMS 2xx: 80 m; the log's own maximum, "
            "e.g. 81.91 m = no return, applies as well)")
    max_range_margin: float = param(
        3.0, unit="sigma", min=0.0,
        doc="ranges within this many range stds of the longest usable range are not points: "
            "noise decides whether such a beam returns at all, so the returns there are "
            "biased short")
    breakpoint_lambda: float = param(
        math.radians(10.0), unit="rad", min=1e-3, max=math.pi / 2,
        doc="adaptive breakpoint detector (Borges & Aldon): the shallowest incidence angle "
            "of a wall that still keeps neighbouring beams in one cluster (10°)")
    bridge_missing_beams: int = param(
        2, unit="beams", min=0,
        doc="a run of at most this many beams without a reading (zero, negative or NaN "
            "error codes) does not split a cluster: the breakpoint test across it decides; "
            "beams with no return (max range) always split")
    breakpoint_sigmas: float = param(
        3.0, unit="sigma", min=0.0,
        doc="adaptive breakpoint detector: range-noise allowance added to the jump "
            "threshold, in range stds")
    split_sigmas: float = param(
        4.0, unit="sigma", min=0.5,
        doc="split and merge: a point farther from the line than this many stds of its "
            "deviation splits the segment; two neighbours merge when no point of the "
            "union is farther")
    line_probability: float = param(
        0.999, unit="", min=0.5, max=0.999999,
        doc="split and merge: a piece is a line when the sum of its squared residuals "
            "(in stds of the range noise across the line) is inside this chi-square(n - 2) "
            "quantile, besides the distance test")
    min_segment_points: int = param(
        5, unit="points", min=3, doc="fewest points a line segment is fitted to")
    min_segment_length: float = param(
        0.2, unit="m", min=0.0, doc="shortest line segment kept (between its fitted end points)")
    breakpoint_trim: int = param(
        0, unit="points", min=0, max=10,
        doc="points dropped on each side of the point shared by two neighbouring segments, "
            "besides that point itself, so neither wall's fit uses a point of the other")
    ambiguity_sigmas: float = param(
        3.0, unit="sigma", min=0.0,
        doc="near a breakpoint between two walls, a beam that meets its own wall's line "
            "within this many stds (of its noise across the other line) of the neighbouring "
            "wall's line may belong to either wall and is left out of both fits "
            "(0 = only breakpoint_trim; measured: 3 gives the best NEES)")
    corner_min_angle: float = param(
        math.radians(45.0), unit="rad", min=0.01, max=math.pi - 0.01,
        doc="smallest angle between the two walls of a corner, 45° (concave: the opening "
            "'angle'; convex: 2π − 'angle')")
    corner_max_angle: float = param(
        math.radians(135.0), unit="rad", min=0.01, max=math.pi - 0.01,
        doc="largest angle between the two walls of a corner, 135° (the band is mirrored "
            "for convex corners: 'angle' in [2π − max, 2π − min])")
    corner_max_gap: float = param(
        0.2, unit="m", min=0.0,
        doc="largest distance from the corner vertex to the facing end of either wall "
            "(the walls must meet: no corner across a gap)")

    # The paper gives the laser noise model (the defaults) but not its segmentation
    # parameters (that part of the text is lost), so the paper preset keeps the defaults.
    PAPER: ClassVar[dict] = {}

    def __post_init__(self) -> None:
        check_section(self, "segmentation")
        if self.corner_min_angle >= self.corner_max_angle:
            raise ValueError(
                "configuration key 'segmentation.corner_min_angle': must be below "
                f"corner_max_angle ({self.corner_max_angle!r}), got {self.corner_min_angle!r}")
        if self.urg_min_range >= self.urg_max_range:
            raise ValueError(
                "configuration key 'segmentation.urg_min_range': must be below "
                f"urg_max_range ({self.urg_max_range!r}), got {self.urg_min_range!r}")
        if self.sick_min_range >= self.sick_max_range:
            raise ValueError(
                "configuration key 'segmentation.sick_min_range': must be below "
                f"sick_max_range ({self.sick_max_range!r}), got {self.sick_min_range!r}")

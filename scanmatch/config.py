"""Parameters of the 2D scan matcher (one frozen dataclass, validated when built)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from scanmatch._params import check_section, param


@dataclass(frozen=True)
class ICPConfig:
    """Scan matching: kiss-icp registration, point-to-line polish, covariance, failure tests."""

    voxel_size: float = param(
        0.5, unit="m", min=0.01,
        doc="kiss-icp voxel edge; must be >= kiss_distance (kiss-icp searches only the 27 "
            "voxels around a point and misses farther correspondences without a warning)")
    max_points_per_voxel: int = param(
        100, unit="points", min=1,
        doc="points kiss-icp keeps per voxel (its spacing is voxel_size / sqrt(this))")
    kiss_distance: float = param(
        0.5, unit="m", min=0.001,
        doc="kiss-icp point-to-point stage: maximum correspondence distance")
    kiss_max_iterations: int = param(
        10, unit="iterations", min=1,
        doc="iteration cap of the kiss-icp stage (it only has to bring the pose within "
            "reach of the point-to-line stages)")
    kiss_max_points: int = param(
        64, unit="points", min=3,
        doc="the kiss-icp stage registers an even subsample of at most this many source "
            "points (its cost grows with points x iterations; the later stages use all)")
    kiss_convergence: float = param(1e-4, unit="", min=0.0,
                                    doc="kiss-icp stops when an update's twist norm is below")
    max_threads: int = param(
        1, unit="threads", min=0,
        doc="threads kiss-icp may use (0 = all); one is as fast for scans of a few hundred "
            "points (examples/bench_scanmatch.py)")
    coarse_distance: float = param(
        0.2, unit="m", min=0.001,
        doc="first point-to-line stage (no residual gate): a source point pairs with its "
            "nearest target point within this (skipped unless above fine_distance)")
    fine_distance: float = param(
        0.1, unit="m", min=0.001,
        doc="final point-to-line stage (gated): a source point pairs with its nearest "
            "target point within this")
    residual_gate: float = param(
        3.0, unit="sigma", min=1.0,
        doc="point-to-line stage: residuals beyond this many robust sigmas are outliers")
    min_residual_gate: float = param(
        0.01, unit="m", min=0.0,
        doc="point-to-line stage: the outlier gate is never tighter than this")
    gn_max_iterations: int = param(10, unit="iterations", min=1,
                                   doc="cap of the point-to-line Gauss-Newton iterations")
    gn_tolerance: float = param(
        1e-4, unit="m|rad", min=0.0,
        doc="point-to-line Gauss-Newton has converged when a step is below this (m and rad)")
    normal_neighbors: int = param(
        20, unit="points", min=3,
        doc="target points (including itself) in the local line fit that gives a normal")
    normal_radius: float = param(
        0.2, unit="m", min=0.001,
        doc="neighbours of the local line fit lie within this of the target point")
    max_line_flatness: float = param(
        0.1, unit="", min=0.0, max=1.0,
        doc="a local fit is a line when its smallest/largest scatter eigenvalue is below this")
    target_noise: str = param(
        "estimate", unit="", choices=("estimate", "same", "none"),
        doc="covariance: target noise from its own line-fit scatter ('estimate'), equal to "
            "the source's ('same'), or ignored ('none' = plain Hessian, over-confident)")
    noise_model: str = param(
        "range", unit="", choices=("range", "isotropic"),
        doc="covariance: point noise along the beam from the source origin ('range', a "
            "laser) or the same in every direction ('isotropic')")
    sigma_floor: float = param(
        0.001, unit="m", min=0.0,
        doc="covariance: the residual noise std is never taken below this")
    covariance_floor_xy: float = param(1e-4, unit="m", min=0.0,
                                       doc="covariance: std added to x and y")
    covariance_floor_theta: float = param(1e-4, unit="rad", min=0.0,
                                          doc="covariance: std added to the heading")
    min_points: int = param(
        25, unit="points", min=4,
        doc="failure 'too_few_points' below this many source, target or inlier points")
    max_correction_xy: float = param(
        0.3, unit="m", min=0.0,
        doc="failure 'large_correction' when the result moves farther from the initial guess")
    max_correction_theta: float = param(
        math.radians(10.0), unit="rad", min=0.0,
        doc="failure 'large_correction' when the result turns farther from the initial guess")
    min_inlier_ratio: float = param(
        0.5, unit="", min=0.0, max=1.0,
        doc="failure 'low_inlier_ratio' when fewer source points have a correspondence")
    degenerate_eigenvalue: float = param(
        0.01, unit="", min=0.0,
        doc="failure 'degenerate' when the smallest eigenvalue of the normalised point-to-line "
            "information per point is below (translation with the rotation free, rotation "
            "with the translation free over the squared extent; a straight wall ~0, an L "
            "corner 1/8)")

    # The paper's refinement (eq. 17) names ICP without settings of its own to copy.
    PAPER: ClassVar[dict] = {}

    def __post_init__(self) -> None:
        check_section(self)
        if self.kiss_distance > self.voxel_size:
            raise ValueError(
                f"configuration key 'kiss_distance': {self.kiss_distance!r} m exceeds "
                f"voxel_size {self.voxel_size!r} m; kiss-icp searches only the 27 voxels "
                "around a point and would silently miss farther correspondences")

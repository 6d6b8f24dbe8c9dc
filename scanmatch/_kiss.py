"""The one place that touches kiss-icp: a 2D adapter over its voxel map and registration.

kiss-icp is a 3D point-to-point ICP (PRBonn). Our points are planar, so they are embedded
at z = 0 and the 3D result is projected back to SE(2) after checking that z, roll and
pitch stayed (numerically) zero. What kiss-icp does not report — whether it found any
correspondence, whether the result is planar, a 2D pose — this adapter adds.

Pitfall (docs/method.md step 6): kiss-icp looks for the nearest neighbour of a point only in the
27 voxels around the point's own voxel. A neighbour farther than one voxel size may lie
outside them, so with ``max_correspondence_distance > voxel_size`` correspondences are
silently lost and the registration stops short. This adapter does not forbid it (the
tests show the failure through it); :class:`scanmatch.config.ICPConfig` does.
"""

from __future__ import annotations

import numpy as np
from kiss_icp.pybind import kiss_icp_pybind as _kiss

from scanmatch._se2 import pose_from_matrix, pose_to_matrix

# How far from planar a 3D result may be before it is reported (m, rad): kiss-icp solves
# the out-of-plane block with all residuals zero, so anything beyond rounding is a fault.
OUT_OF_PLANE_TOLERANCE = 1e-6


def _embed(points: np.ndarray) -> object:
    """``(N, 2)`` points as kiss-icp's vector of 3D points at z = 0."""
    points = np.asarray(points, dtype=np.float64)
    xyz = np.zeros((len(points), 3))
    xyz[:, :2] = points
    return _kiss._Vector3dVector(xyz)


class KissVoxelMap:
    """A kiss-icp voxel hash map of 2D points (stored at z = 0).

    Args:
        voxel_size: edge of a voxel, m. Correspondences are searched only in the 27
            voxels around a point, so it bounds the usable correspondence distance.
        max_points_per_voxel: points a voxel keeps; kiss-icp also drops a new point
            closer than ``voxel_size / sqrt(max_points_per_voxel)`` to one already kept.
        max_distance: points farther than this from the origin given to
            :meth:`remove_far_points` are dropped, m.
    """

    def __init__(self, voxel_size: float, max_points_per_voxel: int,
                 max_distance: float = 1.0e6) -> None:
        self.voxel_size = float(voxel_size)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.max_distance = float(max_distance)
        self._map = _kiss._VoxelHashMap(
            voxel_size=self.voxel_size,
            max_distance=self.max_distance,
            max_points_per_voxel=self.max_points_per_voxel,
        )

    def add_points(self, points: np.ndarray) -> None:
        """Add ``(N, 2)`` points given in the map's frame, m."""
        if len(points):
            self._map._add_points(_embed(points))

    def remove_far_points(self, origin: np.ndarray) -> None:
        """Drop voxels farther than ``max_distance`` from ``origin`` ``(2,)`` (map frame, m)."""
        self._map._remove_far_away_points(np.array([origin[0], origin[1], 0.0]))

    def clear(self) -> None:
        """Remove every point."""
        self._map._clear()

    def is_empty(self) -> bool:
        """True when the map holds no point."""
        return bool(self._map._empty())

    def points(self) -> np.ndarray:
        """The stored points as ``(M, 2)`` in the map's frame, m."""
        cloud = np.asarray(self._map._point_cloud())
        if cloud.size == 0:
            return np.zeros((0, 2))
        return np.ascontiguousarray(cloud[:, :2])


class KissRegistration:
    """kiss-icp point-to-point registration (robust Geman-McClure kernel), planar.

    Args:
        max_iterations: iteration cap of one call.
        convergence: kiss-icp stops when the norm of an update's twist is below this.
        max_threads: threads kiss-icp may use (0 = all cores); set it explicitly.
    """

    def __init__(self, max_iterations: int, convergence: float, max_threads: int) -> None:
        self._registration = _kiss._Registration(
            max_num_iterations=int(max_iterations),
            convergence_criterion=float(convergence),
            max_num_threads=int(max_threads),
        )

    def align(self, source: np.ndarray, voxel_map: KissVoxelMap, initial_guess: np.ndarray,
              max_correspondence_distance: float, kernel: float
              ) -> tuple[np.ndarray, str | None]:
        """Register ``source`` ``(N, 2)`` onto ``voxel_map`` starting from ``initial_guess``.

        Args:
            source: points in the source frame, m.
            voxel_map: the target points, in the target frame.
            initial_guess: ``(3,)`` pose ``(x, y, theta)`` mapping source into target frame.
            max_correspondence_distance: nearest neighbours farther than this are ignored, m
                (only effective up to ``voxel_map.voxel_size``, see the module docstring).
            kernel: scale of kiss-icp's Geman-McClure kernel, m.

        Returns:
            ``(pose (3,), failure)``: the registered pose (target ≈ pose ⊕ source) and
            None, or the initial guess and a reason (``"empty_target"``,
            ``"registration_failed"`` for a non-finite result, ``"out_of_plane"``).
        """
        guess = np.asarray(initial_guess, dtype=float)
        if voxel_map.is_empty():
            return guess.copy(), "empty_target"
        matrix = np.asarray(self._registration._align_points_to_map(
            points=_embed(source),
            voxel_map=voxel_map._map,
            initial_guess=pose_to_matrix(guess),
            max_correspondance_distance=float(max_correspondence_distance),
            kernel=float(kernel),
        ))
        if not np.all(np.isfinite(matrix)):
            return guess.copy(), "registration_failed"
        out_of_plane = max(abs(matrix[2, 3]), abs(matrix[2, 0]), abs(matrix[2, 1]),
                           abs(matrix[0, 2]), abs(matrix[1, 2]))
        if out_of_plane > OUT_OF_PLANE_TOLERANCE:
            return guess.copy(), "out_of_plane"
        return pose_from_matrix(matrix), None

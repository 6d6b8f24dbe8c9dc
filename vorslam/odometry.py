"""Laser odometry: each scan registered against a voxel map of the recent scans
(docs/method.md step 1).

The prediction source ``predict_source = "scanmatch"``: a :class:`LaserOdometry` keeps a
kiss-icp voxel map of the last scans within ``map_radius`` of the robot, in an odometry
frame of its own (the robot's first pose is its origin), and registers each new scan
against it with :mod:`scanmatch`:

1. initial guess: the previous pose composed with the wheel-odometry increment, or with
   the previous laser increment (constant velocity) when the log has no odometry;
2. single start, coarse to fine: kiss-icp with correspondences within ``kiss_distance``,
   then point-to-line within ``coarse_distance`` and, gated, ``fine_distance``;
3. only when the alignment cost stays poor (real logs' odometry heading is biased by several
   degrees per metre and 1°-spaced beams trap point-to-point ICP in a local minimum): a
   multi-start heading search, ±``multistart_half_width`` in ``multistart_step`` steps,
   then ±``multistart_wide_half_width`` if the cost is still poor; the lowest cost wins;
4. a registration farther from a wheel-odometry guess than that odometry can err by
   (``max_guess_error_xy``; in heading ``max_guess_error_theta``, or
   ``max_guess_error_theta_per_turn`` of the wheels' own turn when larger: wheels err most
   when they turn fast) is refused, and the guess kept;
5. the increment ``⊖x_{k-1} ⊕ x_k`` in the previous robot frame: the registration fused
   with the guess by their covariances (``motion_prior``; the guess decides along what the
   scan leaves unconstrained), and its covariance: the fused one scaled by
   ``covariance_scale`` (calibrated on the MIT CSAIL log against its corrected poses: the
   point-to-line covariance ignores the real scans' systematic errors) plus a floor that
   grows with the motion. It feeds the EKF's process noise.

The scan then joins the map when the robot moved ``keyframe_distance`` or turned
``keyframe_angle`` since the last scan that did (so a robot standing still neither
grows the map nor rebuilds the registration target); a scan whose registration failed
joins only after ``failed_keyframe_distance`` (so a scan placed by a biased guess does not
spoil the map the next scans register against).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scanmatch import ICPConfig, KissVoxelMap, MatchResult, Target, match_target, screen_starts
from vorslam.chi2 import chi2_ppf
from vorslam.geometry import compose, relative, rotation, transform_points, wrap_angle
from vorslam.params import param

UNCONSTRAINED_VARIANCE = 1.0e4
"""Variance (m², rad²) given to the direction a degenerate registration leaves free, so
that the fusion with the guess takes the guess's value along it."""


@dataclass(frozen=True)
class LaserOdometryConfig:
    """Laser odometry: scan-to-map registration with a multi-start heading search, checked
    against the wheel odometry's guess by a gate that grows with its turn."""

    max_scan_points: int = param(
        200, unit="points", min=10,
        doc="a scan with more points is registered by an even subsample of this many (the "
            "map still receives all of them)")
    map_radius: float = param(15.0, unit="m", min=1.0,
                              doc="map points farther than this from the robot are dropped")
    map_keyframes: int = param(
        10, unit="scans", min=0,
        doc="the map holds the last this many keyframe scans (0 = all within map_radius)")
    map_voxel_size: float = param(
        1.0, unit="m", min=0.05,
        doc="voxel of the kiss-icp map of recent scans; must be >= kiss_distance (kiss-icp "
            "searches only the 27 voxels around a point)")
    map_resolution: float = param(
        0.05, unit="m", min=0.005,
        doc="spacing of the map points (kiss-icp keeps (voxel / resolution)^2 per voxel)")
    keyframe_distance: float = param(0.1, unit="m", min=0.0,
                                     doc="a scan joins the map after the robot moved this far")
    keyframe_angle: float = param(math.radians(3.0), unit="rad", min=0.0,
                                  doc="... or turned this much since the last scan that did")
    failed_keyframe_distance: float = param(
        1.5, unit="m", min=0.0,
        doc="a scan whose registration failed (placed by the guess) joins the map only "
            "after the robot moved this far from the last keyframe")
    kiss_distance: float = param(1.0, unit="m", min=0.01,
                                 doc="kiss-icp stage: maximum correspondence distance")
    coarse_distance: float = param(0.3, unit="m", min=0.01,
                                   doc="first, ungated point-to-line stage: correspondence "
                                       "distance (skipped when not above fine_distance)")
    fine_distance: float = param(0.3, unit="m", min=0.01,
                                 doc="final, gated point-to-line stage: correspondence distance")
    normal_radius: float = param(
        0.6, unit="m", min=0.01,
        doc="map lines are fitted to the neighbours within this (1° beams are 0.17 m apart "
            "at 10 m)")
    normal_neighbors: int = param(12, unit="points", min=3,
                                  doc="map points in one local line fit")
    max_threads: int = param(
        1, unit="threads", min=0,
        doc="threads kiss-icp may use (0 = all); one is as fast for scans of a few hundred "
            "points (examples/bench_scanmatch.py)")
    gn_max_iterations: int = param(15, unit="iterations", min=1,
                                   doc="cap of each point-to-line Gauss-Newton stage")
    gn_tolerance: float = param(1e-4, unit="m|rad", min=0.0,
                                doc="point-to-line stages converge when a step is below this")
    min_points: int = param(20, unit="points", min=4,
                            doc="a registration with fewer scan, map or inlier points fails")
    min_inlier_ratio: float = param(
        0.25, unit="", min=0.0, max=1.0,
        doc="a registration pairing fewer of the scan's points fails (scans 1 m apart in a "
            "cluttered lab share half their points or less)")
    max_line_flatness: float = param(
        0.1, unit="", min=0.0, max=1.0,
        doc="map lines: a neighbourhood is a line when its scatter eigenvalue ratio is below")
    max_correction_xy: float = param(
        0.5, unit="m", min=0.0,
        doc="a start whose result moves farther from its own initial guess fails (it slid "
            "into another minimum)")
    max_correction_theta: float = param(
        math.radians(10.0), unit="rad", min=0.0,
        doc="a start whose result turns farther from its own initial guess fails")
    max_guess_error_xy: float = param(
        0.3, unit="m", min=0.0,
        doc="the chosen registration may differ from the odometry guess by at most this "
            "(wheel odometry errs by 0.13 m p95 per Intel step), else the guess is kept")
    max_guess_error_theta: float = param(
        math.radians(12.0), unit="rad", min=0.0,
        doc="... and turn at most this from it (Intel odometry: up to 10.6 degrees per step)")
    max_guess_error_theta_per_turn: float = param(
        0.0, unit="rad/rad", min=0.0,
        doc="... or this fraction of the odometry's own turn in the step when that is "
            "larger: wheel odometry errs most in heading when it turns fast (MIT CSAIL: "
            "12-19 degrees on steps the wheels call a 27-33 degree turn), and a right "
            "registration refused there leaves the step the wheels' wrong heading (0 = the "
            "fixed bound only; 0.7 halves CSAIL's rotational error but flips the loop "
            "world's seed-7 run of tests/test_loops_slam.py, so it is off by default; over "
            "that world's seeds 0-5 and 7 (paper noise, laser odometry, nn) the final ATE "
            "goes from 1.45 to 1.10 m mean, better on seeds 2 and 4, worse on seed 7 only "
            "(0.122 -> 0.328 m); with max_guess_slide_xy = 0.5 as well 0.56 m, seed 7 at "
            "0.152 m, but that slide ends the whole Intel log at 0.157 m)")
    max_guess_slide_xy: float = param(
        0.0, unit="m", min=0.0,
        doc="0 (default): a degenerate registration (a corridor) beyond max_guess_error_xy "
            "from the guess fails the step. Above 0, one that is good in itself and agrees "
            "with the guess where it is constrained may slide along its free direction up "
            "to this and still be used, that direction taken from the guess (1.0 m: the "
            "loop world's plain corridors slid good fits 0.3-0.74 m, the arched corridor's "
            "bays repeat every ~2.2 m). Off by default: on Freiburg 079 one marginal fit "
            "(cost 0.496, slid 0.97 m while turning in place) was accepted 3 degrees off "
            "and the run ended 0.45 m off instead of 0.038 m; with max_slide_cost it is "
            "unchanged there (0.0383 m) and the loop world with the paper's odometry noise "
            "(seeds 0-5, nn) ends at 0.63 m mean against 1.67 m, but the whole Intel log "
            "ends at 0.158 m against 0.0201 m, MIT CSAIL's third perturbed copy at 0.0383 "
            "against 0.0329 m and Intel 910 at 0.0181 against 0.0174 m")
    max_slide_cost: float = param(
        0.25, unit="", min=0.0, max=1.0,
        doc="a slide (max_guess_slide_xy) is used only from a registration whose alignment "
            "cost (about the fraction of unmatched points) is at most this: Freiburg 079's "
            "wrong slide left half its points unmatched (0.496)")
    multistart_cost: float = param(
        0.5, unit="", min=0.0, max=1.0,
        doc="run the multi-start heading search when the single start's alignment cost "
            "(scanmatch MatchResult.cost: about the fraction of unmatched points) is above")
    multistart_half_width: float = param(math.radians(12.0), unit="rad", min=0.0,
                                         doc="multi-start: headings tried each side of the guess")
    multistart_step: float = param(math.radians(4.0), unit="rad", min=math.radians(0.1),
                                   doc="multi-start: spacing of the headings tried")
    multistart_refine: int = param(
        2, unit="starts", min=1,
        doc="multi-start: headings (ranked by a cheap kiss-icp alignment) fully registered")
    multistart_wide_half_width: float = param(
        math.radians(30.0), unit="rad", min=0.0,
        doc="multi-start: wider search when the cost is still poor (0 = none)")
    motion_prior: bool = param(
        True, unit="",
        doc="fuse the registration with the initial guess (wheel odometry or constant "
            "velocity) by their covariances, so that along a weakly constrained direction "
            "(a corridor) the guess decides; without it a degenerate registration is "
            "rejected")
    odometry_sigma_xy: float = param(0.05, unit="m", min=0.0,
                                     doc="odometry prior: translation std per step")
    odometry_sigma_xy_per_metre: float = param(0.1, unit="m/m", min=0.0,
                                               doc="odometry prior: translation std per metre")
    odometry_sigma_theta: float = param(math.radians(2.0), unit="rad", min=0.0,
                                        doc="odometry prior: heading std per step")
    odometry_sigma_theta_per_metre: float = param(
        math.radians(3.0), unit="rad/m", min=0.0,
        doc="odometry prior: heading std per metre (real logs' heading bias)")
    covariance_scale: float = param(
        6.0, unit="", min=0.0,
        doc="the increment's covariance is the fused registration covariance times this: "
            "199 increments of the MIT CSAIL log against its corrected poses gave a median "
            "NEES of 2.3 with 6 (chi-square(3) median 2.37; 5.6 with 1)")
    floor_xy: float = param(0.002, unit="m", min=0.0,
                            doc="std added to each increment's x and y")
    floor_theta: float = param(math.radians(0.1), unit="rad", min=0.0,
                               doc="std added to each increment's heading")
    floor_per_metre: float = param(0.01, unit="m/m", min=0.0,
                                   doc="translation std added per metre of the increment")
    floor_theta_per_metre: float = param(math.radians(0.2), unit="rad/m", min=0.0,
                                         doc="heading std added per metre of the increment")
    failure_sigma_xy: float = param(
        0.1, unit="m", min=0.0,
        doc="when every start fails the guess is used, with this std per metre plus floor_xy")
    failure_sigma_theta: float = param(
        math.radians(5.0), unit="rad", min=0.0,
        doc="... and this heading std per step (plus floor_theta)")

    # Laser odometry is beyond the paper (its prediction is wheel odometry); the pipeline's
    # predict_source switches it off in the paper preset.
    PAPER = {}

    def __post_init__(self) -> None:
        if self.kiss_distance > self.map_voxel_size:
            raise ValueError(
                f"odometry.kiss_distance {self.kiss_distance!r} m exceeds map_voxel_size "
                f"{self.map_voxel_size!r} m: kiss-icp searches only the 27 voxels around a "
                "point and would silently miss farther correspondences")
        if self.map_resolution > self.map_voxel_size:
            raise ValueError("odometry.map_resolution must not exceed map_voxel_size")

    def icp_config(self) -> ICPConfig:
        """The scan matcher's parameters for scan-to-map registration."""
        per_voxel = int(math.ceil((self.map_voxel_size / self.map_resolution) ** 2))
        return ICPConfig(
            voxel_size=self.map_voxel_size, max_points_per_voxel=per_voxel,
            kiss_distance=self.kiss_distance, coarse_distance=self.coarse_distance,
            fine_distance=self.fine_distance, normal_radius=self.normal_radius,
            normal_neighbors=self.normal_neighbors, min_points=self.min_points,
            min_inlier_ratio=self.min_inlier_ratio, max_line_flatness=self.max_line_flatness,
            gn_max_iterations=self.gn_max_iterations, gn_tolerance=self.gn_tolerance,
            max_threads=self.max_threads,
            max_correction_xy=self.max_correction_xy,
            max_correction_theta=self.max_correction_theta)


@dataclass(frozen=True)
class OdometryResult:
    """One laser-odometry step.

    Attributes:
        increment: ``(3,)`` motion ``⊖x_{k-1} ⊕ x_k`` in the previous robot frame (m, rad).
        covariance: ``(3, 3)`` covariance of ``increment`` (symmetric positive definite).
        pose: ``(3,)`` robot pose in the odometry's own frame after the step.
        registration: the chosen registration, or None (first scan).
        multistart: whether the heading search ran.
        starts: registrations run in this step.
        failed: every start failed; ``increment`` is then the initial guess.
        guess: ``"odometry"``, ``"constant_velocity"`` or ``"none"`` (first scan).
    """

    increment: np.ndarray
    covariance: np.ndarray
    pose: np.ndarray
    registration: MatchResult | None
    multistart: bool
    starts: int
    failed: bool
    guess: str


_SLIDE_PROBABILITY = 0.999
"""A degenerate registration off the guess beyond chi-square(3) at this probability, where
it is constrained, is not a slide along its free direction."""

_USABLE = (None, "degenerate")
"""Registration outcomes a step may use. A degenerate one (a corridor) still fixes the
directions it constrains; fused with the motion prior, the prior decides the others."""


class LaserOdometry:
    """Scan-to-map laser odometry (see the module docstring).

    Args:
        config: its parameters.
    """

    def __init__(self, config: LaserOdometryConfig | None = None) -> None:
        self.config = config if config is not None else LaserOdometryConfig()
        self._icp = self.config.icp_config()
        self._map = KissVoxelMap(self._icp.voxel_size, self._icp.max_points_per_voxel,
                                 max_distance=self.config.map_radius)
        self._target: Target | None = None
        self._keyframes: list[np.ndarray] = []
        self.pose = np.zeros(3)
        self._last_increment = np.zeros(3)
        self._keyframe_pose: np.ndarray | None = None
        self.steps = 0
        self.multistart_steps = 0
        self.failed_steps = 0

    def reset(self) -> None:
        """Forget the map and the motion (the next scan starts a new odometry frame)."""
        self.__init__(self.config)

    def step(self, points_robot: np.ndarray, odom_increment: np.ndarray | None = None,
             sensor_origin: np.ndarray | None = None) -> OdometryResult:
        """Register one scan and return the motion since the previous one.

        Args:
            points_robot: ``(N, 2)`` the scan's points in the robot frame, m.
            odom_increment: ``(3,)`` wheel-odometry motion since the previous scan, in the
                previous robot frame (m, rad), or None (constant-velocity guess).
            sensor_origin: ``(2,)`` the laser's position in the robot frame (m), the origin
                of its beams for the range-noise model; default the robot origin.

        Returns:
            The :class:`OdometryResult`.
        """
        points_robot = np.asarray(points_robot, dtype=float).reshape(-1, 2)
        cfg = self.config
        self.steps += 1
        if self._target is None:
            self._insert(points_robot)
            return OdometryResult(increment=np.zeros(3), covariance=self._floor(np.zeros(3)),
                                  pose=self.pose.copy(), registration=None, multistart=False,
                                  starts=0, failed=False, guess="none")

        if odom_increment is not None:
            increment_guess, guess_kind = np.asarray(odom_increment, dtype=float), "odometry"
        else:
            increment_guess, guess_kind = self._last_increment, "constant_velocity"
        guess = compose(self.pose, increment_guess)

        scan = self._subsample(points_robot)
        best = self._register(scan, guess, sensor_origin)
        starts, multistart = 1, False
        if self._poor(best):
            multistart = True
            tried: list[float] = [0.0]
            widths = [cfg.multistart_half_width, cfg.multistart_wide_half_width]
            if guess_kind == "odometry":
                # Beyond what the odometry can err by, a heading would be rejected anyway.
                widths = [min(w, self._heading_allowance(increment_guess)) for w in widths]
            for half_width in widths:
                offsets = [o for o in _headings(half_width, cfg.multistart_step)
                           if all(abs(o - t) > 1e-9 for t in tried)]
                if not offsets:
                    continue
                tried += offsets
                heads = np.tile(guess, (len(offsets), 1))
                heads[:, 2] = wrap_angle(heads[:, 2] + np.array(offsets))
                # Rank the headings by a cheap kiss-icp alignment, refine only the best.
                _, scores = screen_starts(scan, self._target, heads, self._icp)
                for k in np.argsort(-scores)[: cfg.multistart_refine]:
                    candidate = self._register(scan, heads[k], sensor_origin)
                    starts += 1
                    if _better(candidate, best):
                        best = candidate
                if not self._poor(best):
                    break

        usable = best.failure is None or (best.failure == "degenerate" and cfg.motion_prior)
        if multistart:
            self.multistart_steps += 1
        registration_cov = None
        new_pose = guess
        failed = not usable
        slid = False
        if usable:
            candidate = best.pose
            candidate_cov = self._to_previous_frame(best.covariance)
            if best.degenerate:
                # Along the direction the scan leaves (almost) free, the estimate is set by
                # noise and by which points happen to pair, not by what the covariance says:
                # leave that direction to the guess entirely.
                variances, directions = np.linalg.eigh(candidate_cov)
                weak = directions[:, -1]
                candidate_cov = candidate_cov + UNCONSTRAINED_VARIANCE * np.outer(weak, weak)
            registered_cov = candidate_cov
            if cfg.motion_prior:
                candidate, candidate_cov = self._fuse(candidate, candidate_cov,
                                                      increment_guess)
            failed = not self._plausible(best.pose, guess, guess_kind, increment_guess)
            if (failed and cfg.max_guess_slide_xy > 0 and best.degenerate and cfg.motion_prior
                    and guess_kind == "odometry"):
                # A degenerate registration is judged after the fusion when it differs from
                # the guess only along the direction it leaves free (a corridor's axis):
                # the guess decides that direction anyway, and failing the step would
                # throw away the heading and cross-corridor position the walls do fix (a
                # failed step leaves them to the guess's loose covariance). One that is poor
                # in itself (its alignment cost above multistart_cost: after a kidnap the
                # scan slides because it fits nowhere) or also contradicts the guess where
                # it is constrained still fails.
                offset = relative(guess, best.pose)
                slid = (math.hypot(offset[0], offset[1]) <= cfg.max_guess_slide_xy
                        and not self._poor(best) and best.cost <= cfg.max_slide_cost
                        and self._consistent_slide(best.pose,
                                                   cfg.covariance_scale * registered_cov,
                                                   increment_guess)
                        and self._plausible(candidate, guess, guess_kind, increment_guess))
                failed = not slid
            if not failed:
                new_pose, registration_cov = candidate, candidate_cov
        if failed:
            self.failed_steps += 1
        increment = relative(self.pose, new_pose)
        covariance = self._increment_covariance(increment, registration_cov)
        self.pose = new_pose
        self._last_increment = increment
        if self._is_keyframe(failed or slid):
            self._insert(points_robot)
        return OdometryResult(increment=increment, covariance=covariance, pose=self.pose.copy(),
                              registration=best, multistart=multistart, starts=starts,
                              failed=failed, guess=guess_kind)

    # ------------------------------------------------------------------ saving

    def state_dict(self) -> dict[str, np.ndarray]:
        """The odometry's whole state as plain arrays (for ``--save``): its pose and motion,
        the keyframe window and the voxel map's points (in the odometry frame)."""
        sizes = np.array([len(k) for k in self._keyframes], dtype=np.int64)
        keyframes = (np.concatenate(self._keyframes) if self._keyframes
                     else np.zeros((0, 2)))
        return {
            "pose": self.pose.copy(), "last_increment": self._last_increment.copy(),
            "keyframe_pose": (np.full(3, np.nan) if self._keyframe_pose is None
                              else self._keyframe_pose.copy()),
            "keyframes": keyframes, "keyframe_sizes": sizes,
            "map_points": self._map.points(), "has_target": np.array(self._target is not None),
            "counters": np.array([self.steps, self.multistart_steps, self.failed_steps]),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray],
                        config: LaserOdometryConfig | None = None) -> LaserOdometry:
        """Rebuild an odometry saved by :meth:`state_dict` (the voxel map is refilled with
        the saved points, so registrations continue against the same map)."""
        odometry = cls(config)
        odometry.pose = np.asarray(state["pose"], dtype=float).copy()
        odometry._last_increment = np.asarray(state["last_increment"], dtype=float).copy()
        keyframe_pose = np.asarray(state["keyframe_pose"], dtype=float)
        odometry._keyframe_pose = None if np.isnan(keyframe_pose).any() else keyframe_pose.copy()
        sizes = np.asarray(state["keyframe_sizes"], dtype=np.int64)
        points = np.asarray(state["keyframes"], dtype=float).reshape(-1, 2)
        odometry._keyframes = [chunk.copy() for chunk in
                               np.split(points, np.cumsum(sizes)[:-1])] if len(sizes) else []
        odometry._map.add_points(np.asarray(state["map_points"], dtype=float).reshape(-1, 2))
        if bool(state["has_target"]):
            odometry._target = Target.from_voxel_map(odometry._map, odometry._icp)
        odometry.steps, odometry.multistart_steps, odometry.failed_steps = (
            int(v) for v in state["counters"])
        return odometry

    # ------------------------------------------------------------------ internals

    def _register(self, points_robot: np.ndarray, guess: np.ndarray,
                  sensor_origin: np.ndarray | None) -> MatchResult:
        return match_target(points_robot, self._target, guess, self._icp,
                            source_origin=sensor_origin)

    def _subsample(self, points_robot: np.ndarray) -> np.ndarray:
        count = self.config.max_scan_points
        if len(points_robot) <= count:
            return points_robot
        return points_robot[np.linspace(0, len(points_robot) - 1, count).astype(int)]

    def _poor(self, result: MatchResult) -> bool:
        return result.failure not in _USABLE or result.cost > self.config.multistart_cost

    def _plausible(self, pose: np.ndarray, guess: np.ndarray, guess_kind: str,
                   increment_guess: np.ndarray) -> bool:
        """Whether ``pose`` lies within what the guess's own error allows."""
        if guess_kind != "odometry":
            return True
        offset = relative(guess, pose)
        return (math.hypot(offset[0], offset[1]) <= self.config.max_guess_error_xy
                and abs(offset[2]) <= self._heading_allowance(increment_guess))

    def _heading_allowance(self, increment_guess: np.ndarray) -> float:
        """How far (rad) a registration may turn from a wheel-odometry guess whose step is
        ``increment_guess`` ``(3,)``: a fixed bound, or one proportional to its turn when
        that is larger (so steps that turn little keep the fixed bound exactly)."""
        cfg = self.config
        return max(cfg.max_guess_error_theta,
                   cfg.max_guess_error_theta_per_turn * abs(wrap_angle(increment_guess[2])))

    def _is_keyframe(self, failed: bool) -> bool:
        """Whether the scan joins the map: after enough motion, and — so that a scan placed
        by the guess alone does not spoil the map — only if registered, unless the robot
        has moved so far since the last keyframe that the map would not reach."""
        if self._keyframe_pose is None:
            return True
        motion = relative(self._keyframe_pose, self.pose)
        distance = math.hypot(motion[0], motion[1])
        if failed:
            return distance >= self.config.failed_keyframe_distance
        return (distance >= self.config.keyframe_distance
                or abs(motion[2]) >= self.config.keyframe_angle)

    def _insert(self, points_robot: np.ndarray) -> None:
        self._keyframes.append(transform_points(self.pose, points_robot))
        if self.config.map_keyframes and len(self._keyframes) > self.config.map_keyframes:
            # A sliding window: an old scan placed badly leaves the map again, instead of
            # holding its voxels (kiss-icp keeps the first points of a voxel) for good.
            del self._keyframes[0]
            self._map.clear()
            for points in self._keyframes:
                self._map.add_points(points)
        else:
            self._map.add_points(self._keyframes[-1])
        self._map.remove_far_points(self.pose[:2])
        self._target = Target.from_voxel_map(self._map, self._icp)
        # The registrations against it will pair most of its few hundred points: fit all
        # their lines in one call now rather than a batch per iteration (5 % of the
        # odometry's cost on the Intel log; the same lines).
        self._target.ensure_lines(np.arange(len(self._target)))
        self._keyframe_pose = self.pose.copy()

    def _floor(self, increment: np.ndarray) -> np.ndarray:
        cfg = self.config
        distance = math.hypot(increment[0], increment[1])
        sigma_xy = cfg.floor_xy + cfg.floor_per_metre * distance
        sigma_theta = cfg.floor_theta + cfg.floor_theta_per_metre * distance
        return np.diag([sigma_xy**2, sigma_xy**2, sigma_theta**2])

    def _to_previous_frame(self, covariance: np.ndarray) -> np.ndarray:
        """A covariance of the new pose (odometry frame) as one of the increment: the
        increment is that pose seen from the previous one, whose error the map shares."""
        frame = np.eye(3)
        frame[:2, :2] = rotation(-self.pose[2])
        return frame @ covariance @ frame.T

    def _odometry_covariance(self, increment: np.ndarray) -> np.ndarray:
        return guess_covariance(self.config, increment)

    def _consistent_slide(self, pose: np.ndarray, covariance: np.ndarray,
                          odom_increment: np.ndarray) -> bool:
        """Whether a degenerate registration ``pose`` (3,) (odometry frame), with its
        covariance ``(3, 3)`` (previous robot frame, scaled, its free direction inflated),
        agrees with the wheel-odometry increment within chi-square(3, 0.999) of both
        covariances: it differs from the guess only where it leaves the pose free."""
        difference = relative(self.pose, pose) - odom_increment
        difference[2] = wrap_angle(difference[2])
        innovation = covariance + self._odometry_covariance(odom_increment)
        return (float(difference @ np.linalg.solve(innovation, difference))
                <= chi2_ppf(_SLIDE_PROBABILITY, 3))

    def _fuse(self, pose: np.ndarray, covariance: np.ndarray, odom_increment: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Information-weighted fusion of the registered increment with the odometry's."""
        registered = relative(self.pose, pose)
        prior_information = np.linalg.inv(self._odometry_covariance(odom_increment))
        information = np.linalg.inv(covariance)
        fused_cov = np.linalg.inv(prior_information + information)
        difference = registered - odom_increment
        difference[2] = wrap_angle(difference[2])
        fused = odom_increment + fused_cov @ information @ difference
        fused[2] = wrap_angle(fused[2])
        return compose(self.pose, fused), 0.5 * (fused_cov + fused_cov.T)

    def _increment_covariance(self, increment: np.ndarray,
                              registration_cov: np.ndarray | None) -> np.ndarray:
        cfg = self.config
        floor = self._floor(increment)
        if registration_cov is None:
            distance = math.hypot(increment[0], increment[1])
            sigma_xy = cfg.failure_sigma_xy * distance
            return floor + np.diag([sigma_xy**2, sigma_xy**2, cfg.failure_sigma_theta**2])
        cov = cfg.covariance_scale * registration_cov
        return 0.5 * (cov + cov.T) + floor


def guess_covariance(config: LaserOdometryConfig, increment: np.ndarray) -> np.ndarray:
    """``(3, 3)`` covariance the laser odometry gives a wheel-odometry increment ``(3,)``
    (previous robot frame, m, rad) as its prior: the ``odometry_sigma_*`` parameters."""
    distance = math.hypot(increment[0], increment[1])
    sigma_xy = config.odometry_sigma_xy + config.odometry_sigma_xy_per_metre * distance
    sigma_theta = (config.odometry_sigma_theta
                   + config.odometry_sigma_theta_per_metre * distance)
    return np.diag([sigma_xy**2, sigma_xy**2, sigma_theta**2])


def _headings(half_width: float, step: float) -> list[float]:
    """Heading offsets within ±half_width in steps of ``step``, nearest first."""
    count = int(math.floor(half_width / step + 1e-9))
    offsets = [sign * k * step for k in range(1, count + 1) for sign in (1.0, -1.0)]
    return offsets


def _better(candidate: MatchResult, incumbent: MatchResult) -> bool:
    """Usable beats unusable; among usable, the lower alignment cost wins."""
    usable_candidate = candidate.failure in _USABLE
    usable_incumbent = incumbent.failure in _USABLE
    if usable_candidate != usable_incumbent:
        return usable_candidate
    return candidate.cost < incumbent.cost

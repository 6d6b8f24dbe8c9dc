"""Keyframes, place recognition and the pose-graph back end (docs/method.md step 10).

:class:`LoopCloser` receives every processed scan (:meth:`LoopCloser.add_scan`) with its
filtered pose and covariance, its points and the motion since the previous scan:

1. **Keyframes.** The motion is chained since the last keyframe (pose and covariance
   composed increment by increment); after ``keyframe_distance`` or ``keyframe_angle`` the
   scan becomes a keyframe: a node of the pose graph at the given pose, joined to the
   previous keyframe by the chained motion (an odometry edge), its points kept in its own
   frame. A keyframe may be *anchored* to a map feature (its pose in the feature's frame);
   :meth:`LoopCloser.feature_poses_changed` then moves it with the feature's estimate.
2. **Candidates** (at each new keyframe). Old keyframes — made at least
   ``min_separation_steps`` scans and ``min_separation_distance`` metres of path ago — are
   candidates when the robot is predicted within ``search_sigmas`` standard deviations of
   the relative pose plus ``candidate_radius`` of them. The relative pose's covariance is
   the smaller of two conservative bounds (``search_covariance``): propagated along the
   least uncertain path of the pose graph (odometry and accepted loop edges), and the
   caller's pose covariance plus the keyframe's at its creation. The nearest candidate of
   each distinct place (``candidate_gap``) is tried, at most ``max_candidates``.
3. **Registration.** The scan is matched against a submap: the candidate and
   ``submap_keyframes`` chain neighbours each side, in the candidate's frame. A correlative
   search (:mod:`vorslam.loops.search`) over the window ``prediction ± sqrt((search_sigmas
   · σ)² + margin²)`` (capped; σ from the relative covariance times
   ``search_covariance_scale``, or ``search_covariance_scale_laser`` when the caller says
   laser odometry predicts, :attr:`LoopCloser.laser_prediction`) finds the distinct peaks
   of the score; each is ranked by its score times the prior
   ``exp(-prior_weight · d² / 2)`` (``d²``: its squared Mahalanobis distance from the
   prediction), so a look-alike place far from where the
   robot should be loses to the right one. ICP (:mod:`scanmatch`) refines the chosen peak
   and gives the covariance.
4. **Acceptance** only on: a score of at least ``min_score``; no other peak ranked within
   ``max_ambiguity`` of it (look-alike places); with laser odometry, no distinct peak
   scoring more than ``max_score_overturn`` times it by score alone (the prior chose a
   worse-fitting place: the estimate has drifted); a score that drops by more than
   ``1 - max_flatness`` when the scan is shifted by ``flatness_shift`` in any direction
   (else a corridor: ``degenerate``); an ICP that is not degenerate, pairs at least
   ``min_points`` points and ``min_inlier_ratio`` of the scan with an RMS of at most
   ``max_rms``, and stays within ``max_icp_shift`` / ``max_icp_turn`` of the peak
   (``unstable``); a result consistent with the prediction (``consistency_gate``). The
   loop's covariance is the ICP's times ``covariance_scale`` plus a floor.
5. **Back end** (``optimize_on_loop``). The loop edge joins the graph and the graph is
   solved (least squares, then robust, :mod:`vorslam.loops.graph`); a new loop the robust
   solve leaves with a large residual is taken out again (``rejected_by_graph``).

An accepted loop returns a :class:`LoopEvent`; failures are counted by reason in
:attr:`LoopCloser.stats`. :meth:`LoopCloser.smoothed_poses` gives every processed scan's
pose after the back end.
"""

from __future__ import annotations

import heapq
import math
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from scanmatch import ICPConfig, Target, match_target
from vorslam.geometry import (
    compose,
    compose_jacobians,
    compose_with_covariance,
    inverse,
    inverse_jacobian,
    relative,
    relative_jacobians,
    rotation,
    transform_points,
)
from vorslam.loops.config import LoopConfig
from vorslam.loops.graph import LOOP, ODOMETRY, OptimizationResult, PoseGraph
from vorslam.loops.search import LikelihoodField, SearchWindow, correlative_search
from vorslam.odometry import UNCONSTRAINED_VARIANCE

FAILURE_REASONS = ("low_score", "ambiguous", "overturned", "too_few_points", "low_overlap",
                   "high_rms", "degenerate", "unstable", "registration_failed", "inconsistent",
                   "rejected_by_graph")
"""Why a registration attempt was not accepted (``stats["failures"]`` keys; ICP failures
other than degenerate and too few points count as ``registration_failed``)."""

_SUBMAP_CACHE = 2
"""Submaps (and their ICP targets) the closer keeps for repeated attempts."""


@dataclass
class LoopEvent:
    """An accepted loop closure.

    Attributes:
        index: the scan (its index in the log) that closed the loop.
        keyframe: id of the keyframe matched (the best, when several were accepted).
        current_keyframe: id of the keyframe the scan became.
        measured_pose: ``(3,)`` the robot pose in the world frame implied by the match,
            ``x_keyframe ⊕ relative`` (with the keyframe's pose after the back end when it
            ran), m and rad.
        covariance: ``(3, 3)`` its covariance (SPD): the loop's covariance rotated into the
            world frame; the keyframe's own uncertainty and its correlation with the robot
            are not in it, which ``covariance_scale`` inflates for.
        absolute_covariance: ``(3, 3)`` ``covariance`` plus the keyframe's own uncertainty
            (the pose covariance it was made with, carried through the match): the robot's
            world-frame covariance after the loop for a caller without a filter of its own.
        relative: ``(3,)`` the scan's pose in the keyframe's frame.
        relative_cov: ``(3, 3)`` its covariance (ICP's × covariance_scale + floor; SPD).
        registration_cov: ``(3, 3)`` the ICP covariance before inflation.
        corrections: after the back end, per keyframe id the world-frame correction ``Δ``
            with ``new = Δ ⊕ old``; None when it did not run.
        optimized_pose: ``(3,)`` the current keyframe's pose after the back end, or None.
        inliers: ICP point-to-line pairs; inlier_ratio: their fraction of the scan.
        rms: RMS point-to-line residual, m.
        score: correlative search score; ambiguity: the competitor's score ratio.
        innovation_chi2: squared Mahalanobis distance of the match from the prediction.
        accepted_keyframes: every keyframe matched by this scan.
        optimization: the back end's :class:`~vorslam.loops.graph.OptimizationResult`.
    """

    index: int
    keyframe: int
    current_keyframe: int
    measured_pose: np.ndarray
    covariance: np.ndarray
    absolute_covariance: np.ndarray
    relative: np.ndarray
    relative_cov: np.ndarray
    registration_cov: np.ndarray
    inliers: int
    inlier_ratio: float
    rms: float
    score: float
    ambiguity: float
    innovation_chi2: float
    accepted_keyframes: tuple[int, ...] = ()
    corrections: dict[int, np.ndarray] | None = None
    optimized_pose: np.ndarray | None = None
    optimization: OptimizationResult | None = None


@dataclass
class _Keyframe:
    index: int                      # scan index
    points_robot: np.ndarray        # (N, 2) its points, robot frame
    pose_cov: np.ndarray            # (3, 3) the caller's pose covariance when it was made
    path_length: float              # m of path from the first scan
    anchor_id: int = -1             # feature it is anchored to (-1: none)
    anchor_pose: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class _Attempt:
    keyframe: int
    relative: np.ndarray
    relative_cov: np.ndarray
    registration_cov: np.ndarray
    inliers: int
    inlier_ratio: float
    rms: float
    score: float
    ambiguity: float
    innovation_chi2: float
    current: int = -1               # the current keyframe the scan was matched from
    score_ambiguity: float = 0.0    # the best distinct competitor's score over the chosen's


@dataclass(frozen=True)
class _Tree:
    """Poses ``(M, 3)`` and covariances ``(M, 3, 3)`` of graph nodes ``(M,)`` in the frame
    of node ``source`` (least uncertain paths)."""

    source: int
    nodes: np.ndarray
    poses: np.ndarray
    covariances: np.ndarray


def _spd(matrix: np.ndarray) -> np.ndarray:
    return 0.5 * (matrix + matrix.T)


def voxel_subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per ``voxel`` × ``voxel`` cell of ``(N, 2)`` points; order kept."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    if voxel <= 0.0 or len(points) == 0:
        return points
    cells = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return points[np.sort(first)]


def even_subsample(points: np.ndarray, count: int) -> np.ndarray:
    """At most ``count`` rows of ``points``, evenly spread over their order."""
    if len(points) <= count:
        return points
    return points[np.linspace(0, len(points) - 1, count).astype(int)]


def relative_covariance(pose_a: np.ndarray, cov_a: np.ndarray, pose_b: np.ndarray,
                        cov_b: np.ndarray) -> np.ndarray:
    """Covariance ``(3, 3)`` of ``⊖a ⊕ b`` for independent world poses ``a``, ``b`` ``(3,)``
    with covariances ``(3, 3)`` (an upper bound when they are positively correlated)."""
    jac_a, jac_b = relative_jacobians(pose_a, pose_b)
    return _spd(jac_a @ cov_a @ jac_a.T + jac_b @ cov_b @ jac_b.T)


class LoopBackEnd(Protocol):
    """What the loop closer needs of a back end that solves its loops."""

    def close_loops(self, loops: list[tuple[int, int, np.ndarray, np.ndarray]]
                    ) -> list[bool]:
        """Add loops ``(scan a, scan b, b in a's frame (3,), covariance (3, 3))``, solve;
        per loop whether it was kept."""
        ...

    def scan_pose(self, scan_index: int) -> np.ndarray:
        """The current world pose ``(3,)`` of a processed scan."""
        ...

    def add_registration(self, scan_a: int, scan_b: int, relative: np.ndarray,
                         covariance: np.ndarray) -> None:
        """Add scan ``b``'s pose in scan ``a``'s frame ``(3,)`` measured by registration,
        covariance ``(3, 3)``."""
        ...


class LoopCloser:
    """Keyframes, place recognition and the pose-graph back end (see the module docstring).

    Args:
        config: loop-closure parameters.
        icp_config: the scan matcher's parameters for the final registration (default
            :meth:`LoopConfig.icp_config`).
    """

    def __init__(self, config: LoopConfig | None = None,
                 icp_config: ICPConfig | None = None) -> None:
        self.config = config if config is not None else LoopConfig()
        self.icp_config = icp_config if icp_config is not None else self.config.icp_config()
        self.graph = PoseGraph(self.config.robust_kernel, self.config.kernel_scale)
        self._keyframes: list[_Keyframe] = []
        self._edge_cov: list[np.ndarray] = []        # covariance of every graph edge
        self._adjacent: list[list[tuple[int, int]]] = []   # per node: (neighbour, edge)
        # Per processed scan: its keyframe, its pose in that keyframe's frame, the motion
        # measure since that keyframe (for interpolating corrections).
        self._scan_index: list[int] = []
        self._scan_keyframe: list[int] = []
        self._scan_relative: list[np.ndarray] = []
        self._scan_motion: list[float] = []
        self._segment_motion: list[float] = []        # per keyframe: motion to the next
        self._chain_pose = np.zeros(3)
        self._chain_cov = np.zeros((3, 3))
        self._chain_motion = 0.0
        self._path_length = 0.0
        self._tree: _Tree | None = None               # cache of _tree_for
        # Cache of _cached_submap (not part of the state: it only saves work).
        self._submaps: OrderedDict[tuple, list] = OrderedDict()
        self._edge_cov_reversed: dict[int, np.ndarray] = {}   # cache of _reversed_edge_cov
        self._counts = {"scans": 0, "keyframes": 0, "candidates": 0, "attempted": 0,
                        "accepted": 0, "events": 0, "optimizations": 0,
                        "keyframe_registrations": 0, "keyframe_registrations_failed": 0,
                        "joins_pending": 0, "joins_confirmed": 0, "joins_conflicting": 0,
                        "joins_unconfirmed": 0, "joins_ambiguous": 0}
        self._failures = {reason: 0 for reason in FAILURE_REASONS}
        # The run's factor graph (vorslam.backend.GraphBackend) when it has one: it then
        # solves the loops and the keyframes take its poses; not part of the state.
        self.back_end: LoopBackEnd | None = None
        # Whether a new keyframe is registered against the previous one for the back end
        # (set by the caller: only when its motion does not come from the laser already).
        self.register_keyframes = False
        # Whether laser odometry predicts the motion the closer is given (set by the caller):
        # its per-step covariance misses its biases, so the windows are wider
        # (search_covariance_scale_laser) and a prior from it may not overturn the score
        # (max_score_overturn).
        self.laser_prediction = False
        # Which map component (vorslam.recovery: segments tied by joins) a scan index belongs
        # to, set by a caller whose map has segments; loops between two components wait in
        # _pending_joins until confirmed (join_confirmations).
        self.component_of: Callable[[int], int] | None = None
        self._pending_joins: list[_Attempt] = []

    # ------------------------------------------------------------------ public API

    def sync_keyframe_poses(self) -> None:
        """Set every keyframe's pose from the back end's estimate of its scan."""
        if self.back_end is None:
            return
        for node, keyframe in enumerate(self._keyframes):
            self.graph.set_pose(node, self.back_end.scan_pose(keyframe.index))
        self._tree = None

    @property
    def num_keyframes(self) -> int:
        """Keyframes made so far."""
        return len(self._keyframes)

    @property
    def covariance_scale(self) -> float:
        """The factor on a relative covariance before it sizes a search window."""
        cfg = self.config
        return (cfg.search_covariance_scale_laser if self.laser_prediction
                else cfg.search_covariance_scale)

    def keyframe_poses(self) -> np.ndarray:
        """``(K, 3)`` keyframe poses, world frame (after the back end when it ran)."""
        return self.graph.poses.copy()

    def keyframe_anchor(self, keyframe: int) -> tuple[int, np.ndarray]:
        """The feature id keyframe ``keyframe`` is anchored to (-1: none) and its pose
        ``(3,)`` in that feature's frame."""
        kf = self._keyframes[keyframe]
        return kf.anchor_id, kf.anchor_pose.copy()

    def remap_anchor(self, duplicate: int, survivor: int) -> int:
        """Keyframes anchored to feature ``duplicate``, which became one with ``survivor``
        (fusion, map joining: the identity imposed, so the two frames coincide), are
        anchored to ``survivor`` with the same pose in its frame. Returns how many."""
        moved = 0
        for keyframe in self._keyframes:
            if keyframe.anchor_id == duplicate:
                keyframe.anchor_id = int(survivor)
                moved += 1
        return moved

    def keyframe_scan_indices(self) -> np.ndarray:
        """``(K,)`` the scan index each keyframe was made from."""
        return np.array([kf.index for kf in self._keyframes], dtype=int)

    @property
    def stats(self) -> dict:
        """Counts for ``summary.json``: ``attempted``, ``accepted`` (registrations), the
        ``failures`` by reason, and ``scans``, ``keyframes``, ``candidates``, ``events``,
        ``optimizations``; ``succeeded`` = ``accepted`` (the shape of the other
        registration counts)."""
        out = dict(self._counts)
        out["succeeded"] = out["accepted"]
        out["failures"] = {k: v for k, v in self._failures.items() if v}
        return out

    def add_scan(self, index: int, pose_world: np.ndarray, pose_cov: np.ndarray,
                 points_robot: np.ndarray, increment: np.ndarray, increment_cov: np.ndarray,
                 anchor: tuple[int, np.ndarray] | None = None,
                 sensor_origin: np.ndarray | None = None) -> LoopEvent | None:
        """Take one processed scan; returns a :class:`LoopEvent` when it closed a loop.

        Args:
            index: the scan's index in the log (increasing).
            pose_world: ``(3,)`` its filtered pose, world frame (m, rad).
            pose_cov: ``(3, 3)`` that pose's covariance.
            points_robot: ``(N, 2)`` its points, robot frame (m).
            increment: ``(3,)`` the motion since the previous processed scan, in that scan's
                robot frame (ignored for the first scan).
            increment_cov: ``(3, 3)`` its covariance (SPD).
            anchor: ``(feature id, (3,) the scan pose in that feature's frame)`` of the
                nearest map feature, or None; kept if the scan becomes a keyframe.
            sensor_origin: ``(2,)`` the laser's position in the robot frame (range-noise
                model of the registration); default the robot origin.
        """
        cfg = self.config
        pose_world = np.asarray(pose_world, dtype=float).reshape(3)
        pose_cov = _spd(np.asarray(pose_cov, dtype=float).reshape(3, 3))
        points_robot = np.asarray(points_robot, dtype=float).reshape(-1, 2)
        self._counts["scans"] += 1
        if self._scan_index and index <= self._scan_index[-1]:
            raise ValueError(f"scan index {index} after {self._scan_index[-1]}: indices must "
                             "increase")
        if not self._keyframes:
            self._make_keyframe(index, pose_world, pose_cov, points_robot, anchor)
            return None

        increment = np.asarray(increment, dtype=float).reshape(3)
        increment_cov = _spd(np.asarray(increment_cov, dtype=float).reshape(3, 3))
        self._chain_pose, chain_cov = compose_with_covariance(
            self._chain_pose, self._chain_cov, increment, increment_cov)
        self._chain_cov = _spd(chain_cov)
        step = math.hypot(increment[0], increment[1])
        self._path_length += step
        self._chain_motion += step + abs(float(increment[2])) * (cfg.keyframe_distance
                                                                 / cfg.keyframe_angle)
        is_keyframe = (math.hypot(self._chain_pose[0], self._chain_pose[1])
                       >= cfg.keyframe_distance
                       or abs(self._chain_pose[2]) >= cfg.keyframe_angle)
        if not is_keyframe:
            self._record_scan(index, len(self._keyframes) - 1, self._chain_pose,
                              self._chain_motion)
            return None

        previous = len(self._keyframes) - 1
        self._segment_motion[previous] = self._chain_motion
        chained, chained_cov = self._chain_pose, self._chain_cov
        current = self._make_keyframe(index, pose_world, pose_cov, points_robot, anchor)
        self._add_edge(previous, current, chained, chained_cov, ODOMETRY)
        if self.back_end is not None and self.register_keyframes:
            self._register_to_previous(previous, current, chained, chained_cov,
                                       sensor_origin)
        if not cfg.enabled:
            return None
        return self._close_loops(current, pose_cov, sensor_origin)

    def feature_poses_changed(self, lookup: Callable[[int], np.ndarray | None]) -> None:
        """Move the keyframes anchored to features with the features' current estimates.

        Args:
            lookup: feature id -> its ``(3,)`` world pose, or None when the feature is gone
                (the keyframe then keeps its last pose).
        """
        for node, keyframe in enumerate(self._keyframes):
            if keyframe.anchor_id < 0:
                continue
            feature = lookup(keyframe.anchor_id)
            if feature is None:
                continue
            self.graph.set_pose(node, compose(np.asarray(feature, dtype=float),
                                              keyframe.anchor_pose))
            self._tree = None

    def smoothed_poses(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """The world poses ``(K, 3)`` of processed scans ``indices`` ``(K,)`` after the back end.

        A keyframe takes its graph pose; a scan between keyframes ``k`` and ``k+1`` its
        odometry relative to ``k``, with the part of the graph's correction of the segment
        ``k → k+1`` that its motion measure has covered (linear in the motion; a chain
        without loops gives back exactly the odometry poses). An index that was not
        processed takes the pose of the last processed scan before it.

        Raises:
            ValueError: an index lies before the first processed scan.
        """
        indices = np.asarray(indices, dtype=int).reshape(-1)
        if not self._scan_index:
            raise ValueError("no scan processed yet")
        processed = np.asarray(self._scan_index)
        rows = np.searchsorted(processed, indices, side="right") - 1
        if np.any(rows < 0):
            raise ValueError(f"scan index {int(indices[rows < 0][0])} precedes the first "
                             f"processed scan {int(processed[0])}")
        keyframe = np.asarray(self._scan_keyframe)[rows]
        rel = np.asarray(self._scan_relative).reshape(-1, 3)[rows]
        motion = np.asarray(self._scan_motion)[rows]
        poses_kf = self.graph.poses
        forward = compose(poses_kf[keyframe], rel).reshape(-1, 3)
        out = forward.copy()
        has_next = keyframe + 1 < len(self._keyframes)
        if np.any(has_next):
            k = keyframe[has_next]
            segment = self._odometry_edge_measurements()[k]
            total = np.asarray(self._segment_motion)[k]
            fraction = np.where(total > 0.0, motion[has_next] / np.maximum(total, 1e-12), 0.0)
            fraction = np.clip(fraction, 0.0, 1.0)
            backward = compose(poses_kf[k + 1], relative(segment, rel[has_next]))
            fwd = forward[has_next]
            gap = relative(fwd, backward).reshape(-1, 3)
            out[has_next] = compose(fwd, gap * fraction[:, None])
        return out

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole state as plain numpy arrays (for ``--save``; :meth:`from_state_dict`)."""
        counts = np.array([len(kf.points_robot) for kf in self._keyframes], dtype=np.int64)
        state = self.graph.state_dict()
        state.update({
            "kf_index": np.array([kf.index for kf in self._keyframes], dtype=np.int64),
            "kf_pose_cov": np.array([kf.pose_cov for kf in self._keyframes]).reshape(-1, 3, 3),
            "kf_path_length": np.array([kf.path_length for kf in self._keyframes]),
            "kf_anchor_id": np.array([kf.anchor_id for kf in self._keyframes], dtype=np.int64),
            "kf_anchor_pose": np.array([kf.anchor_pose for kf in self._keyframes]
                                       ).reshape(-1, 3),
            "kf_points": (np.concatenate([kf.points_robot for kf in self._keyframes])
                          if self._keyframes else np.zeros((0, 2))),
            "kf_point_counts": counts,
            "kf_segment_motion": np.array(self._segment_motion),
            "edge_cov": np.array(self._edge_cov).reshape(-1, 3, 3),
            "scan_index": np.array(self._scan_index, dtype=np.int64),
            "scan_keyframe": np.array(self._scan_keyframe, dtype=np.int64),
            "scan_relative": np.array(self._scan_relative).reshape(-1, 3),
            "scan_motion": np.array(self._scan_motion),
            "chain_pose": self._chain_pose.copy(),
            "chain_cov": self._chain_cov.copy(),
            "chain_motion": np.array(self._chain_motion),
            "path_length": np.array(self._path_length),
            "count_names": np.array(list(self._counts)),
            "count_values": np.array(list(self._counts.values()), dtype=np.int64),
            "failure_names": np.array(list(self._failures)),
            "failure_values": np.array(list(self._failures.values()), dtype=np.int64),
        })
        held = self._pending_joins
        state.update({
            "pending_keyframe": np.array([a.keyframe for a in held], dtype=np.int64),
            "pending_current": np.array([a.current for a in held], dtype=np.int64),
            "pending_relative": np.array([a.relative for a in held]).reshape(-1, 3),
            "pending_relative_cov": np.array([a.relative_cov for a in held]).reshape(-1, 3, 3),
            "pending_registration_cov": np.array([a.registration_cov for a in held]
                                                 ).reshape(-1, 3, 3),
            "pending_numbers": np.array([[a.inliers, a.inlier_ratio, a.rms, a.score,
                                          a.ambiguity, a.innovation_chi2, a.score_ambiguity]
                                         for a in held]).reshape(-1, 7)})
        if self._tree is not None:  # the cache, so that a resumed run decides identically
            state.update({"tree_source": np.array(self._tree.source),
                          "tree_nodes": self._tree.nodes, "tree_poses": self._tree.poses,
                          "tree_covariances": self._tree.covariances})
        return state

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray], config: LoopConfig | None = None,
                        icp_config: ICPConfig | None = None) -> LoopCloser:
        """A closer that continues exactly where the saved one (:meth:`state_dict`) stopped."""
        closer = cls(config, icp_config)
        cfg = closer.config
        closer.graph = PoseGraph.from_state_dict(state, cfg.robust_kernel, cfg.kernel_scale)
        offsets = np.concatenate(([0], np.cumsum(state["kf_point_counts"])))
        points = np.asarray(state["kf_points"], dtype=float).reshape(-1, 2)
        for k in range(len(state["kf_index"])):
            closer._keyframes.append(_Keyframe(
                index=int(state["kf_index"][k]),
                points_robot=points[offsets[k]:offsets[k + 1]].copy(),
                pose_cov=np.array(state["kf_pose_cov"][k], dtype=float),
                path_length=float(state["kf_path_length"][k]),
                anchor_id=int(state["kf_anchor_id"][k]),
                anchor_pose=np.array(state["kf_anchor_pose"][k], dtype=float)))
            closer._adjacent.append([])
        closer._segment_motion = [float(v) for v in state["kf_segment_motion"]]
        closer._edge_cov = [np.array(c, dtype=float) for c in state["edge_cov"]]
        for edge in range(closer.graph.num_edges):
            if closer.graph.edge_active[edge]:
                closer._link(edge)
        closer._scan_index = [int(v) for v in state["scan_index"]]
        closer._scan_keyframe = [int(v) for v in state["scan_keyframe"]]
        closer._scan_relative = [np.array(v, dtype=float) for v in state["scan_relative"]]
        closer._scan_motion = [float(v) for v in state["scan_motion"]]
        closer._chain_pose = np.array(state["chain_pose"], dtype=float)
        closer._chain_cov = np.array(state["chain_cov"], dtype=float)
        closer._chain_motion = float(state["chain_motion"])
        closer._path_length = float(state["path_length"])
        # States saved before a count existed start it at zero.
        closer._counts.update({str(k): int(v) for k, v in zip(
            state["count_names"], state["count_values"], strict=True)})
        # States saved before a failure reason existed start it at zero.
        closer._failures.update({str(k): int(v) for k, v in zip(state["failure_names"],
                                                                state["failure_values"],
                                                                strict=True)})
        for k in range(len(state.get("pending_keyframe", ()))):
            numbers = state["pending_numbers"][k]
            closer._pending_joins.append(_Attempt(
                keyframe=int(state["pending_keyframe"][k]),
                relative=np.array(state["pending_relative"][k], dtype=float),
                relative_cov=np.array(state["pending_relative_cov"][k], dtype=float),
                registration_cov=np.array(state["pending_registration_cov"][k], dtype=float),
                inliers=int(numbers[0]), inlier_ratio=float(numbers[1]), rms=float(numbers[2]),
                score=float(numbers[3]), ambiguity=float(numbers[4]),
                innovation_chi2=float(numbers[5]), current=int(state["pending_current"][k]),
                score_ambiguity=float(numbers[6])))
        if "tree_source" in state:
            closer._tree = _Tree(source=int(state["tree_source"]),
                                 nodes=np.array(state["tree_nodes"], dtype=np.intp),
                                 poses=np.array(state["tree_poses"], dtype=float),
                                 covariances=np.array(state["tree_covariances"], dtype=float))
        return closer

    # ------------------------------------------------------------------ keyframes

    def _record_scan(self, index: int, keyframe: int, rel: np.ndarray, motion: float) -> None:
        self._scan_index.append(int(index))
        self._scan_keyframe.append(int(keyframe))
        self._scan_relative.append(np.array(rel, dtype=float))
        self._scan_motion.append(float(motion))

    def _make_keyframe(self, index: int, pose_world: np.ndarray, pose_cov: np.ndarray,
                       points_robot: np.ndarray, anchor: tuple[int, np.ndarray] | None) -> int:
        node = self.graph.add_node(pose_world)
        anchor_id, anchor_pose = -1, np.zeros(3)
        if anchor is not None:
            anchor_id = int(anchor[0])
            anchor_pose = np.asarray(anchor[1], dtype=float).reshape(3).copy()
        self._keyframes.append(_Keyframe(
            index=int(index), points_robot=voxel_subsample(points_robot,
                                                           self.config.keyframe_voxel),
            pose_cov=pose_cov.copy(), path_length=self._path_length,
            anchor_id=anchor_id, anchor_pose=anchor_pose))
        self._adjacent.append([])
        self._segment_motion.append(0.0)
        self._record_scan(index, node, np.zeros(3), 0.0)
        self._chain_pose = np.zeros(3)
        self._chain_cov = np.zeros((3, 3))
        self._chain_motion = 0.0
        self._counts["keyframes"] += 1
        return node

    def _register_to_previous(self, previous: int, current: int, guess: np.ndarray,
                              guess_cov: np.ndarray, sensor_origin: np.ndarray | None
                              ) -> None:
        """The new keyframe's scan registered (ICP from the chained motion ``guess``
        ``(3,)``, covariance ``guess_cov``) against the previous keyframe's; a good result
        becomes a registration factor of the back end with the loops' covariance model (a
        degenerate one, in a corridor, with the direction it leaves free unconstrained).
        One that fails the loops' acceptance tests or is inconsistent with the motion
        (``consistency_gate``) adds nothing."""
        cfg = self.config
        source = self._keyframes[current].points_robot
        target_points = self._keyframes[previous].points_robot
        if len(source) < cfg.min_points or len(target_points) < cfg.min_points:
            self._counts["keyframe_registrations_failed"] += 1
            return
        result = match_target(even_subsample(source, cfg.icp_max_points),
                              Target(target_points, self.icp_config), guess,
                              self.icp_config, source_origin=sensor_origin)
        if (result.failure not in (None, "degenerate")
                or result.correspondences < cfg.min_points
                or result.inlier_ratio < cfg.min_inlier_ratio or result.rms > cfg.max_rms):
            self._counts["keyframe_registrations_failed"] += 1
            return
        covariance = self._match_covariance(result.covariance)
        if result.failure == "degenerate":
            # A corridor still fixes the heading and the lateral offset; along the
            # direction it leaves free the match says nothing (as in the laser odometry).
            weak = np.linalg.eigh(covariance)[1][:, -1]
            covariance = covariance + UNCONSTRAINED_VARIANCE * np.outer(weak, weak)
        # The difference is in the guess's frame, as is the chained covariance.
        innovation = relative(guess, result.pose)
        frame = np.eye(3)
        frame[:2, :2] = rotation(-guess[2])
        spread = frame @ (self.covariance_scale * guess_cov + covariance) @ frame.T
        if float(innovation @ np.linalg.solve(spread, innovation)) > cfg.consistency_gate:
            self._counts["keyframe_registrations_failed"] += 1
            return
        self.back_end.add_registration(self._keyframes[previous].index,
                                       self._keyframes[current].index, result.pose,
                                       covariance)
        self._counts["keyframe_registrations"] += 1

    def _match_covariance(self, icp_covariance: np.ndarray) -> np.ndarray:
        """``(3, 3)`` covariance (SPD) of a registration (a loop or a keyframe-to-keyframe
        factor): the ICP's ``(3, 3)`` times ``covariance_scale`` plus the floor."""
        cfg = self.config
        floor = np.diag([cfg.covariance_floor_xy**2, cfg.covariance_floor_xy**2,
                         cfg.covariance_floor_theta**2])
        return _spd(cfg.covariance_scale * icp_covariance) + floor

    def _add_edge(self, i: int, j: int, measured: np.ndarray, covariance: np.ndarray,
                  kind: int) -> int:
        # A standstill keyframe chain can be exactly certain; keep the information finite.
        covariance = _spd(covariance) + np.diag([1e-10, 1e-10, 1e-12])
        edge = self.graph.add_edge(i, j, measured, covariance, kind)
        self._edge_cov.append(covariance)
        self._link(edge)
        return edge

    def _link(self, edge: int) -> None:
        i, j = self.graph.edge_i[edge], self.graph.edge_j[edge]
        self._adjacent[i].append((j, edge))
        self._adjacent[j].append((i, edge))

    def _unlink(self, edge: int) -> None:
        i, j = self.graph.edge_i[edge], self.graph.edge_j[edge]
        self._adjacent[i].remove((j, edge))
        self._adjacent[j].remove((i, edge))

    def _odometry_edge_measurements(self) -> np.ndarray:
        """``(K, 3)`` the chained motion from each keyframe to the next (last row zero)."""
        out = np.zeros((len(self._keyframes), 3))
        for edge in range(self.graph.num_edges):
            if self.graph.edge_kind[edge] == ODOMETRY:
                out[self.graph.edge_i[edge]] = self.graph.edge_z[edge]
        return out

    # ------------------------------------------------------------------ loop search

    def _uncertainty(self, cov: np.ndarray) -> np.ndarray | float:
        """The scalar that ranks covariances ``(..., 3, 3)``: position variance plus the
        heading variance at ``candidate_radius`` (where it displaces the scan points)."""
        lever = max(self.config.candidate_radius, 1.0) ** 2
        return cov[..., 0, 0] + cov[..., 1, 1] + lever * cov[..., 2, 2]

    def _cap(self) -> float:
        """:meth:`_uncertainty` of a relative covariance whose window is capped in every
        direction (beyond it the graph's estimate no longer matters)."""
        cfg = self.config
        sigmas = max(cfg.search_sigmas, 1e-9) * math.sqrt(max(self.covariance_scale,
                                                             1e-12))
        return float(self._uncertainty(np.diag([(cfg.max_search_xy / sigmas) ** 2] * 2
                                               + [(cfg.max_search_theta / sigmas) ** 2])))

    def _full_tree(self, source: int) -> _Tree:
        """Every node's pose and covariance in the frame of node ``source``, propagated along
        the least uncertain path of the graph (best-first on :meth:`_uncertainty`; nodes
        beyond the capped search window are left out)."""
        cap = self._cap()
        poses = self.graph.poses
        settled: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        best: dict[int, float] = {source: 0.0}
        frame_pose = {source: np.zeros(3)}
        covariance = {source: np.zeros((3, 3))}
        heap = [(0.0, source)]
        while heap:
            priority, node = heapq.heappop(heap)
            if node in settled or priority > best.get(node, math.inf) + 1e-15:
                continue
            settled[node] = (frame_pose[node], covariance[node])
            for neighbour, edge in self._adjacent[node]:
                if neighbour in settled:
                    continue
                cov_edge = self._edge_cov[edge]
                if self.graph.edge_i[edge] != node:  # stored as neighbour -> node: invert
                    cov_edge = self._reversed_edge_cov(edge)
                step = relative(poses[node], poses[neighbour])
                jac_frame, jac_step = compose_jacobians(frame_pose[node], step)
                cov = _spd(jac_frame @ covariance[node] @ jac_frame.T
                           + jac_step @ cov_edge @ jac_step.T)
                value = float(self._uncertainty(cov))
                if value < best.get(neighbour, math.inf) and value <= cap:
                    best[neighbour] = value
                    covariance[neighbour] = cov
                    frame_pose[neighbour] = compose(frame_pose[node], step)
                    heapq.heappush(heap, (value, neighbour))
        nodes = np.array(sorted(settled), dtype=np.intp)
        return _Tree(source=source, nodes=nodes,
                     poses=np.array([settled[n][0] for n in nodes]).reshape(-1, 3),
                     covariances=np.array([settled[n][1] for n in nodes]).reshape(-1, 3, 3))

    def _reversed_edge_cov(self, edge: int) -> np.ndarray:
        """``(3, 3)`` covariance of edge ``edge``'s inverted measurement (edges never
        change, so it is computed once)."""
        cov = self._edge_cov_reversed.get(edge)
        if cov is None:
            jac = inverse_jacobian(self.graph.edge_z[edge])
            cov = self._edge_cov_reversed[edge] = jac @ self._edge_cov[edge] @ jac.T
        return cov

    def _tree_for(self, current: int) -> _Tree:
        """The propagation tree from ``current``: extended from the previous keyframe's by
        the odometry edge when that is the current keyframe's only edge (then every best
        path runs through it), rebuilt otherwise (after loops and moves)."""
        tree = self._tree
        if tree is not None and tree.source == current:
            return tree
        only = self._adjacent[current]
        if (tree is not None and tree.source == current - 1 and len(only) == 1
                and only[0][0] == current - 1):
            edge = only[0][1]
            step = self.graph.edge_z[edge]                  # current in previous's frame
            jac_step, jac_node = relative_jacobians(step, tree.poses)
            covariances = (np.einsum("nab,bc,ndc->nad", jac_step, self._edge_cov[edge],
                                     jac_step)
                           + np.einsum("nab,nbc,ndc->nad", jac_node, tree.covariances,
                                       jac_node))
            covariances = 0.5 * (covariances + np.transpose(covariances, (0, 2, 1)))
            keep = self._uncertainty(covariances) <= self._cap()
            tree = _Tree(source=current,
                         nodes=np.append(tree.nodes[keep], current),
                         poses=np.vstack((relative(step, tree.poses).reshape(-1, 3)[keep],
                                          np.zeros((1, 3)))),
                         covariances=np.concatenate((covariances[keep],
                                                     np.zeros((1, 3, 3)))))
        else:
            tree = self._full_tree(current)
        self._tree = tree
        return tree

    def _relative_covariances(self, current: int, candidates: list[int],
                              pose_cov: np.ndarray) -> dict[int, np.ndarray | None]:
        """Covariance of the current keyframe's pose in each candidate's frame (None: more
        uncertain than the capped window).

        On the stacked ``(K, 3, 3)`` arrays of all candidates at once: numpy's stacked
        matmul multiplies matrix by matrix as ``@`` on one does, so the result is the
        per-candidate arithmetic's (:meth:`_relative_covariances_each`, tested)."""
        cfg = self.config
        poses = self.graph.poses
        nodes = np.asarray(candidates, dtype=np.intp).reshape(-1)
        if len(nodes) == 0:
            return {}
        use_graph = cfg.search_covariance in ("min", "graph")
        use_pose = cfg.search_covariance in ("min", "pose")
        graph_cov = np.zeros((len(nodes), 3, 3))
        in_tree = np.zeros(len(nodes), dtype=bool)
        if use_graph:
            tree = self._tree_for(current)
            where = np.full(max(int(nodes.max()), int(tree.nodes.max(initial=0))) + 1, -1)
            where[tree.nodes] = np.arange(len(tree.nodes))
            rows = where[nodes]
            in_tree = rows >= 0
            if np.any(in_tree):
                # The tree holds the candidate in the current frame; invert to the current
                # pose in the candidate's frame.
                jac = inverse_jacobian(tree.poses[rows[in_tree]])
                spread = jac @ tree.covariances[rows[in_tree]] @ np.transpose(jac, (0, 2, 1))
                graph_cov[in_tree] = 0.5 * (spread + np.transpose(spread, (0, 2, 1)))
        if use_pose:
            pose_cov_nodes = np.array([self._keyframes[n].pose_cov for n in nodes.tolist()]
                                      ).reshape(-1, 3, 3)
            jac_a, jac_b = relative_jacobians(poses[nodes], poses[current])
            spread = (jac_a @ pose_cov_nodes @ np.transpose(jac_a, (0, 2, 1))
                      + jac_b @ pose_cov @ np.transpose(jac_b, (0, 2, 1)))
            pose_based = 0.5 * (spread + np.transpose(spread, (0, 2, 1)))
        out: dict[int, np.ndarray | None] = {}
        for i, node in enumerate(nodes.tolist()):
            options = []
            if in_tree[i]:
                options.append(graph_cov[i])
            if use_pose:
                options.append(pose_based[i])
            # min keeps the first of equals: the graph's, as before.
            out[node] = min(options, key=self._uncertainty).copy() if options else None
        return out

    def _relative_covariances_each(self, current: int, candidates: list[int],
                                   pose_cov: np.ndarray) -> dict[int, np.ndarray | None]:
        """:meth:`_relative_covariances` candidate by candidate (its reference)."""
        cfg = self.config
        poses = self.graph.poses
        out: dict[int, np.ndarray | None] = {}
        graph_cov: dict[int, np.ndarray] = {}
        if cfg.search_covariance in ("min", "graph"):
            tree = self._tree_for(current)
            where = dict(zip(tree.nodes.tolist(), range(len(tree.nodes)), strict=True))
            for node in candidates:
                row = where.get(node)
                if row is not None:
                    jac = inverse_jacobian(tree.poses[row])
                    graph_cov[node] = _spd(jac @ tree.covariances[row] @ jac.T)
        for node in candidates:
            options = []
            if node in graph_cov:
                options.append(graph_cov[node])
            if cfg.search_covariance in ("min", "pose"):
                options.append(relative_covariance(poses[node], self._keyframes[node].pose_cov,
                                                   poses[current], pose_cov))
            out[node] = min(options, key=self._uncertainty) if options else None
        return out

    def _candidates(self, current: int, pose_cov: np.ndarray
                    ) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """``(keyframe, predicted relative pose, its covariance or None)`` to register."""
        cfg = self.config
        keyframe = self._keyframes[current]
        poses = self.graph.poses
        old = [k for k in range(current)
               if keyframe.index - self._keyframes[k].index >= cfg.min_separation_steps
               and keyframe.path_length - self._keyframes[k].path_length
               >= cfg.min_separation_distance]
        if not old:
            return []
        old_arr = np.array(old)
        distance = np.hypot(*(poses[old_arr, :2] - poses[current, :2]).T)
        reach = cfg.search_sigmas * 1e9 if cfg.max_search_xy <= 0.0 else cfg.max_search_xy
        near = old_arr[distance <= reach + cfg.candidate_radius]
        if len(near) == 0:
            return []
        covariances = self._relative_covariances(current, near.tolist(), pose_cov)
        scored = []
        for node in near.tolist():
            rel = relative(poses[node], poses[current])
            cov = covariances[node]
            if cov is None:
                sigma = math.inf
            else:
                sigma = math.sqrt(self.covariance_scale
                                  * max(np.linalg.eigvalsh(cov[:2, :2])[-1], 0.0))
            allowance = min(cfg.search_sigmas * sigma + cfg.search_margin_xy,
                            cfg.max_search_xy)
            gap = math.hypot(rel[0], rel[1])
            if gap <= allowance + cfg.candidate_radius:
                scored.append((gap, node, rel, cov))
        scored.sort(key=lambda item: item[0])
        chosen: list[tuple[int, np.ndarray, np.ndarray]] = []
        for _, node, rel, cov in scored:
            if all(abs(node - other) >= cfg.candidate_gap for other, _, _ in chosen):
                chosen.append((node, rel, cov))
            if len(chosen) == cfg.max_candidates:
                break
        return chosen

    def _submap(self, candidate: int, current: int) -> np.ndarray:
        """Points ``(M, 2)`` of the candidate and its old chain neighbours, candidate frame
        (``submap_keyframes_graph`` each side when the factor graph places the keyframes,
        else ``submap_keyframes``)."""
        return self._cached_submap(candidate, current)[0]

    def _submap_members(self, candidate: int, current: int) -> list[int]:
        """The keyframes of the candidate's submap, seen from keyframe ``current``."""
        cfg = self.config
        keyframe = self._keyframes[current]
        neighbours = (cfg.submap_keyframes_graph if self.back_end is not None
                      else cfg.submap_keyframes)
        low = max(0, candidate - neighbours)
        high = min(current - 1, candidate + neighbours)
        members = []
        for k in range(low, high + 1):
            other = self._keyframes[k]
            if (k != candidate and (keyframe.index - other.index < cfg.min_separation_steps
                                    or keyframe.path_length - other.path_length
                                    < cfg.min_separation_distance)):
                continue
            members.append(k)
        return members

    def _cached_submap(self, candidate: int, current: int) -> list:
        """``[submap points (M, 2), its ICP Target or None]`` of :meth:`_submap`, from the
        cache when the same keyframes sit at bit-identical poses (the submap and the
        target's lines are then the same; on the Intel 910-scan log half the attempts
        repeat a submap, 668 of 703 within two attempts). Least recently used first out,
        at most ``_SUBMAP_CACHE`` entries (a target of ~1600 points is ~0.5 MB)."""
        members = self._submap_members(candidate, current)
        poses = self.graph.poses
        key = (candidate, tuple(members), poses[[candidate, *members]].tobytes())
        entry = self._submaps.get(key)
        if entry is not None:
            self._submaps.move_to_end(key)
            return entry
        parts = [transform_points(relative(poses[candidate], poses[k]),
                                  self._keyframes[k].points_robot) for k in members]
        entry = [voxel_subsample(np.concatenate(parts), self.config.submap_voxel), None]
        self._submaps[key] = entry
        if len(self._submaps) > _SUBMAP_CACHE:
            self._submaps.popitem(last=False)
        return entry

    def _window(self, predicted: np.ndarray, cov: np.ndarray | None) -> tuple[SearchWindow,
                                                                             np.ndarray]:
        """The search window and the covariance it stands for (margins included)."""
        cfg = self.config
        margins = np.array([cfg.search_margin_xy, cfg.search_margin_xy,
                            cfg.search_margin_theta])
        caps = np.array([cfg.max_search_xy, cfg.max_search_xy, cfg.max_search_theta])
        if cov is None:
            window_cov = np.diag((caps / max(cfg.search_sigmas, 1e-9)) ** 2)
        else:
            window_cov = (self.covariance_scale * cov
                          + np.diag((margins / max(cfg.search_sigmas, 1e-9)) ** 2))
        half = np.minimum(cfg.search_sigmas * np.sqrt(np.diag(window_cov)), caps)
        half = np.maximum(half, [cfg.search_resolution, cfg.search_resolution, 0.0])
        return SearchWindow(center=predicted, half_width=half), window_cov

    def _register(self, candidate: int, current: int, predicted: np.ndarray,
                  cov: np.ndarray | None, sensor_origin: np.ndarray | None,
                  prior_weight: float | None = None) -> _Attempt | str:
        """Match the current keyframe's scan against the candidate's submap: the attempt,
        or the failure reason (peaks ranked with ``prior_weight``, default the config's)."""
        cfg = self.config
        cached = self._cached_submap(candidate, current)
        submap = cached[0]
        scan = self._keyframes[current].points_robot
        if len(scan) < cfg.min_points or len(submap) < cfg.min_points:
            return "too_few_points"
        window, window_cov = self._window(predicted, cov)
        source = even_subsample(scan, cfg.search_max_points)
        at_center = transform_points(predicted, source)
        reach = (window.half_width[:2]
                 + float(np.max(np.hypot(source[:, 0], source[:, 1])))
                 * 2.0 * math.sin(0.5 * min(float(window.half_width[2]), math.pi)))
        region = (at_center.min(axis=0) - reach, at_center.max(axis=0) + reach)
        if not np.any(np.all((submap >= region[0]) & (submap <= region[1]), axis=1)):
            return "low_score"
        cells = 2.0 * float(np.max(window.half_width[:2])) / cfg.search_resolution + 1.0
        levels = max(1, math.ceil(math.log(max(cells / 4.0, 1.0))
                                  / math.log(cfg.search_coarse_factor)))
        field = LikelihoodField(submap, cfg.search_resolution, cfg.search_sigma,
                                cfg.search_coarse_factor, levels, region=region)
        found = correlative_search(source, field, window, cfg.search_angle_step,
                                   cfg.ambiguity_distance, cfg.ambiguity_angle,
                                   ratio_of_interest=cfg.search_peak_ratio,
                                   min_score=cfg.min_score, max_peaks=cfg.search_peaks)
        if found.score < cfg.min_score:
            return "low_score"
        # Rank the peaks by score and prior: the frame of the prediction, window covariance.
        frame = np.eye(3)
        frame[:2, :2] = rotation(-predicted[2])
        spread_window = frame @ window_cov @ frame.T
        offsets = relative(predicted, found.poses).reshape(-1, 3)
        distance_sq = np.einsum("pa,pa->p", offsets,
                                np.linalg.solve(spread_window, offsets.T).T)
        weight = cfg.prior_weight if prior_weight is None else prior_weight
        ranked = found.scores * np.exp(-0.5 * weight * distance_sq)
        order = np.argsort(-ranked, kind="stable")
        chosen = int(order[0])
        ambiguity = float(ranked[order[1]] / ranked[chosen]) if len(order) > 1 else 0.0
        if found.scores[chosen] < cfg.min_score:
            return "low_score"
        if ambiguity >= cfg.max_ambiguity:
            return "ambiguous"
        score_ambiguity = float(np.max(np.delete(found.scores, chosen), initial=0.0)
                                / found.scores[chosen])
        if (self.laser_prediction and cfg.max_score_overturn > 0.0
                and score_ambiguity > cfg.max_score_overturn):
            return "overturned"
        if cfg.max_flatness < 1.0 and self._flatness(field, source, found.poses[chosen],
                                                     found.scores[chosen]) >= cfg.max_flatness:
            return "degenerate"
        if cached[1] is None:
            cached[1] = Target(submap, self.icp_config)
        target = cached[1]
        result = match_target(even_subsample(scan, cfg.icp_max_points), target,
                              found.poses[chosen],
                              self.icp_config, source_origin=sensor_origin)
        if result.failure == "degenerate":
            return "degenerate"
        if result.failure == "too_few_points" or result.correspondences < cfg.min_points:
            return "too_few_points"
        if result.failure is not None:
            return "registration_failed"
        if result.inlier_ratio < cfg.min_inlier_ratio:
            return "low_overlap"
        if result.rms > cfg.max_rms:
            return "high_rms"
        shift = relative(found.poses[chosen], result.pose)
        if math.hypot(shift[0], shift[1]) > cfg.max_icp_shift or abs(shift[2]) > cfg.max_icp_turn:
            return "unstable"
        relative_cov = self._match_covariance(result.covariance)
        innovation = relative(predicted, result.pose)
        # The innovation is in the predicted pose's frame; its covariance there.
        spread = frame @ (window_cov + relative_cov) @ frame.T
        chi2_value = float(innovation @ np.linalg.solve(spread, innovation))
        if chi2_value > cfg.consistency_gate:
            return "inconsistent"
        return _Attempt(keyframe=candidate, relative=result.pose.copy(),
                        relative_cov=relative_cov, registration_cov=_spd(result.covariance),
                        inliers=int(result.correspondences),
                        inlier_ratio=float(result.inlier_ratio), rms=float(result.rms),
                        score=float(found.scores[chosen]), ambiguity=ambiguity,
                        innovation_chi2=chi2_value, current=current,
                        score_ambiguity=score_ambiguity)

    def _flatness(self, field: LikelihoodField, source: np.ndarray, pose: np.ndarray,
                  score: float) -> float:
        """The best score of the scan shifted by ``flatness_shift`` in one of 8 directions
        from ``pose`` (target frame), over the score at ``pose``."""
        angles = np.arange(8) * (np.pi / 4.0)
        shifts = self.config.flatness_shift * np.column_stack((np.cos(angles), np.sin(angles)))
        placed = transform_points(pose, source)
        best = max(field.score(placed + shift) for shift in shifts)
        return best / score if score > 0.0 else 1.0

    def _close_loops(self, current: int, pose_cov: np.ndarray,
                     sensor_origin: np.ndarray | None) -> LoopEvent | None:
        cfg = self.config
        candidates = self._candidates(current, pose_cov)
        self._counts["candidates"] += len(candidates)
        accepted: list[_Attempt] = []
        for candidate, predicted, cov in candidates:
            self._counts["attempted"] += 1
            prior_weight = cfg.prior_weight
            if self.component_of is not None and (
                    self.component_of(self._keyframes[candidate].index)
                    != self.component_of(self._keyframes[current].index)):
                prior_weight = cfg.join_prior_weight
            outcome = self._register(candidate, current, predicted, cov, sensor_origin,
                                     prior_weight)
            if isinstance(outcome, str):
                self._failures[outcome] += 1
                continue
            accepted.append(outcome)
        accepted = self._confirm_joins(accepted)
        if not accepted:
            return None
        self._tree = None  # new paths (and new poses after the back end)
        edges = [self._add_edge(a.keyframe, a.current, a.relative, a.relative_cov, LOOP)
                 for a in accepted]
        corrections = optimized_pose = optimization = None
        if cfg.optimize_on_loop:
            before = self.graph.poses.copy()
            if self.back_end is not None:
                kept = self.back_end.close_loops(
                    [(self._keyframes[a.keyframe].index, self._keyframes[a.current].index,
                      a.relative, a.relative_cov) for a in accepted])
                self._counts["optimizations"] += 1
                self._reject_edges(edges, kept)
                self.sync_keyframe_poses()
            else:
                optimization, kept = self._optimize_own_graph(edges, before)
            accepted = [a for a, ok in zip(accepted, kept, strict=True) if ok]
            if not accepted:
                return None
            after = self.graph.poses
            # All nodes at once (the same elementwise arithmetic as node by node: ~10 ms
            # per loop on a thousand keyframes otherwise).
            delta = compose(after, inverse(before)).reshape(-1, 3)
            corrections = {node: delta[node].copy() for node in range(len(after))}
            optimized_pose = after[current].copy()
        self._counts["accepted"] += len(accepted)
        self._counts["events"] += 1
        # The event is the current scan's: from its own matches when one was kept, else
        # from a confirmed earlier one carried to it along the segment's chain.
        own = [a for a in accepted if a.current == current] or accepted
        best = max(own, key=lambda a: (a.inliers, a.score))
        poses = self.graph.poses
        if best.current != current:
            best = replace(best, relative=compose(best.relative,
                                                  relative(poses[best.current],
                                                           poses[current])),
                           current=current)
        measured = compose(poses[best.keyframe], best.relative)
        jac_keyframe, jac = compose_jacobians(poses[best.keyframe], best.relative)
        covariance = _spd(jac @ best.relative_cov @ jac.T)
        keyframe_cov = self._keyframes[best.keyframe].pose_cov
        return LoopEvent(
            index=self._keyframes[current].index, keyframe=best.keyframe,
            current_keyframe=current, measured_pose=measured, covariance=covariance,
            absolute_covariance=_spd(covariance + jac_keyframe @ keyframe_cov @ jac_keyframe.T),
            relative=best.relative,
            relative_cov=best.relative_cov, registration_cov=best.registration_cov,
            inliers=best.inliers, inlier_ratio=best.inlier_ratio, rms=best.rms,
            score=best.score, ambiguity=best.ambiguity, innovation_chi2=best.innovation_chi2,
            accepted_keyframes=tuple(a.keyframe for a in accepted), corrections=corrections,
            optimized_pose=optimized_pose, optimization=optimization)

    def _confirm_joins(self, attempts: list[_Attempt]) -> list[_Attempt]:
        """The attempts that may go into the graph now: loops within one map component,
        and a loop tying two components once ``join_confirmations`` loops from current
        keyframes ``join_confirm_distance`` apart agree with it (:meth:`_joins_agree`); it
        then goes in with every held loop that agrees, and the held ones that do not are
        dropped (``joins_conflicting``). Unconfirmed joining loops are held; a joining loop
        a competitor scores ``join_max_ambiguity`` of by score alone is refused."""
        cfg = self.config
        if self.component_of is None or (cfg.join_confirmations <= 1
                                         and cfg.join_max_ambiguity >= 1.0):
            return attempts
        component_of = self.component_of

        def pair(attempt: _Attempt) -> tuple[int, int]:
            return (component_of(self._keyframes[attempt.current].index),
                    component_of(self._keyframes[attempt.keyframe].index))

        held = []
        for attempt in self._pending_joins:
            here, there = pair(attempt)
            if here == there:  # tied meanwhile by fixes, relocalisation or the map
                self._counts["joins_unconfirmed"] += 1
            else:
                held.append(attempt)
        self._pending_joins = held
        out: list[_Attempt] = []
        confirmed: dict[tuple[int, int], _Attempt] = {}
        for attempt in attempts:
            key = pair(attempt)
            if key[0] == key[1]:
                out.append(attempt)
                continue
            if key in confirmed:  # a second match of a scan whose pair was just confirmed
                if self._joins_agree(confirmed[key], attempt):
                    out.append(attempt)
                else:
                    self._counts["joins_conflicting"] += 1
                continue
            if attempt.score_ambiguity >= cfg.join_max_ambiguity:
                self._failures["ambiguous"] += 1
                self._counts["joins_ambiguous"] += 1
                continue
            if cfg.join_confirmations <= 1:
                out.append(attempt)
                continue
            rivals = [p for p in self._pending_joins if pair(p) == key]
            agreeing = [p for p in rivals if self._joins_agree(p, attempt)]
            support = [attempt]
            for p in agreeing:
                if all(abs(self._keyframes[p.current].path_length
                           - self._keyframes[q.current].path_length)
                       >= cfg.join_confirm_distance for q in support):
                    support.append(p)
            if len(support) < cfg.join_confirmations:
                self._pending_joins.append(attempt)
                self._counts["joins_pending"] += 1
                continue
            confirmed[key] = attempt
            self._counts["joins_confirmed"] += 1
            self._counts["joins_conflicting"] += len(rivals) - len(agreeing)
            self._pending_joins = [p for p in self._pending_joins if pair(p) != key]
            out.extend(agreeing)
            out.append(attempt)
        return out

    def _joins_agree(self, first: _Attempt, second: _Attempt) -> bool:
        """Whether two loops between the same two map components put the second's current
        keyframe where the first's does: the pose of the second current keyframe in the
        first's frame through the segment's chain against through the two loops, within
        ``join_agree_xy`` / ``join_agree_theta`` plus the chains' drift over their span."""
        cfg = self.config
        poses = self.graph.poses
        own = relative(poses[first.current], poses[second.current])
        through = relative(compose(poses[first.keyframe], first.relative),
                           compose(poses[second.keyframe], second.relative))
        difference = relative(own, through)
        span = (math.hypot(own[0], own[1])
                + math.hypot(*(poses[second.keyframe, :2] - poses[first.keyframe, :2])))
        return (math.hypot(difference[0], difference[1])
                <= cfg.join_agree_xy + cfg.join_agree_per_metre * span
                and abs(math.remainder(float(difference[2]), math.tau))
                <= cfg.join_agree_theta + cfg.join_agree_theta_per_metre * span)

    def _reject_edges(self, edges: list[int], kept: list[bool]) -> None:
        """Take the loop edges not ``kept`` out of the graph (``rejected_by_graph``)."""
        for edge, ok in zip(edges, kept, strict=True):
            if not ok:
                self.graph.deactivate(edge)
                self._unlink(edge)
                self._failures["rejected_by_graph"] += 1

    def _optimize_own_graph(self, edges: list[int], before: np.ndarray
                            ) -> tuple[OptimizationResult, list[bool]]:
        """Without a back end: solve the closer's own graph, take out the new loop edges the
        robust solve leaves above ``outlier_chi2`` and solve again without them, from
        where the graph stood before them; the solve's result and per edge whether kept."""
        cfg = self.config
        optimization = self.graph.optimize(cfg.graph_max_iterations)
        self._counts["optimizations"] += 1
        kept = [value <= cfg.outlier_chi2 for value in self._edge_chi2(edges)]
        self._reject_edges(edges, kept)
        if not all(kept):
            for node, pose in enumerate(before):
                self.graph.set_pose(node, pose)
            if any(kept):
                optimization = self.graph.optimize(cfg.graph_max_iterations)
                self._counts["optimizations"] += 1
        return optimization, kept

    def _edge_chi2(self, edges: list[int]) -> list[float]:
        poses = self.graph.poses
        out = []
        for edge in edges:
            i, j = self.graph.edge_i[edge], self.graph.edge_j[edge]
            residual = relative(self.graph.edge_z[edge], relative(poses[i], poses[j]))
            out.append(float(residual @ self.graph.edge_info[edge] @ residual))
        return out


"""One SLAM step, in the order of docs/method.md section 3 — and nothing else.

:class:`SLAM` holds the filter, the feature descriptors and (from the local-maps stage
on) the dense local maps; :meth:`SLAM.step` takes one :class:`vorslam.scan.Scan` and
returns what happened as a :class:`StepRecord`. Files, progress bars and plots live
above this module (``vorslam.runner``, ``vorslam.cli``).
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from vorslam.association import (
    Gating,
    JointCompatibility,
    Observations,
    individual_compatibility,
    is_distinct,
    jcbb,
    nearest_neighbour,
)
from vorslam.association.check import FAIL, PASS, UNKNOWN, PairScore, ShapeChecker
from vorslam.backend import GraphBackend
from vorslam.ekf import EKF
from vorslam.errors import ConfigError
from vorslam.fixes import Fixes
from vorslam.frontend import (  # noqa: F401 - re-exported: the pipeline's public types
    DEFERRED,
    MATCHED,
    NEW,
    REJECTED,
    RETRACTED,
    AssociationRow,
    FeatureInfo,
    Oracle,
    StageTimer,
    StepRecord,
    extract_observations,
    take_pending_motion,
)
from vorslam.geometry import (
    compose,
    compose_jacobians,
    compose_with_covariance,
    inverse,
    inverse_jacobian,
    inverse_transform_points,
    relative,
    transform_points,
    wrap_angle,
)
from vorslam.loops.measurement import loop_as_feature_observation
from vorslam.mapjoin import JoinConfig, MapJoiner, start_local_map
from vorslam.methods import METHODS, PARTICLE_METHODS, USER_METHODS  # noqa: F401 - re-exported
from vorslam.params import param
from vorslam.recovery import FixPairing, SegmentTracker
from vorslam.refinement import refine_observation
from vorslam.scan import Scan
from vorslam.tracking import TrackingMonitor
from vorslam.voronoi import LocalMaps, partition_scan

# The robot moves less than this between two processed scans at indoor speeds: a feature
# this far beyond the scan's farthest return may be seen by the next one.
REANCHOR_MARGIN = 1.0  # m


@dataclass(frozen=True)
class PipelineConfig:
    """The SLAM step: method, prediction source, which scans are processed."""

    method: str = param(
        "vorslam", unit="", choices=METHODS,
        doc="method: 'vorslam' (NN + shape checks + local maps), 'nn' (gated nearest "
            "neighbour), 'jcbb' (joint compatibility), the particle filters 'fastslam2' and "
            "'ufastslam'; 'oracle' uses simulator truth (tests only)")
    predict_source: str = param(
        "auto", unit="", choices=("auto", "odometry", "scanmatch"),
        doc="prediction: wheel 'odometry' (the paper's), laser odometry 'scanmatch', or "
            "'auto' = odometry for simulated logs, scanmatch for real logs and logs "
            "without odometry")
    min_translation: float = param(
        0.0, unit="m", min=0.0,
        doc="a scan is skipped (robot standing still) when the robot moved less than this "
            "and turned less than min_rotation since the last processed scan")
    min_rotation: float = param(
        0.0, unit="rad", min=0.0, doc="see min_translation")

    PAPER = {"method": "vorslam", "predict_source": "odometry",
             "min_translation": 0.0, "min_rotation": 0.0}


def _reach(points_robot: np.ndarray) -> float:
    """The farthest of the ``(N, 2)`` points from the robot, m (0 with none)."""
    if len(points_robot) == 0:
        return 0.0
    return float(np.sqrt((points_robot * points_robot).sum(axis=1).max()))


def _fitness(score: PairScore) -> float:
    """How well a passing pair fits: the ICP outlier fraction, else VS (smaller is better)."""
    return score.icp_outlier if np.isfinite(score.icp_outlier) else score.vs




# The losses after which the dead-reckoned pose says nothing (backend.relocalise_search =
# "global" searches without a prior only then; a continued map's session always does).
GLOBAL_LOSSES = ("kidnap", "end_of_session")

class SLAM:
    """The VorSLAM filter: feed it scans with :meth:`step`.

    Args:
        config: the whole configuration (:class:`vorslam.config.Config`).
        simulated: the log comes from our simulator (selects the ``auto`` defaults of
            docs/method.md section 3: wheel odometry and the paper's constant process noise).
        oracle: association truth, used when ``config.pipeline.method == "oracle"``.
    """

    def __init__(self, config, *, simulated: bool = False, oracle: Oracle | None = None,
                 fixes: Fixes | None = None) -> None:
        self.config = config
        self.simulated = simulated
        self.method = config.pipeline.method
        if self.method == "oracle" and oracle is None:
            raise ValueError("method 'oracle' needs an oracle (simulator truth)")
        self.oracle = oracle
        self.ekf: EKF | None = None
        self.features: dict[int, FeatureInfo] = {}
        self.local_maps = LocalMaps(config.local_maps)
        self.shape_checker = ShapeChecker(config.shape, config.scanmatch)
        self.timer = StageTimer()
        self.counters: dict[str, int] = defaultdict(int)
        self._last_odometry: np.ndarray | None = None
        self._pending = np.zeros(3)  # odometry increment accumulated over skipped scans
        self._pending_cov = np.zeros((3, 3))
        self.registrations: dict[str, dict] = {
            kind: {"attempted": 0, "succeeded": 0, "failures": {}}
            for kind in ("icp", "odometry", "loops")}
        self.predict_source = self._resolve_predict_source()
        self.laser_odometry = None
        if self.predict_source == "scanmatch":
            from vorslam.odometry import LaserOdometry

            self.laser_odometry = LaserOdometry(config.odometry)
        self._label_to_feature: dict[int, int] = {}
        self.steps_done = 0
        self.last_index = -1
        self.localize = False
        self._restart_robot = False
        self.loops = None
        if config.loops.enabled:
            from vorslam.loops import LoopCloser

            self.loops = LoopCloser(config.loops)
        # Every scan stepped (processed or skipped): (log index, timestamp text), for the
        # final trajectory written at the end.
        self.scan_indices: list[int] = []
        self.scan_stamps: list[str] = []
        # The motion and its covariance the last prediction used: the loop closer chains
        # them into its odometry edges.
        self._last_increment = np.zeros(3)
        self._last_increment_cov = np.zeros((3, 3))
        self._scan_reach = 0.0  # m: the farthest return of the step's scan (robot frame)
        self._graph_pose: np.ndarray | None = None  # the robot in the loop closer's frame
        # Per keyframe: the covariance (3, 3) of its pose in its anchor feature's frame.
        self._anchor_covs: dict[int, np.ndarray] = {}
        self._graph_cov = np.zeros((3, 3))
        self.back_end: GraphBackend | None = None
        self.backend_error = ""
        if config.backend.kind == "graph":
            self.back_end = GraphBackend(config.backend, config.loops.robust_kernel,
                                         config.loops.kernel_scale, config.loops.outlier_chi2,
                                         simulated=simulated)
            if self.loops is not None:
                self.loops.back_end = self.back_end
                self.loops.component_of = self._component_of_scan
        self.tracking = TrackingMonitor(config.tracking, config.odometry)
        # Map recovery (vorslam.recovery): segments on tracking losses, absolute fixes.
        if fixes is not None and self.back_end is None:
            raise ConfigError("backend.kind", "absolute fixes (--fixes) need the factor "
                                              "graph: backend.kind = 'graph'")
        self.fix_pairing = (None if fixes is None
                            else FixPairing(fixes, config.alignment.max_fix_gap))
        self.segments = SegmentTracker()
        self._loss_pending = None  # a tracking loss the graph has not split at yet
        self._steps_since_update = 0  # steps whose iSAM2 update waits (backend.update_every)
        self._inflate_pending = False
        self._loss_start = -1  # the scan the pending loss's segment starts at
        self._loss_wheel = False
        self._failed_since: int | None = None  # first scan of the current odometry failures
        self._landmark_node: dict[int, int] = {}  # feature id -> the node that made it
        # Feature fusion across joined segments (vorslam.backend.fusion): duplicate id ->
        # the id it was fused into; an attempt is due after a join, and every
        # backend.fuse_interval scans while a component holds several segments.
        self.fused: dict[int, int] = {}
        self._fuse_pending = False
        self._fuse_last = -1
        self._step_timestamp = 0.0
        self.index_offset = 0  # added to a continued map's new scans (start_session)
        self.steps_before_session = 0
        # The scans (log indices, numbered on, and timestamp texts) of the earlier sessions
        # of a continued map, one pair per session: their poses are re-solved with the new
        # session's, and session_trajectory() gives them.
        self.earlier_sessions: list[tuple[list[int], list[str]]] = []
        self._session_pending = False
        self._relocalised: tuple[int, np.ndarray] | None = None  # the last find, unconfirmed
        # The places global searches gave the open segment: (segment, [(node, pose (3,))]).
        self._places: tuple[int, list[tuple[int, np.ndarray]]] = (-1, [])
        # The open segment's scans kept as the global search's context: (segment, [(node,
        # points (N, 2) robot frame)]).
        self._context: tuple[int, list[tuple[int, np.ndarray]]] = (-1, [])
        # Map joining (ekf.local_map_features / local_map_distance): self.ekf and
        # self.local_maps are the open local map's; the closed ones are in the joiner.
        self.joiner: MapJoiner | None = None
        self._joined_dense: LocalMaps | None = None
        self._local_travel = 0.0
        if ((config.ekf.local_map_features or config.ekf.local_map_distance)
                and self.back_end is not None):
            # The graph keeps one world frame for every pose and feature; local maps each
            # have their own (see the README: the two are alternatives for now).
            raise ConfigError("ekf.local_map_features",
                              "map joining needs backend.kind = 'ekf' (the graph back end "
                              "works in one world frame)")

    def _resolve_predict_source(self) -> str:
        """docs/method.md step 1: wheel odometry for simulated logs, laser odometry for real ones
        (and for logs without odometry, decided at the first scan)."""
        source = self.config.pipeline.predict_source
        if source == "auto":
            return "odometry" if self.simulated else "scanmatch"
        return source

    # ------------------------------------------------------------------ the step
    def step(self, scan: Scan) -> StepRecord:
        """Process one scan (docs/method.md step 1-10) and say what happened."""
        self._step_timestamp = float(scan.timestamp)
        if self.ekf is None:
            return self._first_step(scan)
        if self._restart_robot:
            self._restart_at(scan)
        with self.timer("predict"):
            moved = self._predict(scan)
        if not moved:
            self.counters["skipped_standstill"] += 1
            return self._record(scan, skipped=True)
        self._join_local_map()
        with self.timer("segmentation"):
            points_robot, observations = self.extract_corners(scan)
        self._scan_reach = _reach(points_robot)
        with self.timer("partition"):
            parts = self._partition(points_robot, observations)
        rows = [AssociationRow(j, observations.z[j].copy(), str(observations.kind[j]),
                               float(observations.angle[j])) for j in range(len(observations))]
        labels = self._labels(scan, observations)
        with self.timer("association"):
            assigned, unmatched = self._associate(observations, rows, labels, points_robot,
                                                  scan.index)
        if self.config.refine.enabled and assigned:
            with self.timer("refinement"):
                refined = self._refine(observations, rows, assigned, parts, scan)
        else:
            refined = observations
        with self.timer("update"):
            self._update(scan.index, refined, rows, assigned)
        with self.timer("augment"):
            self._add_features(scan.index, observations, rows, unmatched, labels)
        with self.timer("local_maps"):
            self._grow_local_maps(rows, parts, scan.index)
        if self._smoothing:
            with self.timer("backend"):
                self._smooth(scan.index, observations, refined, rows)
            if self._segmenting and self.segments.current > 0:
                with self.timer("relocalise"):
                    self._relocalise(scan, points_robot)
        if self.loops is not None and not self.localize:
            with self.timer("loops"):
                self._close_loops(scan, points_robot)
        return self._record(scan, skipped=False, rows=rows)

    @property
    def _smoothing(self) -> bool:
        """Whether the factor graph takes this run's measurements (not in localization)."""
        return self.back_end is not None and not self.localize

    def _restart_at(self, scan: Scan) -> None:
        """Localization: put the robot at the scan's odometry pose (the map frame), with
        no uncertainty of its own and no correlation with the map."""
        self._restart_robot = False
        pose = np.zeros(3) if scan.odometry is None else np.asarray(scan.odometry, dtype=float)
        self.ekf.set_robot(pose)
        P = self.ekf.P
        P[0:3, :] = 0.0
        P[:, 0:3] = 0.0
        self._last_odometry = None

    def _first_step(self, scan: Scan) -> StepRecord:
        pose = np.zeros(3) if scan.odometry is None else np.asarray(scan.odometry, dtype=float)
        self.ekf = EKF(pose, np.zeros((3, 3)), capacity=self.config.ekf.initial_capacity)
        if scan.odometry is None and self.laser_odometry is None:
            # Without wheel odometry the only prediction is laser odometry (docs/method.md step 1).
            from vorslam.odometry import LaserOdometry

            self.predict_source = "scanmatch"
            self.laser_odometry = LaserOdometry(self.config.odometry)
        self._motion(scan)
        with self.timer("segmentation"):
            points_robot, observations = self.extract_corners(scan)
        self._scan_reach = _reach(points_robot)
        with self.timer("partition"):
            parts = self._partition(points_robot, observations)
        rows = [AssociationRow(j, observations.z[j].copy(), str(observations.kind[j]),
                               float(observations.angle[j])) for j in range(len(observations))]
        labels = self._labels(scan, observations)
        with self.timer("augment"):
            self._add_features(scan.index, observations, rows, np.arange(len(observations)),
                               labels)
        with self.timer("local_maps"):
            self._grow_local_maps(rows, parts, scan.index)
        if self._smoothing:
            with self.timer("backend"):
                self._smooth(scan.index, observations, observations, rows, first=True)
        if self.loops is not None and not self.localize:
            with self.timer("loops"):
                self._close_loops(scan, points_robot)
        return self._record(scan, skipped=False, rows=rows)

    # ------------------------------------------------------------------ 11. smooth
    def _smooth(self, index: int, observations: Observations, refined: Observations,
                rows: list[AssociationRow], first: bool = False) -> None:
        """Step 11: this step's measurements into the factor graph — the motion the
        prediction used, every corner matched (as the update used it, ``refined``) or made
        a feature (``observations``) — one iSAM2 update, and the EKF re-anchored from it."""
        back_end, ekf = self.back_end, self.ekf
        if first:
            node = back_end.add_first_pose(index, ekf.robot)
            self.segments.start(index, node)
        elif self._session_pending:
            node = back_end.add_segment_start(index, ekf.robot)
            self.segments.start(index, node, "end_of_session")
            self._session_pending = False
        elif self._loss_pending is not None and self._starts_segment(index):
            cfg = self.config.backend
            if (self._loss_pending.reason == "scan_gap" and cfg.bridge_gaps
                    and self._loss_wheel):
                inflation = np.diag([cfg.loss_inflation_xy**2, cfg.loss_inflation_xy**2,
                                     cfg.loss_inflation_theta**2])
                node = back_end.add_motion(index, self._last_increment,
                                           self._last_increment_cov + inflation, ekf.robot)
                current = self.segments.current
                self._segment_joined(current, current - 1, "odometry", index)
            else:
                node = back_end.add_segment_start(index, ekf.robot)
        else:
            node = back_end.add_motion(index, self._last_increment, self._last_increment_cov,
                                       ekf.robot)
        self._loss_pending = None
        segment = self.segments.current
        self._steps_since_update += 1
        # Between updates the EKF predicts and updates alone; only a plain step may wait
        # (fixes, several segments and their fusion read the graph after every step).
        defer = (self._steps_since_update < self.config.backend.update_every and not first
                 and self.fix_pairing is None and len(self.segments.segments) == 1)
        seen = []
        for row in rows:
            if row.decision == MATCHED and row.chosen in self._landmark_node:
                made_in = self.segments.segment_of_node(self._landmark_node[row.chosen])
                if made_in != segment:  # the new segment found an older one's map
                    self._segment_joined(segment, made_in, "map", index)
            if row.decision == NEW:
                self._landmark_node[row.chosen] = node
                back_end.add_landmark(row.chosen, ekf.feature(row.chosen))
                back_end.add_observation(node, row.chosen, observations.z[row.obs],
                                         observations.cov[row.obs])
            elif row.decision == MATCHED:
                back_end.add_observation(node, row.chosen, refined.z[row.obs],
                                         refined.cov[row.obs])
            else:
                continue
            seen.append(row.chosen)
        try:
            back_end.update(defer=defer)
            if defer:
                return
            self._steps_since_update = 0
            moved = self._link_fixes(node, index)
        except RuntimeError as exc:
            self._drop_back_end(exc)
            return
        if moved and self.config.backend.reanchor != "never":
            self._reanchor()  # a segment moved as a whole: the filter's map follows it
        elif self.config.backend.reanchor == "step":
            self._reanchor(self._features_in_reach(seen))
        if self._fusing:
            try:
                self._fuse_segments(index)
            except RuntimeError as exc:
                self._drop_back_end(exc)

    def _drop_back_end(self, error: RuntimeError) -> None:
        """GTSAM gave up on the graph (an indeterminate system): the run goes on with the
        EKF alone, whose online trajectory is then the answer; summary.json counts it
        (``backend_failed``) and keeps the solver's first line (``backend_error``)."""
        self.counters["backend_failed"] += 1
        self.backend_error = str(error).strip().splitlines()[0] if str(error).strip() else ""
        self.back_end = None
        if self.loops is not None:
            self.loops.back_end = None
            self.loops.component_of = None

    def _features_in_reach(self, seen: list[int]) -> np.ndarray:
        """``(k,)`` ids of the features to re-anchor after a step: those observed and,
        with ``backend.reanchor_nearby`` (by default when wheel odometry predicts), every
        feature within the scan's reach of the graph's robot (the ones the next scans may
        see)."""
        ekf = self.ekf
        seen_ids = np.asarray(seen, dtype=int)
        setting = self.config.backend.reanchor_nearby
        nearby = setting == "on" or (setting == "auto" and self.predict_source == "odometry")
        if not nearby or ekf.num_features == 0:
            return seen_ids
        robot = self.back_end.pose(self.back_end.num_nodes - 1)
        offsets = ekf.features()[:, :2] - robot[:2]
        reach = self._scan_reach + REANCHOR_MARGIN
        near = (offsets * offsets).sum(axis=1) <= reach * reach
        return np.union1d(seen_ids, ekf.ids[near])

    def _reanchor(self, feature_ids: np.ndarray | None = None) -> None:
        """Set the EKF's robot (and the features ``feature_ids``, all when None) to the
        graph's estimates; the covariance stays the filter's. Local maps, anchored to their
        features, follow."""
        back_end, ekf = self.back_end, self.ekf
        if back_end.num_nodes == 0:  # a run that ended before its first pose: nothing to set
            return
        ekf.set_robot(back_end.pose(back_end.num_nodes - 1))
        if feature_ids is None:
            feature_ids = ekf.ids
            ekf.set_features(np.arange(len(feature_ids)),
                             back_end.landmark_estimates(feature_ids))
        elif len(feature_ids):
            ekf.set_features(np.array([ekf.slot(int(f)) for f in feature_ids]),
                             np.array([back_end.landmark(int(f)) for f in feature_ids]))

    # ------------------------------------------------------------------ recovery
    @property
    def _segmenting(self) -> bool:
        """Whether a tracking loss starts a new map segment (graph back end only)."""
        return self._smoothing and self.config.backend.segments

    def _inflate_robot(self) -> None:
        """A tracking loss: the EKF's robot covariance grows by ``backend.loss_inflation_*``
        (a PSD addition: P stays SPD), so the new segment's first scans are associated with
        gates that admit where the robot may now be rather than forced onto the old map."""
        self._inflate_pending = False
        cfg = self.config.backend
        self.ekf.P[0:3, 0:3] += np.diag([cfg.loss_inflation_xy**2, cfg.loss_inflation_xy**2,
                                         cfg.loss_inflation_theta**2])

    def _starts_segment(self, index: int) -> bool:
        """Start a new segment for the pending loss. When the loss began at an earlier
        processed scan (a kidnap is decided a scan later, a run of failures ten scans
        later), the segment starts there: that node's motion factor is removed and the
        node held by the weak prior (True is then not returned: this scan's node follows
        by its motion). True when this scan's node is to start the segment itself."""
        loss = self._loss_pending
        back_end = self.back_end
        scans = back_end.node_scan
        first = int(np.searchsorted(np.asarray(scans), self._loss_start, side="left"))
        if first < len(scans) and scans[first] < index and back_end.split_at(first):
            self.segments.start(scans[first], first, loss.reason, scans[first - 1])
            self.counters["segments_started"] += 1
            return False
        self.segments.start(index, back_end.num_nodes, loss.reason)
        self.counters["segments_started"] += 1
        return True

    def _segment_joined(self, segment: int, other: int, how: str, scan: int) -> None:
        """Tie two segments (or a segment and the fixes' frame, ``other = -1``); fixes
        buffered by segments now tied to the fixes' frame go into the graph at the next
        :meth:`_link_fixes`."""
        if self.segments.join(segment, other, how, scan):
            self.counters[f"segment_joins_{how}"] += 1
            self._fuse_pending = True

    def _component_of_scan(self, scan: int) -> int:
        """The map component (the smallest segment tied to it) of processed scan ``scan``:
        the loop closer holds a loop between two components until others confirm it."""
        segments = self.segments
        return segments.component(segments.segment_of_node(self.back_end.node_of(scan)))

    def _loop_joins(self, scan: int) -> None:
        """Every loop factor between two segments ties them."""
        back_end = self.back_end
        for scan_a, scan_b in back_end.loop_scans():
            a = self.segments.segment_of_node(back_end.node_of(scan_a))
            b = self.segments.segment_of_node(back_end.node_of(scan_b))
            if a != b:
                self._segment_joined(max(a, b), min(a, b), "loop", scan)

    def _relocalise(self, scan: Scan, points_robot: np.ndarray) -> None:
        """The first ``backend.relocalise_scans`` scans of a segment not yet joined are
        registered against the dense map of the features the segments apart from it made
        (:func:`vorslam.relocalise.relocalise` within a window around the dead-reckoned
        pose, or with ``backend.relocalise_search = "global"`` every
        ``relocalise_global_stride``-th of them by place recognition without a prior,
        :func:`vorslam.relocalise.relocalise_global`; a continued map's new session searches
        globally over its first ``relocalise_session_scans``); a scan found there becomes a
        loop factor from the nearest pose of those segments, through the back end's loop
        stages."""
        from vorslam.relocalise import (
            Relocalisation,
            relative_covariance_in,
            relocalise,
            relocalise_global,
        )

        cfg = self.config.backend
        segments, back_end = self.segments, self.back_end
        current = segments.current
        record = segments.segments[current]
        node = back_end.num_nodes - 1
        scans, search = cfg.relocalise_scans, cfg.relocalise_search
        ended = segments.segments[current - 1].ended  # the loss that started this segment
        if cfg.relocalise_session_scans and ended == "end_of_session":
            scans, search = cfg.relocalise_session_scans, "global"
        elif search == "global" and ended not in GLOBAL_LOSSES:
            # After a scan gap or an odometry failure the wheels' dead reckoning still says
            # where the robot is: a window around it. Searched globally, the loop world's
            # first corner (its old map ends 4 m before it) was found in the start corner,
            # turned 90° — on all three 10 s blackouts, 21 m off.
            search = "window"
        if (not scans or node - record.first_node >= scans
                or min(segments.members(current)) < current):
            return
        if search == "global":
            self._keep_context(current, node, points_robot)
            if (node - record.first_node) % cfg.relocalise_global_stride:
                return
        apart = set(segments.members(current))
        ids = np.array(sorted(f for f, n in self._landmark_node.items()
                              if segments.segment_of_node(n) not in apart and self.ekf.has(f)),
                       dtype=int)
        if len(ids) == 0:
            return
        map_points, _ = self.local_maps.all_world_points(back_end.landmark_estimates(ids), ids)
        if search == "global":
            self.counters["relocalise_global_attempts"] += 1
            poses = back_end.poses()
            older = np.array([n for n in range(node)
                              if segments.segment_of_node(n) not in apart], dtype=int)
            found = relocalise_global(points_robot, map_points, poses[older, :2],
                                      self.config.loops, self._global_search(),
                                      scan.laser_pose[:2], cfg.relocalise_max_range,
                                      self._segment_context(node))
        else:
            half = np.array([cfg.relocalise_xy, cfg.relocalise_xy, cfg.relocalise_theta])
            found = relocalise(points_robot, map_points, back_end.pose(node), half,
                               self.config.loops, scan.laser_pose[:2],
                               cfg.relocalise_max_range)
        if search == "global" and not self._places_agree(current, node, found):
            self.counters["relocalise_places_inconsistent"] += 1
            return
        if not isinstance(found, Relocalisation):
            self.counters[f"relocalise_{getattr(found, 'reason', found)}"] += 1
            return
        # Two finds must agree with the segment's own motion between them: in a repetitive
        # place (a corridor's arches) a scan at the old map's frontier fits one bay back,
        # and that alias jumps from bay to bay as the robot drives into unmapped corridor.
        previous, self._relocalised = self._relocalised, (node, found.pose.copy())
        if previous is None or previous[0] < record.first_node:
            self.counters["relocalise_unconfirmed"] += 1
            return
        moved = relative(back_end.pose(previous[0]), back_end.pose(node))
        found_moved = relative(previous[1], found.pose)
        if (np.hypot(*(moved[:2] - found_moved[:2])) > cfg.relocalise_agreement_xy
                or abs(wrap_angle(moved[2] - found_moved[2])) > cfg.relocalise_agreement_theta):
            self.counters["relocalise_inconsistent"] += 1
            return
        poses = back_end.poses()
        others = np.array([n for n in range(node)
                           if segments.segment_of_node(n) not in apart], dtype=int)
        nearest = int(others[np.argmin(np.hypot(*(poses[others, :2] - found.pose[:2]).T))])
        rel = relative(poses[nearest], found.pose)
        try:
            kept = back_end.close_loops([(back_end.node_scan[nearest], scan.index, rel,
                                          relative_covariance_in(poses[nearest],
                                                                 found.covariance))])
        except RuntimeError as exc:
            self._drop_back_end(exc)
            return
        if not kept[0]:
            self.counters["relocalise_rejected_by_graph"] += 1
            return
        self.counters["relocalised"] += 1
        self._segment_joined(current, segments.segment_of_node(nearest), "relocalised",
                             scan.index)
        if cfg.reanchor != "never":
            self._reanchor()

    def _places_agree(self, segment: int, node: int, found) -> bool:
        """Whether the place a global search gave pose ``node`` (a find, or a refusal's
        unambiguous place) agrees with every earlier place this segment was given, moved by
        the segment's own motion (``backend.relocalise_global_consistency_*``); the place is
        kept either way. True when the search gave no place."""
        place = getattr(found, "pose", None)
        if place is None:
            place = getattr(found, "place", None)
        if place is None:
            return True
        cfg = self.config.backend
        if self._places[0] != segment:
            self._places = (segment, [])
        places = self._places[1]
        agree = True
        for earlier, earlier_place in places:
            moved = relative(self.back_end.pose(earlier), self.back_end.pose(node))
            found_moved = relative(earlier_place, place)
            if (np.hypot(*(moved[:2] - found_moved[:2])) > cfg.relocalise_global_consistency_xy
                    or abs(wrap_angle(moved[2] - found_moved[2]))
                    > cfg.relocalise_global_consistency_theta):
                agree = False
                break
        places.append((node, np.asarray(place, dtype=float).copy()))
        return agree

    def _keep_context(self, segment: int, node: int, points_robot: np.ndarray) -> None:
        """Keep this scan's points ``(N, 2)`` (robot frame; within
        ``backend.relocalise_max_range``, one per 0.1 m voxel) for the global search's
        context while ``segment`` is searched."""
        from vorslam.loops.closer import voxel_subsample

        if self._context[0] != segment:
            self._context = (segment, [])
        reach = self.config.backend.relocalise_max_range
        points = np.asarray(points_robot, dtype=float).reshape(-1, 2)
        if reach > 0.0:
            points = points[np.hypot(points[:, 0], points[:, 1]) <= reach]
        self._context[1].append((node, voxel_subsample(points, 0.1)))

    def _segment_context(self, node: int) -> np.ndarray | None:
        """The segment's earlier scans (:meth:`_keep_context`) placed by the graph's poses,
        their points within ``backend.relocalise_global_context`` of pose ``node``, in that
        pose's frame ``(C, 2)`` (None when off or empty). The scans, not the features'
        dense map: on the office floor that map scored 0.61–0.77 at the true pose against
        0.82–0.92 for the scan (its voxel means ride on features the segment has barely
        placed), and the search's best scores fell as the segment grew."""
        radius = self.config.backend.relocalise_global_context
        kept = [(n, p) for n, p in self._context[1] if n != node and len(p)]
        if radius <= 0.0 or not kept:
            return None
        pose = self.back_end.pose(node)
        points = np.concatenate([transform_points(self.back_end.pose(n), p) for n, p in kept])
        points = points[np.hypot(*(points - pose[:2]).T) <= radius]
        return inverse_transform_points(pose, points) if len(points) else None

    def _merge_feature_info(self, duplicate: int, survivor: int) -> None:
        """Feature ``duplicate`` is one with ``survivor`` (fusion, map joining): its record
        goes, its opening angle, observation count and first/last sighting join the
        survivor's, and the loop closer's keyframes anchored to it move to the survivor."""
        info = self.features.pop(duplicate, None)
        keep = self.features.get(survivor)
        if self.loops is not None:
            # A loop at such a keyframe still updates the filter through the survivor.
            self.counters["keyframe_anchors_moved"] += self.loops.remap_anchor(duplicate,
                                                                             survivor)
        if info is not None and keep is not None:
            keep.fuse_angle(info.angle, info.angle_var)
            keep.observations += info.observations
            keep.created = min(keep.created, info.created)
            keep.last_seen = max(keep.last_seen, info.last_seen)

    def _global_search(self):
        """The global search's settings (``backend.relocalise_global_*``)."""
        from vorslam.relocalise import GlobalSearch

        return GlobalSearch.from_backend(self.config.backend)

    def _link_fixes(self, node: int, index: int) -> bool:
        """The fix of this scan, if any (:class:`vorslam.recovery.FixPairing`), and the
        fix factors that can now go into the graph: a segment's fixes wait until they
        determine its pose in the fixes' frame (:meth:`SegmentTracker.fixes_determine`) or
        the segment is tied to that frame otherwise; the frame variable itself starts at
        the alignment (:func:`vorslam.alignment.align_se2`) of the first such segment's
        poses with its fixes. Returns whether a segment was newly tied (the graph was
        iterated as after a loop)."""
        if self.fix_pairing is None:
            return False
        segments, back_end = self.segments, self.back_end
        current = segments.current
        pair = self.fix_pairing.at(self._step_timestamp)
        if pair is not None:
            segments.add_fix(current, node, index, pair[0], pair[1])
            self.counters["fixes_paired"] += 1
        added = 0
        newly_tied = False
        for segment in range(len(segments.segments)):
            if not segments.pending_fixes[segment]:
                continue
            if not segments.tied_to_fixes(segment):
                if not segments.fixes_determine(segment, self.config.alignment):
                    continue
                if not back_end.has_fix_frame:
                    back_end.add_fix_frame(self._initial_fix_frame(segment))
                self._segment_joined(segment, -1, "fixes", index)
                newly_tied = True
            for fix_node, _, x, y, sigma in segments.take_fixes(segment):
                back_end.add_fix(fix_node, np.array([x, y]), np.eye(2) * sigma**2)
                added += 1
        if added:
            back_end.update(self.config.backend.loop_iterations if newly_tied else 0)
        return newly_tied

    def _initial_fix_frame(self, segment: int) -> np.ndarray:
        """The map frame's pose ``(3,)`` in the fixes' frame from a segment's buffered fixes
        and the graph's estimates of their nodes (weighted least squares)."""
        from vorslam.alignment import align_se2

        pending = self.segments.pending_fixes[segment]
        source = np.array([self.back_end.pose(p[0])[:2] for p in pending])
        target = np.array([[p[2], p[3]] for p in pending])
        sigma = np.array([p[4] for p in pending])
        return align_se2(source, target, sigma, self.config.alignment).transform

    # ------------------------------------------------------------------ fusion
    @property
    def _fusing(self) -> bool:
        """Whether joined segments' duplicate features are fused (``backend.fuse_segments``)."""
        return self._segmenting and self.config.backend.fuse_segments

    def _fuse_segments(self, index: int, final: bool = False) -> int:
        """Fuse the features mapped twice (:mod:`vorslam.backend.fusion`): two features of
        one component of joined segments, from different segments (and, with
        ``backend.fuse_within_segment``, from the same one) that are one corner. Tried after
        a join, every ``backend.fuse_interval`` scans and (``final``) before the final
        solve, on the pairs with a feature observed since the last try (all after a join
        and at the end). Returns the pairs fused."""
        cfg = self.config.backend
        segments = self.segments
        joined = any(len(segments.members(s.id)) > 1 for s in segments.segments)
        if not (joined or cfg.fuse_within_segment):
            return 0
        everything = final or self._fuse_pending
        if not (everything or index - self._fuse_last >= cfg.fuse_interval):
            return 0
        since = -1 if everything else self._fuse_last
        self._fuse_pending = False
        self._fuse_last = index
        ids = [int(f) for f in self.ekf.ids.tolist()
               if int(f) in self._landmark_node and int(f) in self.back_end.landmarks]
        if len(ids) < 2:
            return 0
        self.counters["fusion_attempts"] += 1
        pairs = self._fusion_pairs(np.asarray(ids), since)
        if pairs:
            self._apply_fusion(pairs)
        return len(pairs)

    def _may_fuse(self, a: int, b: int) -> bool:
        """Whether features ``a`` (older) and ``b`` may be fused at all: ``a`` older, both
        in one component of joined segments, from two segments unless
        ``backend.fuse_within_segment``, the same kind and opening angle, and never
        observed in one scan."""
        if a >= b:
            return False
        segments = self.segments
        sa = segments.segment_of_node(self._landmark_node[a])
        sb = segments.segment_of_node(self._landmark_node[b])
        if sa == sb:
            if not self.config.backend.fuse_within_segment:
                return False
        elif segments.component(sa) != segments.component(sb):
            return False
        # two corners of one scan are two corners
        return self._descriptors_compatible(a, b) and not self.back_end.seen_together(a, b)

    def _fusion_pairs(self, ids: np.ndarray, since: int) -> list[tuple[int, int]]:
        """``[(duplicate, survivor)]`` among the features ``ids`` ``(n,)``: the pairs
        :meth:`_may_fuse` allows, within ``backend.fuse_max_distance`` of each other in the
        graph's estimate, one of them seen after scan ``since``, go (at most
        ``fuse_max_landmarks`` features, the nearest pairs first) into one joint marginal
        and :func:`vorslam.backend.fusion.pair_landmarks` (a feature may be the duplicate of
        one and the survivor of another: chains are followed to the oldest)."""
        from scipy.spatial import cKDTree

        from vorslam.backend.fusion import dense_maps_agree, pair_landmarks, resolve

        cfg = self.config.backend
        back_end = self.back_end
        estimates = back_end.landmark_estimates(ids)
        tree = cKDTree(estimates[:, :2])
        if since < 0:
            near = tree.query_pairs(cfg.fuse_max_distance, output_type="ndarray").tolist()
        else:  # only the features seen since: a long run's map is not searched each time
            seen = np.flatnonzero([self.features[int(f)].last_seen > since for f in ids])
            found = tree.query_ball_point(estimates[seen, :2], cfg.fuse_max_distance)
            near = sorted({(min(i, j), max(i, j)) for i, others in zip(seen.tolist(), found,
                                                                       strict=True)
                           for j in others if j != i})
        rows = []
        for i, j in near:
            a, b = sorted((int(ids[i]), int(ids[j])))
            if self._may_fuse(a, b):
                gap = float(np.hypot(*(estimates[i, :2] - estimates[j, :2])))
                rows.append((gap, a, b))
        if not rows:
            return []
        chosen: list[int] = []
        for _, a, b in sorted(rows):
            grow = [f for f in (a, b) if f not in chosen]
            if len(chosen) + len(grow) > cfg.fuse_max_landmarks:
                break
            chosen.extend(grow)
        chosen.sort()
        allowed = {(a, b) for _, a, b in rows}
        selected = np.asarray(chosen)
        joint = back_end.joint_marginal(back_end.num_nodes - 1, selected)[3:, 3:]
        est = back_end.landmark_estimates(selected)
        shape = self.config.shape

        def compatible(a: int, b: int) -> bool:
            if (a, b) not in allowed:
                return False
            agree = dense_maps_agree(self.local_maps.points(a), self.local_maps.points(b),
                                     shape)
            return agree is not False

        pairs, _ = pair_landmarks(est, joint, selected, compatible, cfg.fuse_gate_probability,
                                  cfg.fuse_max_distance, self.config.association.jcbb_max_nodes,
                                  unique=cfg.fuse_unique)
        merged = resolve({dup: survivor for dup, survivor in pairs})
        return sorted(merged.items())

    def _apply_fusion(self, pairs: list[tuple[int, int]]) -> None:
        """Each ``(duplicate, survivor)``: an identity factor in the graph, solved as after
        a loop (removed again when it strains the map: ``fusion_rejected``); for those
        kept the filter is re-anchored, then the identity imposed on it too and the
        duplicate removed (its descriptor and observations go to the survivor, its dense
        local map is merged into the survivor's)."""
        from vorslam.mapjoin import impose_identities

        back_end, ekf = self.back_end, self.ekf
        kept = back_end.fuse(pairs, self.config.backend.fuse_reject_chi2)
        self.counters["fusion_rejected"] += len(kept) - sum(kept)
        pairs = [p for p, ok in zip(pairs, kept, strict=True) if ok]
        self._reanchor()
        if not pairs:
            return
        slots = [(ekf.slot(s), ekf.slot(d)) for d, s in pairs]
        g_idx = np.concatenate([3 + 3 * s + np.arange(3) for s, _ in slots])
        l_idx = np.concatenate([3 + 3 * d + np.arange(3) for _, d in slots])
        try:
            impose_identities(ekf.x, ekf.P, g_idx, l_idx)
        except np.linalg.LinAlgError:  # already one to the filter's precision
            self.counters["fusion_filter_update_skipped"] += 1
        for dup, survivor in pairs:
            ekf.remove(dup)
            self._merge_feature_info(dup, survivor)
            self._landmark_node.pop(dup, None)
            for label, fid in list(self._label_to_feature.items()):
                if fid == dup:
                    self._label_to_feature[label] = survivor
            self.fused[int(dup)] = int(survivor)
        self.local_maps.absorb(None, dict(pairs))
        self._reanchor()
        self.counters["fused"] += len(pairs)

    def fused_features(self) -> dict[int, int]:
        """Every fused feature's id -> the feature it is now part of."""
        from vorslam.backend.fusion import resolve

        return resolve(self.fused)

    def segment_rows(self) -> list[dict] | None:
        """The map segments for ``segments.csv`` (:meth:`SegmentTracker.rows`), or None
        when the run has none (no graph, or segments off)."""
        if self.back_end is None or not self.config.backend.segments or not self.segments.segments:
            return None
        return self.segments.rows()

    def segments_summary(self) -> dict:
        """For ``summary.json`` ``segments``."""
        if self.back_end is None or not self.config.backend.segments:
            return {"enabled": False,
                    "note": "map segments need the factor graph (backend.kind = 'graph', "
                            "backend.segments = true); tracking losses are only reported"}
        return {"enabled": True, **self.segments.summary()}

    # ------------------------------------------------------------------ 1. predict
    def _predict(self, scan: Scan) -> bool:
        """Step 1: predict with the motion since the last processed scan; False when the
        robot stood still (the motion is kept and added to the next processed scan's)."""
        increment, covariance = self._motion(scan)
        motion, noise, moved = take_pending_motion(
            self._pending, self._pending_cov, increment, covariance, self.config,
            self.simulated, self.laser_odometry is not None)
        if not moved:
            self._pending, self._pending_cov = motion, noise
            return False
        self.ekf.predict(motion, noise)
        if self._inflate_pending:
            self._inflate_robot()
        self._last_increment = motion
        self._last_increment_cov = noise
        self._pending = np.zeros(3)
        self._pending_cov = np.zeros((3, 3))
        return True

    def _motion(self, scan: Scan) -> tuple[np.ndarray, np.ndarray | None]:
        """The robot's motion since the previous scan (previous robot frame) and, from
        laser odometry, its covariance (None: the motion model gives it)."""
        wheel = None
        if scan.odometry is not None and self._last_odometry is not None:
            wheel = relative(self._last_odometry, scan.odometry)
        if scan.odometry is not None:
            self._last_odometry = np.asarray(scan.odometry, dtype=float).copy()
        if self.laser_odometry is None:
            self._watch_tracking(scan, wheel, None)
            return (np.zeros(3) if wheel is None else wheel), None
        with self.timer("odometry"):
            result = self.laser_odometry.step(scan.points_robot(), wheel, scan.laser_pose[:2])
        self._count_registration(
            "odometry", result.failed,
            None if result.registration is None else result.registration.failure)
        self._watch_tracking(scan, wheel, result)
        return result.increment, result.covariance

    def _watch_tracking(self, scan: Scan, wheel: np.ndarray | None, odometry) -> None:
        """Tell the tracking-loss monitor about every scan (its losses: summary.json)."""
        loss = self.tracking.update(scan.index, scan.timestamp,
                                    int(np.count_nonzero(scan.valid)), odometry, wheel)
        failed = odometry is not None and odometry.failed
        if not failed:
            self._failed_since = None
        elif self._failed_since is None:
            self._failed_since = int(scan.index)
        # A laser odometry that fails while the wheels go on has not lost the robot: its
        # fallback is the wheels' motion with a covariance that says how little it knows.
        wheels_tracked = (loss is not None and loss.reason == "odometry_failed"
                          and wheel is not None
                          and not self.config.backend.segment_wheel_tracked)
        if loss is not None and self._segmenting and not wheels_tracked:
            self._loss_pending = loss
            self._loss_wheel = wheel is not None  # the wheel odometry saw the gap through
            # The scan a kidnapped robot lands on may fail to register without contradicting
            # the guess (in a corridor it slides along), and the monitor reports the kidnap
            # from the first contradicting scan: the segment starts at the failures leading
            # into it (a segment started early loses a motion; one started late keeps a
            # wrong one).
            self._loss_start = loss.step
            if loss.reason == "kidnap" and self._failed_since is not None:
                self._loss_start = min(loss.step, self._failed_since)
            self._inflate_pending = True
            if odometry is not None and self.laser_odometry is not None:
                # The laser odometry's own map is of where the robot was: start it afresh
                # from this scan, as the new segment starts afresh.
                self.laser_odometry.reset()
                self.laser_odometry.step(scan.points_robot(), None, scan.laser_pose[:2])

    def tracking_losses(self) -> list[dict]:
        """The tracking losses so far, ``{step, timestamp, reason, detected_step, detail}``."""
        return [loss.as_dict() for loss in self.tracking.losses]

    def _count_registration(self, kind: str, failed: bool, reason: str | None) -> None:
        """Count a registration (``icp``, ``odometry``, ``loops``) and, when it failed,
        its reason, for summary.json."""
        stats = self.registrations[kind]
        stats["attempted"] += 1
        if failed:
            key = reason or "failed"
            stats["failures"][key] = stats["failures"].get(key, 0) + 1
        else:
            # A degenerate odometry registration (a corridor) is still used for the
            # directions it constrains: it counts as a success.
            stats["succeeded"] += 1

    # ------------------------------------------------------------------ 2. corners
    def extract_corners(self, scan: Scan) -> tuple[np.ndarray, Observations]:
        """Step 2: the scan's points ``(N, 2)`` and its corners, robot frame."""
        return extract_observations(scan, self.config.segmentation)

    # ------------------------------------------------------------------ 3. partition
    def _partition(self, points_robot: np.ndarray, observations: Observations
                   ) -> list[np.ndarray]:
        """The scan split by the Voronoi diagram of the observed corners (docs/method.md step 3):
        the part ``o'_j`` ``(N_j, 2)`` of every observation, robot frame."""
        labels = partition_scan(points_robot, observations.z[:, :2])
        return [points_robot[labels == j] for j in range(len(observations))]

    # ------------------------------------------------------------------ 9. local maps
    def _grow_local_maps(self, rows: list[AssociationRow], parts: list[np.ndarray],
                         index: int) -> None:
        """Grow the local maps from this step's matched and new corners (docs/method.md step 9).

        New features first take over the points of their neighbours that now lie in their
        cells; then every matched or new feature keeps the points of its part ``o'_j``
        inside its global cell. Parts of rejected corners are not stored.

        A part goes into its feature's frame by the filter's posterior relative pose
        ``⊖x_r ⊕ f_i`` rather than by the raw corner ``z_j``: both relate the scan to the
        feature without the robot's world pose, but the posterior fuses every observation
        of the feature, while one corner's bisector is off by about 1.5° (2.5 cm at 1 m),
        which would smear the map around its vertex.

        When the final solve may retract associations (``backend.retract_chi2``), the
        points each association added are kept under ``(index, feature id)``, so that a
        retraction can take them out again (:meth:`_retract_local_map_points`).
        """
        if self.localize:
            return
        keep = self._smoothing and self.config.backend.retract_chi2 > 0
        ids = self.ekf.ids
        features_world = self.ekf.features()
        robot = self.ekf.robot
        for row in rows:
            if row.decision == NEW:
                self.local_maps.transfer_to_new(row.chosen, features_world, ids)
        for row in rows:
            if row.decision in (MATCHED, NEW):
                frame = relative(robot, features_world[self.ekf.slot(row.chosen)])
                points_feature = inverse_transform_points(frame, parts[row.obs])
                self.local_maps.integrate(row.chosen, points_feature, features_world, ids,
                                          keep_as=(index, row.chosen) if keep else None)
        if self.steps_done > 0 and self.steps_done % self.config.local_maps.repartition_every == 0:
            self.local_maps.repartition(features_world, ids)

    # ------------------------------------------------------------------ 10. loops
    def _close_loops(self, scan: Scan, points_robot: np.ndarray) -> None:
        """Step 10: hand the scan to the loop closer; a loop it accepts updates the filter.

        The closer keeps its own estimate, the pose graph of keyframes (laser odometry plus
        loops); the pose it is given follows that graph (``_graph_pose``), so its
        predictions and windows are in one frame. Each keyframe is stored in the frame of
        the feature nearest the filter's robot when it was made (its anchor). A loop then
        says where the anchor feature is seen from the robot now, ``⊖(a ⊕ r)`` with ``a``
        the keyframe in the feature's frame and ``r`` the scan in the keyframe's frame:
        a corner observation of an old feature with the registration's covariance, so the
        filter updates with its usual correlations and the correction spreads to the map.
        A loop whose squared Mahalanobis distance from the filter's prediction exceeds
        ``loops.filter_gate`` is not applied to the filter (``inconsistent_with_filter``).
        """
        ekf = self.ekf
        anchor = None
        anchor_cov = None
        if ekf.num_features:
            features_world = ekf.features()
            nearest = int(np.argmin(np.hypot(features_world[:, 0] - ekf.robot[0],
                                              features_world[:, 1] - ekf.robot[1])))
            # The robot in the feature's frame and how well the filter knows it now: a
            # young feature's frame is uncertain, and a loop through it must say so.
            z_hat, hph = ekf.predict_observations(np.array([nearest]))
            jac = inverse_jacobian(z_hat[0])
            anchor = (int(ekf.ids[nearest]), inverse(z_hat[0]))
            anchor_cov = jac @ hph[0] @ jac.T
        keyframes_before = self.loops.num_keyframes
        if self._smoothing:
            # The closer's keyframes live in the graph's frame: so does the pose it is given.
            # Its covariance is the motion chained since the last loop, not the filter's:
            # on real logs the corner updates leave the filter claiming centimetres where
            # the drift is metres (MIT CSAIL, scan 1891: σ 0.07 m against 2.3 m of error),
            # and windows that small miss the loop that would correct it.
            previous = self._graph_pose
            if previous is not None and self.back_end.deferred:
                # The graph's update waits (backend.update_every): its last estimate chained
                # with this step's motion, as the graph's new node starts.
                self._graph_pose = compose(previous, self._last_increment)
            else:
                self._graph_pose = self.back_end.pose(self.back_end.num_nodes - 1)
            if previous is None:
                self._graph_cov = ekf.robot_covariance.copy()
            else:
                self._graph_cov = compose_with_covariance(
                    previous, self._graph_cov, self._last_increment,
                    self._last_increment_cov)[1]
        elif self._graph_pose is None:
            self._graph_pose, self._graph_cov = ekf.robot.copy(), ekf.robot_covariance.copy()
        else:
            self._graph_pose, self._graph_cov = compose_with_covariance(
                self._graph_pose, self._graph_cov, self._last_increment,
                self._last_increment_cov)
        setting = self.config.loops.keyframe_registration
        self.loops.register_keyframes = self._smoothing and (
            setting == "on" or (setting == "auto" and self.predict_source == "odometry"))
        self.loops.laser_prediction = self.predict_source == "scanmatch"
        try:
            event = self.loops.add_scan(scan.index, self._graph_pose, self._graph_cov,
                                        points_robot, self._last_increment,
                                        self._last_increment_cov, anchor=anchor,
                                        sensor_origin=scan.laser_pose[:2])
        except RuntimeError as exc:  # only the back end's solver raises it here
            self._drop_back_end(exc)
            return
        if self.loops.num_keyframes > keyframes_before and anchor_cov is not None:
            self._anchor_covs[self.loops.num_keyframes - 1] = 0.5 * (anchor_cov + anchor_cov.T)
        if event is None:
            return
        if self._smoothing:
            self._loop_joins(scan.index)
        self._graph_pose = (event.optimized_pose if event.optimized_pose is not None
                            else event.measured_pose).copy()
        self._graph_cov = event.absolute_covariance.copy()
        if self._smoothing and self.config.backend.reanchor != "never":
            # The graph has moved the whole past: the filter's map follows it, and the
            # loop's update below then mostly tightens the filter's covariance.
            self._reanchor()
        if not self.config.loops.update_filter:
            return
        feature_id, anchor_pose = self.loops.keyframe_anchor(event.keyframe)
        if feature_id < 0 or feature_id not in self.features or not ekf.has(feature_id):
            self.counters["loops_without_anchor"] += 1
            return
        z, z_cov = loop_as_feature_observation(
            anchor_pose, self._anchor_covs.get(int(event.keyframe)), event.relative,
            event.relative_cov)
        slot = ekf.slot(feature_id)
        z_hat, hph = ekf.predict_observations(np.array([slot]))
        innovation = z - z_hat[0]
        innovation[2] = wrap_angle(innovation[2])
        d2 = float(innovation @ np.linalg.solve(hph[0] + z_cov, innovation))
        gate = self.config.loops.filter_gate
        if gate > 0.0 and d2 > gate:
            self.counters["loops_ekf_inconsistent"] += 1
            return
        ekf.update(np.array([feature_id]), z[None], z_cov[None])
        self.features[feature_id].last_seen = scan.index
        self.counters["loops_applied"] += 1

    def final_trajectory(self) -> tuple[list[str], np.ndarray] | None:
        """The graph's pose ``(K, 3)`` (world frame) of every scan stepped, after the final
        solve, with the scans' timestamp texts (a scan skipped at a standstill takes the pose
        of the last processed scan); None without a graph (the online trajectory is then the
        answer)."""
        if not self._smoothing or self.back_end.num_nodes == 0 or not self.scan_indices:
            return None
        return self.scan_stamps, self.back_end.poses()[self._node_rows(self.scan_indices)]

    def _node_rows(self, scan_indices: list[int]) -> np.ndarray:
        """The graph node ``(K,)`` of each of ``scan_indices`` ``(K,)``: its own, or for a
        scan skipped at a standstill the last processed scan's before it."""
        rows = np.searchsorted(np.asarray(self.back_end.node_scan),
                               np.asarray(scan_indices), side="right") - 1
        return np.maximum(rows, 0)

    def session_trajectory(self) -> tuple[list[str], np.ndarray] | None:
        """The graph's pose ``(K, 3)`` (world frame) of every scan of every session of a
        continued map (the earlier sessions' first, in their order, then this log's), after
        the final solve, with the scans' timestamp texts; None when the map has one session
        or no graph."""
        if not self.earlier_sessions:
            return None
        current = self.final_trajectory()
        if current is None:
            return None
        poses = self.back_end.poses()
        stamps: list[str] = []
        parts: list[np.ndarray] = []
        for indices, session_stamps in self.earlier_sessions:
            parts.append(poses[self._node_rows(indices)])
            stamps.extend(session_stamps)
        stamps.extend(current[0])
        parts.append(current[1])
        return stamps, np.concatenate(parts)

    def retracted_associations(self) -> list[tuple[int, int]]:
        """``(step, feature id)`` of every association the final solve retracted."""
        return [] if self.back_end is None else list(self.back_end.retracted)

    def loop_events(self) -> int:
        """Loop closures accepted so far."""
        return 0 if self.loops is None else int(self.loops.stats["events"])

    def backend_stats(self) -> dict:
        """The back end's figures for ``summary.json`` (the graph's, or ``kind: ekf``; with
        ``error`` when the graph was given up during the run)."""
        if self.back_end is not None:
            return self.back_end.stats()
        stats: dict = {"kind": "ekf"}
        if self.counters.get("backend_failed"):
            stats["error"] = self.backend_error
        return stats

    def final_pose_covariances(self) -> np.ndarray | None:
        """The graph's marginal covariance ``(K, 3, 3)`` of every scan stepped (world-frame
        ``x, y, theta``), or None without a graph or when the graph cannot give them."""
        if not self._smoothing or self.back_end.num_nodes == 0 or not self.scan_indices:
            return None
        try:
            covariances = self.back_end.pose_marginals()
        except RuntimeError:  # an indeterminate graph: the filter's covariances stand
            self.counters["backend_marginals_failed"] += 1
            return None
        return covariances[self._node_rows(self.scan_indices)]

    def finish(self) -> None:
        """End-of-run work: the open local map joined into the global map (map joining),
        the graph's final solve, whose poses and features become the answer (the EKF's
        means are set from it), then every local map re-partitioned with the final feature
        estimates (docs/method.md step 9: when results are written)."""
        self._join_local_map(final=True)
        if self._smoothing and self.ekf is not None:
            try:
                if self._fusing:
                    self._fuse_segments(self.last_index, final=True)
                self.back_end.finish()
                self._reanchor()
            except RuntimeError as exc:
                self._drop_back_end(exc)
            else:
                self._retract_local_map_points()
        if self.joiner is not None:  # a chain of bounded joined maps stays after the end
            table = self.feature_table()
            if len(table["ids"]):
                self.local_maps.repartition(table["features"], table["ids"])
        elif self.ekf is not None and self.ekf.num_features:
            self.local_maps.repartition(self.ekf.features(), self.ekf.ids)
        if self.loops is not None:
            stats = self.loops.stats
            self.registrations["loops"] = {
                "attempted": stats["attempted"], "succeeded": stats["succeeded"],
                "failures": stats["failures"], "keyframes": stats["keyframes"],
                "candidates": stats["candidates"], "events": stats["events"],
                "optimizations": stats["optimizations"],
                "joins": {k.removeprefix("joins_"): stats[k] for k in
                          ("joins_pending", "joins_confirmed", "joins_conflicting",
                           "joins_unconfirmed", "joins_ambiguous")},
                "applied_to_filter": self.counters.get("loops_applied", 0),
                "inconsistent_with_filter": self.counters.get("loops_ekf_inconsistent", 0)}

    def _retract_local_map_points(self) -> None:
        """Take the points every association the final solve retracted added out of the
        local maps (``local_maps.retracted``; ``retracted_not_found`` counts those a
        transfer had merged into another voxel)."""
        features_world, ids = self.ekf.features(), self.ekf.ids
        for scan_index, feature_id in self.retracted_associations():
            self.local_maps.take_out((int(scan_index), int(feature_id)), features_world, ids)
        self.local_maps.forget_kept()

    # ------------------------------------------------------------------ 4. propose
    def _descriptor_arrays(self, ids: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Kinds, opening angles and their variances of the features ``ids`` (default: the
        filter's, in slot order)."""
        infos = [self.features[i] for i in (self.ekf.ids if ids is None else ids)]
        kinds = np.array([f.kind for f in infos], dtype="<U7")
        angles = np.array([f.angle for f in infos], dtype=float)
        angle_var = np.array([f.angle_var for f in infos], dtype=float)
        return kinds, angles, angle_var

    def _labels(self, scan: Scan, observations: Observations) -> np.ndarray | None:
        if self.method != "oracle" or len(observations) == 0:
            return None
        return np.asarray(self.oracle(scan.index, observations.z[:, :2]), dtype=int)

    def _associate(
        self, observations: Observations, rows: list[AssociationRow],
        labels: np.ndarray | None, points_robot: np.ndarray, step: int,
    ) -> tuple[dict[int, int], np.ndarray]:
        """Steps 4-5: fill ``nn`` (and the shape scores) of every row; return matched
        ``{obs: feature id}`` and the observations without candidate (they may become
        features)."""
        # Every run's summary counts deferred corners, 0 included (counts.deferred).
        self.counters["deferred"] += 0
        m = len(observations)
        if m == 0:
            return {}, np.zeros(0, dtype=int)
        with self._gate_covariance(observations):
            return self._associate_with(observations, rows, labels, points_robot, step)

    @contextmanager
    def _gate_covariance(self, observations: Observations):
        """With ``association.gate_covariance = "graph"``, the filter's covariance of the
        robot and of the features the scan may see is, during association only, the
        graph's joint marginal (the last pose propagated by this step's motion), with no
        correlation to the other features; the filter's own is put back afterwards."""
        ekf, back_end = self.ekf, self.back_end
        if (self.config.association.gate_covariance != "graph" or not self._smoothing
                or back_end.num_nodes == 0 or ekf.num_features == 0
                or self._loss_pending is not None):
            yield
            return
        reach = (float(np.hypot(observations.z[:, 0], observations.z[:, 1]).max())
                 + self.config.association.candidate_range + 3.0)
        offsets = ekf.features()[:, :2] - ekf.robot[:2]
        slots = np.flatnonzero((offsets * offsets).sum(axis=1) <= reach * reach)
        ids = ekf.ids[slots]
        if len(slots) == 0 or not all(int(f) in back_end.landmarks for f in ids):
            yield
            return
        node = back_end.num_nodes - 1
        joint = back_end.joint_marginal(node, ids)
        jac_pose, jac_motion = compose_jacobians(back_end.pose(node), self._last_increment)
        k = len(slots)
        lift = np.eye(3 + 3 * k)
        lift[0:3, 0:3] = jac_pose
        graph = lift @ joint @ lift.T
        graph[0:3, 0:3] += jac_motion @ self._last_increment_cov @ jac_motion.T
        rows = np.r_[0:3, (3 + 3 * slots[:, None] + np.arange(3)).ravel()]
        P = ekf.P
        saved = P[rows, :].copy()
        P[rows, :] = 0.0
        P[:, rows] = 0.0
        P[np.ix_(rows, rows)] = 0.5 * (graph + graph.T)
        try:
            yield
        finally:
            P[rows, :] = saved
            P[:, rows] = saved.T

    def _associate_with(
        self, observations: Observations, rows: list[AssociationRow],
        labels: np.ndarray | None, points_robot: np.ndarray, step: int,
    ) -> tuple[dict[int, int], np.ndarray]:
        m = len(observations)
        kinds, angles, angle_var = self._descriptor_arrays()
        cfg = self.config.association
        gating: Gating = individual_compatibility(self.ekf, observations, kinds, angles, cfg,
                                                  feature_angle_var=angle_var)
        ids = self.ekf.ids
        nearest = gating.nearest()
        nearest_d2 = gating.nearest_d2()
        for j, row in enumerate(rows):
            row.nn = int(ids[nearest[j]]) if nearest[j] >= 0 else -1
            row.d2 = float(nearest_d2[j])
        if self.method == "oracle":
            with self.timer("shape_check"):
                self._score_nn_pairs(rows, nearest, points_robot, observations)
            return self._associate_oracle(rows, labels)
        if self.method == "vorslam":
            with self.timer("shape_check"):
                assigned_slots = self._shape_checked(observations, rows, gating, points_robot,
                                                     step)
        elif self.method == "jcbb":
            result = jcbb(self.ekf, observations, gating, cfg)
            if result.truncated:
                self.counters["jcbb_truncated"] += 1
            assigned_slots = result.assigned
            for j in range(m):
                if assigned_slots[j] < 0 and len(gating.candidates[j]):
                    rows[j].reason = "not_jointly_compatible"
        else:
            assigned_slots, conflict = nearest_neighbour(gating)
            for j in np.flatnonzero(conflict):
                rows[j].reason = "lost_conflict"
        if self.method != "vorslam":
            with self.timer("shape_check"):
                self._score_nn_pairs(rows, nearest, points_robot, observations)
        matched = {j: int(ids[s]) for j, s in enumerate(assigned_slots) if s >= 0}
        unmatched = np.array([j for j in range(m) if len(gating.candidates[j]) == 0], dtype=int)
        return matched, unmatched

    # ------------------------------------------------------------------ 5. check shapes
    def _score(self, slot: int, points_robot: np.ndarray, z: np.ndarray, z_cov: np.ndarray,
               use_icp: bool | None = None, count: bool = True,
               cache: dict | None = None) -> PairScore:
        start = 3 + 3 * int(slot)
        feature_cov = self.ekf.P[start : start + 3, start : start + 3]
        score = self.shape_checker.score(self.local_maps, self.ekf.features(), self.ekf.ids,
                                         int(slot), points_robot, z, use_icp, z_cov,
                                         feature_cov, cache)
        if count:
            self.counters[f"check_{score.verdict}"] += 1
        return score

    @staticmethod
    def _log_score(row: AssociationRow, score: PairScore) -> None:
        row.vs, row.vb, row.check = score.vs, score.vb, score.verdict
        row.extra["icp_outlier"] = score.icp_outlier
        row.extra["icp_shift"] = score.icp_shift
        row.extra["icp_d2"] = score.icp_d2

    def _score_nn_pairs(self, rows: list[AssociationRow], nearest: np.ndarray,
                        points_robot: np.ndarray, observations: Observations) -> None:
        """Methods nn and jcbb: score the NN pair of every observation, for the record
        (VS and VB always, the ICP fitness when ``shape.icp_every_method``)."""
        use_icp = self.config.shape.icp_every_method and self.config.shape.icp_fitness
        for j, row in enumerate(rows):
            if nearest[j] >= 0:
                self._log_score(row, self._score(nearest[j], points_robot, observations.z[j],
                                                 observations.cov[j], use_icp))

    def _shape_checked(self, observations: Observations, rows: list[AssociationRow],
                       gating: Gating, points_robot: np.ndarray, step: int) -> np.ndarray:
        """VorSLAM's association (docs/method.md step 5): NN proposes, the shapes decide.

        ``shape.choice = "joint"`` (the default) is :meth:`_joint_shape_checked`. With
        ``"veto"`` only NN's proposal is scored and a failed check
        rejects the observation; with ``"nearest"`` the gated candidates are scored in D²
        order and the first that passes wins; with ``"best"`` the passing candidate with
        the best ICP fitness (or VS without ICP) wins. A nearest candidate whose sides are
        too thin to compare is ``unknown``: NN decides. When every candidate checked fails
        the observation is rejected: it neither updates nor creates a feature. At most one
        observation per feature (the smaller D² wins), and a set of pairs that revisits
        features last seen long ago must be jointly compatible.
        """
        cfg = self.config.shape
        if cfg.choice == "joint":
            return self._joint_shape_checked(observations, rows, gating, points_robot, step)
        m = len(observations)
        assigned = -np.ones(m, dtype=int)
        assigned_d2 = np.full(m, np.inf)
        passed: list[list[int]] = [[] for _ in range(m)]
        for j in range(m):
            limit = 1 if cfg.choice == "veto" else cfg.max_candidates
            candidates = gating.candidates[j][:limit]
            if len(candidates) == 0:
                continue
            scores = []
            for c in candidates:
                scores.append(self._score(c, points_robot, observations.z[j],
                                          observations.cov[j]))
                if cfg.choice == "nearest" and scores[-1].verdict == PASS:
                    break  # the nearest candidate that passes: no need to score the rest
            if scores[0].verdict == UNKNOWN:
                assigned[j], assigned_d2[j] = candidates[0], gating.d2[j][0]
                self._log_score(rows[j], scores[0])
                passed[j] = [int(candidates[0])]
                continue
            ok = [k for k, sc in enumerate(scores) if sc.verdict == PASS]
            passed[j] = [int(candidates[k]) for k in ok]
            if not ok:
                self._log_score(rows[j], scores[0])
                rows[j].reason = "shape_check_failed:" + scores[0].reason
                continue
            best = (min(ok, key=lambda k: (_fitness(scores[k]), gating.d2[j][k]))
                    if cfg.choice == "best" else ok[0])
            assigned[j], assigned_d2[j] = candidates[best], gating.d2[j][best]
            self._log_score(rows[j], scores[best])
        for slot in np.unique(assigned[assigned >= 0]):
            rivals = np.flatnonzero(assigned == slot)
            if len(rivals) > 1:
                winner = rivals[np.argmin(assigned_d2[rivals])]
                for j in rivals[rivals != winner]:
                    assigned[j] = -1
                    rows[j].reason = "lost_conflict"
        return self._revisit_test(observations, rows, gating, assigned, passed, step)

    def _joint_shape_checked(self, observations: Observations, rows: list[AssociationRow],
                             gating: Gating, points_robot: np.ndarray, step: int
                             ) -> np.ndarray:
        """Joint compatibility with shape evidence (``shape.choice = "joint"``).

        Every gated candidate (the ``max_candidates`` nearest) gets VS/VB; the ICP fitness
        only where VS/VB does not already decide (:meth:`_needs_icp`). A pair enters a
        hypothesis only if no check vetoes it; JCBB then chooses the scan's pairs jointly,
        the largest jointly compatible set, ties broken by the summed shape cost
        (:meth:`_shape_cost`) and then the joint NIS; a chosen pair with a rival the
        joint test and the shapes cannot tell from it is ``deferred``
        (:meth:`_ambiguous`). An observation all of whose
        candidates fail is rejected (it neither updates nor creates a feature); one with
        passing candidates left out of the hypothesis is ``not_jointly_compatible``.
        Returns the feature slot ``(m,)`` of every observation or -1.
        """
        cfg = self.config.shape
        m = len(observations)
        z, cov = observations.z, observations.cov
        candidates = [[int(c) for c in gating.candidates[j][: cfg.max_candidates]]
                      for j in range(m)]
        scores: dict[tuple[int, int], PairScore] = {}
        sides: dict = {}  # the map and scan sides, shared by the pairs of this stage
        for j in range(m):
            for c in candidates[j]:
                scores[(j, c)] = self._score(c, points_robot, z[j], cov[j], use_icp=False,
                                             count=False, cache=sides)
        passed = [[c for c in candidates[j] if scores[(j, c)].verdict != FAIL]
                  for j in range(m)]
        if cfg.icp_fitness:
            wanted = Counter(c for ok in passed for c in ok)
            for j in range(m):
                for c in passed[j]:
                    if (scores[(j, c)].verdict == PASS
                            and self._needs_icp(c, len(passed[j]), wanted[c], step)):
                        scores[(j, c)] = self._score(c, points_robot, z[j], cov[j],
                                                     use_icp=True, count=False, cache=sides)
                        self.counters["icp_fitness_runs"] += 1
            passed = [[c for c in passed[j] if scores[(j, c)].verdict != FAIL]
                      for j in range(m)]
        for score in scores.values():
            self.counters[f"check_{score.verdict}"] += 1
        restricted = Gating([np.array(ok, dtype=int) for ok in passed],
                            [np.zeros(len(ok)) for ok in passed])
        cost = {pair: self._shape_cost(score) for pair, score in scores.items()}
        result = jcbb(self.ekf, observations, restricted, self.config.association, cost,
                      cfg.defer_margin)
        if result.truncated:
            self.counters["jcbb_truncated"] += 1
        assigned = result.assigned
        rivals = self._ambiguous(observations, passed, cost, assigned)
        self.counters["deferred"] += len(rivals)
        for j in range(m):
            if j in rivals:
                self._log_score(rows[j], scores[(j, int(assigned[j]))])
                rows[j].decision = DEFERRED
                rows[j].reason = "deferred:" + ",".join(
                    str(int(self.ekf.ids[s])) for s in (int(assigned[j]), *rivals[j]))
                assigned[j] = -1
            elif assigned[j] >= 0:
                self._log_score(rows[j], scores[(j, int(assigned[j]))])
            elif candidates[j]:
                first = scores[(j, candidates[j][0])]
                self._log_score(rows[j], first)
                rows[j].reason = ("not_jointly_compatible" if passed[j]
                                  else "shape_check_failed:" + first.reason)
        return assigned

    def _ambiguous(self, observations: Observations, passed: list[list[int]],
                   cost: dict[tuple[int, int], float], assigned: np.ndarray
                   ) -> dict[int, list[int]]:
        """The observations of the chosen hypothesis to defer, each with its rival slots.

        An observation is deferred when a jointly compatible hypothesis of the same size
        pairs it with another of its passing candidates and its total shape cost is within
        ``shape.defer_margin`` of the chosen one's: neither the scan's geometry nor the
        shapes can tell the features apart (look-alike pilasters one pitch apart, alone
        or the whole scan shifted by a pitch); a rival within ``shape.duplicate_distance``
        of the chosen feature is the same corner mapped twice and does not count. A later
        scan that sees the corner from where it is unambiguous associates it as usual; one
        that never does leaves it unmatched.
        """
        cfg = self.config
        chosen = [(j, int(s)) for j, s in enumerate(assigned) if s >= 0]
        total = sum(cost.get(pair, 0.0) for pair in chosen)
        out: dict[int, list[int]] = {}
        positions = self.ekf.features()[:, :2]
        for j, slot in chosen:
            # A rival at the chosen feature's vertex is that corner mapped twice (a
            # duplicate feature): either is the right place, deferring would only lose it.
            others = [c for c in passed[j] if c != slot
                      and np.hypot(*(positions[c] - positions[slot]))
                      >= cfg.shape.duplicate_distance]
            if not others:
                continue
            # The best hypothesis in which j takes a rival.
            trial = Gating([np.array(others if k == j else ok, dtype=int)
                            for k, ok in enumerate(passed)],
                           [np.zeros(len(others if k == j else ok))
                            for k, ok in enumerate(passed)])
            result = jcbb(self.ekf, observations, trial, cfg.association, cost,
                          cfg.shape.defer_margin)
            rival = int(result.assigned[j])
            pairs = [(k, int(s)) for k, s in enumerate(result.assigned) if s >= 0]
            if (rival >= 0 and len(pairs) == len(chosen)
                    and sum(cost.get(p, 0.0) for p in pairs) - total <= cfg.shape.defer_margin):
                out[j] = [rival]
        return out

    def _needs_icp(self, slot: int, passing: int, contested: int, step: int) -> bool:
        """Whether a pair that passed VS/VB also needs the ICP fitness: when its observation
        has another passing candidate (``passing`` > 1), when another observation also
        wants the feature (``contested`` > 1), when the feature is a revisit (last seen more
        than ``revisit_steps`` ago) or was not matched at the previous scan (a track
        starting or resuming); a continuing, unambiguous track is decided by VS/VB."""
        if passing > 1 or contested > 1:
            return True
        info = self.features[int(self.ekf.ids[slot])]
        if step - info.last_seen > self.config.shape.revisit_steps:
            return True
        return info.last_seen != self.last_index or self.config.shape.icp_on_tracks

    def _shape_cost(self, score: PairScore) -> float:
        """A pair's shape cost for JCBB's ties (smaller is better): VS, VB and (where
        computed) the ICP outlier fraction, each over its veto threshold; 2 for a pair
        whose sides are too thin to compare (no evidence ranks below weak evidence)."""
        cfg = self.config.shape
        if score.verdict == UNKNOWN:
            return 2.0
        cost = score.vs / max(cfg.vs_max, 1e-9) + score.vb / max(cfg.vb_max, 1e-9)
        if np.isfinite(score.icp_outlier):
            cost += score.icp_outlier / max(cfg.icp_outlier_max, 1e-9)
        return float(cost)

    def _revisit_test(self, observations: Observations, rows: list[AssociationRow],
                      gating: Gating, assigned: np.ndarray, passed: list[list[int]],
                      step: int) -> np.ndarray:
        """A set of pairs with a feature last seen more than ``revisit_steps`` ago must be
        jointly compatible; if it is not, JCBB picks among the pairs that passed."""
        pairs = [(j, int(s)) for j, s in enumerate(assigned) if s >= 0]
        ids = self.ekf.ids
        revisit = any(step - self.features[int(ids[s])].last_seen > self.config.shape.revisit_steps
                      for _, s in pairs)
        if not revisit:
            return assigned
        self.counters["revisits"] += 1
        nis = JointCompatibility(self.ekf, observations).nis(pairs)
        if nis < self.config.association.joint_gate(3 * len(pairs)):
            return assigned
        self.counters["revisit_jc_failed"] += 1
        restricted = Gating([np.array(c, dtype=int) for c in passed],
                            [np.zeros(len(c)) for c in passed])
        result = jcbb(self.ekf, observations, restricted, self.config.association)
        for j in range(len(assigned)):
            if assigned[j] >= 0 and result.assigned[j] < 0:
                rows[j].reason = "revisit_not_jointly_compatible"
        return result.assigned

    def _associate_oracle(
        self, rows: list[AssociationRow], labels: np.ndarray
    ) -> tuple[dict[int, int], np.ndarray]:
        matched: dict[int, int] = {}
        unmatched = []
        used: set[int] = set()
        for j, label in enumerate(labels):
            if label < 0:
                rows[j].reason = "no_true_corner"
                continue
            feature = self._label_to_feature.get(int(label))
            if feature is None:
                unmatched.append(j)
            elif feature not in used:
                matched[j] = feature
                used.add(feature)
        return matched, np.array(unmatched, dtype=int)

    # ------------------------------------------------------------------ 6. refine
    def _refine(self, observations: Observations, rows: list[AssociationRow],
                matched: dict[int, int], parts: list[np.ndarray], scan: Scan) -> Observations:
        """Step 6 (paper eq. 17): each accepted corner refined by ICP of its scan part
        against its feature's local map; the refined corner and the registration's
        covariance replace the raw ones (failures keep the raw corner, counted)."""
        z = observations.z.copy()
        cov = observations.cov.copy()
        features_world = self.ekf.features()
        for j, fid in matched.items():
            result = refine_observation(
                self.local_maps, fid, self.ekf.slot(fid), features_world, parts[j],
                observations.z[j], observations.cov[j], self.config.refine,
                self.config.scanmatch, scan.laser_pose[:2])
            self._count_registration("icp", not result.ok, result.failure)
            rows[j].extra["refined"] = result.ok
            if result.ok:
                z[j], cov[j] = result.z, result.cov
                rows[j].extra.update(refined_z=result.z, refined_cov=result.cov,
                                     raw_cov=observations.cov[j], refine_shift=result.shift)
        return Observations(z, cov, observations.kind, observations.angle,
                            observations.angle_var)

    # ------------------------------------------------------------------ 7. update
    def _update(self, step: int, observations: Observations, rows: list[AssociationRow],
                matched: dict[int, int]) -> None:
        if not matched:
            return
        obs_index = np.array(sorted(matched), dtype=int)
        feature_ids = np.array([matched[j] for j in obs_index], dtype=int)
        self.ekf.update(feature_ids, observations.z[obs_index], observations.cov[obs_index])
        for j, fid in zip(obs_index, feature_ids, strict=True):
            rows[j].chosen = int(fid)
            rows[j].decision = MATCHED
            info = self.features[int(fid)]
            info.last_seen = step
            info.observations += 1
            info.fuse_angle(float(observations.angle[j]), float(observations.angle_var[j]))
        self.counters["matched"] += len(obs_index)

    # ------------------------------------------------------------------ 8. augment
    def _add_features(self, step: int, observations: Observations, rows: list[AssociationRow],
                      candidates: np.ndarray, labels: np.ndarray | None = None) -> None:
        for j in candidates:
            j = int(j)
            if self.localize:
                rows[j].reason = "localization"
                continue
            if self.method != "oracle":
                distinct, _ = is_distinct(self.ekf, observations.z[j], observations.cov[j],
                                          self.config.association)
                if not distinct:
                    rows[j].reason = "not_distinct"
                    rows[j].nn = -1
                    self.counters["not_distinct"] += 1
                    continue
            elif labels is None or labels[j] < 0:
                continue
            fid = self.ekf.augment(observations.z[j], observations.cov[j])
            label = int(labels[j]) if labels is not None else -1
            angle_var = max(float(observations.angle_var[j]), FeatureInfo.ANGLE_STD_FLOOR**2)
            self.features[fid] = FeatureInfo(str(observations.kind[j]),
                                             float(observations.angle[j]), angle_var, step,
                                             step, label=label)
            if label >= 0:
                self._label_to_feature[label] = fid
            rows[j].chosen = fid
            rows[j].decision = NEW
            self.counters["new"] += 1

    # ------------------------------------------------------------------ records
    def _record(self, scan: Scan, skipped: bool, rows: list[AssociationRow] | None = None
                ) -> StepRecord:
        if not skipped and self.segments.segments:
            self.segments.saw_scan(scan.index)
        self.steps_done += 1
        self.last_index = scan.index
        self.scan_indices.append(int(scan.index))
        self.scan_stamps.append(str(scan.stamp))
        for row in rows or []:
            if row.decision == REJECTED:
                self.counters["rejected"] += 1
        if self.joiner is None:
            pose, pose_cov = self.ekf.robot, self.ekf.robot_covariance
        else:  # the open local map joined: the answer the full EKF would give
            with self.timer("map_joining"):
                pose, pose_cov = self.joiner.robot_joined(self.ekf)
        return StepRecord(
            index=scan.index, timestamp=scan.timestamp, stamp=scan.stamp,
            pose=pose, pose_covariance=pose_cov,
            skipped=skipped, associations=rows or [], features=self.num_features,
        )

    # ------------------------------------------------------------------ saving
    def state_dict(self) -> dict[str, np.ndarray]:
        """The filter's whole state as plain arrays (``--save``): EKF, feature descriptors,
        local maps, laser odometry, the motion pending over skipped scans, counters."""
        state: dict[str, np.ndarray] = {}
        if self.ekf is not None:
            state.update({f"ekf/{k}": v for k, v in self.ekf.state_dict().items()})
        ids = sorted(self.features)
        infos = [self.features[i] for i in ids]
        state["features/ids"] = np.asarray(ids, dtype=np.int64)
        state["features/kind"] = np.asarray([f.kind for f in infos], dtype="<U7")
        state["features/numbers"] = np.asarray(
            [[f.angle, f.angle_var] for f in infos], dtype=float).reshape(-1, 2)
        state["features/integers"] = np.asarray(
            [[f.created, f.last_seen, f.observations, f.label] for f in infos],
            dtype=np.int64).reshape(-1, 4)
        state.update({f"local_maps/{k}": v for k, v in self.local_maps.state_dict().items()})
        if self.laser_odometry is not None:
            state.update({f"odometry/{k}": v
                          for k, v in self.laser_odometry.state_dict().items()})
        if self.loops is not None:
            state.update({f"loops/{k}": v for k, v in self.loops.state_dict().items()})
        if self.back_end is not None:
            state.update({f"backend/{k}": v for k, v in self.back_end.state_dict().items()})
        state.update({f"tracking/{k}": v for k, v in self.tracking.state_dict().items()})
        if self.joiner is not None:  # map joining: the closed local maps and their dense maps
            state.update({f"joiner/{k}": v for k, v in self.joiner.state_dict().items()})
            state.update({f"joined_dense/{k}": v
                          for k, v in self._joined_dense.state_dict().items()})
            state["pipeline/local_travel"] = np.array(self._local_travel)
        state["pipeline/scan_indices"] = np.asarray(self.scan_indices, dtype=np.int64)
        state["pipeline/scan_stamps"] = np.asarray(self.scan_stamps, dtype=str)
        state["pipeline/earlier_session_lengths"] = np.asarray(
            [len(indices) for indices, _ in self.earlier_sessions], dtype=np.int64)
        state["pipeline/earlier_scan_indices"] = np.asarray(
            [i for indices, _ in self.earlier_sessions for i in indices], dtype=np.int64)
        state["pipeline/earlier_scan_stamps"] = np.asarray(
            [t for _, stamps in self.earlier_sessions for t in stamps], dtype=str)
        state["pipeline/last_increment"] = np.concatenate(
            (self._last_increment, self._last_increment_cov.ravel()))
        keys = sorted(self._anchor_covs)
        state["pipeline/anchor_keyframes"] = np.asarray(keys, dtype=np.int64)
        state["pipeline/anchor_covs"] = np.asarray(
            [self._anchor_covs[k] for k in keys], dtype=float).reshape(-1, 3, 3)
        if self._graph_pose is not None:
            state["pipeline/graph_pose"] = np.concatenate(
                (self._graph_pose, self._graph_cov.ravel()))
        state["pipeline/last_odometry"] = (np.full(3, np.nan) if self._last_odometry is None
                                           else self._last_odometry)
        state["pipeline/pending"] = self._pending
        state["pipeline/pending_cov"] = self._pending_cov
        labels = sorted(self._label_to_feature.items())
        state["pipeline/labels"] = np.asarray(labels, dtype=np.int64).reshape(-1, 2)
        state["pipeline/steps"] = np.array([self.steps_done, self.last_index])
        state["pipeline/predict_source"] = np.array(self.predict_source)
        state["pipeline/recovery_json"] = np.array(json.dumps({
            "segments": self.segments.state_json(),
            "landmark_node": [[k, v] for k, v in self._landmark_node.items()],
            "fixes_used": sorted(self.fix_pairing.used) if self.fix_pairing else [],
            "loss_pending": None if self._loss_pending is None else self._loss_pending.step,
            "loss_start": self._loss_start, "failed_since": self._failed_since,
            "loss_wheel": self._loss_wheel,
            "relocalised": (None if self._relocalised is None else
                            [self._relocalised[0], *self._relocalised[1].tolist()]),
            "places": [self._places[0], [[n, *p.tolist()] for n, p in self._places[1]]],
            "context_segment": self._context[0],
            "fused": [[k, v] for k, v in self.fused.items()],
            "fuse_pending": self._fuse_pending, "fuse_last": self._fuse_last,
            "inflate_pending": self._inflate_pending,
            "index_offset": self.index_offset,
            "steps_before_session": self.steps_before_session,
            "session_pending": self._session_pending,
            "steps_since_update": self._steps_since_update}))
        kept = self._context[1]
        state["pipeline/relocalise_context"] = (
            np.concatenate([np.column_stack([np.full(len(p), n, dtype=float), p])
                            for n, p in kept]) if kept else np.zeros((0, 3)))
        state["pipeline/relocalise_context_nodes"] = np.array([n for n, _ in kept], dtype=int)
        state["pipeline/counts_json"] = np.array(json.dumps(
            {"counters": dict(self.counters), "registrations": self.registrations}))
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Continue from a state saved by :meth:`state_dict` (same configuration)."""
        from vorslam.odometry import LaserOdometry

        ekf = {k.split("/", 1)[1]: v for k, v in state.items() if k.startswith("ekf/")}
        self.ekf = (EKF.from_state_dict(ekf, capacity=self.config.ekf.initial_capacity)
                    if ekf else None)
        self.features = {}
        numbers = state["features/numbers"]
        integers = state["features/integers"]
        for k, fid in enumerate(state["features/ids"]):
            created, last_seen, count, label = (int(v) for v in integers[k])
            self.features[int(fid)] = FeatureInfo(
                str(state["features/kind"][k]), float(numbers[k, 0]), float(numbers[k, 1]),
                created, last_seen, count, label)
        maps = {k.split("/", 1)[1]: v for k, v in state.items() if k.startswith("local_maps/")}
        self.local_maps = LocalMaps.from_state_dict(maps, self.config.local_maps)
        odometry = {k.split("/", 1)[1]: v for k, v in state.items() if k.startswith("odometry/")}
        self.predict_source = str(state["pipeline/predict_source"])
        self.laser_odometry = (LaserOdometry.from_state_dict(odometry, self.config.odometry)
                               if odometry else None)
        tracking = {k.split("/", 1)[1]: v for k, v in state.items()
                    if k.startswith("tracking/")}
        if tracking:  # states saved before the monitor existed start it afresh
            self.tracking.load_state_dict(tracking)
        loops = {k.split("/", 1)[1]: v for k, v in state.items() if k.startswith("loops/")}
        if loops and self.config.loops.enabled:
            from vorslam.loops import LoopCloser

            self.loops = LoopCloser.from_state_dict(loops, self.config.loops)
        backend = {k.split("/", 1)[1]: v for k, v in state.items() if k.startswith("backend/")}
        if backend and self.config.backend.kind == "graph":
            cfg = self.config.loops
            self.back_end = GraphBackend.from_state_dict(backend, self.config.backend,
                                                         cfg.robust_kernel, cfg.kernel_scale,
                                                         cfg.outlier_chi2,
                                                         simulated=self.simulated)
        else:  # saved without a graph (the EKF alone, or the graph given up): none now
            self.back_end = None
        if self.loops is not None:
            self.loops.back_end = self.back_end
            self.loops.component_of = (None if self.back_end is None
                                       else self._component_of_scan)
        joiner = {k.split("/", 1)[1]: v for k, v in state.items() if k.startswith("joiner/")}
        self.joiner, self._joined_dense, self._local_travel = None, None, 0.0
        if joiner:
            self.joiner = MapJoiner.from_state_dict(joiner, self._descriptors_compatible,
                                                    self._join_config())
            dense = {k.split("/", 1)[1]: v for k, v in state.items()
                     if k.startswith("joined_dense/")}
            self._joined_dense = LocalMaps.from_state_dict(dense, self.config.local_maps)
            self._local_travel = float(state["pipeline/local_travel"])
        if "pipeline/scan_indices" in state:
            self.scan_indices = [int(v) for v in state["pipeline/scan_indices"]]
            self.scan_stamps = [str(v) for v in state["pipeline/scan_stamps"]]
        self.earlier_sessions = []
        if "pipeline/earlier_session_lengths" in state:
            indices = [int(v) for v in state["pipeline/earlier_scan_indices"]]
            stamps = [str(v) for v in state["pipeline/earlier_scan_stamps"]]
            start = 0
            for length in (int(v) for v in state["pipeline/earlier_session_lengths"]):
                self.earlier_sessions.append((indices[start:start + length],
                                              stamps[start:start + length]))
                start += length
        if "pipeline/last_increment" in state:
            packed = np.asarray(state["pipeline/last_increment"], dtype=float)
            self._last_increment = packed[:3].copy()
            self._last_increment_cov = packed[3:].reshape(3, 3).copy()
        if "pipeline/anchor_keyframes" in state:
            self._anchor_covs = {int(k): np.array(c, dtype=float) for k, c in
                                 zip(state["pipeline/anchor_keyframes"],
                                     state["pipeline/anchor_covs"], strict=True)}
        if "pipeline/graph_pose" in state:
            packed = np.asarray(state["pipeline/graph_pose"], dtype=float)
            self._graph_pose = packed[:3].copy()
            self._graph_cov = packed[3:].reshape(3, 3).copy()
        last = np.asarray(state["pipeline/last_odometry"], dtype=float)
        self._last_odometry = None if np.isnan(last).any() else last.copy()
        self._pending = np.asarray(state["pipeline/pending"], dtype=float).copy()
        self._pending_cov = np.asarray(state["pipeline/pending_cov"], dtype=float).copy()
        self._label_to_feature = {int(a): int(b) for a, b in state["pipeline/labels"]}
        self.steps_done, self.last_index = (int(v) for v in state["pipeline/steps"])
        if "pipeline/recovery_json" in state:
            recovery = json.loads(str(state["pipeline/recovery_json"]))
            self.segments = SegmentTracker.from_json(recovery["segments"])
            self._landmark_node = {int(k): int(v) for k, v in recovery["landmark_node"]}
            self.fused = {int(k): int(v) for k, v in recovery.get("fused", [])}
            self._fuse_pending = bool(recovery.get("fuse_pending", False))
            self._fuse_last = int(recovery.get("fuse_last", -1))
            if self.fix_pairing is not None:
                self.fix_pairing.used = {int(v) for v in recovery["fixes_used"]}
            pending = recovery["loss_pending"]
            self._loss_pending = (None if pending is None else next(
                (x for x in self.tracking.losses if x.step == pending), None))
            self._inflate_pending = bool(recovery["inflate_pending"])
            self._loss_start = int(recovery["loss_start"])
            self._failed_since = recovery["failed_since"]
            self._loss_wheel = bool(recovery.get("loss_wheel", False))
            # A continued map's run, resumed: its new scans keep their numbering.
            self.index_offset = int(recovery.get("index_offset", 0))
            self.steps_before_session = int(recovery.get("steps_before_session", 0))
            self._session_pending = bool(recovery.get("session_pending", False))
            self._steps_since_update = int(recovery.get("steps_since_update", 0))
            found = recovery.get("relocalised")
            self._relocalised = (None if found is None
                                 else (int(found[0]), np.array(found[1:], dtype=float)))
            segment, places = recovery.get("places", [-1, []])
            self._places = (int(segment), [(int(p[0]), np.array(p[1:], dtype=float))
                                           for p in places])
            rows = state.get("pipeline/relocalise_context", np.zeros((0, 3)))
            nodes = state.get("pipeline/relocalise_context_nodes", np.zeros(0, dtype=int))
            self._context = (int(recovery.get("context_segment", -1)),
                             [(int(n), np.asarray(rows[rows[:, 0] == n, 1:], dtype=float))
                              for n in np.asarray(nodes).tolist()])
        counts = json.loads(str(state["pipeline/counts_json"]))
        self.counters = defaultdict(int, counts["counters"])
        self.registrations = counts["registrations"]

    def start_session(self) -> None:
        """Continue this (loaded) map with a new log (``vorslam run NEW_LOG --map STATE``):
        the robot restarts at the next scan's odometry pose in the map frame (as with
        :meth:`start_localization`, so the new log should start near where its odometry
        says), as the first pose of a new map segment (weak prior, inflated covariance),
        which relocalisation against the old map (:meth:`_relocalise`) or loops join; then
        mapping goes on. The new log's scans are numbered on from the saved ones
        (:attr:`index_offset` is added to their indices) so that no node, keyframe or step
        is confused with an old one; :meth:`final_trajectory` covers the new log,
        :meth:`session_trajectory` every session."""
        if not self._segmenting:
            raise ConfigError("backend.kind", "continuing a map (--map) needs the factor "
                                              "graph with segments (backend.kind = 'graph', "
                                              "backend.segments = true)")
        self._restart_robot = True
        if self.laser_odometry is not None:
            self.laser_odometry.reset()
        self._last_odometry = None
        self._pending = np.zeros(3)
        self._pending_cov = np.zeros((3, 3))
        self.index_offset = self.last_index + 1
        self.steps_before_session = self.steps_done
        if self.scan_indices:
            self.earlier_sessions.append((self.scan_indices, self.scan_stamps))
        self.scan_indices, self.scan_stamps = [], []
        self._session_pending = True
        self._inflate_pending = True
        # The new log's clock and odometry are its own: the monitor starts afresh (the old
        # session's losses stay listed).
        losses = self.tracking.losses
        self.tracking = TrackingMonitor(self.config.tracking, self.config.odometry)
        self.tracking.losses = list(losses)
        self._failed_since = None

    def start_localization(self) -> None:
        """Localization only on the current map: from now on no feature is added and the
        local maps do not grow; the robot restarts at the next scan's odometry pose (the
        map's frame is the first pose of the run that built it) and laser odometry starts
        afresh. Features are still refined by the filter's updates."""
        self.localize = True
        self._restart_robot = True
        if self.laser_odometry is not None:
            self.laser_odometry.reset()
        self._last_odometry = None
        self._pending = np.zeros(3)
        self._pending_cov = np.zeros((3, 3))

    # ------------------------------------------------------------------ results
    @property
    def num_features(self) -> int:
        """Features in the map (with map joining: the joined maps' and the open local
        map's, whose duplicates of joined features count until its join removes them)."""
        open_map = 0 if self.ekf is None else self.ekf.num_features
        if self.joiner is None:
            return open_map
        return open_map + sum(ekf.num_features for ekf in self.joiner.maps)

    def feature_table(self) -> dict[str, np.ndarray]:
        """The map: ids ``(n,)``, features ``(n, 3)`` world frame, marginal stds ``(n, 3)``,
        kinds ``(n,)`` and angles ``(n,)``."""
        if self.ekf is None:
            return {"ids": np.zeros(0, dtype=int), "features": np.zeros((0, 3)),
                    "std": np.zeros((0, 3)), "kind": np.zeros(0, dtype="<U7"),
                    "angle": np.zeros(0)}
        # With map joining the map is the closed local maps and the open one joined (the
        # filter itself is left alone: that join is done again when the local map closes).
        if self.joiner is not None and self.joiner.max_features:
            # A chain of bounded joined maps: each feature's world marginal, no dense joint.
            ids, features, covs = self.joiner.world_table(self.ekf)
            std = np.sqrt(np.maximum(np.diagonal(covs, axis1=1, axis2=2), 0.0))
            kinds, angles, _ = self._descriptor_arrays(ids)
            return {"ids": ids, "features": features, "std": std, "kind": kinds,
                    "angle": angles}
        ekf = self.ekf if self.joiner is None else self.joiner.joined(self.ekf)[0]
        covs = ekf.feature_covariances()
        if self._smoothing and self.back_end.final is not None and ekf.num_features:
            try:
                covs = self.back_end.landmark_marginals(ekf.ids)
            except RuntimeError:  # an indeterminate graph: the filter's covariances stand
                self.counters["backend_marginals_failed"] += 1
        std = np.sqrt(np.maximum(np.diagonal(covs, axis1=1, axis2=2), 0.0))
        kinds, angles, _ = self._descriptor_arrays(ekf.ids)
        return {"ids": ekf.ids, "features": ekf.features().copy(), "std": std,
                "kind": kinds, "angle": angles}

    # ------------------------------------------------------------------ map joining
    def _join_local_map(self, final: bool = False) -> None:
        """Local maps and map joining (Tardós et al. 2002; ``ekf.local_map_features``,
        ``ekf.local_map_distance``, ``ekf.map_joining``).

        When the open local map holds ``local_map_features`` features or the robot has
        travelled ``local_map_distance`` in it (``final``: always), it is closed and joined
        into the global map (:class:`vorslam.mapjoin.MapJoiner`): the features found in
        both by the joint-compatibility test become one, their descriptors and dense maps
        merged into the survivor's. A new local map starts at the robot with zero
        covariance. Called after the prediction and before the step's observations: they
        all go to the new map (each observation is in one map only, the maps stay
        independent), as features seen from its origin, which anchors the robot as in the
        first map. (Started after the update, the robot would move with the full process
        noise before it saw any feature; on the corridor the local maps' heading then went
        overconfident and the joins missed pairs.) Association, shape checks and
        refinement work on the open local map only. With ``final`` (the end of a run) the
        joined map becomes the filter and its dense maps the local maps, so the outputs
        need nothing else.
        """
        cfg = self.config.ekf
        if (self.ekf is None or self.localize
                or (cfg.local_map_features == 0 and cfg.local_map_distance == 0.0)):
            return
        if not final:
            self._local_travel += float(np.hypot(self._last_increment[0],
                                                 self._last_increment[1]))
            full = ((cfg.local_map_features and self.ekf.num_features >= cfg.local_map_features)
                    or (cfg.local_map_distance and self._local_travel >= cfg.local_map_distance))
            if not full:
                return
        elif self.joiner is None:
            return  # the run never closed a local map: it is the global map already
        with self.timer("map_joining"):
            if self.joiner is None:
                self.joiner = MapJoiner(cfg.map_joining, self._descriptors_compatible,
                                        self._join_config(), cfg.join_max_features)
                self._joined_dense = LocalMaps(self.config.local_maps)
            merged = self.joiner.add(self.ekf)
            if final:
                merged.update(self.joiner.collapse())
            for dup, survivor in merged.items():
                self._merge_feature_info(dup, survivor)
            self._joined_dense.absorb(self.local_maps, merged)
            self.counters["local_maps_closed"] += 1
            self.counters["map_joining_pairs"] += len(merged)
            if final and len(self.joiner.maps) > 1:
                # Joined maps bounded (ekf.join_max_features): the chain stays, read by
                # feature_table(); the filter is an empty local map at the last robot.
                self.ekf = start_local_map(cfg.initial_capacity, first_id=self.joiner.next_id)
                self.local_maps = self._joined_dense
                return
            if final:
                self.ekf = self.joiner.maps[0]
                self.local_maps = self._joined_dense
                self.joiner, self._joined_dense = None, None
                return
            self.ekf = start_local_map(cfg.initial_capacity, first_id=self.joiner.next_id)
            self.local_maps = LocalMaps(self.config.local_maps)
            self._label_to_feature = {}  # the oracle's corners are new in each local map
            self._local_travel = 0.0

    def _join_config(self) -> JoinConfig:
        """The joins' joint-compatibility test from the configuration."""
        return JoinConfig(gate_probability=self.config.ekf.join_gate_probability,
                          max_nodes=self.config.association.jcbb_max_nodes)

    def _descriptors_compatible(self, a: int, b: int) -> bool:
        """Whether features ``a`` and ``b`` may be one corner: same kind, opening angles
        within the association's tolerance."""
        fa, fb = self.features.get(a), self.features.get(b)
        if fa is None or fb is None:
            return True
        cfg = self.config.association
        tolerance = max(cfg.angle_tolerance, cfg.angle_sigmas * np.sqrt(fa.angle_var
                                                                        + fb.angle_var))
        return fa.kind == fb.kind and abs(fa.angle - fb.angle) <= tolerance


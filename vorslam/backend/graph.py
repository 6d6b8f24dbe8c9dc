"""The factor-graph back end: every measurement of the run in one graph (GTSAM, iSAM2).

Variables (GTSAM ``Pose2``, world frame, m and rad):

- ``X(n)``: the robot at the n-th processed scan (every processed scan is a node, so the
  trajectory needs no interpolation and a corner factor joins the pose it was seen from);
- ``L(f)``: corner feature ``f`` as an SE(2) landmark ``(x, y, phi)`` (docs/method.md section 2).

Factors, each with its own covariance:

- a prior on ``X(0)`` (the world frame is the first pose);
- a motion factor ``X(n-1) → X(n)`` per processed scan (wheel or laser odometry, the
  covariance the EKF's prediction used);
- a corner factor ``X(n) → L(f)`` per accepted association and per new feature, measuring
  ``z = ⊖x_r ⊕ f`` with the corner's covariance (robust kernel ``landmark_kernel``);
- a loop factor ``X(a) → X(b)`` per accepted loop closure, robust (the loop closer's kernel);
- a registration factor ``X(a) → X(b)`` between consecutive keyframes (the laser's
  measurement of the motion when the prediction is wheel odometry; plain Gaussian);
- a fix factor ``X(n) → F`` per absolute position fix paired with a scan: ``F`` is the map
  frame's pose in the fixes' own frame (a GPS east-north plane), one Pose2 variable the fixes
  determine together (:func:`vorslam.factors.fix_factor`);
- a weak prior on the first pose of every map segment after the first (a tracking loss ends a
  segment: the next one has no motion factor from the last, see :meth:`split_at`);
- a fusion factor ``L(dup) → L(survivor)`` measuring the identity, robust
  (``backend.fuse_kernel``), per pair of landmarks two joined segments made of one corner
  (:mod:`vorslam.backend.fusion`, :meth:`add_identity`).

GTSAM's residual of a between factor is ``Local(z, ⊖x_a ⊕ x_b)``, in the tangent space at
the measurement, i.e. rotated by ``-z_theta`` with respect to the plain difference in which
our covariances are written; :func:`tangent_covariance` rotates them (tested against
GTSAM's own ``localCoordinates``).

A loop is added in two stages, as in the earlier pose graph: first as a plain Gaussian
factor, solved, then replaced by its robust version from that solution. A robust kernel
alone cannot tell a right loop from a wrong one while both carry the whole drift of the
loop as residual; from the least-squares solution a right loop agrees with the chain and
the other loops and a wrong one stands out. A new loop left with a squared Mahalanobis
residual above ``outlier_chi2`` is removed (``rejected_by_graph``).

Every operation goes through :meth:`GraphBackend._apply` and is logged, so a saved state
rebuilds the identical iSAM2 by replaying the log (``--save`` / ``--resume`` give the same
numbers as an uninterrupted run).
"""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from vorslam.backend.config import BackendConfig
from vorslam.factors import fix_factor, robust_kernel, tangent_covariance
from vorslam.memory import release_free_heap

# Kinds of factor (``stats["factors"]`` keys).
PRIOR = 0
MOTION = 1
LANDMARK = 2
LOOP_GAUSSIAN = 3
LOOP = 4
FIX = 5  # measured (x, y, 0), covariance [[fix (2, 2), 0], [0, 1]]
SEGMENT_PRIOR = 6
REGISTRATION = 7
FUSION = 8  # L(dup) -> L(survivor), identity: two copies of one corner (backend.fusion)
FACTOR_NAMES = {PRIOR: "prior", MOTION: "motion", LANDMARK: "landmark",
                LOOP_GAUSSIAN: "loop", LOOP: "loop", FIX: "fix", SEGMENT_PRIOR: "segment_prior",
                REGISTRATION: "registration", FUSION: "fusion"}

FIX_FRAME = gtsam.symbol("F", 0)
"""The key of the fixes' frame variable (the map frame's pose in the fixes' frame)."""

# Logged operations.
_OP_VALUE = 0
_OP_FACTOR = 1
_OP_REMOVE = 2
_OP_UPDATE = 3


def _spd(covariance: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """A symmetric matrix with eigenvalues of at least ``floor`` (GTSAM needs a finite
    information)."""
    sym = 0.5 * (covariance + covariance.T)
    values, vectors = np.linalg.eigh(sym)
    return (vectors * np.maximum(values, floor)) @ vectors.T


class _Factor:
    """A factor's kind, keys and numbers: ``data`` ``(12,)`` is the measured value (3,) then
    the covariance (3, 3, tangent space) row by row — its row of the operation log, shared,
    not copied (the whole Intel log: ~25000 factors)."""

    __slots__ = ("kind", "key1", "key2", "data")

    def __init__(self, kind: int, key1: int, key2: int, data: np.ndarray) -> None:
        self.kind, self.key1, self.key2, self.data = kind, key1, key2, data

    @property
    def measured(self) -> np.ndarray:
        """``(3,)`` (a view: do not write)."""
        return self.data[:3]

    @property
    def covariance(self) -> np.ndarray:
        """``(3, 3)``, tangent space (a view: do not write)."""
        return self.data[3:].reshape(3, 3)

    def as_kind(self, kind: int) -> _Factor:
        """The same keys and numbers as another kind of factor."""
        return _Factor(kind, self.key1, self.key2, self.data)


class _OpLog:
    """The operation log in chunks of rows, an operation a row: ``(op, kind, key1, key2)``
    int64 and 12 floats (a value's pose, a factor's measured value and covariance; zeros
    otherwise). Chunks rather than a list of small arrays: 128 bytes an operation instead
    of ~350 (a Python tuple and a 12-float array each; ~55000 operations on the whole
    Intel log)."""

    _ROWS = 4096

    def __init__(self) -> None:
        self._ints: list[np.ndarray] = []
        self._floats: list[np.ndarray] = []
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def append(self, op: int, kind: int, key1: int, key2: int,
               data: np.ndarray | None = None) -> np.ndarray:
        """Log an operation; returns its float row ``(12,)`` (a view), ``data`` in front
        (zeros without)."""
        row = self._size % self._ROWS
        if row == 0:
            self._ints.append(np.zeros((self._ROWS, 4), dtype=np.int64))
            self._floats.append(np.zeros((self._ROWS, 12)))
        self._ints[-1][row] = (op, kind, key1, key2)
        floats = self._floats[-1][row]
        if data is not None:
            floats[: len(data)] = data
        self._size += 1
        return floats

    def rows(self):
        """Every operation in order: ``((op, kind, key1, key2) ints, float row (12,) view)``."""
        for chunk, (ints, floats) in enumerate(zip(self._ints, self._floats, strict=True)):
            count = min(self._ROWS, self._size - chunk * self._ROWS)
            for i in range(count):
                yield tuple(int(v) for v in ints[i]), floats[i]

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole log as ``(K, 4)`` int64 and ``(K, 12)`` float arrays (copies)."""
        if not self._size:
            return np.zeros((0, 4), dtype=np.int64), np.zeros((0, 12))
        return (np.concatenate(self._ints)[: self._size],
                np.concatenate(self._floats)[: self._size])

    @classmethod
    def from_arrays(cls, log_int: np.ndarray, log_float: np.ndarray) -> _OpLog:
        """A log of the operations ``(K, 4)`` / ``(K, 12)`` (copied in)."""
        log = cls()
        for start in range(0, len(log_int), cls._ROWS):
            ints = np.zeros((cls._ROWS, 4), dtype=np.int64)
            floats = np.zeros((cls._ROWS, 12))
            count = min(cls._ROWS, len(log_int) - start)
            ints[:count] = log_int[start : start + count]
            floats[:count] = log_float[start : start + count]
            log._ints.append(ints)
            log._floats.append(floats)
        log._size = len(log_int)
        return log


class GraphBackend:
    """Robot poses and corner landmarks in one iSAM2 factor graph (module docstring).

    Args:
        config: the back end's section.
        loop_kernel: robust kernel of loop factors (``"dcs"``, ``"cauchy"``, ``"huber"``,
            ``"none"``) and ``loop_kernel_scale`` its scale (Φ of dcs, c² of the others).
        outlier_chi2: a new loop whose squared Mahalanobis residual after the robust
            solve exceeds this is removed.
        simulated: the log comes from our simulator (``final_corner_floor = "auto"`` is
            then off).
    """

    def __init__(self, config: BackendConfig | None = None, loop_kernel: str = "dcs",
                 loop_kernel_scale: float = 5.0, outlier_chi2: float = 16.27, *,
                 simulated: bool = False) -> None:
        self.config = config if config is not None else BackendConfig()
        floor = self.config.final_corner_floor
        # (3, 3) added to a corner factor's tangent covariance in the final solve.
        self._final_floor = np.diag([self.config.final_corner_floor_xy**2,
                                     self.config.final_corner_floor_xy**2,
                                     self.config.final_corner_floor_phi**2])
        if floor == "off" or (floor == "auto" and simulated):
            self._final_floor = np.zeros((3, 3))
        self.loop_kernel = loop_kernel
        self.loop_kernel_scale = float(loop_kernel_scale)
        self.outlier_chi2 = float(outlier_chi2)
        self._new_isam()
        self._log = _OpLog()
        self.node_scan: list[int] = []          # scan index of every pose node
        self._scan_node: dict[int, int] = {}
        self.landmarks: set[int] = set()
        self._factors: dict[int, _Factor] = {}  # by iSAM2 factor index, active ones
        self._removed: dict[int, _Factor] = {}
        self._next_index = 0
        self.update_ms: list[float] = []
        self.counts = {"updates": 0, "loops_added": 0, "loops_rejected": 0,
                       "final_solve_kept": 0, "final_solve_iterations": 0}
        self.final: dict[int, np.ndarray] | None = None  # key -> pose after the final solve
        # (scan index, feature id) of every corner factor the final solve retracted.
        self.retracted: list[tuple[int, int]] = []
        self._final_graph_error: float | None = None
        self.has_fix_frame = False
        # (graph version, Bayes tree) of the final answer's marginals (see _marginals).
        self._marginals_cache: tuple[tuple, gtsam.ISAM2] | None = None
        # Per landmark, the pose nodes that observed it (every corner factor ever added:
        # two landmarks seen from one node are two corners, never one).
        self._observed_from: dict[int, set[int]] = {}
        # From the final solve on, corner factors carry final_corner_floor_* (the online
        # tree and its replay never do).
        self._final_weights = False

    def _new_isam(self) -> None:
        self._isam: gtsam.ISAM2 | None = _isam(self.config.relinearize_threshold,
                                               self.config.relinearize_skip,
                                               self.config.partial_relinearization_check)
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._pending: list[_Factor] = []
        self._remove: list[int] = []
        self._deferred = False  # an update asked for with defer=True, not yet run

    @property
    def isam(self) -> gtsam.ISAM2:
        """The online iSAM2 (rebuilt from the operation log if :meth:`finish` released it),
        with any deferred update run first: every estimate is read through here."""
        if self._isam is None:
            self._rebuild_isam()
        self._flush()
        return self._isam

    @property
    def deferred(self) -> bool:
        """Whether an update waits (:meth:`update` with ``defer``) for the next read."""
        return self._deferred

    def _flush(self) -> None:
        """Run the update :meth:`update` deferred (logged now, when it runs)."""
        if self._deferred:
            self._deferred = False
            self._log.append(_OP_UPDATE, 0, 0, 0)
            self._run_update(0)

    def _rebuild_isam(self) -> None:
        """A fresh iSAM2 from the log, the back end's bookkeeping left as it is (the replay
        registers every logged factor again; the final solve's removals are not logged)."""
        kept = (self._factors, self._removed, dict(self.counts), self.update_ms,
                self.has_fix_frame, self._observed_from)
        self._factors, self._removed, self.update_ms = {}, {}, []
        self._observed_from = {}
        self._new_isam()
        self._replay(self._log.rows())
        (self._factors, self._removed, self.counts, self.update_ms,
         self.has_fix_frame, self._observed_from) = kept

    def _replay(self, rows) -> None:
        """Apply logged operations (:meth:`_OpLog.rows`) to iSAM2 (without logging them)."""
        for (op, kind, key1, key2), data in rows:
            if op == _OP_VALUE:
                self._values.insert(key1, gtsam.Pose2(*data[:3]))
                self.has_fix_frame |= key1 == FIX_FRAME
            elif op == _OP_FACTOR:
                self._push_factor(_Factor(kind, key1, key2, data))
            elif op == _OP_REMOVE:
                self._remove.append(key1)
            else:
                self._run_update(key1, bool(key2))

    # ------------------------------------------------------------------ building

    @property
    def num_nodes(self) -> int:
        """Pose nodes so far."""
        return len(self.node_scan)

    def node_of(self, scan_index: int) -> int | None:
        """The pose node of a processed scan, or None."""
        return self._scan_node.get(int(scan_index))

    def add_first_pose(self, scan_index: int, pose_world: np.ndarray) -> int:
        """The first pose node ``X(0)`` at ``pose_world`` ``(3,)``, held by a tight prior."""
        node = self._add_node(scan_index, pose_world)
        sigma = self.config.prior_sigma
        self._add_factor(PRIOR, X(node), X(node), pose_world, np.eye(3) * sigma**2)
        return node

    def add_motion(self, scan_index: int, increment: np.ndarray, covariance: np.ndarray,
                   initial_world: np.ndarray) -> int:
        """A new pose node for scan ``scan_index``, joined to the previous node by the motion
        ``increment`` ``(3,)`` (previous robot frame) with ``covariance`` ``(3, 3)``;
        ``initial_world`` ``(3,)`` is its initial estimate."""
        node = self._add_node(scan_index, initial_world)
        cov = tangent_covariance(increment, covariance) + np.diag([1e-10, 1e-10, 1e-12])
        self._add_factor(MOTION, X(node - 1), X(node), increment, cov)
        return node

    def add_landmark(self, feature_id: int, initial_world: np.ndarray) -> None:
        """A new corner landmark ``L(feature_id)`` with initial estimate ``(3,)``."""
        self._apply_value(L(int(feature_id)), np.asarray(initial_world, dtype=float))
        self.landmarks.add(int(feature_id))

    def add_observation(self, node: int, feature_id: int, z: np.ndarray,
                        covariance: np.ndarray) -> None:
        """A corner factor: feature ``feature_id`` seen as ``z`` ``(3,)`` (robot frame of
        pose node ``node``) with the corner's ``covariance`` ``(3, 3)``."""
        cfg = self.config
        floor = np.diag([cfg.corner_floor_xy**2, cfg.corner_floor_xy**2,
                         cfg.corner_floor_phi**2])
        self._add_factor(LANDMARK, X(int(node)), L(int(feature_id)), z,
                         tangent_covariance(z, np.asarray(covariance) + floor))

    def _add_node(self, scan_index: int, initial_world: np.ndarray) -> int:
        node = len(self.node_scan)
        self.node_scan.append(int(scan_index))
        self._scan_node[int(scan_index)] = node
        self._apply_value(X(node), np.asarray(initial_world, dtype=float))
        return node

    # ------------------------------------------------------------------ the log

    def _apply_value(self, key: int, pose: np.ndarray) -> None:
        self._log.append(_OP_VALUE, 0, key, 0, pose.reshape(3))
        self._values.insert(key, gtsam.Pose2(*map(float, pose)))

    def _add_factor(self, kind: int, key1: int, key2: int, measured: np.ndarray,
                    covariance: np.ndarray) -> None:
        measured = np.asarray(measured, dtype=float).reshape(3)
        covariance = _spd(np.asarray(covariance, dtype=float).reshape(3, 3))
        data = self._log.append(_OP_FACTOR, kind, key1, key2,
                                np.concatenate((measured, covariance.ravel())))
        self._push_factor(_Factor(kind, key1, key2, data))

    def _push_factor(self, factor: _Factor) -> None:
        if factor.kind == LANDMARK:
            self._observed_from.setdefault(int(gtsam.Symbol(factor.key2).index()),
                                           set()).add(int(gtsam.Symbol(factor.key1).index()))
        self._graph.add(self._gtsam_factor(factor))
        self._pending.append(factor)

    def _remove_factor(self, index: int) -> None:
        self._log.append(_OP_REMOVE, 0, int(index), 0)
        self._remove.append(int(index))

    def _covariance(self, factor: _Factor, final: bool) -> np.ndarray:
        """A factor's covariance ``(3, 3)`` (tangent space); in the ``final`` solve a corner
        factor's grown by ``final_corner_floor_*`` (an isotropic x-y floor is the same in
        the tangent space as in the robot frame: the two differ by a rotation about z)."""
        if final and factor.kind == LANDMARK:
            return factor.covariance + self._final_floor
        return factor.covariance

    def _gtsam_factor(self, factor: _Factor, final: bool = False):
        noise = gtsam.noiseModel.Gaussian.Covariance(self._covariance(factor, final))
        if factor.kind == LANDMARK and self.config.landmark_kernel != "none":
            kernel = robust_kernel(self.config.landmark_kernel,
                                   self.config.landmark_kernel_scale)
            noise = gtsam.noiseModel.Robust.Create(kernel, noise)
        elif factor.kind == FUSION and self.config.fuse_kernel != "none":
            noise = gtsam.noiseModel.Robust.Create(
                robust_kernel(self.config.fuse_kernel, self.config.fuse_kernel_scale), noise)
        elif factor.kind == LOOP and self.loop_kernel != "none":
            noise = gtsam.noiseModel.Robust.Create(
                robust_kernel(self.loop_kernel, self.loop_kernel_scale, squared=True), noise)
        if factor.kind == FIX:
            return fix_factor(factor.key1, factor.key2, factor.measured[:2],
                              factor.covariance[:2, :2])
        pose = gtsam.Pose2(*map(float, factor.measured))
        if factor.kind in (PRIOR, SEGMENT_PRIOR):
            return gtsam.PriorFactorPose2(factor.key1, pose, noise)
        return gtsam.BetweenFactorPose2(factor.key1, factor.key2, pose, noise)

    def update(self, iterations: int = 0, relinearize: bool = False,
               defer: bool = False) -> None:
        """Hand the pending factors and values to iSAM2 (one Gauss-Newton step), then
        ``iterations`` more steps without new factors; ``relinearize``: every step
        relinearizes what moved beyond the threshold, whatever ``relinearize_skip`` says.
        ``defer`` (a plain update only): keep the factors pending until the next update or
        the next read of an estimate, which then runs them in one iSAM2 update."""
        if defer and not iterations and not relinearize:
            self._deferred = True
            return
        self._deferred = False
        self._log.append(_OP_UPDATE, 0, int(iterations), int(relinearize))
        self._run_update(iterations, relinearize)

    def _run_update(self, iterations: int, relinearize: bool = False) -> None:
        start = time.perf_counter()
        if self._remove or relinearize:
            params = gtsam.ISAM2UpdateParams()
            params.removeFactorIndices = list(self._remove)
            params.force_relinearize = relinearize
            result = self.isam.update(self._graph, self._values, params)
        else:
            result = self.isam.update(self._graph, self._values)
        indices = list(result.getNewFactorsIndices())
        for index, factor in zip(indices, self._pending, strict=True):
            self._factors[int(index)] = factor
        for index in self._remove:
            factor = self._factors.pop(index, None)
            if factor is not None:
                self._removed[index] = factor
        for _ in range(iterations):
            if relinearize:
                # A metre-sized loop correction: the extra steps are only Gauss-Newton
                # iterations if the linearization follows them.
                params = gtsam.ISAM2UpdateParams()
                params.force_relinearize = True
                self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), params)
            else:
                self.isam.update()
        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._pending = []
        self._remove = []
        self.counts["updates"] += 1
        self.update_ms.append((time.perf_counter() - start) * 1e3)

    def add_registration(self, scan_a: int, scan_b: int, relative: np.ndarray,
                         covariance: np.ndarray) -> None:
        """A registration factor: processed scan ``scan_b``'s pose in scan ``scan_a``'s
        frame ``relative`` ``(3,)`` (m, rad) with ``covariance`` ``(3, 3)``, then an
        update (so that the graph is never left with a factor pending between steps)."""
        node_a, node_b = self._scan_node[int(scan_a)], self._scan_node[int(scan_b)]
        self._add_factor(REGISTRATION, X(node_a), X(node_b), relative,
                         tangent_covariance(relative, covariance)
                         + np.diag([1e-10, 1e-10, 1e-12]))
        self.update()

    # ------------------------------------------------------------------ fixes, segments

    def add_fix_frame(self, initial: np.ndarray) -> None:
        """The fixes' frame variable ``F`` with initial estimate ``initial`` ``(3,)`` (the map
        frame's pose in the fixes' frame, m and rad); no prior: the fixes determine it."""
        if self.has_fix_frame:
            raise RuntimeError("the fixes' frame is in the graph already")
        self._apply_value(FIX_FRAME, np.asarray(initial, dtype=float))
        self.has_fix_frame = True

    def add_fix(self, node: int, measured: np.ndarray, covariance: np.ndarray) -> None:
        """A fix factor: pose node ``node`` was at ``measured`` ``(2,)`` in the fixes' frame
        (m) with ``covariance`` ``(2, 2)``; needs :meth:`add_fix_frame` first."""
        if not self.has_fix_frame:
            raise RuntimeError("add_fix before add_fix_frame")
        packed = np.eye(3)
        packed[:2, :2] = np.asarray(covariance, dtype=float).reshape(2, 2)
        measured = np.asarray(measured, dtype=float).reshape(2)
        self._add_factor(FIX, X(int(node)), FIX_FRAME, np.array([*measured, 0.0]), packed)

    def fix_frame(self) -> np.ndarray:
        """The current estimate ``(3,)`` of the fixes' frame variable (map frame in the
        fixes' frame)."""
        return _array(self._pose_of(FIX_FRAME))

    def add_segment_start(self, scan_index: int, pose_world: np.ndarray) -> int:
        """A new pose node with no motion factor from the previous one, held by the weak
        segment prior at ``pose_world`` ``(3,)`` (the first pose of a new map segment)."""
        node = self._add_node(scan_index, pose_world)
        self._add_segment_prior(node, pose_world)
        return node

    def split_at(self, node: int) -> bool:
        """Start a new segment at pose node ``node`` (already in iSAM2): its motion factor
        from the previous node is removed and the weak segment prior holds it at its
        current estimate instead. False (nothing done) when it has no motion factor."""
        self._flush()
        key = X(int(node))
        for index, factor in self._factors.items():
            if factor.kind == MOTION and factor.key2 == key:
                self._remove_factor(index)
                self._add_segment_prior(int(node), self.pose(int(node)))
                return True
        return False

    def _add_segment_prior(self, node: int, pose: np.ndarray) -> None:
        cfg = self.config
        sigmas = np.array([cfg.segment_prior_xy, cfg.segment_prior_xy, cfg.segment_prior_theta])
        self._add_factor(SEGMENT_PRIOR, X(node), X(node), np.asarray(pose, dtype=float),
                         np.diag(sigmas**2))

    def add_identity(self, duplicate: int, survivor: int) -> None:
        """A fusion factor: landmarks ``duplicate`` and ``survivor`` are one corner (the
        identity pose between them, σ ``backend.fuse_sigma_xy`` / ``fuse_sigma_phi``,
        robust ``backend.fuse_kernel``: a wrong fusion is turned down, not forced)."""
        cfg = self.config
        cov = np.diag([cfg.fuse_sigma_xy**2, cfg.fuse_sigma_xy**2, cfg.fuse_sigma_phi**2])
        self._add_factor(FUSION, L(int(duplicate)), L(int(survivor)), np.zeros(3), cov)

    def seen_together(self, a: int, b: int) -> bool:
        """Whether landmarks ``a`` and ``b`` were both observed from one pose node."""
        return not self._observed_from.get(int(a), set()).isdisjoint(
            self._observed_from.get(int(b), set()))

    def fuse(self, pairs: list[tuple[int, int]], reject_chi2: float) -> list[bool]:
        """A fusion factor per ``(duplicate, survivor)`` pair, solved as after a loop (with
        ``loop_iterations`` relinearized steps); a factor then left with a squared
        Mahalanobis residual above ``reject_chi2`` (the two would strain the map apart) is
        removed again. Returns, per pair, whether it was kept."""
        self._flush()
        if not pairs:
            return []
        iterations = self.config.loop_iterations
        first = self._next_factor_index()
        for duplicate, survivor in pairs:
            self.add_identity(duplicate, survivor)
        self.update(iterations, relinearize=True)
        kept = []
        for index in range(first, first + len(pairs)):
            ok = self.factor_chi2(index) <= reject_chi2
            kept.append(ok)
            if not ok:
                self._remove_factor(index)
        if not all(kept):
            self.update(iterations, relinearize=True)
        return kept

    def fusion_chi2(self) -> list[tuple[int, int, float]]:
        """``(duplicate, survivor, squared Mahalanobis residual)`` of every fusion factor at
        the current estimate (after the final solve: at its answer)."""
        self._flush()
        out = []
        estimate = self._as_values(self.final) if self.final is not None else None
        for index, factor in self._factors.items():
            if factor.kind == FUSION:
                out.append((int(gtsam.Symbol(factor.key1).index()),
                            int(gtsam.Symbol(factor.key2).index()),
                            self.factor_chi2(index, estimate)))
        return sorted(out)

    def loop_scans(self) -> list[tuple[int, int]]:
        """``(scan a, scan b)`` of every active loop factor."""
        self._flush()
        out = []
        for factor in self._factors.values():
            if factor.kind in (LOOP, LOOP_GAUSSIAN):
                a = gtsam.Symbol(factor.key1).index()
                b = gtsam.Symbol(factor.key2).index()
                out.append((self.node_scan[a], self.node_scan[b]))
        return out

    # ------------------------------------------------------------------ loops

    def close_loops(self, loops: list[tuple[int, int, np.ndarray, np.ndarray]]) -> list[bool]:
        """Add loop closures ``(scan a, scan b, pose of b in a's frame (3,), covariance
        (3, 3))`` between processed scans; returns, per loop, whether it was kept (see the
        module docstring for the two stages and the rejection)."""
        self._flush()
        if not loops:
            return []
        iterations = self.config.loop_iterations
        first = self._next_factor_index()
        for scan_a, scan_b, relative, covariance in loops:
            node_a, node_b = self._scan_node[int(scan_a)], self._scan_node[int(scan_b)]
            self._add_factor(LOOP_GAUSSIAN, X(node_a), X(node_b), relative,
                             tangent_covariance(relative, covariance)
                             + np.diag([1e-10, 1e-10, 1e-12]))
        self.update(iterations, relinearize=True)
        gaussian = list(range(first, first + len(loops)))
        robust_first = self._next_factor_index()
        for index in gaussian:
            factor = self._factors[index]
            self._remove_factor(index)
            self._add_factor(LOOP, factor.key1, factor.key2, factor.measured,
                             factor.covariance)
        self.update(iterations, relinearize=True)
        robust = list(range(robust_first, robust_first + len(loops)))
        kept = []
        for index in robust:
            chi2 = self.factor_chi2(index)
            ok = chi2 <= self.outlier_chi2
            kept.append(ok)
            if not ok:
                self._remove_factor(index)
        if not all(kept):
            self.update(iterations, relinearize=True)
        self.counts["loops_added"] += sum(kept)
        self.counts["loops_rejected"] += len(kept) - sum(kept)
        return kept

    def _next_factor_index(self) -> int:
        """The iSAM2 index the next new factor gets (indices are handed out in order and
        removed slots are not reused)."""
        self._flush()
        used = max(self._factors.keys() | self._removed.keys(), default=-1) + 1
        return used + len(self._pending)

    def factor_chi2(self, index: int, estimate: gtsam.Values | None = None) -> float:
        """The squared Mahalanobis residual of an active factor at the current estimate
        (or at ``estimate``)."""
        self._flush()
        factor = self._factors[index]
        values = estimate if estimate is not None else self._estimate_of(
            (factor.key1, factor.key2))
        residual = self._residual(factor, values)
        covariance = self._covariance(factor, self._final_weights)
        covariance = covariance[:2, :2] if factor.kind == FIX else covariance
        return float(residual @ np.linalg.solve(covariance, residual))

    def _residual(self, factor: _Factor, values: gtsam.Values) -> np.ndarray:
        """A factor's residual ``(3,)`` in the tangent space (robust kernels play no part)."""
        if factor.kind in (LANDMARK, LOOP, LOOP_GAUSSIAN, FUSION):  # as a plain between factor
            factor = factor.as_kind(MOTION)
        return np.asarray(self._gtsam_factor(factor).unwhitenedError(values), dtype=float)

    def _estimate_of(self, keys) -> gtsam.Values:
        values = gtsam.Values()
        for key in set(keys):
            values.insert(key, self.isam.calculateEstimatePose2(key))
        return values

    # ------------------------------------------------------------------ estimates

    def pose(self, node: int) -> np.ndarray:
        """The current estimate ``(3,)`` of pose node ``node`` (world frame)."""
        return _array(self._pose_of(X(int(node))))

    def scan_pose(self, scan_index: int) -> np.ndarray:
        """The current estimate ``(3,)`` of a processed scan's pose (world frame)."""
        return self.pose(self._scan_node[int(scan_index)])

    def landmark(self, feature_id: int) -> np.ndarray:
        """The current estimate ``(3,)`` of landmark ``feature_id`` (world frame)."""
        return _array(self._pose_of(L(int(feature_id))))

    def _pose_of(self, key: int) -> gtsam.Pose2:
        if self.final is not None and key in self.final:
            return gtsam.Pose2(*self.final[key])
        return self.isam.calculateEstimatePose2(key)

    def poses(self) -> np.ndarray:
        """Every pose node's estimate ``(N, 3)`` (world frame), node order."""
        estimate = self._all()
        return np.array([estimate[X(n)] for n in range(self.num_nodes)]).reshape(-1, 3)

    def landmark_estimates(self, feature_ids: np.ndarray) -> np.ndarray:
        """The estimates ``(n, 3)`` of landmarks ``feature_ids`` ``(n,)`` (world frame)."""
        estimate = self._all()
        return np.array([estimate[L(int(f))] for f in feature_ids]).reshape(-1, 3)

    def _all(self) -> dict[int, np.ndarray]:
        if self.final is not None:
            return self.final
        values = self.isam.calculateEstimate()
        return _values_dict(values)

    def joint_marginal(self, node: int, feature_ids: np.ndarray) -> np.ndarray:
        """The joint marginal covariance ``(3 + 3k, 3 + 3k)`` of pose node ``node`` and the
        landmarks ``feature_ids`` ``(k,)``, in that order, world-frame ``(x, y, theta)``
        components each, from iSAM2's Bayes tree (no batch solve)."""
        keys = [X(int(node))] + [L(int(f)) for f in feature_ids]
        vector = gtsam.KeyVector()
        for key in keys:
            vector.append(key)
        joint = self.isam.jointMarginalCovariance(vector)
        size = 3 * len(keys)
        out = np.empty((size, size))
        rotations = []
        for key in keys:
            theta = self._pose_of(key).theta()
            c, s = math.cos(theta), math.sin(theta)
            rotations.append(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
        for i, key_i in enumerate(keys):
            for j in range(i, len(keys)):
                block = rotations[i] @ joint.at(key_i, keys[j]) @ rotations[j].T
                out[3 * i:3 * i + 3, 3 * j:3 * j + 3] = block
                out[3 * j:3 * j + 3, 3 * i:3 * i + 3] = block.T
        return 0.5 * (out + out.T)

    def pose_marginals(self) -> np.ndarray:
        """The marginal covariance ``(N, 3, 3)`` of every pose node in its world-frame
        ``(x, y, theta)`` components, from the graph after the last solve."""
        marginals = self._marginals()
        out = np.empty((self.num_nodes, 3, 3))
        estimate = self._all()
        for n in range(self.num_nodes):
            out[n] = _world_covariance(estimate[X(n)], marginals.marginalCovariance(X(n)))
        return out

    def landmark_marginals(self, feature_ids: np.ndarray) -> np.ndarray:
        """The marginal covariances ``(n, 3, 3)`` of landmarks ``feature_ids`` (world
        frame ``(x, y, phi)`` components)."""
        marginals = self._marginals()
        estimate = self._all()
        return np.array([_world_covariance(estimate[L(int(f))],
                                           marginals.marginalCovariance(L(int(f))))
                         for f in feature_ids]).reshape(-1, 3, 3)

    def _marginals(self) -> gtsam.ISAM2:
        """A Bayes tree of the whole graph linearized at the current answer, for marginal
        covariances (iSAM2 by QR: ``gtsam.Marginals`` only factorizes by Cholesky).

        Kept while the graph and the answer stay the same (the end of a run asks for the
        poses' and then the landmarks' marginals of the final answer: one tree, not two)."""
        self._flush()
        version = (len(self._log), len(self._factors), len(self._removed),
                   id(self.final))
        cached = self._marginals_cache
        if cached is not None and cached[0] == version and self.final is not None:
            return cached[1]
        isam = _isam(self.config.relinearize_threshold)
        isam.update(self._active_graph(), self._as_values(self._all()))
        self._marginals_cache = (version, isam) if self.final is not None else None
        return isam

    # ------------------------------------------------------------------ final solve

    def _active_graph(self, robust_loops: bool = True) -> gtsam.NonlinearFactorGraph:
        """Every active factor; the loops as plain Gaussian factors unless
        ``robust_loops``."""
        graph = gtsam.NonlinearFactorGraph()
        for index in sorted(self._factors):
            factor = self._factors[index]
            if factor.kind == LOOP and not robust_loops:
                factor = factor.as_kind(LOOP_GAUSSIAN)
            graph.add(self._gtsam_factor(factor, self._final_weights))
        return graph

    @staticmethod
    def _as_values(poses: dict[int, np.ndarray]) -> gtsam.Values:
        values = gtsam.Values()
        for key, pose in poses.items():
            values.insert(key, gtsam.Pose2(*map(float, pose)))
        return values

    def finish(self) -> None:
        """The final batch solve: as for a new loop, Levenberg-Marquardt over the whole
        graph with every loop a plain factor, then from that solution with the robust
        loops (incrementally, a loop the kernel once turned down stays down even after the
        map has come its way), loops still inconsistent removed; kept only when its robust
        cost is below that of iSAM2's estimate. Then the retractions."""
        if self._pending or self._remove:
            self.update()
        if not self.node_scan:
            return
        incremental = self.isam.calculateEstimate()
        # The online tree is not needed for the answer any more: its memory (~90 MB at the
        # whole Intel log's 13631 nodes) is freed before the batch solves and the marginals
        # build theirs. A later use rebuilds it from the log (the same operations in the
        # same order give the same tree).
        self._isam = None
        release_free_heap()
        best = incremental
        self._final_weights = True
        if self.config.final_solve:
            candidate = self._batch_solve(self._batch_solve(incremental, robust_loops=False))
            loops = [index for index, factor in self._factors.items() if factor.kind == LOOP]
            outliers = [index for index in loops
                        if self.factor_chi2(index, candidate) > self.outlier_chi2]
            if outliers:
                for index in outliers:
                    self._removed[index] = self._factors.pop(index)
                self.counts["loops_rejected"] += len(outliers)
                self.counts["loops_added"] -= len(outliers)
                candidate = self._batch_solve(candidate)
            graph = self._active_graph()
            if graph.error(candidate) < graph.error(incremental):
                best = candidate
                self.counts["final_solve_kept"] = 1
        for _ in range(5):  # a retraction moves the map: the next solve may expose more
            if self.config.retract_chi2 <= 0.0 or not self._retract(best):
                break
            best = self._batch_solve(best)
        self._final_graph_error = float(self._active_graph().error(best))
        self.final = _values_dict(best)

    def _batch_solve(self, start: gtsam.Values, robust_loops: bool = True) -> gtsam.Values:
        """Levenberg-Marquardt over the active graph from ``start``; ``start`` itself when
        the solve does not lower the cost."""
        graph = self._active_graph(robust_loops)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.final_max_iterations)
        params.setRelativeErrorTol(1e-9)
        params.setAbsoluteErrorTol(1e-12)
        params.setLinearSolverType("MULTIFRONTAL_QR")  # see _isam
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, start, params)
        solved = optimizer.optimize()
        self.counts["final_solve_iterations"] += int(optimizer.iterations())
        better = graph.error(solved) < graph.error(start)
        del optimizer, graph
        release_free_heap()  # the solve's ~50 MB of factorization, before the next one
        return solved if better else start

    def _retract(self, estimate: gtsam.Values) -> bool:
        """Remove the corner factors that fail ``retract_chi2`` at ``estimate`` (never a
        landmark's last one: it would leave the landmark unconstrained); whether any was."""
        remaining: dict[int, int] = {}
        failing = []
        for index, factor in self._factors.items():
            if factor.kind != LANDMARK:
                continue
            remaining[factor.key2] = remaining.get(factor.key2, 0) + 1
            chi2 = self.factor_chi2(index, estimate)
            if chi2 > self.config.retract_chi2:
                failing.append((chi2, index))
        removed = False
        touched: set[int] = set()
        for _, index in sorted(failing, reverse=True):  # the worst first
            factor = self._factors[index]
            # A wrong factor strains the right ones on its pose and landmark until it is
            # gone: at most one removal per variable and solve.
            if remaining[factor.key2] <= 1 or factor.key1 in touched or factor.key2 in touched:
                continue
            touched.update((factor.key1, factor.key2))
            remaining[factor.key2] -= 1
            self._removed[index] = self._factors.pop(index)
            node = gtsam.Symbol(factor.key1).index()
            self.retracted.append((self.node_scan[node], int(gtsam.Symbol(factor.key2).index())))
            removed = True
        return removed

    # ------------------------------------------------------------------ reporting

    def stats(self) -> dict:
        """For ``summary.json``: factors by type, updates, ms per update, loops."""
        self._flush()
        factors: dict[str, int] = {}
        for factor in self._factors.values():
            name = FACTOR_NAMES[factor.kind]
            factors[name] = factors.get(name, 0) + 1
        ms = np.asarray(self.update_ms) if self.update_ms else np.zeros(1)
        return {"kind": "graph", "nodes": self.num_nodes, "landmarks": len(self.landmarks),
                "factors": factors, "updates": self.counts["updates"],
                "update_median_ms": float(np.median(ms)),
                "update_p95_ms": float(np.percentile(ms, 95)),
                "update_total_s": float(ms.sum() / 1e3),
                "loops_added": self.counts["loops_added"],
                "loops_rejected": self.counts["loops_rejected"],
                "final_solve_kept": bool(self.counts["final_solve_kept"]),
                "final_solve_iterations": self.counts["final_solve_iterations"],
                "final_error": self._final_graph_error,
                "retracted": len(self.retracted),
                **self._fusion_stats(),
                **({"fix_frame": self.fix_frame().tolist()} if self.has_fix_frame else {})}

    def _fusion_stats(self) -> dict:
        """``fusion_inconsistent``: fusion factors whose squared Mahalanobis residual
        exceeds ``outlier_chi2`` at the answer (a fusion the robust kernel turned down);
        nothing without fusion factors."""
        if not any(f.kind == FUSION for f in self._factors.values()):
            return {}
        return {"fusion_inconsistent": sum(c > self.outlier_chi2
                                           for _, _, c in self.fusion_chi2())}

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict[str, np.ndarray]:
        """The back end as plain arrays: the log of every operation (replayed on load; a
        deferred update's factors are in the log already and stay deferred, so a resumed run
        updates where the uninterrupted one does)."""
        if self._remove or (self._pending and not self._deferred):
            raise RuntimeError("save the back end between updates, not with factors pending")
        log_int, log_float = self._log.arrays()
        return {"log_int": log_int, "log_float": log_float,
                "node_scan": np.asarray(self.node_scan, dtype=np.int64),
                "landmarks": np.asarray(sorted(self.landmarks), dtype=np.int64),
                "update_ms": np.asarray(self.update_ms, dtype=float),
                "counts_names": np.asarray(list(self.counts)),
                "counts_values": np.asarray(list(self.counts.values()), dtype=np.int64),
                "deferred": np.asarray(self._deferred)}

    @classmethod
    def from_state_dict(cls, state: dict[str, np.ndarray], config: BackendConfig | None = None,
                        loop_kernel: str = "dcs", loop_kernel_scale: float = 5.0,
                        outlier_chi2: float = 16.27, *, simulated: bool = False
                        ) -> GraphBackend:
        """The back end a saved :meth:`state_dict` describes, rebuilt by replaying its log
        through a fresh iSAM2 (the same operations in the same order give the same
        estimates)."""
        backend = cls(config, loop_kernel, loop_kernel_scale, outlier_chi2,
                      simulated=simulated)
        backend._log = _OpLog.from_arrays(
            np.asarray(state["log_int"], dtype=np.int64).reshape(-1, 4),
            np.asarray(state["log_float"], dtype=float).reshape(-1, 12))
        backend._replay(backend._log.rows())
        backend.node_scan = [int(v) for v in state["node_scan"]]
        backend._scan_node = {s: n for n, s in enumerate(backend.node_scan)}
        backend.landmarks = {int(v) for v in state["landmarks"]}
        backend.update_ms = [float(v) for v in state["update_ms"]]
        backend.counts = {str(k): int(v) for k, v in zip(state["counts_names"],
                                                         state["counts_values"], strict=True)}
        backend._deferred = bool(state.get("deferred", False))
        return backend


def _isam(relinearize_threshold: float, relinearize_skip: int = 1,
          partial_check: bool = False) -> gtsam.ISAM2:
    """An iSAM2 that factorizes by QR: with Cholesky, a simulated corner's information
    (σ ≈ 0.3 mm: 1e7) beside the odometry's (1e4) was declared an indeterminate system on
    two of the first simulated runs tried (office loop seed 1, loop world seed 3); QR solved
    both, at 0.21 ms per update median on the loop world. ``partial_check``: GTSAM's
    partial relinearization check (BackendConfig.partial_relinearization_check)."""
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    params.enablePartialRelinearizationCheck = bool(partial_check)
    params.setFactorization("QR")
    return gtsam.ISAM2(params)


def _array(pose: gtsam.Pose2) -> np.ndarray:
    return np.array([pose.x(), pose.y(), pose.theta()])


def _values_dict(values: gtsam.Values) -> dict[int, np.ndarray]:
    keys = list(values.keys())
    poses = gtsam.utilities.extractPose2(values)
    # extractPose2 lists the Pose2 values in key order, as values.keys() does.
    return {int(k): poses[i].copy() for i, k in enumerate(sorted(keys))}


def _world_covariance(pose: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """GTSAM's Pose2 marginal (tangent space at the pose: body-frame translation) in the
    world-frame ``(x, y, theta)`` components."""
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = rot @ np.asarray(tangent, dtype=float) @ rot.T
    return 0.5 * (out + out.T)

"""The particle filters: FastSLAM 2.0 (``--method fastslam2``) and the iterated unscented
FastSLAM (``--method ufastslam``, docs/method.md refs. 5, 6), over the same corner
features, the same observation model (paper eq. 12) and the same outputs as the EKF methods.

One step, in order (compare docs/method.md section 3):

1. **Predict** every particle with the odometry (or laser-odometry) increment and the
   configured process noise: ``N(x ⊕ u, J Q Jᵀ)`` (``fastslam2``) or its unscented
   transform over the noise (``ufastslam``).
2. **Extract corners** exactly as the EKF pipeline does.
3. **Associate per particle by maximum likelihood**: a feature of the particle is a
   candidate when kind and opening angle are compatible (as in
   :func:`vorslam.association.individual_compatibility`) and the squared Mahalanobis
   distance under ``H_r P̂ H_rᵀ + H_f Σ_f H_fᵀ + R`` is inside the association gate; the most
   likely candidate is taken when its log-likelihood reaches
   ``new_feature_log_likelihood`` (``log p0``), else the corner is a would-be new
   feature. At most one corner per feature (the more likely one wins, the other is
   ``rejected``).
4. **Proposal**: the predicted pose updated with the particle's associated corners —
   linearised once (FastSLAM 2.0) or by the iterated sigma-point update of the iterated-UPF
   paper (docs/method.md ref. 6) —
   and the new pose drawn from it. A would-be new feature must then pass, seen from the
   drawn pose, the position-only distinctness test of docs/method.md step 8 (else it is
   ``rejected``): within a particle the pose is known, so the test is not diluted by the
   prediction's spread (which made it reject a good share of genuinely new corners).
5. **Weights**: ``w ← w · N(ν; 0, L)`` of the associated corners (the proposal's
   predictive density) ``· p0`` per unassociated corner, in the log domain, normalised.
6. **Features**: an EKF (``fastslam2``) or unscented (``ufastslam``) update of every
   associated feature from the drawn pose; new features from ``x ⊕ z``.
7. **Resample** (systematic) when ``N_eff < resample_threshold · N``, then optionally
   the evolution-strategy moves of Li et al. 2008.

Particles share their maps (:class:`~vorslam.fastslam.persistent.PersistentMap`) and
their paths (:class:`~vorslam.fastslam.persistent.PathNode`): resampling copies
pointers. Feature ids are global and tied to the observation that made a feature (scan,
corner index): two particles that made a feature from the same corner call it by the
same id, so association rows of different particles speak of the same features.

What each step returns (and ``vorslam run`` writes) is the **best particle** of that
step (largest weight): its pose, its associations; the pose covariance is the weighted
spread of all particles. The best particle at the end may descend from a different
lineage than an earlier step's best, so the trajectory written as the run goes is not
one particle's path; :meth:`FastSLAM.best_path` and :meth:`FastSLAM.best_records` give
the final best particle's own path and association history; :meth:`FastSLAM.mean_pose`
the weighted mean of the particles. The particle filters keep
no dense local maps (``local_maps`` stays empty, so ``local_maps.npz`` holds empty
arrays).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from vorslam.association import Observations
from vorslam.errors import VorSLAMError
from vorslam.fastslam.config import FastSLAMConfig
from vorslam.fastslam.evolution import evolve
from vorslam.fastslam.gaussian import (
    Matched,
    Proposal,
    feature_init_ekf,
    feature_init_unscented,
    feature_update_ekf,
    feature_update_unscented,
    gaussian_log_likelihood,
    linearised_prediction,
    linearised_proposal,
    mahalanobis_small,
    sample_gaussian,
    symmetrise,
    unscented_prediction,
    unscented_proposal,
)
from vorslam.fastslam.persistent import Landmark, PathNode, PersistentMap
from vorslam.fastslam.unscented import UnscentedWeights
from vorslam.fastslam.weights import (
    effective_sample_size,
    normalise_log_weights,
    systematic_resample,
)
from vorslam.frontend import (
    MATCHED,
    NEW,
    REJECTED,
    AssociationRow,
    FeatureInfo,
    Oracle,
    StageTimer,
    StepRecord,
    extract_observations,
    take_pending_motion,
)
from vorslam.geometry import compose, compose_jacobians, relative, relative_jacobians, wrap_angle
from vorslam.methods import PARTICLE_METHODS
from vorslam.scan import Scan
from vorslam.tracking import TrackingMonitor
from vorslam.voronoi import LocalMaps

DECISIONS = (MATCHED, NEW, REJECTED)
_MATCHED, _NEW, _REJECTED = 0, 1, 2
REASONS = ("", "lost_conflict", "not_distinct", "no_true_corner", "below_new_feature_likelihood")
_NONE, _CONFLICT, _NOT_DISTINCT, _NO_TRUTH, _UNLIKELY = range(5)
# is_distinct's neighbourhood (docs/method.md step 8): features farther than this are distinct.
_DISTINCT_RADIUS = 3.0
_EYE3 = np.eye(3)
_ZERO3 = np.zeros(3)


@dataclass
class _ScanEntry:
    """What every particle shares about one scan of the log (for :meth:`best_records`)."""

    index: int
    timestamp: float
    stamp: str
    skipped: bool
    observations: Observations | None
    pose_covariance: np.ndarray


@dataclass
class _Association:
    """Every particle's decision on every observed corner of one step, ``(N, m)`` each."""

    nn: np.ndarray  # ML proposal (feature id) or -1
    d2: np.ndarray  # its squared Mahalanobis distance (inf without candidate)
    chosen: np.ndarray  # associated or created feature id, or -1
    decision: np.ndarray  # _MATCHED / _NEW / _REJECTED
    reason: np.ndarray  # index into REASONS
    landmarks: list[list[Landmark | None]]  # the associated landmark, None elsewhere
    # ML only: the gathered candidates (ids (K,), means (N, K, 3), covs (N, K, 3, 3),
    # valid (N, K)) for the distinctness test of new corners.
    candidates: tuple | None = None


class FastSLAM:
    """The particle filters over corner features: feed them scans with :meth:`step`.

    Args:
        config: the whole configuration (:class:`vorslam.config.Config`); the method is
            ``config.pipeline.method`` (``fastslam2`` or ``ufastslam``), the filter's own
            parameters are ``config.fastslam`` (:class:`FastSLAMConfig`), association
            gates come from ``config.association``, process noise from ``config.ekf``.
        simulated: the log comes from our simulator (selects the ``auto`` defaults:
            wheel odometry and the paper's constant process noise).
        oracle: association truth, used when ``config.fastslam.data_association`` is
            ``"oracle"``.
    """

    def __init__(self, config, *, simulated: bool = False, oracle: Oracle | None = None) -> None:
        self.method = config.pipeline.method
        if self.method not in PARTICLE_METHODS:
            raise ValueError(f"FastSLAM runs the methods {', '.join(PARTICLE_METHODS)}, "
                             f"not {self.method!r}")
        self.config = config
        self.params: FastSLAMConfig = config.fastslam
        if self.params.data_association == "oracle" and oracle is None:
            raise ValueError("fastslam.data_association = 'oracle' needs an oracle "
                             "(simulator truth)")
        self.simulated = simulated
        self.oracle = oracle
        self.rng = np.random.default_rng(self.params.seed)
        self.sigma_weights = UnscentedWeights(3, self.params.alpha, self.params.beta,
                                              self.params.kappa)
        n = self.params.particles
        self.poses: np.ndarray | None = None
        self.log_weights = np.full(n, -np.log(n))
        self.maps: list[PersistentMap] = [PersistentMap()] * n
        self.paths: list[PathNode | None] = [None] * n
        self.best = 0
        self.local_maps = LocalMaps(config.local_maps)
        self.timer = StageTimer()
        self.counters: dict[str, int] = defaultdict(int)
        self.registrations: dict[str, dict] = {
            kind: {"attempted": 0, "succeeded": 0, "failures": {}}
            for kind in ("icp", "odometry", "loops")}
        source = config.pipeline.predict_source
        self.predict_source = ("odometry" if simulated else "scanmatch") if source == "auto" \
            else source
        self.laser_odometry = None
        if self.predict_source == "scanmatch":
            from vorslam.odometry import LaserOdometry

            self.laser_odometry = LaserOdometry(config.odometry)
        self._last_odometry: np.ndarray | None = None
        self.tracking = TrackingMonitor(config.tracking, config.odometry)
        self._pending = np.zeros(3)
        self._pending_cov = np.zeros((3, 3))
        self._feature_ids: dict[tuple, int] = {}
        self._kinds: list[str] = []
        self._approx_xy = np.zeros((64, 2))
        self._announced: set[int] = set()
        self._history: list[_ScanEntry] = []
        self.effective_sizes: list[float] = []
        self.steps_done = 0
        self.last_index = -1

    # ------------------------------------------------------------------ the step
    @property
    def particles(self) -> int:
        """Number of particles N."""
        return len(self.maps)

    def step(self, scan: Scan, observations: Observations | None = None) -> StepRecord:
        """Process one scan (module docstring, steps 1-7) and say what the best particle
        did.

        ``observations`` (robot frame) replace the corners extracted from the scan, e.g.
        corners extracted once and reused by several runs of a study; the scan then
        gives only its odometry and times (and its points to laser odometry).
        """
        with self.timer("step"):
            return self._step(scan, observations)

    def extract(self, scan: Scan) -> Observations:
        """The corners of a scan (robot frame) exactly as :meth:`step` extracts them."""
        return self._observe(scan)

    def _step(self, scan: Scan, given: Observations | None) -> StepRecord:
        if self.poses is None:
            motion = self._start(scan)
        else:
            with self.timer("predict"):
                motion = self._accumulate_motion(scan)
            if motion is None:
                self.counters["skipped_standstill"] += 1
                return self._record_skipped(scan)
        if given is None:
            with self.timer("segmentation"):
                observations = self._observe(scan)
        else:
            observations = given
        labels = self._labels(scan, observations)
        with self.timer("predict"):
            increment, noise = motion
            if self.method == "ufastslam":
                pred_mean, pred_cov = unscented_prediction(self.poses, increment, noise,
                                                           self.sigma_weights)
            else:
                pred_mean, pred_cov = linearised_prediction(self.poses, increment, noise)
        with self.timer("association"):
            association = self._associate(scan.index, observations, pred_mean, pred_cov,
                                          labels)
            matched = self._matched(observations, association)
        with self.timer("proposal"):
            proposal = self._proposal(pred_mean, pred_cov, matched)
            self.poses = sample_gaussian(proposal.mean, proposal.cov, self.rng)
        with self.timer("association"):
            self._admit_new(scan.index, observations, association, labels)
        with self.timer("weights"):
            unmatched = len(observations) - matched.count
            self.log_weights = normalise_log_weights(
                self.log_weights + proposal.log_likelihood
                + self.params.new_feature_log_likelihood * unmatched)
        with self.timer("update"):
            updated = self._update_maps(scan.index, observations, association, matched,
                                        labels)
        self.best = int(np.argmax(self.log_weights))
        spread = self.pose_spread()
        self._extend_paths(scan.index, association)
        record = self._record(scan, observations, association, spread)
        with self.timer("resample"):
            self._resample(scan.index, updated)
        return record

    def _proposal(self, pred_mean: np.ndarray, pred_cov: np.ndarray, matched: Matched
                  ) -> Proposal:
        if self.method == "ufastslam":
            return unscented_proposal(pred_mean, pred_cov, matched, self.sigma_weights,
                                      self.params.proposal_iterations)
        return linearised_proposal(pred_mean, pred_cov, matched)

    def _start(self, scan: Scan) -> tuple[np.ndarray, np.ndarray]:
        """The first scan: every particle at the first odometry pose (or the origin)."""
        pose = np.zeros(3) if scan.odometry is None else np.asarray(scan.odometry, dtype=float)
        if scan.odometry is None and self.laser_odometry is None:
            from vorslam.odometry import LaserOdometry

            self.predict_source = "scanmatch"
            self.laser_odometry = LaserOdometry(self.config.odometry)
        self._motion(scan)
        self.poses = np.tile(pose, (self.particles, 1))
        return np.zeros(3), np.zeros((3, 3))

    # ------------------------------------------------------------------ 1. motion
    def _motion(self, scan: Scan) -> tuple[np.ndarray, np.ndarray | None]:
        """The motion since the previous scan (previous robot frame) and, from laser
        odometry, its covariance (None: the motion model gives it) — as the EKF
        pipeline."""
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
        self._watch_tracking(scan, wheel, result)
        stats = self.registrations["odometry"]
        stats["attempted"] += 1
        reason = None if result.registration is None else result.registration.failure
        if result.failed or reason is not None:
            key = reason or "failed"
            stats["failures"][key] = stats["failures"].get(key, 0) + 1
        if not result.failed:
            stats["succeeded"] += 1
        return result.increment, result.covariance

    def _accumulate_motion(self, scan: Scan) -> tuple[np.ndarray, np.ndarray] | None:
        """The increment and its noise ``(3, 3)`` since the last processed scan, or None
        when the robot stood still (the motion is kept for the next scan)."""
        increment, covariance = self._motion(scan)
        motion, noise, moved = take_pending_motion(
            self._pending, self._pending_cov, increment, covariance, self.config,
            self.simulated, self.laser_odometry is not None)
        if not moved:
            self._pending, self._pending_cov = motion, noise
            return None
        increment = motion
        self._pending = np.zeros(3)
        self._pending_cov = np.zeros((3, 3))
        return increment, symmetrise(noise) * self.params.process_noise_scale**2

    # ------------------------------------------------------------------ 2. corners
    def _observe(self, scan: Scan) -> Observations:
        """The scan's corners, robot frame, as the EKF pipeline extracts them."""
        # The EKF pipeline's own extraction: the particle filters see exactly the corners
        # (and covariances) the EKF methods see.
        _, observations = extract_observations(scan, self.config.segmentation)
        scale = self.params.observation_noise_scale
        if scale != 1.0 and len(observations):
            observations = Observations(observations.z, observations.cov * scale**2,
                                        observations.kind, observations.angle,
                                        observations.angle_var)
        return observations

    def _labels(self, scan: Scan, observations: Observations) -> np.ndarray | None:
        if self.params.data_association != "oracle":
            return None
        if len(observations) == 0:
            return np.zeros(0, dtype=int)
        return np.asarray(self.oracle(scan.index, observations.z[:, :2]), dtype=int)

    # ------------------------------------------------------------------ feature ids
    def _feature_id(self, key: tuple, kind: str) -> int:
        """The global id of the feature made from ``key`` (an observation, or a true
        corner under the oracle), assigned the first time any particle makes it."""
        fid = self._feature_ids.get(key)
        if fid is None:
            fid = len(self._kinds)
            self._feature_ids[key] = fid
            self._kinds.append(kind)
            if fid >= len(self._approx_xy):
                grown = np.zeros((2 * len(self._approx_xy), 2))
                grown[: len(self._approx_xy)] = self._approx_xy
                self._approx_xy = grown
        return fid

    def _nearby_ids(self, observations: Observations, pred_mean: np.ndarray) -> np.ndarray:
        """Ids of the features (of any particle) near an observed corner: within
        ``candidate_radius`` plus the particles' spread of that corner's world position,
        judged by the feature's last estimate by any particle."""
        total = len(self._kinds)
        if total == 0 or len(observations) == 0:
            return np.zeros(0, dtype=int)
        world = compose(pred_mean[:, None, :], observations.z[None])[..., :2]  # (N, m, 2)
        center = world.mean(axis=0)
        spread = np.sqrt(((world - center) ** 2).sum(axis=-1).max(axis=0))
        distance = np.hypot(*(self._approx_xy[:total, None, :] - center[None]).transpose(2, 0, 1))
        near = (distance <= self.params.candidate_radius + spread[None]).any(axis=1)
        return np.flatnonzero(near)

    # ------------------------------------------------------------------ 3. associate
    def _associate(self, index: int, observations: Observations, pred_mean: np.ndarray,
                   pred_cov: np.ndarray, labels: np.ndarray | None) -> _Association:
        n, m = self.particles, len(observations)
        assoc = _Association(
            nn=-np.ones((n, m), dtype=int), d2=np.full((n, m), np.inf),
            chosen=-np.ones((n, m), dtype=int), decision=np.full((n, m), _NEW, dtype=int),
            reason=np.zeros((n, m), dtype=int), landmarks=[[None] * m for _ in range(n)])
        if m == 0:
            return assoc
        if labels is not None:
            self._associate_oracle(observations, labels, assoc)
        else:
            self._associate_ml(observations, pred_mean, pred_cov, assoc)
        return assoc

    def _admit_new(self, index: int, observations: Observations, assoc: _Association,
                   labels: np.ndarray | None) -> None:
        """Would-be new features (drawn poses known): the distinctness test, then their
        global ids."""
        if assoc.candidates is not None and self.params.distinct_test:
            new = assoc.decision == _NEW
            if new.any():
                ids, means, covs, valid = assoc.candidates
                bad = new & self._crowded(observations, self.poses, means, covs, valid)
                assoc.decision[bad] = _REJECTED
                assoc.reason[bad] = _NOT_DISTINCT
                assoc.nn[bad] = -1
        for j in range(len(observations)):
            new = assoc.decision[:, j] == _NEW
            if new.any():
                key = ("label", int(labels[j])) if labels is not None else ("obs", index, j)
                assoc.chosen[new, j] = self._feature_id(key, str(observations.kind[j]))

    def _associate_oracle(self, observations: Observations, labels: np.ndarray,
                          assoc: _Association) -> None:
        seen: set[int] = set()
        for j, label in enumerate(labels):
            label = int(label)
            if label < 0 or label in seen:
                assoc.decision[:, j] = _REJECTED
                assoc.reason[:, j] = _NO_TRUTH if label < 0 else _CONFLICT
                continue
            seen.add(label)
            fid = self._feature_ids.get(("label", label))
            if fid is None:
                continue
            for p, particle_map in enumerate(self.maps):
                landmark = particle_map.get(fid)
                if landmark is not None:
                    assoc.decision[p, j] = _MATCHED
                    assoc.chosen[p, j] = assoc.nn[p, j] = fid
                    assoc.landmarks[p][j] = landmark

    def _associate_ml(self, observations: Observations, pred_mean: np.ndarray,
                      pred_cov: np.ndarray, assoc: _Association) -> None:
        """Per-particle maximum-likelihood association (module docstring, step 3)."""
        ids = self._nearby_ids(observations, pred_mean)
        k = len(ids)
        if k == 0:
            return
        n, m = self.particles, len(observations)
        id_list = ids.tolist()
        objects = [particle_map.get(i) for particle_map in self.maps for i in id_list]
        valid = np.fromiter((o is not None for o in objects), dtype=bool,
                            count=n * k).reshape(n, k)
        means = np.array([_ZERO3 if o is None else o.mean for o in objects]).reshape(n, k, 3)
        covs = np.array([_EYE3 if o is None else o.cov for o in objects]).reshape(n, k, 3, 3)
        angle = np.array([0.0 if o is None else o.angle for o in objects]).reshape(n, k)
        angle_var = np.array([0.0 if o is None else o.angle_var for o in objects]).reshape(n, k)
        kinds = np.array([self._kinds[i] for i in ids])
        cfg = self.config.association

        z_hat = relative(pred_mean[:, None, :], means)  # (N, K, 3)
        h_r, h_f = relative_jacobians(pred_mean[:, None, :], means)
        s_base = (h_r @ pred_cov[:, None] @ np.swapaxes(h_r, -1, -2)
                  + h_f @ covs @ np.swapaxes(h_f, -1, -2))
        nu = observations.z[None, :, None, :] - z_hat[:, None, :, :]  # (N, m, K, 3)
        nu[..., 2] = wrap_angle(nu[..., 2])
        # The closed-form likelihood reads the upper triangle only: no symmetrising.
        s = s_base[:, None] + observations.cov[None, :, None]
        log_likelihood, d2 = gaussian_log_likelihood(nu, s)
        same_kind = observations.kind[:, None] == kinds[None, :]  # (m, K)
        tolerance = np.maximum(cfg.angle_tolerance, cfg.angle_sigmas * np.sqrt(
            observations.angle_var[None, :, None] + angle_var[:, None, :]))
        angle_ok = np.abs(observations.angle[None, :, None] - angle[:, None, :]) <= tolerance
        ok = valid[:, None, :] & same_kind[None] & angle_ok & (d2 < cfg.gate())
        score = np.where(ok, log_likelihood, -np.inf)
        best_k = np.argmax(score, axis=2)  # (N, m)
        best_ll = np.take_along_axis(score, best_k[..., None], axis=2)[..., 0]
        has = ok.any(axis=2)
        assoc.nn[:] = np.where(has, ids[best_k], -1)
        assoc.d2[:] = np.where(has, np.take_along_axis(d2, best_k[..., None], axis=2)[..., 0],
                               np.inf)
        match = has & (best_ll >= self.params.new_feature_log_likelihood)
        assoc.reason[has & ~match] = _UNLIKELY
        # At most one corner per feature and particle: the more likely one keeps it.
        rejected = np.zeros((n, m), dtype=bool)
        for a in range(m):
            for b in range(a + 1, m):
                clash = match[:, a] & match[:, b] & (best_k[:, a] == best_k[:, b])
                if clash.any():
                    loser_b = clash & (best_ll[:, a] >= best_ll[:, b])
                    loser_a = clash & ~loser_b
                    match[loser_b, b] = False
                    match[loser_a, a] = False
                    rejected[loser_b, b] = True
                    rejected[loser_a, a] = True
        assoc.decision[match] = _MATCHED
        assoc.chosen[match] = assoc.nn[match]
        assoc.decision[rejected] = _REJECTED
        assoc.reason[rejected] = _CONFLICT
        for p, j in zip(*np.nonzero(match), strict=True):
            assoc.landmarks[p][j] = objects[p * k + best_k[p, j]]
        assoc.candidates = (ids, means, covs, valid)

    def _crowded(self, observations: Observations, poses: np.ndarray, means: np.ndarray,
                 covs: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """``(N, m)``: the new corner, seen from the particle's drawn pose ``(N, 3)``, lies
        inside the position gate of one of the particle's features ``means (N, K, 3)``,
        ``covs (N, K, 3, 3)`` (where ``valid (N, K)``): paper eqs. 13-14, position only,
        any kind (docs/method.md step 8). Within a particle the pose is known and the features
        are independent of it: ``C_D = B_z R B_zᵀ + Σ_f``."""
        z = observations.z
        _, jac_z = compose_jacobians(poses[:, None, :], z[None])  # (N, m, 3, 3)
        b_z = jac_z[..., :2, :]
        position = compose(poses[:, None, :], z[None])[..., :2]  # (N, m, 2)
        cov_new = b_z @ observations.cov[None] @ np.swapaxes(b_z, -1, -2)
        diff = position[:, :, None, :] - means[:, None, :, :2]  # (N, m, K, 2)
        cov = symmetrise(cov_new[:, :, None] + covs[:, None, :, :2, :2])
        d2, _ = mahalanobis_small(diff, cov)
        near = np.hypot(diff[..., 0], diff[..., 1]) <= _DISTINCT_RADIUS
        inside = valid[:, None, :] & near & (d2 < self.config.association.distinct_gate())
        return inside.any(axis=2)

    def _matched(self, observations: Observations, assoc: _Association) -> Matched:
        """The associated corners and their features as arrays for the proposal."""
        n, m = self.particles, len(observations)
        mask = assoc.decision == _MATCHED
        flat = [lm for row in assoc.landmarks for lm in row]
        mean = np.array([_ZERO3 if o is None else o.mean for o in flat]).reshape(n, m, 3)
        cov = np.array([_EYE3 if o is None else o.cov for o in flat]).reshape(n, m, 3, 3)
        return Matched(observations.z, observations.cov, mask, mean, cov)

    # ------------------------------------------------------------------ 6. features
    def _update_maps(self, index: int, observations: Observations, assoc: _Association,
                     matched: Matched, labels: np.ndarray | None) -> Matched:
        """Update every associated feature from the drawn pose and add the new ones;
        returns the associations with the updated features (the ES fitness uses them)."""
        unscented = self.method == "ufastslam"
        updates: list[dict[int, Landmark]] = [{} for _ in range(self.particles)]
        new_mean = matched.feature_mean.copy()
        new_cov = matched.feature_cov.copy()
        rows, cols = np.nonzero(matched.mask)
        if len(rows):
            args = (self.poses[rows], matched.feature_mean[rows, cols],
                    matched.feature_cov[rows, cols], observations.z[cols],
                    observations.cov[cols])
            mean, cov = (feature_update_unscented(*args, self.sigma_weights) if unscented
                         else feature_update_ekf(*args))
            new_mean[rows, cols], new_cov[rows, cols] = mean, cov
            old = [assoc.landmarks[p][j] for p, j in zip(rows.tolist(), cols.tolist(),
                                                           strict=True)]
            angle, angle_var = _fuse_angles(
                np.array([o.angle for o in old]), np.array([o.angle_var for o in old]),
                observations.angle[cols], observations.angle_var[cols])
            made = Landmark.batch(mean, cov, [o.kind for o in old], angle.tolist(),
                                  angle_var.tolist(), [o.created for o in old], index,
                                  [o.observations + 1 for o in old], [o.label for o in old])
            chosen = assoc.chosen[rows, cols]
            for p, fid, landmark in zip(rows.tolist(), chosen.tolist(), made, strict=True):
                updates[p][fid] = landmark
            self._approx_xy[chosen] = mean[:, :2]
        rows, cols = np.nonzero(assoc.decision == _NEW)
        if len(rows):
            args = (self.poses[rows], observations.z[cols], observations.cov[cols])
            mean, cov = (feature_init_unscented(*args, self.sigma_weights) if unscented
                         else feature_init_ekf(*args))
            floor = FeatureInfo.ANGLE_STD_FLOOR**2
            made = Landmark.batch(
                mean, cov, observations.kind[cols].tolist(), observations.angle[cols].tolist(),
                np.maximum(observations.angle_var[cols], floor).tolist(), [index] * len(rows),
                index, [1] * len(rows),
                [-1] * len(rows) if labels is None else labels[cols].tolist())
            chosen = assoc.chosen[rows, cols]
            for p, fid, landmark in zip(rows.tolist(), chosen.tolist(), made, strict=True):
                updates[p][fid] = landmark
            self._approx_xy[chosen] = mean[:, :2]
        for p, changes in enumerate(updates):
            if changes:
                self.maps[p] = self.maps[p].set_many(changes)
        return Matched(matched.z, matched.noise, matched.mask, new_mean, new_cov)

    # ------------------------------------------------------------------ 7. resample
    def _resample(self, index: int, updated: Matched) -> None:
        """Systematic resampling when ``N_eff`` is low, then the optional ES moves."""
        n_eff = effective_sample_size(self.log_weights)
        self.effective_sizes.append(n_eff)
        if n_eff >= self.params.resample_threshold * self.particles:
            return
        survivors = systematic_resample(self.log_weights, self.rng)
        self.counters["resamples"] += 1
        # The heaviest particle always survives a systematic resampling: its first copy
        # stays the best.
        self.best = int(np.flatnonzero(survivors == int(np.argmax(self.log_weights)))[0])
        self.poses = self.poses[survivors]
        self.maps = [self.maps[i] for i in survivors]
        self.paths = [self.paths[i] for i in survivors]
        self.log_weights = np.full(self.particles, -np.log(self.particles))
        if not self.params.evolution:
            return
        cfg = self.params
        result = evolve(self.poses, updated.subset(survivors), self.rng,
                        (cfg.crossover_p1, cfg.crossover_p2), (cfg.mutation_p1, cfg.mutation_p2),
                        np.array([cfg.evolution_sigma_xy, cfg.evolution_sigma_xy,
                                  cfg.evolution_sigma_theta]))
        self.poses = result.poses
        for p in np.flatnonzero(result.moved):
            node = self.paths[p]
            self.paths[p] = PathNode(tuple(self.poses[p].tolist()), index, node.decisions,
                                     node.parent)
        self.counters["es_crossover_tried"] += result.crossovers_tried
        self.counters["es_crossover_kept"] += result.crossovers_kept
        self.counters["es_mutation_tried"] += result.mutations_tried
        self.counters["es_mutation_kept"] += result.mutations_kept

    # ------------------------------------------------------------------ records
    def mean_pose(self) -> np.ndarray:
        """The weighted mean ``(3,)`` of the particle poses, world frame (heading averaged
        through wrapped differences to the best particle's): the filter's minimum
        mean-square-error estimate of the current pose."""
        weights = np.exp(normalise_log_weights(self.log_weights))
        reference = self.poses[self.best]
        diff = self.poses - reference
        diff[:, 2] = wrap_angle(diff[:, 2])
        mean = reference + weights @ diff
        mean[2] = wrap_angle(mean[2])
        return mean

    def pose_spread(self) -> np.ndarray:
        """The weighted covariance ``(3, 3)`` of the particle poses about their weighted
        mean (heading deviations wrapped); zero for a single particle."""
        weights = np.exp(normalise_log_weights(self.log_weights))
        reference = self.poses[self.best]
        diff = self.poses - reference
        diff[:, 2] = wrap_angle(diff[:, 2])
        mean = weights @ diff
        dev = diff - mean
        return symmetrise(np.einsum("n,ni,nj->ij", weights, dev, dev))

    def _extend_paths(self, index: int, assoc: _Association) -> None:
        # One row (nn, chosen, decision, d2, reason) per observed corner and particle,
        # built by a single tolist(): the decisions of the particles' own histories.
        decisions = np.stack((assoc.nn, assoc.chosen, assoc.decision, assoc.d2,
                              assoc.reason), axis=-1).tolist()
        poses = self.poses.tolist()
        self.paths = [PathNode(tuple(poses[p]), index, decisions[p], self.paths[p])
                      for p in range(self.particles)]

    @staticmethod
    def _rows(observations: Observations, decisions) -> list[AssociationRow]:
        """The association rows of one particle's ``(m, 5)`` decisions."""
        return [AssociationRow(j, observations.z[j].copy(), str(observations.kind[j]),
                               float(observations.angle[j]), nn=int(nn), chosen=int(chosen),
                               decision=DECISIONS[int(decision)], d2=float(d2),
                               reason=REASONS[int(reason)])
                for j, (nn, chosen, decision, d2, reason) in enumerate(decisions)]

    def _record(self, scan: Scan, observations: Observations, assoc: _Association,
                spread: np.ndarray) -> StepRecord:
        b = self.best
        rows = self._rows(observations, self.paths[b].decisions)
        for row in rows:
            self.counters[row.decision] += 1
            if row.reason == "not_distinct":
                self.counters["not_distinct"] += 1
            if row.decision == NEW:
                self._announced.add(row.chosen)
            elif row.decision == MATCHED and row.chosen not in self._announced:
                # Made by a lineage that was not the best when it made it: the written
                # associations never show its creation (best_records() do).
                self.counters["matched_unannounced"] += 1
        self._history.append(_ScanEntry(scan.index, scan.timestamp, scan.stamp, False,
                                        observations, spread))
        self.steps_done += 1
        self.last_index = scan.index
        return StepRecord(index=scan.index, timestamp=scan.timestamp, stamp=scan.stamp,
                          pose=self.poses[b].copy(), pose_covariance=spread, skipped=False,
                          associations=rows, features=len(self.maps[b]))

    def _record_skipped(self, scan: Scan) -> StepRecord:
        spread = self.pose_spread()
        self._history.append(_ScanEntry(scan.index, scan.timestamp, scan.stamp, True, None,
                                        spread))
        self.steps_done += 1
        self.last_index = scan.index
        b = self.best
        return StepRecord(index=scan.index, timestamp=scan.timestamp, stamp=scan.stamp,
                          pose=self.poses[b].copy(), pose_covariance=spread, skipped=True,
                          associations=[], features=len(self.maps[b]))

    # ------------------------------------------------------------------ results
    def finish(self) -> None:
        """End of the run: nothing to do (the particle filters keep no local maps)."""

    def final_trajectory(self) -> tuple[list[str], np.ndarray] | None:
        """The run's answer: the final best particle's own path at every scan stepped (its
        pose at a skipped scan's time), with the scans' timestamp texts; the online file
        holds each step's best particle, a patchwork of lineages."""
        records = self.best_records()
        if not records:
            return None
        return [r.stamp for r in records], np.array([r.pose for r in records]).reshape(-1, 3)

    def final_pose_covariances(self) -> np.ndarray | None:
        """None: the particle spread of each step (the online file's) is all there is."""
        return None

    def retracted_associations(self) -> list[tuple[int, int]]:
        """None: a particle filter retracts nothing."""
        return []

    def loop_events(self) -> int:
        """0: the particle filters close no loops by registration."""
        return 0

    def _watch_tracking(self, scan: Scan, wheel: np.ndarray | None, odometry) -> None:
        """Tell the tracking-loss monitor about every scan, as the EKF pipeline does."""
        self.tracking.update(scan.index, scan.timestamp, int(np.count_nonzero(scan.valid)),
                             odometry, wheel)

    def tracking_losses(self) -> list[dict]:
        """The tracking losses so far, ``{step, timestamp, reason, detected_step, detail}``."""
        return [loss.as_dict() for loss in self.tracking.losses]

    def backend_stats(self) -> dict:
        """The estimator for ``summary.json``: the particle filter and its particle count."""
        return {"kind": self.method, "particles": self.particles}

    @property
    def scan_indices(self) -> list[int]:
        """Log index of every scan stepped."""
        return [entry.index for entry in self._history]

    def state_dict(self) -> dict[str, np.ndarray]:
        """Not available: a particle filter's state is not saved."""
        raise VorSLAMError(f"--save/--resume/--localize are not available for {self.method}")

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Not available (see :meth:`state_dict`)."""
        self.state_dict()

    def start_localization(self) -> None:
        """Not available (see :meth:`state_dict`)."""
        self.state_dict()

    def start_session(self) -> None:
        """Not available (see :meth:`state_dict`)."""
        self.state_dict()

    def segment_rows(self) -> list[dict] | None:
        """None: a particle filter keeps no map segments."""
        return None

    def session_trajectory(self) -> tuple[list[str], np.ndarray] | None:
        """None: a particle filter does not continue a saved map."""
        return None

    def segments_summary(self) -> dict:
        """For ``summary.json`` ``segments``: none without the factor graph."""
        return {"enabled": False, "note": "map segments need the factor graph"}

    @property
    def num_features(self) -> int:
        """Features in the best particle's map."""
        return len(self.maps[self.best])

    def feature_table(self) -> dict[str, np.ndarray]:
        """The best particle's map: ids ``(n,)``, features ``(n, 3)`` world frame,
        marginal stds ``(n, 3)``, kinds ``(n,)`` and angles ``(n,)`` (as
        :meth:`vorslam.pipeline.SLAM.feature_table`)."""
        items = list(self.maps[self.best].items())
        if not items:
            return {"ids": np.zeros(0, dtype=int), "features": np.zeros((0, 3)),
                    "std": np.zeros((0, 3)), "kind": np.zeros(0, dtype="<U7"),
                    "angle": np.zeros(0)}
        covs = np.array([lm.cov for _, lm in items])
        return {"ids": np.array([i for i, _ in items], dtype=int),
                "features": np.array([lm.mean for _, lm in items]),
                "std": np.sqrt(np.maximum(np.diagonal(covs, axis1=1, axis2=2), 0.0)),
                "kind": np.array([lm.kind for _, lm in items], dtype="<U7"),
                "angle": np.array([lm.angle for _, lm in items])}

    def best_path(self) -> tuple[np.ndarray, np.ndarray]:
        """The current best particle's own path: scan indices ``(K,)`` of the processed
        scans and its poses ``(K, 3)`` there (world frame). It can differ from the
        trajectory written as the run went, which took each step's best particle."""
        node = self.paths[self.best]
        if node is None:
            return np.zeros(0, dtype=int), np.zeros((0, 3))
        nodes = node.lineage()
        return (np.array([nd.index for nd in nodes], dtype=int),
                np.array([nd.pose for nd in nodes], dtype=float))

    def best_records(self) -> list[StepRecord]:
        """One :class:`StepRecord` per scan so far, as the current best particle lived
        them: its pose (skipped scans: its pose at their time) and its own association
        decisions, so every feature it matches has its ``new`` row. The covariance is the
        particle spread of that step."""
        node = self.paths[self.best]
        by_index = {} if node is None else {nd.index: nd for nd in node.lineage()}
        records = []
        pose = np.zeros(3)
        features = 0
        for entry in self._history:
            rows: list[AssociationRow] = []
            found = by_index.get(entry.index)
            if not entry.skipped and found is not None:
                pose = np.array(found.pose, dtype=float)
                rows = self._rows(entry.observations, found.decisions)
                features += sum(1 for row in rows if row.decision == NEW)
            records.append(StepRecord(index=entry.index, timestamp=entry.timestamp,
                                      stamp=entry.stamp, pose=pose.copy(),
                                      pose_covariance=entry.pose_covariance,
                                      skipped=entry.skipped, associations=rows,
                                      features=features))
        return records


def _fuse_angles(angle: np.ndarray, angle_var: np.ndarray, observed: np.ndarray,
                 observed_var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`vorslam.pipeline.FeatureInfo.fuse_angle`, vectorised ``(P,)``."""
    floor = FeatureInfo.ANGLE_STD_FLOOR**2
    var_obs = np.maximum(observed_var, floor)
    gain = angle_var / (angle_var + var_obs)
    return angle + gain * (observed - angle), np.maximum((1.0 - gain) * angle_var, floor)

"""Shape-checked association on constructed scenes where the right answer is known.

A corridor with identical pilasters one pitch apart (the look-alike case the association
study found), the mirrored corner on the other side of the same pilaster, a corner whose
walls are half occluded, and a corridor end that makes the last pilaster different from
its neighbours. Scans are ray-cast here from the scene's segments (no simulator run);
every random draw comes from a seeded Generator.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vorslam import geometry as g
from vorslam.association import Gating, Observations, individual_compatibility
from vorslam.association.check import (
    FAIL,
    PASS,
    UNKNOWN,
    ShapeChecker,
    correction_d2,
    icp_fitness,
)
from vorslam.config import Config
from vorslam.ekf import EKF
from vorslam.evaluate.association import association_accuracy
from vorslam.pipeline import DEFERRED, SLAM, AssociationRow, FeatureInfo
from vorslam.voronoi import LocalMaps

PITCH, HALF, DEPTH, WIDTH = 2.0, 0.15, 0.25, 2.4  # m: pilaster pitch, half width, depth
CORNER_COV = np.diag([0.02**2, 0.02**2, np.deg2rad(2.0) ** 2])
FEATURE_COV = np.diag([0.03**2, 0.03**2, np.deg2rad(2.0) ** 2])


# ---------------------------------------------------------------- scenes
def corridor(x0: float, x1: float, end_wall: float | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """A corridor along x: segments ``(K, 4)`` and the concave corners ``(n, 3)`` at the
    base of its pilasters (world frame), left and right side of each pilaster in turn."""
    segments = [[x0, WIDTH, x1, WIDTH]]
    centres = np.arange(np.ceil(x0 / PITCH) * PITCH, x1 + 1e-9, PITCH)
    centres = centres[(centres - HALF > x0) & (centres + HALF < x1)]
    previous, corners = x0, []
    for c in centres:
        a, b = c - HALF, c + HALF
        segments += [[previous, 0, a, 0], [a, 0, a, DEPTH], [a, DEPTH, b, DEPTH], [b, DEPTH, b, 0]]
        previous = b
        # Bisectors into the free space between the wall and the pilaster's face.
        corners += [[a, 0.0, 3 * np.pi / 4], [b, 0.0, np.pi / 4]]
    segments.append([previous, 0, x1, 0])
    if end_wall is not None:
        segments.append([end_wall, -0.5, end_wall, WIDTH + 0.5])
    return np.array(segments, dtype=float), np.array(corners)


def sample(segments: np.ndarray, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """Points ``(N, 2)`` on every segment about ``spacing`` m apart, 5 mm noise."""
    chunks = []
    for x0, y0, x1, y1 in segments:
        n = max(int(np.hypot(x1 - x0, y1 - y0) / spacing), 1)
        t = (np.arange(n) + rng.uniform(size=n)) / n
        chunks.append(np.column_stack((x0 + t * (x1 - x0), y0 + t * (y1 - y0))))
    points = np.concatenate(chunks)
    return points + rng.normal(scale=0.005, size=points.shape)


def raycast(segments: np.ndarray, pose: np.ndarray, rng: np.random.Generator,
            beams: int = 682, max_range: float = 5.6) -> np.ndarray:
    """A 240° scan from ``pose`` (world): the hit points ``(N, 2)`` in the robot frame."""
    angles = pose[2] + np.linspace(-np.deg2rad(120), np.deg2rad(120), beams)
    d = np.column_stack((np.cos(angles), np.sin(angles)))
    p0, e = segments[:, :2], segments[:, 2:] - segments[:, :2]
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    w = p0[None] - pose[:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-6) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    seen = t < max_range
    r = t[seen] + rng.normal(scale=0.005, size=int(seen.sum()))
    return g.inverse_transform_points(pose, pose[:2] + r[:, None] * d[seen])


def mapped(features: np.ndarray, points_world: np.ndarray) -> tuple[LocalMaps, np.ndarray]:
    """Local maps of ``features`` (ids 0..n-1) holding the points of their cells."""
    local_maps = LocalMaps()
    ids = np.arange(len(features))
    for fid in ids:
        local_maps.add_feature(int(fid))
    for fid in ids:
        local_maps.integrate(int(fid), g.inverse_transform_points(features[fid], points_world),
                             features, ids)
    return local_maps, ids


def scene(seed: int, end_wall: float | None = None, x1: float = 12.0):
    """A mapped corridor from x = -12 m: segments, corners, local maps, ids."""
    rng = np.random.default_rng(seed)
    segments, corners = corridor(-12.0, x1 if end_wall is None else end_wall, end_wall)
    local_maps, ids = mapped(corners, sample(segments, 0.02, rng))
    return segments, corners, local_maps, ids, rng


def slot_at(corners: np.ndarray, x: float) -> int:
    """The corner whose vertex is at ``x`` on the wall."""
    return int(np.flatnonzero(np.isclose(corners[:, 0], x))[0])


def checker(**shape) -> ShapeChecker:
    config = Config()
    return ShapeChecker(dataclasses.replace(config.shape, **shape), config.scanmatch)


def score(chk: ShapeChecker, corners, local_maps, ids, slot, scan, robot, true_slot):
    """Score the observation of ``true_slot`` seen from ``robot`` against ``slot``."""
    z = g.relative(robot, corners[true_slot])
    return chk.score(local_maps, corners, ids, slot, scan, z, True, CORNER_COV, FEATURE_COV)


# ---------------------------------------------------------------- ShapeChecker
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_right_pair_passes_and_icp_finds_no_correction(seed) -> None:
    segments, corners, local_maps, ids, rng = scene(seed)
    robot = np.array([-1.0, 1.2, -0.3])
    scan = raycast(segments, robot, rng)
    for x in (-0.15, 0.15):
        s = score(checker(), corners, local_maps, ids, slot_at(corners, x), scan, robot,
                  slot_at(corners, x))
        assert s.verdict == PASS, s
        assert s.icp_outlier < 0.02 and s.icp_shift < 0.02 and s.icp_d2 < 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_identical_pilasters_one_pitch_apart_are_not_told_apart(seed) -> None:
    """The known limit of any local score: in a periodic stretch the same corner one
    pitch over has the same surroundings, so it passes like the right one and ICP sees
    nothing to correct (only the map's geometry or time can decide; see deferral)."""
    segments, corners, local_maps, ids, rng = scene(seed)
    robot = np.array([-1.0, 1.2, -0.3])
    scan = raycast(segments, robot, rng)
    chk = checker()
    true_slot = slot_at(corners, -0.15)
    right = score(chk, corners, local_maps, ids, true_slot, scan, robot, true_slot)
    for neighbour in (true_slot - 2, true_slot + 2):
        assert corners[neighbour, 2] == corners[true_slot, 2]  # the same corner, one pitch on
        wrong = score(chk, corners, local_maps, ids, neighbour, scan, robot, true_slot)
        assert wrong.verdict == PASS
        assert wrong.vs < 1.5 * right.vs and wrong.vb < 1.5 * right.vb + 0.1
        assert wrong.icp_shift < 0.05 and wrong.icp_outlier < 0.05


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mirrored_corner_scores_far_worse_than_the_right_one(seed) -> None:
    """The other base corner of the same pilaster, 0.3 m away, is the mirror image: its own
    walls coincide with the observation's (both at ±45° of the bisector) but the rest of
    the scene is reflected. VB doubles and most scan points find no map point after ICP."""
    segments, corners, local_maps, ids, rng = scene(seed)
    robot = np.array([-1.0, 1.2, -0.3])
    scan = raycast(segments, robot, rng)
    chk = checker()
    true_slot = slot_at(corners, -0.15)
    right = score(chk, corners, local_maps, ids, true_slot, scan, robot, true_slot)
    mirror = score(chk, corners, local_maps, ids, slot_at(corners, 0.15), scan, robot,
                   true_slot)
    assert mirror.vb > 1.5 * right.vb
    assert mirror.icp_outlier > 0.5 > 0.05 > right.icp_outlier
    # With a veto at the right pair's scale (half the mirror's outlier fraction) it fails.
    strict = checker(icp_outlier_max=0.3)
    assert score(strict, corners, local_maps, ids, slot_at(corners, 0.15), scan, robot,
                 true_slot).verdict == FAIL
    assert score(strict, corners, local_maps, ids, true_slot, scan, robot,
                 true_slot).verdict == PASS


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_half_occluded_walls_change_nothing(seed) -> None:
    """The corner's own walls lie on two rays from its vertex: hiding their far halves
    (something standing in front of them) leaves the visibility profile's nearest range
    in those bins, so VB is unchanged, VS barely moves and ICP still finds no outlier."""
    segments, corners, local_maps, ids, rng = scene(seed)
    robot = np.array([-1.0, 1.2, -0.3])
    scan = raycast(segments, robot, rng)
    world = g.transform_points(robot, scan)
    floor = (np.abs(world[:, 1]) < 0.03) & (world[:, 0] > -1.85) & (world[:, 0] < -1.0)
    face = (np.abs(world[:, 0] + 0.15) < 0.03) & (world[:, 1] > 0.5 * DEPTH)
    assert (floor | face).sum() > 50
    chk = checker()
    slot = slot_at(corners, -0.15)
    full = score(chk, corners, local_maps, ids, slot, scan, robot, slot)
    half = score(chk, corners, local_maps, ids, slot, scan[~(floor | face)], robot, slot)
    assert half.verdict == PASS
    assert half.vb == pytest.approx(full.vb, abs=2 * (2 * np.pi / chk.config.bins))
    assert half.vs == pytest.approx(full.vs, rel=0.15)
    assert half.icp_outlier < 0.02 and half.icp_shift < 0.02


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_corridor_end_tells_the_last_pilaster_from_its_neighbour(seed) -> None:
    """An end wall 0.85 m past the last pilaster: the neighbour one pitch back has open
    corridor where the last one has the wall, so VS and the ICP outliers rise (several
    times the right pair's) and ICP pulls the wrong pair by most of the wall's offset."""
    segments, corners, local_maps, ids, rng = scene(seed, end_wall=3.0)
    robot = np.array([0.6, 1.2, 0.1])
    scan = raycast(segments, robot, rng)
    chk = checker()
    last, previous = len(corners) - 1, len(corners) - 3
    assert corners[last, 0] == pytest.approx(2.15)
    right = score(chk, corners, local_maps, ids, last, scan, robot, last)
    wrong = score(chk, corners, local_maps, ids, previous, scan, robot, last)
    assert right.verdict == PASS
    assert wrong.vs > 3 * right.vs and wrong.icp_outlier > 0.15 > 0.02 > right.icp_outlier
    # The other way round the map has the wall the scan does not: ICP slides.
    back = score(chk, corners, local_maps, ids, last, scan, robot, previous)
    own = score(chk, corners, local_maps, ids, previous, scan, robot, previous)
    assert own.verdict == PASS
    assert back.icp_shift > 0.5 and back.icp_d2 > 100 * max(own.icp_d2, 1e-3)


def test_too_thin_sides_are_unknown() -> None:
    segments, corners, local_maps, ids, rng = scene(0)
    robot = np.array([-1.0, 1.2, -0.3])
    slot = slot_at(corners, -0.15)
    z = g.relative(robot, corners[slot])
    few = raycast(segments, robot, rng)[:5]
    s = checker().score(local_maps, corners, ids, slot, few, z)
    assert s.verdict == UNKNOWN and s.reason == "observation_side_empty"
    s = checker().score(LocalMaps(), corners, ids, slot, raycast(segments, robot, rng), z)
    assert s.verdict == UNKNOWN and s.reason == "map_side_empty"


# ---------------------------------------------------------------- icp_fitness
def l_room(rng: np.random.Generator) -> np.ndarray:
    """An asymmetric room corner with a box: points ``(N, 2)`` that fix all 3 DOF."""
    segments = np.array([[0, 0, 3, 0], [0, 0, 0, 2], [1.0, 1.0, 1.5, 1.0], [1.5, 1.0, 1.5, 1.4]])
    return sample(segments, 0.01, rng)


@pytest.mark.parametrize("seed", [0, 1])
def test_icp_fitness_recovers_a_known_offset(seed) -> None:
    rng = np.random.default_rng(seed)
    map_points = l_room(rng)
    offset = np.array([0.06, -0.04, np.deg2rad(2.0)])
    # The observation is the scene seen offset: ICP must move it back by ``offset``.
    observation = g.inverse_transform_points(offset, l_room(rng))
    outliers, shift, pose = icp_fitness(map_points, observation, Config().scanmatch, 0.05)
    assert pose is not None
    assert np.all(np.abs(pose - offset) < [0.01, 0.01, np.deg2rad(0.3)]), pose
    assert shift == pytest.approx(np.hypot(*offset[:2]) + offset[2], abs=0.015)
    assert outliers < 0.01


def test_icp_fitness_counts_only_the_compared_points_as_outliers() -> None:
    rng = np.random.default_rng(3)
    map_points = l_room(rng)
    observation = l_room(rng)
    stray = rng.uniform([4.0, 3.0], [5.0, 4.0], size=(100, 2))  # nothing mapped there
    both = np.concatenate([observation, stray])
    outliers, _, _ = icp_fitness(map_points, both, Config().scanmatch, 0.05)
    assert outliers == pytest.approx(len(stray) / len(both), abs=0.01)
    compared = np.arange(len(both)) < len(observation)
    outliers, _, _ = icp_fitness(map_points, both, Config().scanmatch, 0.05, compared)
    assert outliers < 0.01


# ---------------------------------------------------------------- correction_d2
def test_correction_d2_is_the_mahalanobis_size_in_the_corner_frames() -> None:
    corner_cov = np.diag([0.01, 0.04, 0.0025])   # robot frame
    feature_cov = np.diag([0.02, 0.005, 0.0025])  # world frame
    correction = np.array([0.1, 0.0, 0.0])
    # Both frames aligned with their covariances' axes: the x variances add.
    d2 = correction_d2(correction, np.array([1.0, 0.0, 0.0]), corner_cov,
                       np.array([5.0, 0.0, 0.0]), feature_cov)
    assert d2 == pytest.approx(0.01 / (0.01 + 0.02))
    # A corner facing +y sees the robot's y variance along its own x, a feature facing -y
    # sees the world's y variance there.
    d2 = correction_d2(correction, np.array([1.0, 0.0, np.pi / 2]), corner_cov,
                       np.array([5.0, 0.0, -np.pi / 2]), feature_cov)
    assert d2 == pytest.approx(0.01 / (0.04 + 0.005))
    # Rotation alone: the heading variances add.
    d2 = correction_d2(np.array([0.0, 0.0, 0.1]), np.zeros(3), corner_cov, np.zeros(3),
                       feature_cov)
    assert d2 == pytest.approx(0.01 / 0.005)


def test_correction_d2_of_a_general_case_against_the_definition() -> None:
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    corner_cov, feature_cov = a @ a.T * 0.01 + np.eye(3) * 1e-4, b @ b.T * 0.01
    corner, feature = np.array([1.0, 2.0, 0.7]), np.array([3.0, -1.0, -2.2])
    correction = rng.normal(size=3) * 0.1

    def turned(cov, heading):
        c, s = np.cos(heading), np.sin(heading)
        r = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        return r @ cov @ r.T

    total = turned(corner_cov, 0.7) + turned(feature_cov, -2.2)
    expected = correction @ np.linalg.inv(total) @ correction
    assert correction_d2(correction, corner, corner_cov, feature, feature_cov) == \
        pytest.approx(expected, rel=1e-10)
    assert correction_d2(correction, corner, np.zeros((3, 3)), feature,
                         np.zeros((3, 3))) == float("inf")


# ---------------------------------------------------------------- shape.choice, revisit
def slam_on(corners: np.ndarray, local_maps: LocalMaps, robot_estimate: np.ndarray,
            robot_cov: np.ndarray, last_seen: int = 0, **shape) -> SLAM:
    """A vorslam filter whose map is ``corners`` (tiny covariance) with local maps."""
    config = Config()
    config = dataclasses.replace(config, shape=dataclasses.replace(config.shape, **shape))
    slam = SLAM(config, simulated=True)
    ekf = EKF(np.zeros(3), np.zeros((3, 3)))
    for c in corners:
        ekf.augment(g.relative(np.zeros(3), c), np.eye(3) * 1e-6)
    ekf.set_robot(robot_estimate)
    ekf.P[0:3, 0:3] = robot_cov
    slam.ekf = ekf
    slam.local_maps = local_maps
    slam.features = {int(i): FeatureInfo("concave", np.pi / 2, 1e-3, 0, last_seen)
                     for i in ekf.ids}
    return slam


def observe(robot: np.ndarray, corners: np.ndarray, slots: list[int]) -> Observations:
    z = np.array([g.relative(robot, corners[s]) for s in slots])
    m = len(z)
    return Observations(z, np.stack([CORNER_COV] * m), np.array(["concave"] * m),
                        np.full(m, np.pi / 2))


def rows_of(obs: Observations) -> list[AssociationRow]:
    return [AssociationRow(j, obs.z[j].copy(), "concave", np.pi / 2) for j in range(len(obs))]


def end_of_corridor(seed: int, **shape):
    """The last pilaster's corner observed by a robot that believes itself 1.2 m short of
    where it is: NN proposes the neighbour one pitch back, the right feature is second."""
    segments, corners, local_maps, ids, rng = scene(seed, end_wall=3.0)
    robot = np.array([0.6, 1.2, 0.1])
    scan = raycast(segments, robot, rng)
    last = len(corners) - 1
    slam = slam_on(corners, local_maps, robot + [-1.2, 0.0, 0.0],
                   np.diag([0.8**2, 0.05**2, np.deg2rad(1.0) ** 2]), last_seen=0, **shape)
    obs = observe(robot, corners, [last])
    return slam, obs, scan, last


@pytest.mark.parametrize(("choice", "shape", "expected", "reason"), [
    # The veto keeps NN's proposal unless it fails: with a threshold between the right and
    # the wrong pair's VS the wrong proposal is rejected, nothing is matched.
    ("veto", {"vs_max": 3.0}, -1, "shape_check_failed:vs"),
    # ... and with the calibrated loose thresholds the wrong proposal passes (the study's
    # finding: the veto catches a minority of NN's wrong pairs).
    ("veto", {}, "previous", ""),
    # 'nearest' goes on to the next candidate that passes: the right one.
    ("nearest", {"vs_max": 3.0}, "last", ""),
    # 'best': both pass the loose thresholds, the better fit (ICP outliers) wins.
    ("best", {}, "last", ""),
])
def test_shape_choice_on_a_wrong_nn_proposal(choice, shape, expected, reason) -> None:
    slam, obs, scan, last = end_of_corridor(0, choice=choice, revisit_steps=1000, **shape)
    rows = rows_of(obs)
    kinds, angles, var = slam._descriptor_arrays()
    gating = individual_compatibility(slam.ekf, obs, kinds, angles, slam.config.association,
                                      feature_angle_var=var)
    assert gating.candidates[0][:2].tolist() == [last - 2, last]  # the scene defeats NN
    assigned = slam._shape_checked(obs, rows, gating, scan, step=1)
    want = {"previous": last - 2, "last": last}.get(expected, expected)
    assert assigned[0] == want
    assert rows[0].reason == reason


def pitch_walls(seed: int):
    """JCBB's look-alike walls (test_association): a 1 m pitch on one side, 2 m on the
    other, the robot believing itself 0.6 m ahead: NN is wrong on the 1 m wall."""
    rng = np.random.default_rng(seed)
    top = [[x, 1.2, -np.pi / 2] for x in np.arange(0.0, 8.0, 1.0)]
    bottom = [[x, -1.2, np.pi / 2] for x in np.arange(0.0, 8.0, 2.0)]
    features = np.array(top + bottom)
    truth = np.array([3.0, 0.0, 0.0])
    visible = np.flatnonzero(np.abs(features[:, 0] - truth[0]) < 2.1)
    obs = observe(truth, features, list(visible))
    obs = Observations(obs.z + rng.normal(size=obs.z.shape) * 0.005, obs.cov, obs.kind,
                       obs.angle)
    return features, truth, visible, obs


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_revisit_rule_replaces_an_inconsistent_set_by_the_joint_hypothesis(seed) -> None:
    features, truth, visible, obs = pitch_walls(seed)
    robot_cov = np.diag([0.4**2, 0.03**2, np.deg2rad(1.0) ** 2])
    kinds = np.array(["concave"] * len(features))
    for last_seen, expect_joint in [(0, True), (499, False)]:
        slam = slam_on(features, LocalMaps(), truth + [0.6, 0.0, 0.0], robot_cov, last_seen)
        gating = individual_compatibility(slam.ekf, obs, kinds, np.full(len(features),
                                          np.pi / 2), slam.config.association)
        nn = gating.nearest()
        assert np.mean(nn == visible) < 0.7
        passed = [list(map(int, c)) for c in gating.candidates]
        rows = rows_of(obs)
        out = slam._revisit_test(obs, rows, gating, nn.copy(), passed, step=500)
        if expect_joint:
            # Last seen 500 steps ago: a revisit, NN's set is not jointly compatible, JCBB
            # over the pairs that passed finds the truth.
            assert np.array_equal(out, visible)
            assert slam.counters["revisit_jc_failed"] == 1
        else:
            # Seen a step ago: the rule does not apply, NN's pairs stand.
            assert np.array_equal(out, nn)
            assert slam.counters["revisits"] == 0


def test_revisit_rule_keeps_a_jointly_compatible_set() -> None:
    features, truth, visible, obs = pitch_walls(0)
    slam = slam_on(features, LocalMaps(), truth + [0.02, 0.0, 0.0],
                   np.diag([0.05**2, 0.05**2, np.deg2rad(1.0) ** 2]), last_seen=0)
    gating = Gating([np.array([s]) for s in visible], [np.zeros(1) for _ in visible])
    out = slam._revisit_test(obs, rows_of(obs), gating, visible.copy(),
                             [[int(s)] for s in visible], step=500)
    assert np.array_equal(out, visible)
    assert slam.counters["revisits"] == 1 and slam.counters["revisit_jc_failed"] == 0


# ---------------------------------------------------------------- the joint policy
def associate(slam: SLAM, obs: Observations, scan: np.ndarray, step: int = 1):
    """Run the vorslam association stage on one scan: (matched, unmatched, rows)."""
    rows = rows_of(obs)
    matched, unmatched = slam._associate(obs, rows, None, scan, step)
    return matched, unmatched, rows


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_joint_policy_without_shape_evidence_is_jcbb(seed) -> None:
    """No local maps: every check is unknown, so the policy is JCBB's test alone, and it
    finds the truth where NN is wrong on the 1 m pitch."""
    features, truth, visible, obs = pitch_walls(seed)
    slam = slam_on(features, LocalMaps(), truth + [0.6, 0.0, 0.0],
                   np.diag([0.4**2, 0.03**2, np.deg2rad(1.0) ** 2]))
    matched, unmatched, rows = associate(slam, obs, np.zeros((0, 2)))
    assert matched == {j: int(s) for j, s in enumerate(visible)}
    assert len(unmatched) == 0
    assert all(r.check == UNKNOWN for r in rows)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_joint_policy_prefers_the_better_shape_among_equal_hypotheses(seed) -> None:
    """The corridor end: both single-pair hypotheses are jointly compatible (the robot is
    uncertain by more than a pitch) and both pass the loose veto; the right pair's shape
    scores are better, so it is chosen, not NN's proposal."""
    slam, obs, scan, last = end_of_corridor(seed)
    matched, _, rows = associate(slam, obs, scan)
    assert rows[0].nn == last - 2
    assert matched == {0: last}
    # With a veto between the two pairs' VS the wrong one cannot even enter a hypothesis.
    slam, obs, scan, last = end_of_corridor(seed, vs_max=3.0)
    matched, _, rows = associate(slam, obs, scan)
    assert matched == {0: last}


def test_icp_fitness_runs_only_where_visibility_does_not_decide() -> None:
    segments, corners, local_maps, ids, rng = scene(0)
    robot = np.array([-1.0, 1.2, -0.3])
    scan = raycast(segments, robot, rng)
    slot = slot_at(corners, -0.15)
    obs = observe(robot, corners, [slot])
    cov = np.diag([0.02**2, 0.02**2, np.deg2rad(0.5) ** 2])  # one candidate in the gate
    for last_seen, runs in [(9, 0), (3, 1), (-200, 1)]:
        slam = slam_on(corners, local_maps, robot, cov, last_seen=last_seen)
        slam.last_index = 9  # the previous scan: a feature seen there is a continuing track
        matched, _, rows = associate(slam, obs, scan, step=10)
        assert matched == {0: slot}
        assert slam.counters["icp_fitness_runs"] == runs
        assert np.isfinite(rows[0].extra["icp_outlier"]) == bool(runs)
    # shape.icp_on_tracks restores the ICP fitness on every pair.
    slam = slam_on(corners, local_maps, robot, cov, last_seen=9, icp_on_tracks=True)
    slam.last_index = 9
    associate(slam, obs, scan, step=10)
    assert slam.counters["icp_fitness_runs"] == 1


# ---------------------------------------------------------------- deferral
def periodic_views(seed: int, xs: list[float], robot_std: float):
    """The periodic corridor seen from the truth (the estimate is right) by a robot
    whose x is uncertain by ``robot_std``: observations of the corners at ``xs``."""
    segments, corners, local_maps, ids, rng = scene(seed)
    robot = np.array([-1.0, 1.2, -0.3])
    scan = raycast(segments, robot, rng)
    slots = [slot_at(corners, x) for x in xs]
    slam = slam_on(corners, local_maps, robot,
                   np.diag([robot_std**2, 0.02**2, np.deg2rad(0.5) ** 2]), last_seen=0)
    return slam, observe(robot, corners, slots), scan, slots


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_corner_between_look_alikes_is_deferred(seed) -> None:
    """The robot is uncertain by more than a pitch: the corner's gate holds the same
    corner of three pilasters, all pass and each alone is jointly compatible. Neither a
    match nor a new feature: deferred, naming its rivals."""
    slam, obs, scan, slots = periodic_views(seed, [-0.15], robot_std=1.0)
    matched, unmatched, rows = associate(slam, obs, scan)
    assert matched == {} and len(unmatched) == 0
    assert rows[0].decision == DEFERRED and rows[0].reason.startswith("deferred:")
    rivals = {int(i) for i in rows[0].reason.split(":")[1].split(",")}
    assert slots[0] in rivals and rivals <= {slots[0] - 2, slots[0], slots[0] + 2}
    assert slam.counters["deferred"] == 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_certain_robot_decides_the_same_corner(seed) -> None:
    """The same corner seen again with the robot certain to a few centimetres (later,
    from where it is unambiguous): only the right feature is in the gate, it is matched."""
    slam, obs, scan, slots = periodic_views(seed, [-0.15], robot_std=0.05)
    matched, _, rows = associate(slam, obs, scan)
    assert matched == {0: slots[0]} and rows[0].decision != DEFERRED
    assert slam.counters["deferred"] == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_whole_scan_shifted_by_a_pitch_is_deferred(seed) -> None:
    """Two corners of the periodic stretch: the hypothesis shifted by one pitch is jointly
    compatible as a whole (a single swap is not) and its shapes are as good: both
    corners are deferred rather than matched by a coin flip."""
    slam, obs, scan, slots = periodic_views(seed, [-0.15, 1.85], robot_std=1.0)
    matched, _, rows = associate(slam, obs, scan)
    assert matched == {}
    assert [r.decision for r in rows] == [DEFERRED, DEFERRED]
    assert slam.counters["deferred"] == 2


def test_shape_evidence_settles_what_joint_compatibility_cannot() -> None:
    """At the corridor end the rival is jointly compatible too, but its shapes are worse
    by more than ``defer_margin``: matched, not deferred; with a margin wider than that
    difference the same corner is deferred."""
    slam, obs, scan, last = end_of_corridor(0)
    matched, _, rows = associate(slam, obs, scan)
    assert matched == {0: last} and slam.counters["deferred"] == 0
    slam, obs, scan, last = end_of_corridor(0, defer_margin=5.0)
    matched, _, rows = associate(slam, obs, scan)
    assert matched == {} and rows[0].decision == DEFERRED


def test_accuracy_counts_deferred_corners_and_what_became_of_nn_wrong_proposals() -> None:
    """Step 0 makes features 0 and 1 of true corners 10 and 11; at step 1 NN proposes
    the wrong feature 1 for three observations of corner 10: one run matches it (still
    wrong), one defers it, one re-pairs it with feature 0 (caught); a fourth observation,
    of corner 11, is deferred although NN was right."""
    steps = np.array([0, 0, 1, 1, 1, 1])
    labels = np.array([10, 11, 10, 10, 10, 11])
    nn = np.array([-1, -1, 1, 1, 1, 1])
    chosen = np.array([0, 1, 1, -1, 0, -1])
    decision = np.array(["new", "new", "matched", "deferred", "matched", "deferred"])
    acc = association_accuracy(steps, labels, nn, chosen, decision).as_dict()
    assert acc["deferred"] == 2 and acc["right_but_deferred"] == 2
    assert acc["nn_wrong"] == 3 and acc["wrong_accepted"] == 1 and acc["correct"] == 1
    assert acc["recall"] == pytest.approx(1 / 4)
    # Steps, so each outcome at most once per step here.
    assert acc["nn_wrong_accepted_steps"] == [1]
    assert acc["nn_wrong_deferred_steps"] == [1]
    assert acc["nn_wrong_caught_steps"] == [1]


def test_retracted_rows_are_counted_and_judged_against_the_truth() -> None:
    """A match the final solve took back is neither accepted nor caught: it is counted as
    retracted, as a retracted wrong match when its feature is another true corner's, and
    NN's wrong proposal it carried is marked retracted."""
    steps = np.array([0, 0, 1, 1, 2])
    labels = np.array([10, 11, 10, 11, 10])
    nn = np.array([-1, -1, 1, 1, 0])
    chosen = np.array([0, 1, 1, 1, 0])
    decision = np.array(["new", "new", "retracted", "retracted", "matched"])
    acc = association_accuracy(steps, labels, nn, chosen, decision).as_dict()
    assert acc["retracted"] == 2 and acc["retracted_wrong"] == 1
    assert acc["accepted"] == 1 and acc["correct"] == 1 and acc["wrong_accepted"] == 0
    assert acc["nn_wrong_retracted_steps"] == [1] and acc["nn_wrong_caught_steps"] == []


def test_jcbb_breaks_ties_in_size_by_cost_then_by_nis() -> None:
    """One corner between two look-alike features, both in the gate: the cheaper shape
    wins over the smaller NIS; within ``cost_margin`` the costs tie and NIS decides."""
    from vorslam.association import AssociationConfig, jcbb

    features = np.array([[2.0, 1.0, -np.pi / 2], [3.0, 1.0, -np.pi / 2]])
    slam = slam_on(features, LocalMaps(), np.array([0.1, 0.0, 0.0]),
                   np.diag([0.6**2, 0.02**2, np.deg2rad(0.5) ** 2]))
    obs = observe(np.array([0.0, 0.0, 0.0]), features, [0])  # truly feature 0
    cfg = AssociationConfig()
    gating = individual_compatibility(slam.ekf, obs, *(np.array(["concave"] * 2),
                                                       np.full(2, np.pi / 2)), cfg)
    assert sorted(gating.candidates[0].tolist()) == [0, 1]
    nearest = int(gating.candidates[0][0])
    other = 1 - nearest
    assert jcbb(slam.ekf, obs, gating, cfg).assigned[0] == nearest
    cost = {(0, nearest): 1.0, (0, other): 0.2}
    assert jcbb(slam.ekf, obs, gating, cfg, cost).assigned[0] == other
    assert jcbb(slam.ekf, obs, gating, cfg, cost, cost_margin=1.0).assigned[0] == nearest


@pytest.mark.parametrize("seed", [0, 1])
def test_a_corner_mapped_twice_is_matched_not_deferred(seed) -> None:
    """The same corner twice in the map, 3 cm apart (a duplicate feature): both pass and
    both fit jointly, but they are one place, so the corner is matched (to either);
    counted as look-alikes (duplicate_distance 0) the same corner would be deferred."""
    segments, corners, _, _, rng = scene(seed)
    robot = np.array([-1.0, 1.2, -0.3])
    scan = raycast(segments, robot, rng)
    true_slot = slot_at(corners, -0.15)
    twin = corners[true_slot] + [0.03, 0.0, 0.0]
    mapped_corners = np.vstack([corners, twin])
    local_maps, _ = mapped(mapped_corners, sample(segments, 0.02, rng))
    obs = observe(robot, corners, [true_slot])
    cov = np.diag([0.05**2, 0.02**2, np.deg2rad(0.5) ** 2])
    for distance, deferred in [(0.15, False), (0.0, True)]:
        slam = slam_on(mapped_corners, local_maps, robot, cov, duplicate_distance=distance)
        kinds, angles, var = slam._descriptor_arrays()
        gating = individual_compatibility(slam.ekf, obs, kinds, angles,
                                          slam.config.association, feature_angle_var=var)
        assert sorted(gating.candidates[0].tolist()) == [true_slot, len(corners)]
        matched, _, rows = associate(slam, obs, scan)
        if deferred:
            assert matched == {} and rows[0].decision == DEFERRED
        else:
            assert matched[0] in (true_slot, len(corners)) and rows[0].decision != DEFERRED

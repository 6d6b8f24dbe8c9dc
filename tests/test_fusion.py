"""Feature fusion (vorslam.backend.fusion): the pairing on synthetic landmarks with known
identities, and a corridor run whose duplicates are fused — against simulator truth —,
saved and resumed."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest

from vorslam.backend.fusion import pair_landmarks, resolve
from vorslam.config import Config, with_overrides
from vorslam.evaluate.association import label_observations
from vorslam.geometry import compose
from vorslam.io.results import read_csv_columns
from vorslam.io.tum import read_tum

# --------------------------------------------------------------------------- the pairing


def _segment_copy(older: np.ndarray, error: np.ndarray, sigma: np.ndarray,
                  noise: float) -> tuple[np.ndarray, np.ndarray]:
    """The landmarks ``older (k, 3)`` seen again by a segment placed with ``error`` (3,)
    (its pose error, world frame) and the first-order covariance ``(3k, 3k)`` of a segment
    pose known to ``sigma`` (3,) plus ``noise`` m / rad of each landmark's own."""
    newer = compose(error, older)
    k = len(older)
    jac = np.zeros((3 * k, 3))
    for i, (x, y, _) in enumerate(newer):
        # d(T ⊕ b)/dT at T near identity, in world coordinates: x and y move with the
        # translation and turn about the segment's origin with its heading.
        jac[3 * i:3 * i + 3] = [[1.0, 0.0, -y], [0.0, 1.0, x], [0.0, 0.0, 1.0]]
    cov = jac @ np.diag(sigma**2) @ jac.T + noise**2 * np.eye(3 * k)
    return newer, cov


def _two_segments(look_alike_offset: float):
    """Older landmarks along a corridor (independent, 1 cm), a newer segment that mapped
    the first four again with a pose error of (0.3 m, -0.2 m, 2°) known to (0.5 m, 0.5 m,
    3°), and a fifth newer landmark ``look_alike_offset`` m along the corridor from the
    fifth older one (a corner of the same kind one bay of arches on)."""
    older = np.array([[2.0, 1.0, 0.5], [4.4, 1.0, 2.6], [6.8, -1.0, -0.6],
                      [9.2, -1.0, -2.5], [11.6, 1.0, 0.5]])
    error = np.array([0.3, -0.2, math.radians(2.0)])
    truth_newer = older.copy()
    truth_newer[4, 0] += look_alike_offset
    newer, cov_newer = _segment_copy(truth_newer, error, np.array([0.5, 0.5, 0.05]), 0.01)
    estimates = np.concatenate((older, newer))
    cov = np.zeros((30, 30))
    cov[:15, :15] = 0.01**2 * np.eye(15)
    cov[15:, 15:] = cov_newer
    ids = np.arange(10)
    return estimates, cov, ids


def _different_segments(a: int, b: int) -> bool:
    return (a < 5) != (b < 5) and a < b


def test_the_right_pairs_are_found_and_a_look_alike_a_bay_off_is_refused():
    estimates, cov, ids = _two_segments(2.4)
    pairs, nis = pair_landmarks(estimates, cov, ids, _different_segments, 0.99, 3.0,
                                unique=True)
    # the four copies, each with its own original; the fifth, 2.4 m on, is another corner
    assert pairs == [(5, 0), (6, 1), (7, 2), (8, 3)]
    assert 0.0 < nis < 20.09  # chi2(12) at 0.99
    # the same corner seen again is found when it is the same corner
    estimates, cov, ids = _two_segments(0.0)
    pairs, _ = pair_landmarks(estimates, cov, ids, _different_segments, 0.99, 3.0)
    assert pairs == [(5, 0), (6, 1), (7, 2), (8, 3), (9, 4)]


def test_the_test_is_blind_to_the_segments_common_heading():
    """A segment whose heading is unknown (3 rad, before any join): its own two landmarks
    2.4 m apart stay two, however loose their world-frame difference is."""
    older = np.array([[2.0, 1.0, 0.5], [4.4, 1.0, 0.5]])
    estimates, cov = _segment_copy(older, np.zeros(3), np.array([100.0, 100.0, 3.0]), 0.01)
    pairs, _ = pair_landmarks(estimates, cov, np.arange(2), lambda a, b: a < b, 0.99, 3.0)
    assert pairs == []
    # the same two landmarks 2 cm apart are one corner
    close = np.array([[2.0, 1.0, 0.5], [2.02, 1.0, 0.5]])
    estimates, cov = _segment_copy(close, np.zeros(3), np.array([100.0, 100.0, 3.0]), 0.01)
    pairs, _ = pair_landmarks(estimates, cov, np.arange(2), lambda a, b: a < b, 0.99, 3.0)
    assert pairs == [(1, 0)]


def _periodic(sigma_x: float):
    """Six older corners a bay (2.4 m) apart along a corridor, all alike, and a newer
    segment that mapped four of them again (x = 2.4 ... 9.6) 0.2 m off, its position along
    the corridor known to ``sigma_x``."""
    older = np.array([[2.4 * i, 1.0, 0.5] for i in range(6)])
    newer, cov_newer = _segment_copy(older[1:5], np.array([0.2, 0.0, 0.0]),
                                     np.array([sigma_x, 0.05, 0.002]), 0.01)
    cov = np.zeros((30, 30))
    cov[:18, :18] = 0.01**2 * np.eye(18)
    cov[18:, 18:] = cov_newer
    return np.concatenate((older, newer)), cov, np.arange(10)


def _across(a: int, b: int) -> bool:
    return a < 6 <= b


def test_a_periodic_place_is_refused_when_a_bay_off_pairs_as_many():
    # known along the corridor to 0.3 m: a bay off is 8 sigma away, the pairing is unique
    estimates, cov, ids = _periodic(0.3)
    pairs, _ = pair_landmarks(estimates, cov, ids, _across, 0.99, 3.0, unique=True)
    assert pairs == [(6, 1), (7, 2), (8, 3), (9, 4)]
    # known to 1.5 m: one bay on (or back) pairs all four too; without the test the
    # pairing is taken, with it refused
    estimates, cov, ids = _periodic(1.5)
    pairs, _ = pair_landmarks(estimates, cov, ids, _across, 0.99, 3.0)
    assert len(pairs) == 4
    pairs, _ = pair_landmarks(estimates, cov, ids, _across, 0.99, 3.0, unique=True)
    assert pairs == []


def test_descriptors_and_distance_restrict_the_pairs():
    estimates, cov, ids = _two_segments(0.0)
    pairs, _ = pair_landmarks(estimates, cov, ids,
                              lambda a, b: _different_segments(a, b) and (a, b) != (1, 6),
                              0.99, 3.0)
    assert (6, 1) not in pairs and (5, 0) in pairs
    pairs, _ = pair_landmarks(estimates, cov, ids, _different_segments, 0.99, 0.01)
    assert pairs == []


def test_chains_are_followed_to_the_survivor():
    assert resolve({5: 3, 3: 1, 7: 2}) == {5: 1, 3: 1, 7: 2}


# --------------------------------------------------------------------------- a run


def _feature_labels(run_dir, sim_dir, world) -> dict[int, int]:
    """Each feature's true corner: that of the observation that made it (-1: none)."""
    truth = read_tum(sim_dir / "groundtruth.tum")
    rows = read_csv_columns(run_dir / "associations.csv")
    new = np.asarray(rows["decision"]).astype(str) == "new"
    xy = np.column_stack([np.asarray(rows["x"], float), np.asarray(rows["y"], float)])[new]
    labels = label_observations(np.asarray(rows["step"], dtype=int)[new], xy, truth.poses,
                                world.corners.xy, world.corners.ids)
    return dict(zip(np.asarray(rows["chosen"], dtype=int)[new].tolist(), labels.tolist(),
                    strict=True))


def _map_duplicates(run_dir, labels: dict[int, int]) -> int:
    """Features of ``features.csv`` whose true corner another listed feature has too."""
    count: dict[int, int] = defaultdict(int)
    for fid in read_csv_columns(run_dir / "features.csv")["id"]:
        label = labels.get(int(fid), -1)
        if label >= 0:
            count[label] += 1
    return sum(c - 1 for c in count.values())


@pytest.fixture(scope="module")
def blackout(tmp_path_factory, worlds_dir):
    """The tracking study's arched corridor, seed 0, 200 steps: a 10 s blackout at 15 s
    and σ = 0.5 m fixes in the first and last 20 % only."""
    from vorslam.io.fixes import write_fixes
    from vorslam.sim.simulate import FixModel, TimeWindow, simulate, write_simulation
    from vorslam.sim.world import load_world

    out = tmp_path_factory.mktemp("blackout")
    world = load_world(worlds_dir / "arched_corridor.geojson")
    sim = simulate(world, 0, steps=200, blackouts=[TimeWindow(15.0, 10.0)],
                   fixes=FixModel(1.0, 0.5, outages=(TimeWindow(8.0, 24.0),)))
    write_simulation(sim, out)
    write_fixes(out / "fx.txt", sim.fixes)
    return out, world


def _config(fuse: bool, within: bool = False):
    return with_overrides(Config(), {"pipeline.predict_source": "scanmatch",
                                     "loops.enabled": False, "backend.fuse_segments": fuse,
                                     "backend.fuse_within_segment": within})


@pytest.fixture(scope="module")
def kidnap(tmp_path_factory, worlds_dir):
    """The tracking study's arched corridor, seed 1, 200 steps: kidnapped 2 m on and
    turned 45° at step 75, σ = 0.5 m fixes in the first and last 20 % only."""
    from vorslam.io.fixes import write_fixes
    from vorslam.sim.simulate import FixModel, Kidnap, TimeWindow, simulate, write_simulation
    from vorslam.sim.world import load_world

    out = tmp_path_factory.mktemp("kidnap")
    world = load_world(worlds_dir / "arched_corridor.geojson")
    sim = simulate(world, 1, steps=200, kidnaps=[Kidnap(75, (2.0, 0.0, math.radians(45.0)))],
                   fixes=FixModel(1.0, 0.5, outages=(TimeWindow(8.0, 24.0),)))
    write_simulation(sim, out)
    write_fixes(out / "fx.txt", sim.fixes)
    return out, world


@pytest.mark.slow
def test_a_corridor_run_fuses_its_duplicates_and_only_true_ones(kidnap, tmp_path):
    """Within one segment too (backend.fuse_within_segment): this run's copies are corners
    mapped again a few scans after they were first mapped."""
    from vorslam.runner import run_log

    sim, world = kidnap
    runs = {}
    for fuse in (False, True):
        out = tmp_path / f"fuse_{fuse}"
        runs[fuse] = run_log(sim / "log.clf", out, _config(fuse, within=True),
                             fixes=sim / "fx.txt",
                             handle_sigterm=False)
    labels = _feature_labels(tmp_path / "fuse_True", sim, world)
    before = _map_duplicates(tmp_path / "fuse_False",
                             _feature_labels(tmp_path / "fuse_False", sim, world))
    after = _map_duplicates(tmp_path / "fuse_True", labels)
    summary = runs[True].summary
    fused = summary["counts"]["fused"]
    assert fused >= 8
    assert after <= before / 3  # measured: 15 -> 2, 11 fused
    # every fusion joined two copies of one true corner
    slam = runs[True].slam
    for dup, survivor in slam.fused_features().items():
        assert labels[dup] >= 0 and labels[dup] == labels[survivor], (dup, survivor)
    # nothing silently dropped: the map is the features made less those fused, and every
    # association row of a fused feature says where it went
    assert summary["features"] == summary["counts"]["new"] - fused
    assert len(read_csv_columns(tmp_path / "fuse_True" / "features.csv")["id"]) == \
        summary["features"]
    rows = read_csv_columns(tmp_path / "fuse_True" / "associations.csv")
    marked = {int(c) for c, r in zip(rows["chosen"], rows["reason"], strict=True)
              if "fused_into:" in str(r)}
    assert marked == set(slam.fused_features())
    assert summary["backend"]["factors"]["fusion"] == fused
    assert summary["backend"]["fusion_inconsistent"] == 0
    # the local maps of the fused features went to the survivors: no point lost
    assert runs[True].slam.local_maps.ids() == sorted(
        int(v) for v in read_csv_columns(tmp_path / "fuse_True" / "features.csv")["id"])


@pytest.mark.slow
def test_a_run_resumed_after_fusions_equals_the_whole_run(blackout, tmp_path):
    from vorslam.runner import run_log

    sim, _ = blackout
    config = _config(True, within=True)
    whole = run_log(sim / "log.clf", tmp_path / "whole", config, fixes=sim / "fx.txt",
                    handle_sigterm=False)
    first = run_log(sim / "log.clf", tmp_path / "first", config, fixes=sim / "fx.txt",
                    handle_sigterm=False, stop_after=110, save=tmp_path / "state.npz")
    assert first.summary["counts"]["fused"] >= 1  # the state holds fusions
    resumed = run_log(sim / "log.clf", tmp_path / "resumed", config, fixes=sim / "fx.txt",
                      handle_sigterm=False, resume=tmp_path / "state.npz")
    assert resumed.slam.fused_features() == whole.slam.fused_features()
    a = read_tum(tmp_path / "whole" / "trajectory.tum")
    b = read_tum(tmp_path / "resumed" / "trajectory.tum")
    assert a.stamps == b.stamps and np.allclose(a.poses, b.poses, atol=1e-9)
    fa = read_csv_columns(tmp_path / "whole" / "features.csv")
    fb = read_csv_columns(tmp_path / "resumed" / "features.csv")
    assert list(fa["id"]) == list(fb["id"])
    assert np.allclose(fa["x"].astype(float), fb["x"].astype(float), atol=1e-9)


@pytest.mark.slow
def test_a_far_kidnap_joined_by_fixes_is_fused_onto_the_old_map(worlds_dir, tmp_path):
    """The tracking study's far kidnap (step 100, 10 m back into the mapped part, turned
    46°), σ = 0.5 m fixes in the first and last 20 % only: the fixes join the new segment
    to a metre, the fusion of the corners it mapped again ties it to the old map."""
    from vorslam.io.fixes import write_fixes
    from vorslam.runner import run_log
    from vorslam.sim.simulate import FixModel, Kidnap, TimeWindow, simulate, write_simulation
    from vorslam.sim.world import load_world

    world = load_world(worlds_dir / "arched_corridor.geojson")
    sim = simulate(world, 1, steps=200, kidnaps=[Kidnap(100, (-10.0, 0.0, 0.8))],
                   fixes=FixModel(1.0, 0.5, outages=(TimeWindow(8.0, 24.0),)))
    write_simulation(sim, tmp_path / "sim")
    write_fixes(tmp_path / "sim" / "fx.txt", sim.fixes)
    truth = read_tum(tmp_path / "sim" / "groundtruth.tum")
    true_by_stamp = dict(zip(truth.stamps, truth.poses, strict=True))
    ate, duplicates = {}, {}
    for fuse in (False, True):
        out = tmp_path / f"fuse_{fuse}"
        result = run_log(tmp_path / "sim" / "log.clf", out, _config(fuse),
                         fixes=tmp_path / "sim" / "fx.txt", handle_sigterm=False)
        assert result.summary["segments"]["by"] == {"fixes": 1}
        run = read_tum(out / "trajectory.tum")
        errors = [np.hypot(*(p[:2] - true_by_stamp[s][:2]))
                  for s, p in zip(run.stamps, run.poses, strict=True)]
        ate[fuse] = float(np.sqrt(np.mean(np.square(errors))))
        labels = _feature_labels(out, tmp_path / "sim", world)
        duplicates[fuse] = _map_duplicates(out, labels)
        if fuse:
            for dup, survivor in result.slam.fused_features().items():
                assert labels[dup] >= 0 and labels[dup] == labels[survivor]
    # measured: 0.883 m and 43 duplicates without, 0.032 m and 5 with
    assert ate[False] > 0.5 and ate[True] < 0.1
    assert duplicates[False] > 30 and duplicates[True] < duplicates[False] / 5


# --------------------------------------------------------------------------- the graph


def _two_segment_graph():
    """Segment 0: poses 0, 1 (held by the first pose's prior), landmarks 0 and 1 at
    (2, 1) and (4, 1); segment 1: pose 2 under the weak segment prior, 0.4 m and 0.05 rad
    off its true place (2, 0, 0), seeing corner (2, 1) again as landmark 2 and (4, 1) as
    landmark 3 — with 2 mm noise, the graph's answer of its segment is off by the prior's
    guess."""
    from vorslam.backend import GraphBackend
    from vorslam.geometry import relative

    backend = GraphBackend()
    cov = np.diag([1e-6, 1e-6, 1e-6])
    truth = {0: np.array([0.0, 0.0, 0.0]), 1: np.array([1.0, 0.0, 0.0]),
             2: np.array([2.0, 0.0, 0.0])}
    corners = {0: np.array([2.0, 1.0, 0.5]), 1: np.array([4.0, 1.0, 2.0])}
    backend.add_first_pose(0, truth[0])
    backend.add_motion(1, truth[1], np.diag([1e-4, 1e-4, 1e-6]), truth[1])
    for fid, corner in corners.items():
        backend.add_landmark(fid, corner)
        for node in (0, 1):
            backend.add_observation(node, fid, relative(truth[node], corner), cov)
    guess = truth[2] + np.array([0.4, -0.3, 0.05])
    backend.add_segment_start(2, guess)
    for fid, corner in ((2, corners[0]), (3, corners[1])):
        backend.add_landmark(fid, compose(guess, relative(truth[2], corner)))
        backend.add_observation(2, fid, relative(truth[2], corner), cov)
    backend.update()
    return backend, truth


def test_fusion_factors_tie_the_segments_and_a_wrong_one_is_removed():
    backend, truth = _two_segment_graph()
    # the wrong pairing first: landmark 2 (corner (2, 1)) as corner (4, 1): the segment
    # would have to be both 2 m on and where landmark 3 says; one of them is left strained
    kept = backend.fuse([(2, 1), (3, 0)], reject_chi2=16.27)
    assert not all(kept)
    # the right pairs tie segment 1 to segment 0: its pose comes to the truth
    backend, truth = _two_segment_graph()
    assert np.hypot(*(backend.pose(2)[:2] - truth[2][:2])) > 0.4
    kept = backend.fuse([(2, 0), (3, 1)], reject_chi2=16.27)
    assert kept == [True, True]
    assert np.allclose(backend.pose(2), truth[2], atol=5e-3)
    assert backend.stats()["factors"]["fusion"] == 2
    assert [c < 16.27 for _, _, c in backend.fusion_chi2()] == [True, True]

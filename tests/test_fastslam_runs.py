"""The particle filters on simulated runs: exactness without noise, the benefit of more
particles, resampling and weights inside the filter, shared maps across resampling,
reproducibility, and ``vorslam run --method fastslam2|ufastslam`` end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.config import Config, with_overrides
from vorslam.evaluate.association import label_observations
from vorslam.fastslam import FastSLAM, effective_sample_size
from vorslam.io.results import ASSOCIATION_COLUMNS, read_csv_columns
from vorslam.io.tum import read_tum
from vorslam.sim import load_world, simulate

REPO = Path(__file__).resolve().parents[1]

RUN_FILES = ("trajectory.tum", "pose_covariance.csv", "features.csv", "associations.csv",
             "config.toml", "summary.json", "local_maps.npz", "cells.geojson", "map.pgm",
             "map.yaml")
SAMPLE_LOG = REPO / "data" / "samples" / "square_room" / "log.clf"
METHODS = ("fastslam2", "ufastslam")


def make_filter(method: str, particles: int, sim=None, **overrides) -> FastSLAM:
    settings = {"pipeline.method": method, "fastslam.particles": particles, **overrides}
    oracle = None
    if settings.get("fastslam.data_association") == "oracle":
        corners = sim.corners

        def oracle(step, xy):
            return label_observations(np.full(len(xy), step), xy, sim.poses_true,
                                      corners.xy, corners.ids)
    return FastSLAM(with_overrides(Config(), settings), simulated=True, oracle=oracle)


@pytest.fixture(scope="module")
def room(worlds_dir):
    return load_world(worlds_dir / "square_room.geojson")


@pytest.fixture(scope="module")
def room_runs(room):
    """Twenty noisy runs of the square room with their corners extracted once."""
    extractor = make_filter("fastslam2", 1)
    runs = []
    for seed in range(1, 21):
        sim = simulate(room, seed)
        runs.append((sim, [extractor.extract(scan) for scan in sim.scans]))
    return runs


@pytest.mark.parametrize("method", METHODS)
def test_one_noiseless_particle_reproduces_the_true_trajectory(room, method) -> None:
    """No odometry error, exact ranges, no process noise: the particle is the truth, its
    path is the trajectory, and its features are the true corners."""
    sim = simulate(room, None, noise="none", range_noise=False, quantise=False)
    slam = make_filter(method, 1, **{"ekf.q_xy": 0.0, "ekf.q_theta": 0.0})
    poses = np.array([slam.step(scan).pose for scan in sim.scans])
    error = poses - sim.poses_true
    error[:, 2] = np.arctan2(np.sin(error[:, 2]), np.cos(error[:, 2]))
    assert np.abs(error).max() < 1e-9
    indices, path = slam.best_path()
    assert np.array_equal(indices, np.arange(len(sim))) and np.allclose(path, poses, atol=0)
    table = slam.feature_table()
    assert len(table["ids"]) == len(sim.corners)
    distance = np.hypot(*(table["features"][:, None, :2] - sim.corners.xy[None]).transpose(2, 0, 1))
    nearest = distance.argmin(axis=1)
    assert distance.min(axis=1).max() < 2e-3  # segmentation's own discretisation
    phi_error = np.arctan2(np.sin(table["features"][:, 2] - sim.corners.phi[nearest]),
                           np.cos(table["features"][:, 2] - sim.corners.phi[nearest]))
    assert np.abs(phi_error).max() < np.deg2rad(0.5)
    assert len(set(nearest)) == len(nearest)
    assert slam.counters["rejected"] == 0


# (method, margin 1 -> 10 particles, margin 10 -> 50 particles), from measurements over
# three sets of filter seeds (k, k + 100, k + 200): fastslam2 5.1-5.7 mm, 3.3-3.4 mm,
# 2.9-3.2 mm (ratios 1.47-1.76 and 1.08-1.14); ufastslam 4.9-5.6 mm, 3.2-3.4 mm,
# 2.8-3.1 mm (ratios 1.50-1.77 and 1.045-1.22). The iterated proposal already does well
# with 10 particles, so 50 gain it less: its second margin is smaller.
TREND_MARGINS = (("fastslam2", 1.3, 1.04), ("ufastslam", 1.3, 1.02))


@pytest.mark.parametrize("method,margin_10,margin_50", TREND_MARGINS)
@pytest.mark.slow
def test_more_particles_give_a_smaller_mean_pose_error(room_runs, method, margin_10,
                                                       margin_50) -> None:
    """Oracle association, twenty seeds of the square room: the error of the weighted
    particle mean shrinks from 1 to 10 to 50 particles (margins above)."""
    errors = {}
    for n in (1, 10, 50):
        per_run = []
        for k, (sim, observations) in enumerate(room_runs):
            slam = make_filter(method, n, sim, **{"fastslam.data_association": "oracle",
                                                   "fastslam.seed": k})
            means = []
            for scan, obs in zip(sim.scans, observations, strict=True):
                slam.step(scan, obs)
                means.append(slam.mean_pose())
            means = np.array(means)
            per_run.append(np.hypot(*(means[:, :2] - sim.poses_true[:, :2]).T).mean())
        errors[n] = float(np.mean(per_run))
    assert errors[1] > margin_10 * errors[10], errors
    assert errors[10] > margin_50 * errors[50], errors


def test_resampling_inside_the_filter_triggers_only_below_the_threshold(room) -> None:
    sim = simulate(room, 4, steps=3)
    slam = make_filter("fastslam2", 10, **{"fastslam.resample_threshold": 0.6})
    slam.step(sim.scans[0])
    before = slam.counters["resamples"]
    # Five particles r times heavier than the other five: N_eff = 5 (r + 1)² / (r² + 1),
    # 6.04 for r = 9.5 (no resampling), 5.94 for r = 10.5 (resampling).
    slam.log_weights = np.log(np.r_[np.full(5, 9.5), np.ones(5)] / 52.5)
    assert effective_sample_size(slam.log_weights) == pytest.approx(6.041, abs=1e-3)
    slam._resample(0, None)
    assert slam.counters["resamples"] == before
    slam.log_weights = np.log(np.r_[np.full(5, 10.5), np.ones(5)] / 57.5)
    assert effective_sample_size(slam.log_weights) == pytest.approx(5.944, abs=1e-3)
    slam._resample(0, None)
    assert slam.counters["resamples"] == before + 1
    assert np.allclose(slam.log_weights, -np.log(10))


@pytest.mark.parametrize("threshold", [0.0, 0.6, 1.0])
def test_a_run_resamples_exactly_at_the_steps_below_the_threshold(room, threshold) -> None:
    """Over a real run the filter resamples at every step whose N_eff (recorded before the
    decision) is below threshold · N and at no other: never for 0, at every weighted step
    for 1."""
    sim = simulate(room, 10, steps=25)
    slam = make_filter("fastslam2", 10, **{"fastslam.resample_threshold": threshold})
    for scan in sim.scans:
        slam.step(scan)
    n_eff = np.array(slam.effective_sizes)
    assert len(n_eff) == slam.steps_done - slam.counters["skipped_standstill"] > 20
    below = int(np.sum(n_eff < threshold * slam.particles))
    assert slam.counters["resamples"] == below
    if threshold == 0.0:
        assert below == 0
    if threshold == 1.0:
        # Only steps with no matched corner (the first ones) keep the weights uniform.
        assert below >= len(n_eff) - 3


def test_resampled_copies_share_maps_and_an_update_does_not_leak(worlds_dir) -> None:
    sim = simulate(load_world(worlds_dir / "arched_corridor.geojson"), 5, steps=30)
    slam = make_filter("fastslam2", 6, **{"fastslam.resample_threshold": 1.0})
    for scan in sim.scans[:20]:
        slam.step(scan)
    # Make particle 2 the only survivor: every copy is the same map object.
    slam.log_weights = np.log(np.r_[1e-300, 1e-300, 1.0, 1e-300, 1e-300, 1e-300])
    parent = slam.maps[2]
    slam._resample(19, None)
    assert all(m is parent for m in slam.maps)
    snapshot = dict(parent.items())
    slam.params = dataclasses.replace(slam.params, resample_threshold=0.0)
    slam.step(sim.scans[20])
    shared = 0
    for p, particle_map in enumerate(slam.maps):
        assert particle_map is not parent
        matched = {int(chosen) for _, chosen, decision, _, _ in slam.paths[p].decisions
                   if decision == 0}
        assert matched, "every particle re-observed something"
        for fid, landmark in snapshot.items():
            if fid in matched:
                assert particle_map.get(fid) is not landmark
            else:
                assert particle_map.get(fid) is landmark  # unchanged features stay shared
                shared += 1
    assert shared > 0
    # The parent map itself is untouched by its children's updates.
    assert dict(parent.items()) == snapshot and len(parent) == len(snapshot)


def test_weights_stay_normalised_and_finite_when_one_particle_is_lost(room) -> None:
    """A particle moved 5 m away explains nothing: with log p0 = -1e4 per unexplained
    corner its likelihood underflows any linear weight, but the log weights stay finite
    and normalised, and resampling drops it."""
    sim = simulate(room, 6, steps=8)
    slam = make_filter("fastslam2", 8, **{"fastslam.new_feature_log_likelihood": -1e4,
                                          "fastslam.resample_threshold": 0.0})
    slam.step(sim.scans[0])
    slam.poses[3] += [5.0, 5.0, 2.0]
    for scan in sim.scans[1:4]:
        slam.step(scan)
        assert np.isfinite(slam.log_weights).all()
        assert np.exp(slam.log_weights).sum() == pytest.approx(1.0, abs=1e-12)
    assert slam.log_weights[3] < slam.log_weights.max() - 1e4
    assert slam.best != 3
    lost = slam.paths[3]
    slam.params = dataclasses.replace(slam.params, resample_threshold=1.0)
    slam._resample(3, None)
    assert all(node is not lost for node in slam.paths)


@pytest.mark.parametrize("method", METHODS)
def test_same_seed_same_run_other_seed_other_run(room, method) -> None:
    sim = simulate(room, 7, steps=40)

    def run(seed, evolution=False):
        slam = make_filter(method, 12, **{"fastslam.seed": seed,
                                          "fastslam.evolution": evolution,
                                          "fastslam.resample_threshold": 0.9})
        poses = np.array([slam.step(scan).pose for scan in sim.scans])
        return poses, slam.feature_table(), dict(slam.counters)

    first, second, other = run(3), run(3), run(4)
    assert np.array_equal(first[0], second[0])
    assert np.array_equal(first[1]["features"], second[1]["features"])
    assert first[2] == second[2]
    assert not np.array_equal(first[0], other[0])
    es_a, es_b = run(3, True), run(3, True)
    assert np.array_equal(es_a[0], es_b[0])
    assert es_a[2]["es_mutation_tried"] + es_a[2]["es_crossover_tried"] > 0


@pytest.mark.parametrize("method", METHODS)
def test_best_records_are_one_particles_consistent_history(room, method) -> None:
    sim = simulate(room, 8, steps=60)
    slam = make_filter(method, 20, **{"fastslam.resample_threshold": 0.9})
    online = [slam.step(scan) for scan in sim.scans]
    records = slam.best_records()
    assert [r.index for r in records] == [r.index for r in online]
    indices, path = slam.best_path()
    assert np.allclose(np.array([r.pose for r in records])[indices], path)
    created: set[int] = set()
    for record in records:
        for row in record.associations:
            if row.decision == "matched":
                assert row.chosen in created  # its own history made every feature it uses
            elif row.decision == "new":
                created.add(row.chosen)
    assert created == set(slam.feature_table()["ids"].tolist())
    cov = online[-1].pose_covariance
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_standstill_scans_are_skipped_and_get_the_pose_at_their_time(room) -> None:
    """The room is driven at 0.18 m per scan: with min_translation 0.25 m (and no turn
    threshold reached) about every other scan is skipped; skipped scans carry the last
    processed pose, in the online records and in the best particle's history."""
    sim = simulate(room, 9, steps=30)
    slam = make_filter("fastslam2", 5, **{"pipeline.min_translation": 0.25,
                                          "pipeline.min_rotation": 0.5})
    online = [slam.step(scan) for scan in sim.scans]
    skipped = [r for r in online if r.skipped]
    assert 8 <= len(skipped) <= 22 and slam.counters["skipped_standstill"] == len(skipped)
    assert all(record.associations == [] for record in skipped)
    records = slam.best_records()
    assert [r.skipped for r in records] == [r.skipped for r in online]
    for before, record in zip(records[:-1], records[1:], strict=True):
        if record.skipped:
            assert np.array_equal(record.pose, before.pose)
    indices, _ = slam.best_path()
    assert set(indices.tolist()) == {r.index for r in online if not r.skipped}


def test_configuration_errors(room) -> None:
    with pytest.raises(ValueError, match="oracle"):
        FastSLAM(with_overrides(Config(), {"pipeline.method": "fastslam2",
                                           "fastslam.data_association": "oracle"}))
    with pytest.raises(ValueError, match="fastslam2"):
        FastSLAM(with_overrides(Config(), {"pipeline.method": "nn"}))


@pytest.mark.parametrize("method", METHODS)
def test_vorslam_run_writes_every_design_file(tmp_path, method) -> None:
    out = tmp_path / method
    assert main(["run", str(SAMPLE_LOG), "-o", str(out), "--method", method, "--quiet",
                 "--set", "fastslam.particles=8"]) == 0
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    trajectory = read_tum(out / "trajectory.tum")
    truth = read_tum(SAMPLE_LOG.parent / "groundtruth.tum")
    assert trajectory.stamps == truth.stamps
    assert np.hypot(*(trajectory.poses[:, :2] - truth.poses[:, :2]).T).max() < 0.1
    header = (out / "associations.csv").read_text().splitlines()[0].split(",")
    assert tuple(header[:11]) == ASSOCIATION_COLUMNS
    cols = read_csv_columns(out / "associations.csv")
    assert set(cols["decision"]) <= {"matched", "new", "rejected"}
    features = read_csv_columns(out / "features.csv")
    assert set(features["kind"]) <= {"concave", "convex"} and len(features["id"]) >= 8
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == method and summary["scans"] == len(truth)
    assert summary["config"]["fastslam"]["particles"] == 8
    npz = np.load(out / "local_maps.npz")
    assert set(npz.files) == {f"f{i}" for i in features["id"]}
    assert all(npz[k].shape == (0, 2) for k in npz.files)

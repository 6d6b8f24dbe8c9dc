"""Relocalisation by place recognition without a prior (vorslam.relocalise.relocalise_global):
a scan found in a map from 10 m and 46° away where the window search cannot reach, the same
answer twice, a kidnapped run joined again at the true place, the arched corridor's arches
refused rather than joined one bay off, and a second session that starts far from where
its odometry says. Truth from the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from carmen_split import second_half

from vorslam.config import Config, with_overrides
from vorslam.io.results import read_csv_columns
from vorslam.io.tum import read_tum
from vorslam.recovery import NOT_JOINED, RELOCALISED
from vorslam.runner import run_log

KIDNAP_BACK = (-10.0, 0.0, 0.8)  # 10 m back along the corridor, turned 46°: beyond 3 m / 1 rad


def _simulate(worlds_dir, name, seed, steps, kidnap_step, offset, out=None):
    from vorslam.sim.simulate import Kidnap, simulate, write_simulation
    from vorslam.sim.world import load_world

    run = simulate(load_world(worlds_dir / f"{name}.geojson"), seed, steps=steps,
                   kidnaps=[Kidnap(kidnap_step, offset)])
    if out is not None:
        write_simulation(run, out)
    return run


def _errors(run_dir, sim_dir) -> np.ndarray:
    run = read_tum(run_dir / "trajectory.tum")
    truth = read_tum(sim_dir / "groundtruth.tum")
    at = dict(zip(truth.stamps, truth.poses, strict=True))
    return np.array([np.hypot(*(p[:2] - at[s][:2])) for s, p in
                     zip(run.stamps, run.poses, strict=True)])


def _config(search: str | None, **more):
    overrides = {"pipeline.predict_source": "scanmatch", "loops.enabled": False, **more}
    if search is not None:
        overrides.update({"backend.relocalise_scans": 50, "backend.relocalise_search": search})
    return with_overrides(Config(), overrides)


def test_a_scan_is_found_in_a_map_without_a_prior(worlds_dir):
    """Loop world: the map from the true poses of the first 75 scans; the robot carried 10 m
    back and turned 46°. From the dead-reckoned pose the window search finds nothing; the
    global search puts scan 96 (a door in view) at its true pose, and does so again."""
    from vorslam.geometry import compose, transform_points
    from vorslam.loops.config import LoopConfig
    from vorslam.relocalise import GlobalSearch, Relocalisation, relocalise, relocalise_global

    run = _simulate(worlds_dir, "loop", 1, 110, 75, KIDNAP_BACK)
    map_points = np.concatenate([transform_points(run.poses_true[k],
                                                  run.scans[k].points_robot())
                                 for k in range(75)])
    truth = run.poses_true[96]
    scan = run.scans[96].points_robot()
    dead_reckoned = compose(truth, np.array([10.0, 0.0, -0.8]))
    windowed = relocalise(scan, map_points, dead_reckoned, np.array([3.0, 3.0, 1.0]),
                          LoopConfig())
    assert not isinstance(windowed, Relocalisation) or np.hypot(
        *(windowed.pose[:2] - truth[:2])) > 1.0
    found = relocalise_global(scan, map_points, run.poses_true[:75, :2], LoopConfig(),
                              GlobalSearch())
    assert isinstance(found, Relocalisation), found
    assert np.hypot(*(found.pose[:2] - truth[:2])) < 0.05
    assert abs(found.pose[2] - truth[2]) < math.radians(1.0)
    assert found.ambiguity < LoopConfig().max_ambiguity
    assert np.all(np.linalg.eigvalsh(found.covariance) > 0)
    again = relocalise_global(scan, map_points, run.poses_true[:75, :2], LoopConfig(),
                              GlobalSearch())
    assert np.array_equal(again.pose, found.pose) and again.score == found.score
    # the same scan against a map of nothing like it: refused, not placed somewhere
    elsewhere = relocalise_global(scan, map_points[::40] * 3.0, run.poses_true[:75, :2] * 3.0,
                                  LoopConfig(), GlobalSearch())
    assert not isinstance(elsewhere, Relocalisation)


@pytest.mark.slow
def test_a_kidnap_beyond_the_window_is_joined_at_the_true_place(worlds_dir, tmp_path):
    """Office floor, seed 2: at step 100 the robot is carried 10 m back along the corridor it
    mapped and turned 46°. With the global search the new segment is relocalised and the
    final trajectory is within 0.3 m of the truth everywhere; with the window search (or
    none) it stays where dead reckoning put it, metres off."""
    sim = tmp_path / "sim"
    _simulate(worlds_dir, "office_loop", 2, 180, 100, KIDNAP_BACK, out=sim)
    errors, joined = {}, {}
    for search in ("global", "window", None):
        out = tmp_path / str(search)
        result = run_log(sim / "log.clf", out, _config(search), handle_sigterm=False)
        assert [x["reason"] for x in result.summary["tracking_losses"]] == ["kidnap"]
        joined[search] = read_csv_columns(out / "segments.csv")["joined_by"][1]
        errors[search] = _errors(out, sim)
    assert joined["global"] == RELOCALISED
    assert errors["global"].max() < 0.3
    assert joined["window"] == joined[None] == NOT_JOINED
    assert errors["window"].max() > 5.0 and errors[None].max() > 5.0


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "step", "offset"), [
    (0, 75, (2.0, 0.0, math.radians(45.0))),  # into unmapped corridor: arches look alike
    (1, 150, (-12.0, 0.0, 0.8)),  # 12 m back into mapped arches
])
def test_the_arched_corridor_makes_no_wrong_join(worlds_dir, tmp_path, seed, step, offset):
    """Arched corridor (pilasters every 2.4 m): every global find is refused as ambiguous
    or joined at the true place (the final trajectory of the new segment within 0.5 m of
    the truth) — never one bay off. (The window search joins seed 0's kidnap two bays back:
    final ATE 3.8 m, README.)"""
    sim = tmp_path / "sim"
    _simulate(worlds_dir, "arched_corridor", seed, step + 80, step, offset, out=sim)
    result = run_log(sim / "log.clf", tmp_path / "run", _config("global"),
                     handle_sigterm=False)
    assert result.summary["segments"]["count"] == 2
    counters = result.summary["counts"]
    assert counters.get("relocalise_global_attempts", 0) >= 5
    rows = read_csv_columns(tmp_path / "run" / "segments.csv")
    if rows["joined_by"][1] == RELOCALISED:
        first = int(rows["first_scan"][1])
        assert _errors(tmp_path / "run", sim)[first:].max() < 0.5
    else:
        assert counters.get("relocalised", 0) == 0


def _two_sessions(worlds_dir, tmp_path, session_scans: int, split: int = 100,
                  offset=KIDNAP_BACK):
    """The office floor's first ``split`` scans make a map; the second session's log starts
    with the robot carried by ``offset`` from where its odometry (and the first session's
    end) says. Returns the session segment's join, its largest error against the truth
    (m) and the global attempts made."""
    sim = tmp_path / "sim"
    if not sim.exists():
        _simulate(worlds_dir, "office_loop", 2, split + 80, split, offset, out=sim)
    second_log = second_half(sim / "log.clf", split, tmp_path / "second.clf")
    truth = read_tum(sim / "groundtruth.tum")
    at = dict(zip(truth.stamps, truth.poses, strict=True))
    config = _config(None, **{"backend.relocalise_session_scans": session_scans})
    state = tmp_path / f"first_{session_scans}.npz"
    run_log(sim / "log.clf", tmp_path / f"first_{session_scans}", config, stop_after=split,
            save=state, handle_sigterm=False)
    out = tmp_path / f"second_{session_scans}"
    result = run_log(second_log, out, config, map_state=state, handle_sigterm=False)
    run = read_tum(out / "trajectory.tum")
    assert run.stamps == truth.stamps[split:]
    errors = [np.hypot(*(p[:2] - at[s][:2])) for s, p in zip(run.stamps, run.poses,
                                                             strict=True)]
    return (read_csv_columns(out / "segments.csv")["joined_by"][1], max(errors),
            result.summary["counts"].get("relocalise_global_attempts", 0))


@pytest.mark.slow
def test_a_second_session_searches_the_saved_map_and_joins_no_wrong_place(worlds_dir,
                                                                          tmp_path):
    """The session start searches the saved map globally on every 5th of its first 50
    scans until it is joined (none with the session search off); whatever it finds is at
    the true place."""
    joined, error, attempts = _two_sessions(worlds_dir, tmp_path, 50)
    assert 2 <= attempts <= 10
    assert joined == NOT_JOINED or (joined == RELOCALISED and error < 0.3)
    joined, error, attempts = _two_sessions(worlds_dir, tmp_path, 0)
    assert attempts == 0 and joined == NOT_JOINED and error > 5.0


@pytest.mark.slow
def test_a_session_at_the_old_maps_frontier_is_not_joined_to_a_look_alike(worlds_dir,
                                                                        tmp_path):
    """The first 250 scans map the floor's south and east corridors and half the north one;
    the second session starts 6 m back along the north corridor, turned 46°. Its first
    finds are the true place (ICP refuses them: the dense map there is sparse); when the
    robot drives past the old map's end, the south corridor seen reversed fits better
    (unambiguous, ICP accepts it: before the places' consistency test it was joined 13.6 m
    off, turned 180°). It must contradict the earlier places and be refused."""
    joined, error, attempts = _two_sessions(worlds_dir, tmp_path, 50, 250, (-6.0, 0.0, 0.8))
    assert attempts == 10
    assert joined == NOT_JOINED or (joined == RELOCALISED and error < 0.6)


@pytest.mark.slow
def test_a_second_session_that_starts_far_off_is_relocalised(worlds_dir, tmp_path):
    """The same two sessions: the new segment is relocalised, within 0.3 m of the truth
    (before the context was the segment's scans rather than its features' dense map, all
    ten attempts were refused: 8 as ambiguous)."""
    joined, error, _ = _two_sessions(worlds_dir, tmp_path, 50)
    assert joined == RELOCALISED and error < 0.3


@pytest.mark.slow
def test_after_a_blackout_the_global_setting_searches_the_window(worlds_dir, tmp_path):
    """Loop world, no scans for 10 s from t = 15 s: the robot reappears at the first corner,
    4 m past the end of the old map. Searched globally, the start corner (turned 90°) fits
    it: joined 21 m off. After a scan gap the dead reckoning still holds, so the global
    setting searches the window around it: no global attempt, and no join far off."""
    from vorslam.sim.simulate import TimeWindow, simulate, write_simulation
    from vorslam.sim.world import load_world

    sim = tmp_path / "sim"
    write_simulation(simulate(load_world(worlds_dir / "loop.geojson"), 0, steps=150,
                              blackouts=[TimeWindow(15.0, 10.0)]), sim)
    result = run_log(sim / "log.clf", tmp_path / "run", _config("global"),
                     handle_sigterm=False)
    assert [x["reason"] for x in result.summary["tracking_losses"]] == ["scan_gap"]
    counts = result.summary["counts"]
    assert counts.get("relocalise_global_attempts", 0) == 0
    assert sum(v for k, v in counts.items() if k.startswith("relocalise_")) > 0
    rows = read_csv_columns(tmp_path / "run" / "segments.csv")
    if rows["joined_by"][1] == RELOCALISED:
        assert _errors(tmp_path / "run", sim)[int(rows["first_scan"][1]):].max() < 0.6


@pytest.mark.slow
def test_the_global_search_state_is_saved_and_restored(worlds_dir):
    """Stopped at scan 107, between the global attempts of the kidnapped segment: its kept
    scans and places go into the state and come back equal. (A kidnapped run resumed there
    does not end exactly as the whole one, with relocalisation off as well, on main too:
    not this state's doing.)"""
    from vorslam.pipeline import SLAM

    run = _simulate(worlds_dir, "office_loop", 2, 140, 100, KIDNAP_BACK)
    config = _config("global")
    slam = SLAM(config, simulated=True)
    for scan in run.scans[:108]:
        slam.step(scan)
    assert slam._context[0] == 1 and len(slam._context[1]) >= 5
    assert slam._places[0] == 1 and slam._places[1]
    state = {k: np.array(v) for k, v in slam.state_dict().items()}
    again = SLAM(config, simulated=True)
    again.load_state_dict(state)
    for mine, theirs in ((slam._context, again._context), (slam._places, again._places)):
        assert mine[0] == theirs[0] and len(mine[1]) == len(theirs[1])
        for (n, p), (m, q) in zip(mine[1], theirs[1], strict=True):
            assert n == m and np.array_equal(p, q)

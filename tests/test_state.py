"""Save, resume and localize: a resumed run equals an uninterrupted one."""

from __future__ import annotations

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.errors import StateFormatError
from vorslam.io.results import read_csv_columns
from vorslam.io.tum import read_tum
from vorslam.sim import load_world, simulate, write_simulation
from vorslam.state import load_state


@pytest.fixture(scope="module")
def room(tmp_path_factory, worlds_dir):
    out = tmp_path_factory.mktemp("room")
    write_simulation(simulate(load_world(worlds_dir / "square_room.geojson"), 7), out)
    return out / "log.clf"


def run(*args: str) -> None:
    assert main(["run", *args, "--quiet"]) == 0


def assert_same_run(a, b) -> None:
    ta, tb = read_tum(a / "trajectory.tum"), read_tum(b / "trajectory.tum")
    assert ta.stamps == tb.stamps
    assert np.allclose(ta.poses, tb.poses, atol=1e-9)
    fa, fb = read_csv_columns(a / "features.csv"), read_csv_columns(b / "features.csv")
    assert list(fa["id"]) == list(fb["id"])
    for key in ("x", "y", "phi", "sx"):
        assert np.allclose(fa[key].astype(float), fb[key].astype(float), atol=1e-9)
    aa, ab = read_csv_columns(a / "associations.csv"), read_csv_columns(b / "associations.csv")
    for key in ("step", "obs", "nn", "chosen", "decision"):
        assert list(aa[key]) == list(ab[key]), key
    ma, mb = np.load(a / "local_maps.npz"), np.load(b / "local_maps.npz")
    assert set(ma.files) == set(mb.files)
    for key in ma.files:
        assert np.allclose(ma[key], mb[key], atol=1e-9)


@pytest.mark.parametrize("method", ["vorslam", "nn"])
@pytest.mark.slow
def test_resume_equals_a_single_run(room, tmp_path, method) -> None:
    run(str(room), "-o", str(tmp_path / "whole"), "--method", method)
    state = tmp_path / "state.npz"
    run(str(room), "-o", str(tmp_path / "first"), "--method", method, "--stop-after", "30",
        "--save", str(state))
    run(str(room), "-o", str(tmp_path / "resumed"), "--resume", str(state))
    assert_same_run(tmp_path / "whole", tmp_path / "resumed")


@pytest.mark.slow
def test_resume_in_the_middle_of_deferred_updates_equals_a_single_run(room, tmp_path) -> None:
    """Saved with two steps' factors waiting for their iSAM2 update (backend.update_every =
    5, 32 scans), the resumed run updates where the uninterrupted one does."""
    every = ("--set", "backend.update_every=5")
    run(str(room), "-o", str(tmp_path / "whole"), *every)
    state = tmp_path / "state.npz"
    run(str(room), "-o", str(tmp_path / "first"), *every, "--stop-after", "32",
        "--save", str(state))
    assert bool(load_state(state).slam["backend/deferred"])
    run(str(room), "-o", str(tmp_path / "resumed"), "--resume", str(state))
    assert_same_run(tmp_path / "whole", tmp_path / "resumed")


@pytest.mark.slow
def test_resume_of_a_real_log_with_laser_odometry(shared_data, tmp_path) -> None:
    log = str(shared_data / "intel" / "intel-910scans-odom.clf")
    run(log, "-o", str(tmp_path / "whole"), "--method", "nn", "--stop-after", "80")
    state = tmp_path / "state.npz"
    run(log, "-o", str(tmp_path / "first"), "--method", "nn", "--stop-after", "40",
        "--save", str(state))
    run(log, "-o", str(tmp_path / "resumed"), "--resume", str(state), "--stop-after", "80")
    assert_same_run(tmp_path / "whole", tmp_path / "resumed")


def test_localize_adds_no_features(room, tmp_path) -> None:
    state = tmp_path / "map.npz"
    run(str(room), "-o", str(tmp_path / "map"), "--method", "nn", "--save", str(state))
    run(str(room), "-o", str(tmp_path / "loc"), "--localize", str(state))
    before = read_csv_columns(tmp_path / "map" / "features.csv")
    after = read_csv_columns(tmp_path / "loc" / "features.csv")
    assert list(before["id"]) == list(after["id"])
    decisions = set(read_csv_columns(tmp_path / "loc" / "associations.csv")["decision"])
    assert "new" not in decisions and "matched" in decisions
    saved = load_state(state)
    maps_before = np.load(tmp_path / "map" / "local_maps.npz")
    maps_after = np.load(tmp_path / "loc" / "local_maps.npz")
    total = sum(len(maps_before[k]) for k in maps_before.files)
    assert sum(len(maps_after[k]) for k in maps_after.files) == total
    truth = read_tum(room.parent / "groundtruth.tum").poses
    estimate = read_tum(tmp_path / "loc" / "trajectory.tum").poses
    assert np.max(np.hypot(*(estimate[:, :2] - truth[:, :2]).T)) < 0.2
    assert saved.log.endswith("log.clf")


def test_bad_state_files_are_clear_errors(tmp_path, room, capsys) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a state")
    with pytest.raises(StateFormatError, match="junk.npz"):
        load_state(junk)
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(StateFormatError, match="not a VorSLAM state"):
        load_state(tmp_path / "other.npz")
    assert main(["run", str(room), "-o", str(tmp_path / "x"), "--resume",
                 str(tmp_path / "missing.npz"), "--quiet"]) == 1
    assert "missing.npz" in capsys.readouterr().err
    assert main(["run", str(room), "-o", str(tmp_path / "x"), "--resume", str(junk),
                 "--method", "nn", "--quiet"]) == 1
    assert "configuration saved in the state" in capsys.readouterr().err


@pytest.mark.parametrize(("order", "bound"), [("sequential", 0), ("tree", 0),
                                              ("sequential", 4)])
def test_resume_with_map_joining_equals_a_single_run(room, tmp_path, order, bound) -> None:
    # Saved after several local maps were closed (the joiner's stack, the joined dense
    # maps; with a bound, a chain of joined maps) and in the middle of an open one: the
    # resumed run must carry them all.
    options = ["--method", "nn", "--set", "backend.kind=ekf", "--set",
               "ekf.local_map_features=3", "--set", f"ekf.map_joining={order}",
               "--set", f"ekf.join_max_features={bound}"]
    run(str(room), "-o", str(tmp_path / "whole"), *options, "--stop-after", "90")
    state = tmp_path / "state.npz"
    run(str(room), "-o", str(tmp_path / "first"), *options, "--stop-after", "40",
        "--save", str(state))
    saved = load_state(state)
    assert any(k.startswith("joiner/") for k in saved.slam), "no local map closed before --save"
    run(str(room), "-o", str(tmp_path / "resumed"), "--resume", str(state), "--stop-after", "90")
    assert_same_run(tmp_path / "whole", tmp_path / "resumed")

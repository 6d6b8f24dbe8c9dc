"""``vorslam plot`` on hand-made run directories (headless)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
from matplotlib.collections import PathCollection

from vorslam import geometry as g
from vorslam.cli.main import main
from vorslam.io.maps import write_cells_geojson
from vorslam.io.runs import read_run_maps, read_sim_truth
from vorslam.plot.partition import output_paths, partition_figure

FEATURES = np.array([[1.0, 1.0, 0.8], [4.0, 1.5, 2.4], [2.5, 4.0, -1.6]])
IDS = [2, 5, 9]
LOCAL = {  # points in each feature's frame
    2: np.array([[0.5, 0.0], [1.0, 0.1], [0.8, -0.3]]),
    5: np.array([[0.4, 0.2], [0.9, -0.1]]),
    9: np.empty((0, 2)),
}


def tum_lines(poses: np.ndarray, t0: float = 0.0) -> str:
    q = g.yaw_to_quaternion(poses[:, 2])
    return "".join(f"{t0 + 0.2 * k:.6f} {p[0]} {p[1]} 0 {qq[0]} {qq[1]} {qq[2]} {qq[3]}\n"
                   for k, (p, qq) in enumerate(zip(poses, q, strict=True)))


def make_run_dir(path, with_cells: bool = True):
    path.mkdir()
    rows = [f"{i},{f[0]},{f[1]},{f[2]},{'concave' if i != 5 else 'convex'},1.57,0.01,0.01,0.02"
            for i, f in zip(IDS, FEATURES, strict=True)]
    (path / "features.csv").write_text("id,x,y,phi,kind,angle,sx,sy,sphi\n" + "\n".join(rows)
                                       + "\n")
    poses = np.c_[np.linspace(0.5, 4.5, 20), np.linspace(0.5, 3.5, 20), np.full(20, 0.6)]
    (path / "trajectory.tum").write_text(tum_lines(poses))
    np.savez(path / "local_maps.npz", **{f"f{i}": p for i, p in LOCAL.items()})
    if with_cells:
        write_cells_geojson(path / "cells.geojson", FEATURES, IDS, (-1.0, -1.0, 6.0, 6.0))
    return path


def make_sim_dir(path):
    path.mkdir()
    poses = np.c_[np.linspace(0.5, 4.4, 20), np.linspace(0.6, 3.5, 20), np.full(20, 0.6)]
    (path / "groundtruth.tum").write_text(tum_lines(poses))
    (path / "corners.csv").write_text("id,x,y,phi,kind,angle\n0,1.02,0.98,0.8,concave,1.57\n"
                                      "1,4.0,1.52,2.4,convex,4.71\n")
    return path


def test_plot_writes_png_and_svg(tmp_path, capsys) -> None:
    run_dir = make_run_dir(tmp_path / "run")
    assert main(["plot", str(run_dir)]) == 0
    png, svg = run_dir / "partition.png", run_dir / "partition.svg"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert ET.parse(svg).getroot().tag.endswith("svg")
    out = capsys.readouterr().out.split()
    assert out == [str(png), str(svg)]


def test_plot_with_truth_and_suffix(tmp_path) -> None:
    run_dir = make_run_dir(tmp_path / "run", with_cells=False)
    sim_dir = make_sim_dir(tmp_path / "sim")
    target = tmp_path / "figs" / "p.svg"
    assert main(["plot", str(run_dir), "--truth", str(sim_dir), "-o", str(target),
                 "--no-ids"]) == 0
    assert target.is_file() and not (tmp_path / "figs" / "p.png").exists()
    text = target.read_text()
    assert "true trajectory" in text and "true corners" in text


def test_plot_errors_name_the_missing_file(tmp_path, capsys) -> None:
    run_dir = make_run_dir(tmp_path / "run")
    (run_dir / "features.csv").unlink()
    assert main(["plot", str(run_dir)]) == 1
    assert "features.csv" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "nowhere")]) == 1
    bad = make_run_dir(tmp_path / "bad")
    (bad / "trajectory.tum").write_text("0 1 2\n")
    assert main(["plot", str(bad)]) == 1
    assert "trajectory.tum:1" in capsys.readouterr().err


def test_figure_draws_local_maps_in_world_coordinates(tmp_path) -> None:
    run = read_run_maps(make_run_dir(tmp_path / "run"))
    fig = partition_figure(run, read_sim_truth(make_sim_dir(tmp_path / "sim")))
    drawn = {c.get_gid(): np.asarray(c.get_offsets()) for c in fig.axes[0].collections
             if isinstance(c, PathCollection) and (c.get_gid() or "").startswith("local_map_")}
    expected = {f"local_map_f{i}": g.transform_points(FEATURES[IDS.index(i)], p)
                for i, p in LOCAL.items() if len(p)}
    assert drawn.keys() == expected.keys()
    for gid, want in expected.items():
        np.testing.assert_allclose(drawn[gid], want, atol=1e-12)
    # features drawn at their positions, all of them
    feature_points = np.concatenate([c.get_offsets() for c in fig.axes[0].collections
                                     if isinstance(c, PathCollection)
                                     and "features" in c.get_label()])
    assert sorted(map(tuple, np.round(feature_points, 9))) == sorted(
        map(tuple, np.round(FEATURES[:, :2], 9)))


@pytest.mark.parametrize(("target", "names"), [("a.png", ["a.png"]), ("a.pdf", ["a.pdf"]),
                                               ("a", ["a.png", "a.svg"])])
def test_output_paths(tmp_path, target: str, names: list[str]) -> None:
    assert [p.name for p in output_paths(tmp_path / target)] == names

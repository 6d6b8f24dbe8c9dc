"""``vorslam bench``: the pipeline's stage timings and one stage alone, on the sample log."""

from __future__ import annotations

import json
from pathlib import Path

from vorslam.cli.main import main

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "samples" / "square_room" / "log.clf"


def test_full_pipeline_reports_every_stage(capsys) -> None:
    assert main(["bench", str(SAMPLE), "--method", "nn", "--stop-after", "20", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["scans"] == 20
    for stage in ("read", "segmentation", "association", "update", "step"):
        assert result["stages"][stage]["calls"] >= 19, stage
        assert result["stages"][stage]["median_ms"] >= 0
    assert result["real_time_factor"] > 0


def test_one_stage_alone(capsys) -> None:
    assert main(["bench", str(SAMPLE), "--stage", "segmentation", "--repeat", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("segmentation: median") and "683 beams" in out


def test_unknown_stage_is_an_error(capsys) -> None:
    assert main(["bench", str(SAMPLE), "--stage", "nonsense"]) == 1
    assert "nonsense" in capsys.readouterr().err


def test_windows_add_up_to_the_stage_totals(capsys) -> None:
    assert main(["bench", str(SAMPLE), "--method", "nn", "--stop-after", "25", "--window",
                 "10", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    windows = result["windows"]
    assert [w["first_scan"] for w in windows] == [0, 10, 20]
    assert [w["scans"] for w in windows] == [10, 10, 5]
    for stage in ("segmentation", "association", "update"):
        total = sum(w["stages_s"].get(stage, 0.0) for w in windows)
        assert abs(total - result["stages"][stage]["total_s"]) < 1e-9, stage


def test_bench_speed_compares_a_tree_with_itself(tmp_path, capsys) -> None:
    import importlib.util

    repo = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("bench_speed",
                                                  repo / "examples" / "bench_speed.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--before", str(repo), "--after", str(repo), "--log", str(SAMPLE),
                        "--stop-after", "10", "--repeat", "1", "--set",
                        "pipeline.method=nn"]) == 0
    out = capsys.readouterr().out
    assert "#### log.clf: 10 scans" in out
    assert "| **real-time factor (CPU)** |" in out and "| segmentation |" in out


def test_bench_speed_loop_split_times_the_parts_of_the_loop_stage(tmp_path, capsys) -> None:
    """--loop-split adds the loop stage's parts as rows; being inside it, they sum to no
    more than the loop stage (ms per scan, both trees)."""
    import importlib.util

    repo = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("bench_speed",
                                                  repo / "examples" / "bench_speed.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--before", str(repo), "--after", str(repo), "--log", str(SAMPLE),
                        "--stop-after", "10", "--repeat", "1", "--loop-split"]) == 0
    rows = {}
    for line in capsys.readouterr().out.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith("loops"):
            rows[cells[0]] = (float(cells[1]), float(cells[2]))
    parts = {"loops.candidates", "loops.submap", "loops.field", "loops.search", "loops.icp"}
    assert parts <= set(rows)
    for column in (0, 1):
        assert sum(rows[p][column] for p in parts) <= rows["loops"][column] + 0.01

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

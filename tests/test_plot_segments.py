"""`vorslam plot` colours the map segments and marks where each ended and was joined."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.figure import Figure

from vorslam.errors import LogFormatError
from vorslam.io.results import SegmentRow, read_segments_csv
from vorslam.plot.partition import draw_segments


def lines_by_gid(ax) -> dict:
    return {line.get_gid(): line for line in ax.get_lines() if line.get_gid()}


def test_each_segment_its_own_colour_end_and_join() -> None:
    trajectory = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    segments = [SegmentRow(0, 0, 3, "kidnap", "not_joined", -1),
                SegmentRow(1, 4, 9, "end_of_log", "loop", 7)]
    ax = Figure().subplots()
    draw_segments(ax, trajectory, segments)
    lines = lines_by_gid(ax)
    np.testing.assert_array_equal(lines["segment_0"].get_xdata(), [0, 1, 2, 3])
    np.testing.assert_array_equal(lines["segment_1"].get_xdata(), [4, 5, 6, 7, 8, 9])
    assert lines["segment_0"].get_color() != lines["segment_1"].get_color()
    np.testing.assert_array_equal(lines["segment_0_end"].get_xdata(), [3])
    assert "kidnap" in lines["segment_0_end"].get_label()
    assert "segment_0_joined" not in lines  # never joined: no mark
    np.testing.assert_array_equal(lines["segment_1_joined"].get_xdata(), [7])
    assert "loop" in lines["segment_1_joined"].get_label()


def test_a_continued_session_counts_its_rows_from_the_end() -> None:
    # The saved run had scans 0-99; this session's trajectory holds scans 100-109 only.
    trajectory = np.column_stack([np.arange(10.0), np.ones(10), np.zeros(10)])
    segments = [SegmentRow(0, 0, 99, "end_of_session", "not_joined", -1),
                SegmentRow(1, 100, 109, "end_of_log", "map", 102)]
    ax = Figure().subplots()
    draw_segments(ax, trajectory, segments)
    lines = lines_by_gid(ax)
    assert "segment_0" not in lines
    np.testing.assert_array_equal(lines["segment_1"].get_xdata(), np.arange(10.0))
    np.testing.assert_array_equal(lines["segment_1_joined"].get_xdata(), [2])


def test_a_damaged_segments_file_names_file_and_line(tmp_path) -> None:
    path = tmp_path / "segments.csv"
    path.write_text("segment,first_scan,last_scan,ended,joined_by,joined_at\n"
                    "0,0,10,kidnap,loop,4\n1,eleven,20,end_of_log,not_joined,-1\n")
    with pytest.raises(LogFormatError) as error:
        read_segments_csv(path)
    assert "segments.csv" in str(error.value) and ":3" in str(error.value)

"""Parameters of the result files a run writes (``vorslam run``, docs/method.md section 5)."""

from __future__ import annotations

from dataclasses import dataclass

from vorslam.params import param


@dataclass(frozen=True)
class OutputConfig:
    """Result files: the occupancy grid and the extent of the exported cells."""

    occupancy: bool = param(True, unit="", doc="write map.pgm + map.yaml (occupancy grid)")
    occupancy_resolution: float = param(0.05, unit="m", min=0.005, max=1.0,
                                        doc="occupancy grid cell size")
    occupancy_max_range: float = param(
        15.0, unit="m", min=0.1,
        doc="beams longer than this clear free space up to it and mark no obstacle (long "
            "SICK beams would otherwise cost most of the grid's time for little map)")
    occupancy_max_cells: int = param(
        16_000_000, unit="", min=0,
        doc="the occupancy grid has at most about this many cells (80 MB): when the map's "
            "extent (the trajectory plus occupancy_max_range) needs more at "
            "occupancy_resolution, its cells are made larger (summary.json "
            "map_resolution_m; 0: no cap)")
    cells_margin: float = param(1.0, unit="m", min=0.0,
                                doc="cells.geojson is clipped to the map's extent plus this")

    PAPER = {}


RUN_OUTPUTS = (
    "trajectory.tum", "trajectory_online.tum", "trajectory_smoothed.tum", "trajectory_sessions.tum",
    "pose_covariance.csv", "associations.csv", "features.csv", "segments.csv",
    "local_maps.npz", "cells.geojson", "map.pgm", "map.yaml", "config.toml", "summary.json",
    "eval.json", "partition.png", "partition.svg", "*_vsvb.png", "*_vsvb.svg",
    ".*.tmp",
)
"""The files a ``vorslam run`` owns in its output directory (glob patterns): the run's own
outputs and those later commands derive from them (``vorslam eval`` writes ``eval.json``,
``vorslam plot`` the partition and VS/VB figures). A run removes every one of them before
it writes anything, so a reused directory never mixes two runs; ``.*.tmp`` are the
temporary files of an atomic write that a killed process left behind."""

LOCK_NAME = ".vorslam.lock"
"""The lock file that keeps two runs from writing into one directory at once."""

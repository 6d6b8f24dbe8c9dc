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
    cells_margin: float = param(1.0, unit="m", min=0.0,
                                doc="cells.geojson is clipped to the map's extent plus this")

    PAPER = {}

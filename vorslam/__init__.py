"""VorSLAM: 2D laser SLAM with a Voronoi-partitioned map of corner features and dense
local maps anchored to them (Guo et al., Acta Automatica Sinica 37(9), 2011)."""

from vorslam._version import __version__

__all__ = ["__version__"]

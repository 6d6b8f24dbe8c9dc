"""VorSLAM: 2D laser SLAM with a Voronoi-partitioned map of corner features and dense
local maps anchored to them (Guo et al., Acta Automatica Sinica 37(9), 2011).

The Python API in one place (names are loaded on first use, so ``import vorslam`` stays
light and the command line can pin BLAS threads before numpy loads)::

    import vorslam

    config = vorslam.preset("default")                      # or vorslam.load_config(...)
    slam = vorslam.SLAM(config)
    for scan in vorslam.open_log("intel-910scans-odom.clf"):
        record = slam.step(scan)                            # pose, covariance, associations
    table = slam.feature_table()                            # the map: ids, (x, y, phi), std

    result = vorslam.run_log("log.clf", "out", config)      # all the files of `vorslam run`
    report = vorslam.evaluate_run_truth("out", "sim")       # ATE, NEES, association accuracy
    print(report.trajectory.rmse, report.as_dict())         # a result object; JSON form

The scores themselves are pure functions on arrays (``vorslam.evaluate_truth``,
``evaluate_relations``, ``evaluate_reference``); ``evaluate_run_*`` read the files of a
run directory for them, as ``vorslam eval`` does.
"""

from __future__ import annotations

import importlib
from typing import Any

from vorslam._version import __version__

# public name -> module that defines it
_EXPORTS = {
    "SLAM": "vorslam.pipeline",
    "StepRecord": "vorslam.pipeline",
    "AssociationRow": "vorslam.pipeline",
    "Config": "vorslam.config",
    "preset": "vorslam.config",
    "load_config": "vorslam.config",
    "resolve_config": "vorslam.config",
    "with_overrides": "vorslam.config",
    "dump_config": "vorslam.config",
    "Scan": "vorslam.scan",
    "LogOptions": "vorslam.io.options",
    "open_log": "vorslam.io.logs",
    "log_info": "vorslam.io.logs",
    "read_tum": "vorslam.io.tum",
    "write_tum": "vorslam.io.tum",
    "run_log": "vorslam.runner",
    "make_slam": "vorslam.runner",
    "load_world": "vorslam.sim",
    "simulate": "vorslam.sim",
    "write_simulation": "vorslam.sim",
    "evaluate_truth": "vorslam.evaluate.run",
    "evaluate_relations": "vorslam.evaluate.run",
    "evaluate_reference": "vorslam.evaluate.run",
    "evaluate_run_truth": "vorslam.cli.eval",
    "evaluate_run_relations": "vorslam.cli.eval",
    "evaluate_run_reference": "vorslam.cli.eval",
    "save_state": "vorslam.state",
    "load_state": "vorslam.state",
    "VorSLAMError": "vorslam.errors",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vorslam' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)

"""Every estimator a run can use offers the whole :class:`Estimator` interface, which is
all :func:`vorslam.runner.run_log` relies on (it does not tell the estimators apart)."""

from __future__ import annotations

import pytest

from vorslam.backend.protocol import Estimator
from vorslam.config import Config, with_overrides
from vorslam.runner import make_slam


def protocol_members() -> set[str]:
    methods = {name for name, value in vars(Estimator).items()
               if not name.startswith("_") and (callable(value) or isinstance(value, property))}
    return methods | set(Estimator.__annotations__)


@pytest.mark.parametrize("method,kind", [("vorslam", "graph"), ("nn", "ekf"),
                                         ("fastslam2", "graph"), ("ufastslam", "graph")])
def test_every_estimator_has_every_member_of_the_interface(method: str, kind: str) -> None:
    config = with_overrides(Config(), {"pipeline.method": method, "backend.kind": kind})
    estimator = make_slam(config, simulated=True)
    members = protocol_members()
    assert {"step", "finish", "segment_rows", "segments_summary", "start_session"} <= members
    missing = sorted(name for name in members if not hasattr(estimator, name))
    assert not missing, f"{type(estimator).__name__} lacks {missing}"

"""Loops that would tie two map components (a segment after a tracking loss and the older
map) wait for confirmation: a second loop, from a current keyframe far enough along the
path, must put the segment at the same place; a look-alike placement is dropped, and a
placement another peak scores nearly as well is refused. And the loop window's width follows
the prediction source."""

from __future__ import annotations

import numpy as np
import pytest

from vorslam.config import preset, with_overrides
from vorslam.geometry import compose, relative
from vorslam.loops import LoopCloser, LoopConfig
from vorslam.loops.closer import _Attempt
from vorslam.pipeline import SLAM
from vorslam.sim import load_world, simulate

FIRST_OF_SEGMENT = 40  # scans from here on belong to the new segment (component 1)
CONFIRMING = LoopConfig(enabled=False, join_confirmations=2, join_max_ambiguity=0.9)


def straight_closer(config: LoopConfig) -> LoopCloser:
    """A closer over 80 scans 0.25 m apart along x (keyframes every metre), no loops."""
    closer = LoopCloser(config)
    pose = np.zeros(3)
    step = np.array([0.25, 0.0, 0.0])
    for k in range(80):
        pose = compose(pose, step) if k else pose
        closer.add_scan(k, pose, np.eye(3) * 1e-4, np.zeros((0, 2)), step, np.eye(3) * 1e-6)
    closer.component_of = lambda scan: int(scan >= FIRST_OF_SEGMENT)
    return closer


def keyframe_of(closer: LoopCloser, scan: int) -> int:
    return int(np.flatnonzero(closer.keyframe_scan_indices() == scan)[0])


def join_attempt(closer: LoopCloser, old_scan: int, new_scan: int, shift: np.ndarray,
                 score_ambiguity: float = 0.3) -> _Attempt:
    """A loop from the new segment's keyframe at ``new_scan`` to the old one at ``old_scan``
    saying the segment lies moved by ``shift`` ``(3,)`` (world frame) from its estimate."""
    poses = closer.keyframe_poses()
    old, new = keyframe_of(closer, old_scan), keyframe_of(closer, new_scan)
    measured = relative(poses[old], compose(shift, poses[new]))
    return _Attempt(keyframe=old, relative=measured, relative_cov=np.eye(3) * 1e-4,
                    registration_cov=np.eye(3) * 1e-5, inliers=300, inlier_ratio=0.9,
                    rms=0.02, score=0.8, ambiguity=0.2, innovation_chi2=1.0, current=new,
                    score_ambiguity=score_ambiguity)


RIGHT = np.array([0.4, -0.2, 0.05])       # where the segment truly lies
LOOK_ALIKE = RIGHT + np.array([2.0, 0.0, 0.0])   # one bay of a corridor further


def test_a_join_waits_for_an_independent_loop_and_drops_the_look_alike():
    closer = straight_closer(CONFIRMING)
    first = join_attempt(closer, 8, 48, RIGHT)
    near = join_attempt(closer, 12, 52, RIGHT)       # 1 m on: the same walls, not evidence
    wrong = join_attempt(closer, 16, 56, LOOK_ALIKE)
    assert closer._confirm_joins([first]) == []
    assert closer._confirm_joins([near]) == []
    assert closer._confirm_joins([wrong]) == []
    assert closer.stats["joins_pending"] == 3
    confirming = join_attempt(closer, 24, 64, RIGHT)  # 4 m after the first
    out = closer._confirm_joins([confirming])
    assert out == [first, near, confirming]
    assert closer.stats["joins_confirmed"] == 1
    assert closer.stats["joins_conflicting"] == 1   # the look-alike, dropped
    assert closer._pending_joins == []


def test_two_look_alike_loops_do_not_confirm_the_right_one():
    closer = straight_closer(CONFIRMING)
    assert closer._confirm_joins([join_attempt(closer, 8, 48, RIGHT)]) == []
    assert closer._confirm_joins([join_attempt(closer, 24, 64, LOOK_ALIKE)]) == []
    assert closer.stats["joins_confirmed"] == 0
    # Each is held: the next one to agree with either decides.
    assert len(closer._pending_joins) == 2


def test_a_placement_another_peak_scores_nearly_as_well_is_refused():
    closer = straight_closer(CONFIRMING)
    attempt = join_attempt(closer, 8, 48, RIGHT, score_ambiguity=0.95)
    assert closer._confirm_joins([attempt]) == []
    assert closer._pending_joins == []
    assert closer.stats["joins_ambiguous"] == 1
    assert closer.stats["failures"]["ambiguous"] == 1


def test_the_ambiguity_test_works_without_confirmation():
    closer = straight_closer(LoopConfig(enabled=False, join_max_ambiguity=0.9))
    clear = join_attempt(closer, 8, 48, RIGHT)
    assert closer._confirm_joins([clear]) == [clear]
    assert closer._confirm_joins([join_attempt(closer, 12, 52, RIGHT,
                                               score_ambiguity=0.95)]) == []
    assert closer.stats["joins_ambiguous"] == 1 and closer._pending_joins == []


def test_loops_within_one_component_and_single_loop_joins_pass_at_once():
    closer = straight_closer(CONFIRMING)
    inside = join_attempt(closer, 44, 72, np.zeros(3))
    inside.keyframe = keyframe_of(closer, 44)        # both ends in the new segment
    assert closer._confirm_joins([inside]) == [inside]
    single = straight_closer(LoopConfig(enabled=False))
    attempt = join_attempt(single, 8, 48, RIGHT)
    assert single._confirm_joins([attempt]) == [attempt]


def test_held_joins_survive_a_saved_state():
    config = CONFIRMING
    closer = straight_closer(config)
    held = [join_attempt(closer, 8, 48, RIGHT), join_attempt(closer, 16, 56, LOOK_ALIKE)]
    for attempt in held:
        closer._confirm_joins([attempt])
    restored = LoopCloser.from_state_dict(closer.state_dict(), config)
    restored.component_of = closer.component_of
    assert len(restored._pending_joins) == 2
    for a, b in zip(restored._pending_joins, held, strict=True):
        assert (a.keyframe, a.current) == (b.keyframe, b.current)
        np.testing.assert_array_equal(a.relative, b.relative)
        assert a.score_ambiguity == b.score_ambiguity
    out = restored._confirm_joins([join_attempt(restored, 24, 64, RIGHT)])
    assert [(a.keyframe, a.current) for a in out[:1]] == [(held[0].keyframe, held[0].current)]
    assert restored.stats["joins_conflicting"] == 1


@pytest.mark.parametrize(("source", "scale"), [("odometry", 4.0), ("scanmatch", 9.0)])
def test_the_loop_window_is_wider_when_laser_odometry_predicts(worlds_dir, source, scale):
    # Laser odometry's per-step covariance misses its biases on real logs: its windows are
    # sized by search_covariance_scale_laser; wheel odometry's by search_covariance_scale.
    sim = simulate(load_world(worlds_dir / "square_room.geojson"), np.random.default_rng(1),
                   steps=30)
    config = with_overrides(preset("default"), {"pipeline.predict_source": source})
    assert (config.loops.search_covariance_scale,
            config.loops.search_covariance_scale_laser) == (4.0, 9.0)
    slam = SLAM(config, simulated=True)
    for scan in sim.scans:
        slam.step(scan)
    assert slam.predict_source == source
    assert slam.loops.laser_prediction == (source == "scanmatch")
    assert slam.loops.covariance_scale == scale

"""The one interface every estimator of a run offers (the EKF pipeline with or without
its factor graph, and the particle filters): what :func:`vorslam.runner.run_log` and the
benchmark use, so they need no knowledge of which estimator runs."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class Estimator(Protocol):
    """A SLAM estimator fed scan by scan.

    Attributes:
        config: the whole configuration it runs with.
        steps_done: scans stepped (processed or skipped); last_index: the last one's index.
        scan_indices: ``(K,)`` log index of every scan stepped.
        local_maps: the dense local maps (:class:`vorslam.voronoi.LocalMaps`).
        timer: per-stage durations; counters: event counts; registrations: per kind of
            registration (``icp``, ``odometry``, ``loops``) its attempts and failures.
        predict_source: ``"odometry"`` or ``"scanmatch"``.
    """

    config: Any
    steps_done: int
    last_index: int
    scan_indices: list[int]
    local_maps: Any
    timer: Any
    counters: dict[str, int]
    registrations: dict[str, dict]
    predict_source: str

    def step(self, scan: Any) -> Any:
        """Process one scan; returns its :class:`vorslam.pipeline.StepRecord` (the online
        estimate at that scan)."""
        ...

    def finish(self) -> None:
        """End-of-run work (final solves, re-partitions) before the results are read."""
        ...

    def final_trajectory(self) -> tuple[list[str], np.ndarray] | None:
        """The run's final answer: the timestamp text and world pose ``(K, 3)`` of every
        scan stepped, or None when the online estimate is the answer."""
        ...

    def final_pose_covariances(self) -> np.ndarray | None:
        """``(K, 3, 3)`` covariances of :meth:`final_trajectory`'s poses, or None."""
        ...

    def session_trajectory(self) -> tuple[list[str], np.ndarray] | None:
        """A continued map's every session: the timestamp text and final world pose
        ``(K, 3)`` of every scan of its sessions, or None for a map of one session."""
        ...

    @property
    def num_features(self) -> int:
        """Features in the map."""
        ...

    def feature_table(self) -> dict[str, np.ndarray]:
        """The final map: ``ids`` ``(n,)``, ``features`` ``(n, 3)`` world frame, ``std``
        ``(n, 3)``, ``kind`` ``(n,)``, ``angle`` ``(n,)``."""
        ...

    def retracted_associations(self) -> list[tuple[int, int]]:
        """``(step, feature id)`` of the associations the final solve took back."""
        ...

    def loop_events(self) -> int:
        """Loop closures accepted so far (0 for an estimator without a loop closer)."""
        ...

    def backend_stats(self) -> dict:
        """The back end's figures for ``summary.json`` (``kind`` first)."""
        ...

    def tracking_losses(self) -> list[dict]:
        """The tracking losses so far (:class:`vorslam.tracking.TrackingLoss` as dicts)."""
        ...

    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole state as plain arrays (``--save``)."""
        ...

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Continue from a :meth:`state_dict`."""
        ...

    def start_localization(self) -> None:
        """From now on localize on the current map without growing it."""
        ...

    def start_session(self) -> None:
        """A saved map continued by a new log (``--map``): the next scan starts a new
        session (a new map segment); raises ``VorSLAMError`` when the estimator cannot."""
        ...

    def segment_rows(self) -> list[dict] | None:
        """The rows of ``segments.csv``, or None when the run keeps no map segments."""
        ...

    def segments_summary(self) -> dict:
        """For ``summary.json`` ``segments`` (``enabled`` first)."""
        ...

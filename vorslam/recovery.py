"""Map recovery after a tracking loss: map segments, and absolute fixes paired with scans.

Zhang et al. ("Map construction and recovery method based on RTK-aided monocular vision",
Navigation Positioning and Timing, 2020) keep the map made before a tracking loss, start a
new one, and join the two later from RTK positions. Here the factor graph holds every
segment: a loss (:mod:`vorslam.tracking`) ends a segment and the next pose node starts a
new one, with no motion factor across the loss and a weak prior of its own
(:meth:`vorslam.backend.graph.GraphBackend.split_at`). The segments are joined again by

``loop``
    a loop closure between a scan of one segment and a keyframe of another;
``map``
    a corner of the new segment associated with a feature an earlier segment made (the
    EKF's inflated robot covariance lets the association find the old map again);
``relocalised``
    a scan of the new segment registered against the older segments' dense map
    (:mod:`vorslam.relocalise`: within a window around the dead-reckoned pose, or after a
    kidnap and in a continued map's session by a global search without a prior), added as
    a loop factor;
``odometry``
    with ``backend.bridge_gaps``, a scan gap the wheel odometry went on through keeps its
    motion as a factor with an inflated covariance;
``fixes``
    absolute position fixes: every segment whose fixes fix its pose in the fixes' frame
    (at least ``alignment.min_pairs`` of them spread over ``alignment.min_baseline``) is
    tied to that frame, so two such segments are tied to each other.

:class:`SegmentTracker` keeps the segments and which ones are joined (a union-find over
the segments and the fixes' frame); :class:`FixPairing` chooses the fix of each scan.
Pure: no I/O, no printing (``segments.csv`` is written by :mod:`vorslam.io.results`).
"""

from __future__ import annotations

import bisect
import json
from dataclasses import asdict, dataclass

import numpy as np

from vorslam.alignment import AlignmentConfig, principal_extent
from vorslam.fixes import Fixes

END_OF_LOG = "end_of_log"
LOOP = "loop"
MAP = "map"
RELOCALISED = "relocalised"
FIXES = "fixes"
NOT_JOINED = "not_joined"

_FRAME = -1  # the union-find id of the fixes' frame


@dataclass
class Segment:
    """One map segment: a chain of pose nodes between two tracking losses.

    Attributes:
        id: 0, 1, ... in the order the segments started.
        first_scan: log index of its first pose node's scan.
        first_node: the back end's index of that node.
        last_scan: log index of its last processed scan (-1 while it has none).
        ended: the loss reason that ended it (``odometry_failed``, ``scan_gap``,
            ``kidnap``), ``end_of_session`` (a saved map continued by a new log) or
            ``end_of_log``.
        joined_by: how it was first tied to an earlier segment (``relocalised``, ``loop``,
            ``map``, ``fixes``, ``odometry`` for a bridged scan gap) or ``not_joined``.
        joined_at: the scan at which that happened (-1: never).
        joined_to: the earliest segment it was then tied to (-1: none).
    """

    id: int
    first_scan: int
    first_node: int
    last_scan: int = -1
    ended: str = END_OF_LOG
    joined_by: str = NOT_JOINED
    joined_at: int = -1
    joined_to: int = -1


class SegmentTracker:
    """The run's map segments and their joins (module docstring)."""

    def __init__(self) -> None:
        self.segments: list[Segment] = []
        self._parent: dict[int, int] = {_FRAME: _FRAME}
        # Per segment: fixes not yet in the graph, (node, scan, x, y, sigma).
        self.pending_fixes: dict[int, list[tuple[int, int, float, float, float]]] = {}
        self.fix_count: dict[int, int] = {}

    # ------------------------------------------------------------------ segments

    @property
    def current(self) -> int:
        """The id of the open segment."""
        return len(self.segments) - 1

    def start(self, first_scan: int, first_node: int, previous_end: str = END_OF_LOG,
              previous_last_scan: int = -1) -> int:
        """Open a new segment at pose node ``first_node`` (scan ``first_scan``); the open
        one, if any, ends with ``previous_end`` at scan ``previous_last_scan`` (when it is
        given). Fixes the open segment had buffered for nodes from ``first_node`` on move to
        the new one. Returns the new id."""
        moved: list = []
        if self.segments:
            old = self.segments[-1]
            old.ended = previous_end
            if previous_last_scan >= 0:
                old.last_scan = int(previous_last_scan)
            pending = self.pending_fixes.get(old.id, [])
            moved = [p for p in pending if p[0] >= first_node]
            self.pending_fixes[old.id] = [p for p in pending if p[0] < first_node]
        segment = Segment(len(self.segments), int(first_scan), int(first_node))
        self.segments.append(segment)
        self._parent[segment.id] = segment.id
        self.pending_fixes[segment.id] = moved
        self.fix_count[segment.id] = 0
        return segment.id

    def saw_scan(self, scan: int) -> None:
        """The open segment's latest processed scan."""
        self.segments[-1].last_scan = int(scan)

    def segment_of_node(self, node: int) -> int:
        """The segment pose node ``node`` belongs to."""
        firsts = [s.first_node for s in self.segments]
        return max(bisect.bisect_right(firsts, int(node)) - 1, 0)

    # ------------------------------------------------------------------ joins

    def _find(self, a: int) -> int:
        while self._parent[a] != a:
            self._parent[a] = self._parent[self._parent[a]]
            a = self._parent[a]
        return a

    def members(self, a: int) -> list[int]:
        """The segments in the component of ``a`` (a segment id, or -1: the fixes' frame)."""
        root = self._find(a)
        return [s.id for s in self.segments if self._find(s.id) == root]

    def tied_to_fixes(self, segment: int) -> bool:
        """Whether ``segment`` is tied to the fixes' frame (directly or through others)."""
        return self._find(segment) == self._find(_FRAME)

    def join(self, segment: int, other: int, how: str, scan: int) -> bool:
        """Tie ``segment`` to ``other`` (a segment id, or -1: the fixes' frame) by ``how``
        at scan ``scan``; the first time ``segment`` is tied to an earlier segment is its
        join. Returns whether two components became one."""
        a, b = self._find(segment), self._find(other)
        if a == b:
            return False
        others = self.members(other)
        self._parent[b] = a
        record = self.segments[segment]
        earlier = [s for s in others if s != segment]
        if earlier and record.joined_by == NOT_JOINED:
            record.joined_by, record.joined_at = how, int(scan)
            record.joined_to = min(earlier)
        return True

    def component(self, segment: int) -> int:
        """The smallest segment id tied to ``segment``."""
        return min(self.members(segment))

    # ------------------------------------------------------------------ fixes

    def add_fix(self, segment: int, node: int, scan: int, xy: np.ndarray, sigma: float) -> None:
        """Buffer a fix paired with pose node ``node`` of ``segment``."""
        self.pending_fixes[segment].append(
            (int(node), int(scan), float(xy[0]), float(xy[1]), float(sigma)))

    def fixes_determine(self, segment: int, config: AlignmentConfig) -> bool:
        """Whether the segment's fixes (in the graph and buffered) fix its pose in the
        fixes' frame: at least ``min_pairs`` spread over ``min_baseline`` m."""
        pending = self.pending_fixes[segment]
        total = self.fix_count[segment] + len(pending)
        if total < config.min_pairs:
            return False
        if self.fix_count[segment]:
            return True  # it was tied by them already
        xy = np.array([[p[2], p[3]] for p in pending])
        return principal_extent(xy) >= max(config.min_baseline, 1e-9)

    def take_fixes(self, segment: int) -> list[tuple[int, int, float, float, float]]:
        """The segment's buffered fixes, now to go into the graph."""
        pending = self.pending_fixes[segment]
        self.pending_fixes[segment] = []
        self.fix_count[segment] += len(pending)
        return pending

    # ------------------------------------------------------------------ reporting

    def rows(self) -> list[dict]:
        """One dict per segment, for ``segments.csv``: the :class:`Segment` fields, the
        fixes it has in the graph and its ``component`` (smallest segment tied to it)."""
        return [{**asdict(s), "fixes": self.fix_count[s.id], "component": self.component(s.id)}
                for s in self.segments]

    def summary(self) -> dict:
        """For ``summary.json``: segments, how many joined, by what, and the components."""
        by: dict[str, int] = {}
        for s in self.segments[1:]:
            by[s.joined_by] = by.get(s.joined_by, 0) + 1
        components = len({self.component(s.id) for s in self.segments})
        return {"count": len(self.segments),
                "joined": sum(s.joined_by != NOT_JOINED for s in self.segments),
                "by": by, "components": components}

    # ------------------------------------------------------------------ saving

    def state_json(self) -> str:
        """The tracker as JSON (for ``--save``)."""
        return json.dumps({
            "segments": [asdict(s) for s in self.segments],
            "parent": [[k, v] for k, v in self._parent.items()],
            "pending": {str(k): v for k, v in self.pending_fixes.items()},
            "fix_count": {str(k): v for k, v in self.fix_count.items()}})

    @classmethod
    def from_json(cls, text: str) -> SegmentTracker:
        """The tracker a :meth:`state_json` describes."""
        data = json.loads(text)
        tracker = cls()
        tracker.segments = [Segment(**s) for s in data["segments"]]
        tracker._parent = {int(k): int(v) for k, v in data["parent"]}
        tracker.pending_fixes = {int(k): [tuple(p) for p in v]
                                 for k, v in data["pending"].items()}
        tracker.fix_count = {int(k): int(v) for k, v in data["fix_count"].items()}
        return tracker


class FixPairing:
    """Which fix goes with which scan: the fixes interpolated linearly to the scan's time
    (Zhang et al. 2020, Fig. 3), at most ``max_gap`` s between the two used, and every fix
    used by one scan only (denser scans would count one fix's error several times; as in
    :func:`vorslam.alignment.align_to_fixes`)."""

    def __init__(self, fixes: Fixes, max_gap: float) -> None:
        self.fixes = fixes
        self.max_gap = float(max_gap)
        self.used: set[int] = set()

    def at(self, timestamp: float) -> tuple[np.ndarray, float] | None:
        """The fix ``(xy (2,), sigma)`` (fixes' frame, m) paired with a scan at
        ``timestamp`` (s), or None; marks the fixes used."""
        t = self.fixes.timestamps
        if len(t) == 0:
            return None
        hit = int(np.searchsorted(t, timestamp, side="left"))
        if hit < len(t) and t[hit] == timestamp:
            if hit in self.used:
                return None
            self.used.add(hit)
            return self.fixes.xy[hit].copy(), float(self.fixes.sigma[hit])
        b = hit
        a = b - 1
        if a < 0 or b >= len(t) or t[b] - t[a] > self.max_gap or {a, b} & self.used:
            return None
        self.used |= {a, b}
        f = (timestamp - t[a]) / (t[b] - t[a])
        xy = (1.0 - f) * self.fixes.xy[a] + f * self.fixes.xy[b]
        sigma = (1.0 - f) * self.fixes.sigma[a] + f * self.fixes.sigma[b]
        return xy, float(sigma)

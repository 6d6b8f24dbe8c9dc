"""Structures shared between particles: a persistent map keyed by feature id, immutable
landmark estimates, and robot paths linked by parent pointers.

Resampling copies particles; with these structures a copy is a pointer, never a map:

* :class:`PersistentMap` is a persistent radix tree (32 children per node) over the
  feature ids. Every leaf sits at the same depth, ``ceil(log32(max id + 1))``, so the
  tree is balanced by construction; :meth:`PersistentMap.set` copies only the path from
  the root to one leaf (O(32 log32 M)) and shares every other node with the old map.
* :class:`Landmark` is an immutable feature estimate: an update makes a new one, so a
  landmark object can be shared by every particle whose map holds it.
* :class:`PathNode` is one pose of one particle's path with a pointer to the previous
  one; copies of a particle share their whole past.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

_BITS = 5
_WIDTH = 1 << _BITS
_MASK = _WIDTH - 1
_EMPTY: tuple = (None,) * _WIDTH


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=float)
    array.flags.writeable = False
    return array


class Landmark(NamedTuple):
    """One particle's estimate of one corner feature (docs/method.md section 2); immutable (an
    update makes a new landmark) and compared by identity only.

    Attributes:
        mean: ``(3,)`` ``(x, y, phi)`` world frame (m, rad), read-only.
        cov: ``(3, 3)`` its covariance, read-only.
        kind: ``"concave"`` or ``"convex"`` (fixed when the feature is made).
        angle: fused opening angle, rad.
        angle_var: its variance, rad².
        created: scan index of the observation that made it.
        last_seen: scan index of the last observation that updated it.
        observations: number of observations fused.
        label: the true corner it was made from (oracle association only), else -1.
    """

    mean: np.ndarray
    cov: np.ndarray
    kind: str
    angle: float
    angle_var: float
    created: int
    last_seen: int
    observations: int = 1
    label: int = -1

    @classmethod
    def make(cls, mean: np.ndarray, cov: np.ndarray, kind: str, angle: float,
             angle_var: float, created: int, last_seen: int, observations: int = 1,
             label: int = -1) -> Landmark:
        """A landmark with read-only copies of ``mean (3,)`` and ``cov (3, 3)``."""
        return cls(_frozen(mean), _frozen(cov), str(kind), float(angle), float(angle_var),
                   int(created), int(last_seen), int(observations), int(label))

    @classmethod
    def batch(cls, means: np.ndarray, covs: np.ndarray, kinds: list[str],
              angles: list[float], angle_vars: list[float], created: list[int],
              last_seen: int, observations: list[int], labels: list[int]) -> list[Landmark]:
        """Landmarks from stacked ``means (P, 3)`` and ``covs (P, 3, 3)`` (each gets its own
        read-only copy, so no landmark keeps a batch alive) and per-landmark lists."""
        out = []
        for t, (mean, cov) in enumerate(zip(means, covs, strict=True)):
            mean = mean.copy()
            cov = cov.copy()
            mean.flags.writeable = False
            cov.flags.writeable = False
            out.append(cls(mean, cov, kinds[t], angles[t], angle_vars[t], created[t],
                           last_seen, observations[t], labels[t]))
        return out


class PersistentMap:
    """An immutable map ``feature id (int >= 0) -> value``; updates return a new map that
    shares every untouched node with the old one (see the module docstring)."""

    __slots__ = ("_root", "_depth", "_size")

    def __init__(self) -> None:
        self._root: tuple = _EMPTY
        self._depth = 1
        self._size = 0

    @classmethod
    def _of(cls, root: tuple, depth: int, size: int) -> PersistentMap:
        out = cls.__new__(cls)
        out._root, out._depth, out._size = root, depth, size
        return out

    def __len__(self) -> int:
        return self._size

    @property
    def depth(self) -> int:
        """Levels of the tree (every leaf is at this depth)."""
        return self._depth

    def get(self, key: int, default=None):
        """The value of ``key``, or ``default`` when the map does not hold it."""
        key = int(key)
        if key < 0 or key >> (_BITS * self._depth):
            return default
        node = self._root
        for shift in range(_BITS * (self._depth - 1), -1, -_BITS):
            node = node[(key >> shift) & _MASK]
            if node is None:
                return default
        return node

    def __contains__(self, key: object) -> bool:
        return isinstance(key, (int, np.integer)) and self.get(int(key)) is not None

    def set(self, key: int, value) -> PersistentMap:
        """A new map with ``key -> value`` (``value`` must not be None); O(32 log32 M)."""
        if value is None:
            raise ValueError("PersistentMap.set: None is not a value")
        key = int(key)
        if key < 0:
            raise ValueError(f"PersistentMap.set: feature ids are >= 0, got {key}")
        root, depth = self._root, self._depth
        while key >> (_BITS * depth):
            root = (root,) + _EMPTY[1:]
            depth += 1
        path = []
        node = root
        for shift in range(_BITS * (depth - 1), 0, -_BITS):
            index = (key >> shift) & _MASK
            path.append((node, index))
            node = node[index] if node[index] is not None else _EMPTY
        index = key & _MASK
        added = node[index] is None
        new = node[:index] + (value,) + node[index + 1:]
        for parent, index in reversed(path):
            new = parent[:index] + (new,) + parent[index + 1:]
        return PersistentMap._of(new, depth, self._size + added)

    def _node(self, root: tuple, depth: int, prefix: int, level: int) -> tuple | None:
        """The node at ``level`` (1 = leaves) holding the keys ``k >> (5 level) = prefix``."""
        node = root
        for lvl in range(depth, level, -1):
            node = node[(prefix >> (_BITS * (lvl - 1 - level))) & _MASK]
            if node is None:
                return None
        return node

    def set_many(self, items: dict[int, object]) -> PersistentMap:
        """A new map with every ``key -> value`` of ``items``; each touched node is copied
        once, however many of the keys it holds."""
        if not items:
            return self
        groups: dict[int, list[int]] = {}
        top = 0
        for key, value in items.items():
            key = int(key)
            if key < 0 or value is None:
                raise ValueError("PersistentMap.set_many: ids are >= 0 and values not None")
            top = max(top, key)
            groups.setdefault(key >> _BITS, []).append(key)
        root, depth = self._root, self._depth
        while top >> (_BITS * depth):
            root = (root,) + _EMPTY[1:]
            depth += 1
        added = 0
        nodes: dict[int, tuple] = {}
        for prefix, keys in groups.items():
            slots = list(self._node(root, depth, prefix, 1) or _EMPTY)
            for key in keys:
                added += slots[key & _MASK] is None
                slots[key & _MASK] = items[key]
            nodes[prefix] = tuple(slots)
        for level in range(2, depth + 1):
            parents: dict[int, list[int]] = {}
            for prefix in nodes:
                parents.setdefault(prefix >> _BITS, []).append(prefix)
            built: dict[int, tuple] = {}
            for prefix, children in parents.items():
                slots = list(self._node(root, depth, prefix, level) or _EMPTY)
                for child in children:
                    slots[child & _MASK] = nodes[child]
                built[prefix] = tuple(slots)
            nodes = built
        return PersistentMap._of(nodes[0], depth, self._size + added)

    def items(self) -> Iterator[tuple[int, object]]:
        """``(key, value)`` pairs in increasing key order."""
        stack = [(self._root, self._depth, 0)]
        while stack:
            node, level, base = stack.pop()
            if level == 1:
                for i, value in enumerate(node):
                    if value is not None:
                        yield base + i, value
                continue
            shift = _BITS * (level - 1)
            for i in range(_WIDTH - 1, -1, -1):
                if node[i] is not None:
                    stack.append((node[i], level - 1, base + (i << shift)))

    def keys(self) -> list[int]:
        """The keys in increasing order."""
        return [k for k, _ in self.items()]

    def shares_nodes_with(self, other: PersistentMap) -> int:
        """How many tree nodes this map shares (by identity) with ``other`` (a diagnostic
        of structural sharing; O(nodes))."""
        theirs: set[int] = set()
        stack = [other._root]
        while stack:
            node = stack.pop()
            if isinstance(node, tuple):
                theirs.add(id(node))
                stack.extend(n for n in node if isinstance(n, tuple))
        shared = 0
        stack = [self._root]
        while stack:
            node = stack.pop()
            if isinstance(node, tuple):
                if id(node) in theirs:
                    shared += 1
                    continue
                stack.extend(n for n in node if isinstance(n, tuple))
        return shared


class PathNode:
    """One pose of a particle's path and the link to the pose before it.

    Attributes:
        pose: ``(x, y, theta)`` world frame (m, rad) after processing scan ``index``.
        index: the scan index (0-based, log order).
        decisions: this particle's association decisions for the scan, one
            ``[nn, chosen, decision code, d2, reason code]`` row per observed corner
            (see :mod:`vorslam.fastslam.filter`).
        parent: the node of the previous processed scan (None at the first).
    """

    __slots__ = ("pose", "index", "decisions", "parent")

    def __init__(self, pose: tuple[float, float, float], index: int,
                 decisions: list | tuple = (), parent: PathNode | None = None) -> None:
        self.pose = pose
        self.index = index
        self.decisions = decisions
        self.parent = parent

    def lineage(self) -> list[PathNode]:
        """The nodes from the first scan to this one (iterative: paths are long)."""
        nodes = []
        node: PathNode | None = self
        while node is not None:
            nodes.append(node)
            node = node.parent
        nodes.reverse()
        return nodes

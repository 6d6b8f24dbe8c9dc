"""Association accuracy against simulator truth, with the definitions of docs/method.md section 5.

An observation's true corner is the true corner nearest to it (transformed by the true
pose) within 0.15 m, or none; a map feature's true corner is that of the observation that
created it. An association is correct when both have the same true corner. A match
between two observations that have no true corner (a spurious corner matched to a feature
made from a spurious corner) cannot be judged: it is counted as ``unlabelled`` and left
out of precision and recall.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from vorslam.geometry import transform_points

TRUE_CORNER_RADIUS = 0.15  # m, docs/method.md section 5


def label_observations(
    steps: np.ndarray,
    xy_robot: np.ndarray,
    true_poses: np.ndarray,
    true_corners_xy: np.ndarray,
    true_corner_ids: np.ndarray,
    radius: float = TRUE_CORNER_RADIUS,
) -> np.ndarray:
    """True corner id ``(M,)`` of every observation (or -1): nearest within ``radius`` m.

    ``steps (M,)`` index ``true_poses (K, 3)``; ``xy_robot (M, 2)`` are the observed corner
    positions in the robot frame.
    """
    steps = np.asarray(steps, dtype=int)
    labels = -np.ones(len(steps), dtype=int)
    if len(steps) == 0 or len(true_corners_xy) == 0:
        return labels
    world = np.empty((len(steps), 2))
    for step in np.unique(steps):
        rows = steps == step
        world[rows] = transform_points(true_poses[step], xy_robot[rows])
    distance, index = cKDTree(true_corners_xy).query(world, distance_upper_bound=radius)
    found = np.isfinite(distance)
    labels[found] = np.asarray(true_corner_ids)[index[found]]
    return labels


@dataclass
class AssociationAccuracy:
    """Counts over all association rows of a run (see module docstring for definitions)."""

    observations: int = 0
    accepted: int = 0
    correct: int = 0
    wrong: int = 0
    unlabelled: int = 0
    new: int = 0
    rejected: int = 0
    right_but_rejected: int = 0
    deferred: int = 0
    right_but_deferred: int = 0
    # matched, then taken back by the final solve (associations.csv "retracted"); of
    # those, how many were matches to a feature of another true corner
    retracted: int = 0
    retracted_wrong: int = 0
    unknown_checks: int = 0
    duplicate_features: int = 0
    features: int = 0
    recall_base: int = 0
    nn_proposals: int = 0
    nn_wrong: int = 0
    wrong_steps: list[int] = field(default_factory=list)
    nn_wrong_steps: list[int] = field(default_factory=list)
    # What the run did with NN's wrong proposals: still a wrong match, deferred, taken
    # back by the final solve, or caught (rejected, re-paired right, or left unmatched),
    # by step.
    nn_wrong_accepted_steps: list[int] = field(default_factory=list)
    nn_wrong_deferred_steps: list[int] = field(default_factory=list)
    nn_wrong_retracted_steps: list[int] = field(default_factory=list)
    nn_wrong_caught_steps: list[int] = field(default_factory=list)

    @property
    def precision(self) -> float:
        """Correct accepted associations over judged accepted ones (1 when none)."""
        judged = self.correct + self.wrong
        return self.correct / judged if judged else 1.0

    @property
    def recall(self) -> float:
        """Correct accepted associations over observations whose true corner already had
        a feature before that step (1 when there are none)."""
        return self.correct / self.recall_base if self.recall_base else 1.0

    def as_dict(self) -> dict[str, object]:
        """Plain-JSON form."""
        return {
            "observations": self.observations, "accepted": self.accepted,
            "correct": self.correct, "wrong_accepted": self.wrong,
            "unlabelled_accepted": self.unlabelled, "new": self.new,
            "rejected": self.rejected, "right_but_rejected": self.right_but_rejected,
            "deferred": self.deferred, "right_but_deferred": self.right_but_deferred,
            "retracted": self.retracted, "retracted_wrong": self.retracted_wrong,
            "unknown_checks": self.unknown_checks, "features": self.features,
            "duplicate_features": self.duplicate_features, "precision": self.precision,
            "recall": self.recall, "recall_base": self.recall_base,
            "nn_proposals": self.nn_proposals, "nn_wrong": self.nn_wrong,
            "wrong_steps": sorted(set(self.wrong_steps)),
            "nn_wrong_steps": sorted(set(self.nn_wrong_steps)),
            "nn_wrong_accepted_steps": sorted(set(self.nn_wrong_accepted_steps)),
            "nn_wrong_deferred_steps": sorted(set(self.nn_wrong_deferred_steps)),
            "nn_wrong_retracted_steps": sorted(set(self.nn_wrong_retracted_steps)),
            "nn_wrong_caught_steps": sorted(set(self.nn_wrong_caught_steps)),
        }


def association_accuracy(
    steps: np.ndarray,
    labels: np.ndarray,
    nn: np.ndarray,
    chosen: np.ndarray,
    decision: np.ndarray,
    check: np.ndarray | None = None,
) -> AssociationAccuracy:
    """Accuracy of one run's association rows (all ``(M,)``, in step order).

    ``labels`` are the observations' true corners (:func:`label_observations`),
    ``decision`` is ``matched``/``new``/``rejected``/``deferred``/``retracted``,
    ``check`` (optional) the
    shape check outcome ``pass``/``fail``/``unknown``/empty.
    """
    steps = np.asarray(steps, dtype=int)
    labels = np.asarray(labels, dtype=int)
    nn = np.asarray(nn, dtype=int)
    chosen = np.asarray(chosen, dtype=int)
    decision = np.asarray(decision).astype(str)
    acc = AssociationAccuracy(observations=len(steps))
    feature_label: dict[int, int] = {}
    labels_with_feature: set[int] = set()
    order = np.argsort(steps, kind="stable")
    start = 0
    while start < len(order):
        step = steps[order[start]]
        stop = start
        while stop < len(order) and steps[order[stop]] == step:
            stop += 1
        rows = order[start:stop]
        # Judge this step against the map as it was before it.
        for r in rows:
            label = labels[r]
            if label >= 0 and label in labels_with_feature:
                acc.recall_base += 1
            nn_wrong = False
            if nn[r] >= 0:
                acc.nn_proposals += 1
                nn_label = feature_label.get(int(nn[r]), -1)
                if not (label >= 0 and nn_label == label) and not (label < 0 and nn_label < 0):
                    acc.nn_wrong += 1
                    acc.nn_wrong_steps.append(int(step))
                    nn_wrong = True
            if check is not None and str(check[r]) == "unknown":
                acc.unknown_checks += 1
            matched_wrong = False
            if decision[r] == "matched":
                acc.accepted += 1
                feat_label = feature_label.get(int(chosen[r]), -1)
                if label < 0 and feat_label < 0:
                    acc.unlabelled += 1
                elif label == feat_label:
                    acc.correct += 1
                else:
                    acc.wrong += 1
                    acc.wrong_steps.append(int(step))
                    matched_wrong = True
            elif decision[r] == "rejected":
                acc.rejected += 1
                if label >= 0 and label in labels_with_feature:
                    acc.right_but_rejected += 1
            elif decision[r] == "retracted":
                acc.retracted += 1
                feat_label = feature_label.get(int(chosen[r]), -1)
                if not (label < 0 and feat_label < 0) and label != feat_label:
                    acc.retracted_wrong += 1
            elif decision[r] == "deferred":
                acc.deferred += 1
                if label >= 0 and label in labels_with_feature:
                    acc.right_but_deferred += 1
            if nn_wrong:
                outcome = (acc.nn_wrong_accepted_steps if matched_wrong
                           else acc.nn_wrong_deferred_steps if decision[r] == "deferred"
                           else acc.nn_wrong_retracted_steps if decision[r] == "retracted"
                           else acc.nn_wrong_caught_steps)
                outcome.append(int(step))
        for r in rows:
            if decision[r] == "new":
                acc.new += 1
                acc.features += 1
                label = int(labels[r])
                feature_label[int(chosen[r])] = label
                if label >= 0:
                    if label in labels_with_feature:
                        acc.duplicate_features += 1
                    labels_with_feature.add(label)
        start = stop
    return acc

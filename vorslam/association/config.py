"""Parameters of data association: gates, descriptor compatibility, JCBB limits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vorslam.chi2 import chi2_ppf
from vorslam.params import param


@dataclass(frozen=True)
class AssociationConfig:
    """Association: Mahalanobis gates, descriptor compatibility, JCBB limits."""

    gate_probability: float = param(
        0.99, unit="", min=0.5, max=0.999999,
        doc="individual gate: chi-square(3) probability of the Mahalanobis gate D^2 "
            "(paper: 0.99)")
    new_feature_probability: float = param(
        0.999, unit="", min=0.5, max=0.999999,
        doc="distinctness test of a new corner: chi-square(2) probability of the position "
            "gate around existing features (paper eqs. 13-14)")
    angle_tolerance: float = param(
        float(np.deg2rad(10.0)), unit="rad", min=0.0, max=float(np.pi),
        doc="descriptor compatibility: an observed corner and a map feature may differ in "
            "opening angle by this much whatever their uncertainty (model error floor)")
    angle_sigmas: float = param(
        3.0, unit="sigma", min=0.0,
        doc="descriptor compatibility: ... or by this many stds of the difference, the std "
            "coming from the two walls' line fits (a corner on a short wall has an uncertain "
            "angle: at 3 m a 0.3 m pilaster face gives about 5 deg)")
    gate_covariance: str = param(
        "ekf", unit="", choices=("ekf", "graph"),
        doc="the covariance of the robot and the candidate features that the gate, the "
            "joint test and the checks use: the EKF's, or with the graph back end the "
            "joint marginal of the last pose and the candidates from iSAM2's Bayes tree, "
            "propagated by this step's motion")
    candidate_range: float = param(
        2.0, unit="m", min=0.0,
        doc="map features farther than the observed corner's range plus this margin from the "
            "robot are not considered (a cheap prefilter before the gate)")
    jcbb_max_nodes: int = param(
        20000, unit="nodes", min=1,
        doc="JCBB: largest number of search-tree nodes expanded per step (best found so far "
            "is kept when the limit is hit, and the event is counted)")

    PAPER = {}  # the defaults are the paper's values

    def gate(self) -> float:
        """The individual Mahalanobis gate ``chi²(3, gate_probability)``."""
        return chi2_ppf(self.gate_probability, 3)

    def distinct_gate(self) -> float:
        """The position gate ``chi²(2, new_feature_probability)`` of the distinctness test."""
        return chi2_ppf(self.new_feature_probability, 2)

    def joint_gate(self, dof: int) -> float:
        """The joint-compatibility gate ``chi²(dof, gate_probability)``."""
        return chi2_ppf(self.gate_probability, dof)

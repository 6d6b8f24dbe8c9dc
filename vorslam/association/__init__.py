"""Data association: gated nearest neighbour, JCBB, the distinctness test of new corners,
and (VorSLAM's contribution) shape checks of the proposed pairs."""

from vorslam.association.config import AssociationConfig
from vorslam.association.gating import (
    Gating,
    Observations,
    individual_compatibility,
    is_distinct,
    nearest_neighbour,
)
from vorslam.association.jcbb import JCBBResult, JointCompatibility, jcbb

__all__ = [
    "AssociationConfig",
    "Gating",
    "JCBBResult",
    "JointCompatibility",
    "Observations",
    "individual_compatibility",
    "is_distinct",
    "jcbb",
    "nearest_neighbour",
]

"""Parameters of loop closure (one frozen dataclass, validated when built)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from scanmatch import ICPConfig
from vorslam.loops.graph import KERNELS
from vorslam.params import check_section, param


@dataclass(frozen=True)
class LoopConfig:
    """Loop closure: keyframes, place recognition by scan matching, pose-graph back end."""

    enabled: bool = param(True, unit="",
                          doc="close loops (beyond the paper, docs/method.md step 10)")
    # ---- keyframes
    keyframe_distance: float = param(
        1.0, unit="m", min=0.01, doc="a new keyframe after the robot moved this far ...")
    keyframe_angle: float = param(math.radians(15.0), unit="rad", min=math.radians(0.1),
                                  doc="... or turned this much since the last keyframe")
    keyframe_voxel: float = param(
        0.05, unit="m", min=0.0,
        doc="a keyframe keeps one point per voxel of this edge (0 = all points)")
    # ---- candidates
    min_separation_steps: int = param(
        50, unit="scans", min=1,
        doc="a keyframe is a loop candidate only if made at least this many scans ago ...")
    min_separation_distance: float = param(
        8.0, unit="m", min=0.0,
        doc="... and at least this much path ago (the laser odometry already matches the "
            "recent scans; matching them again would count the same information twice)")
    candidate_radius: float = param(
        5.0, unit="m", min=0.0,
        doc="a keyframe is a candidate when the robot is predicted within search_sigmas "
            "standard deviations plus this of it (the scans must overlap)")
    max_candidates: int = param(
        2, unit="places", min=1,
        doc="places (keyframes apart in the chain) registered per keyframe, nearest first")
    candidate_gap: int = param(
        10, unit="keyframes", min=1,
        doc="candidates fewer keyframes apart than this in the chain are one place")
    keyframe_registration: str = param(
        "auto", unit="", choices=("auto", "on", "off"),
        doc="each new keyframe registered (ICP) against the previous one, the result a "
            "factor of the graph back end: the laser's word on the motion when the "
            "prediction does not use it ('auto': on when the prediction is wheel odometry; "
            "laser odometry already holds that information)")
    submap_keyframes: int = param(
        3, unit="keyframes", min=0,
        doc="the candidate is matched as a submap with this many chain neighbours each side "
            "(for overlap), when the keyframes are placed by the closer's own pose graph "
            "(odometry and loops: farther neighbours are misplaced by the drift and blur "
            "the submap; loop-world test, 10 neighbours: loop errors up to 0.16 m)")
    submap_keyframes_graph: int = param(
        10, unit="keyframes", min=0,
        doc="... and when they are placed by the factor graph (backend.kind = graph), whose "
            "poses hold every corner, registration and loop: a revisit from another "
            "direction sees what farther neighbours saw (MIT CSAIL relations 0.238 m with "
            "3, 0.058 m with 6, 0.038 m with 10; Intel 910 scans 0.0170, 0.0182, 0.0167 m)")
    submap_voxel: float = param(0.05, unit="m", min=0.0,
                                doc="the submap keeps one point per voxel of this edge")
    # ---- search window
    search_sigmas: float = param(
        3.0, unit="sigma", min=0.0,
        doc="the translation and heading search spans this many standard deviations of the "
            "relative pose (robot in the candidate's frame) each side, plus the margins")
    search_covariance: str = param(
        "min", unit="", choices=("min", "graph", "pose"),
        doc="the relative pose's covariance: along the pose graph from the candidate to the "
            "robot ('graph': odometry and accepted loop edges, the least uncertain path), "
            "from the pose covariances given to add_scan ('pose': the robot's now plus the "
            "keyframe's when it was made, their correlation ignored), or the smaller ('min')")
    search_covariance_scale: float = param(
        4.0, unit="", min=0.0,
        doc="the relative pose's covariance is multiplied by this before it sizes the "
            "window and the consistency gate (for odometry errors its covariance misses; "
            "4 = twice the std) ...")
    search_covariance_scale_laser: float = param(
        9.0, unit="", min=0.0,
        doc="... and this when laser odometry predicts: on real logs it drifts by more than "
            "its per-step covariance says, from biases no per-step model sees (9 = three "
            "times the std: with 4 the true pose of MIT CSAIL's long loops lay outside the "
            "window, 3.4 m and 13 deg from a prediction whose window reached 2.1 m)")
    search_margin_xy: float = param(0.3, unit="m", min=0.0,
                                    doc="translation added to the search half-width")
    search_margin_theta: float = param(math.radians(3.0), unit="rad", min=0.0,
                                       doc="heading added to the search half-width")
    max_search_xy: float = param(
        4.0, unit="m", min=0.0, doc="the translation search half-width is capped at this")
    max_search_theta: float = param(
        math.radians(45.0), unit="rad", min=0.0, max=math.pi,
        doc="the heading search half-width is capped at this")
    search_resolution: float = param(
        0.05, unit="m", min=0.005, doc="correlative search: cell of the likelihood field")
    search_sigma: float = param(
        0.07, unit="m", min=0.001,
        doc="correlative search: width of the likelihood around a submap point")
    search_angle_step: float = param(
        math.radians(1.0), unit="rad", min=math.radians(0.05),
        doc="correlative search: heading spacing")
    search_coarse_factor: int = param(
        4, unit="", min=2,
        doc="correlative search: branch and bound splits a block into this many × this many")
    search_max_points: int = param(
        150, unit="points", min=10,
        doc="correlative search: the scan is scored by an even subsample of this many points")
    search_peaks: int = param(
        4, unit="peaks", min=1,
        doc="correlative search: distinct peaks found (the best and its competitors)")
    search_peak_ratio: float = param(
        0.5, unit="", min=0.0, max=1.0,
        doc="correlative search: competitors are sought down to this fraction of the best")
    prior_weight: float = param(
        1.0, unit="", min=0.0,
        doc="a peak is ranked by score × exp(-prior_weight · d² / 2), d² its squared "
            "Mahalanobis distance from the prediction under the window's covariance (0 = "
            "by score alone): a look-alike place far from where the robot should be loses "
            "to the right one even when the submap explains the scan less well there")
    min_score: float = param(
        0.5, unit="", min=0.0, max=1.0,
        doc="reject 'low_score': the best pose puts less than this fraction of the scan "
            "on the submap (mean likelihood)")
    max_ambiguity: float = param(
        0.9, unit="", min=0.0, max=1.0,
        doc="reject 'ambiguous': a distinct peak of the window ranks at least this fraction "
            "of the best (equal pilasters, a featureless corridor)")
    max_score_overturn: float = param(
        1.0, unit="", min=0.0,
        doc="when laser odometry predicts, reject 'overturned': a distinct peak scores more "
            "than this times the chosen one by score alone, the prior having ranked the "
            "chosen first (0 = no test; 1 = a higher-scoring competitor refuses the loop: on "
            "a perturbed copy of MIT CSAIL such loops were 2.9 m and 0.9 m off along "
            "corridors, and the run went 0.79 -> 0.037 m). Not with wheel odometry, whose "
            "covariance the prior can trust: on the loop world it refused right loops")
    ambiguity_distance: float = param(
        0.5, unit="m", min=0.0, doc="a competitor is distinct when farther than this ...")
    ambiguity_angle: float = param(math.radians(10.0), unit="rad", min=0.0,
                                   doc="... or turned more than this from the best pose")
    flatness_shift: float = param(
        0.2, unit="m", min=0.0,
        doc="reject 'degenerate' when the scan shifted this far in some direction from the "
            "chosen pose still scores max_flatness of it (a corridor: ICP's covariance is "
            "over-confident along it)")
    max_flatness: float = param(0.95, unit="", min=0.0, max=1.0,
                                doc="... at least this fraction (1 = no test)")
    # ---- acceptance (docs/method.md step 10: >= 100 points, RMS <= 0.05 m)
    min_points: int = param(100, unit="points", min=4,
                            doc="reject 'too_few_points': fewer scan points paired by ICP")
    max_rms: float = param(0.05, unit="m", min=0.0,
                           doc="reject 'high_rms': RMS point-to-line residual above this")
    min_inlier_ratio: float = param(
        0.5, unit="", min=0.0, max=1.0,
        doc="reject 'low_overlap': ICP paired a smaller fraction of the scan's points")
    consistency_gate: float = param(
        14.16, unit="chi2(3)", min=0.0,
        doc="reject 'inconsistent': the match's squared Mahalanobis distance from the "
            "prediction (window plus match covariance) is above this (14.16: the 3-sigma "
            "confidence of the window, chi2(3) at 0.9973)")
    max_icp_shift: float = param(
        0.15, unit="m", min=0.0,
        doc="reject 'unstable': ICP moved farther than this from the search's peak (it slid "
            "along a weakly constrained direction, e.g. a corridor, out of the peak's basin)")
    max_icp_turn: float = param(math.radians(2.0), unit="rad", min=0.0,
                                doc="... or turned more than this from it")
    icp_max_points: int = param(
        400, unit="points", min=10, doc="ICP registers an even subsample of this many points")
    icp_fine_distance: float = param(
        0.15, unit="m", min=0.01, doc="ICP: correspondence distance of the final stage")
    icp_normal_radius: float = param(
        0.5, unit="m", min=0.01, doc="ICP: submap lines are fitted within this radius")
    # ---- loop covariance
    covariance_scale: float = param(
        6.0, unit="", min=1.0,
        doc="a loop's covariance is the ICP covariance times this: for the correlation of "
            "the keyframe with the current pose that the edge ignores and the systematic "
            "errors of real scans (the laser odometry's scale, measured on MIT CSAIL)")
    covariance_floor_xy: float = param(0.01, unit="m", min=0.0,
                                       doc="std added to a loop's x and y")
    covariance_floor_theta: float = param(math.radians(0.3), unit="rad", min=0.0,
                                          doc="std added to a loop's heading")
    # ---- joins of map segments (tracking losses, vorslam.recovery)
    join_confirmations: int = param(
        1, unit="loops", min=1,
        doc="a loop that would tie two map components not yet tied (a segment after a "
            "tracking loss and the older map) waits until this many loops, from current "
            "keyframes at least join_confirm_distance apart along the path, agree on where "
            "the segment lies; 1 = the first loop joins (the default: on MIT CSAIL and "
            "three perturbed copies 2 made the mean error worse, 0.27 -> 0.38 m, "
            "README 'Loops that join segments')")
    join_prior_weight: float = param(
        0.0, unit="", min=0.0,
        doc="prior_weight of a loop that would tie two map components: the prediction of a "
            "segment started by a tracking loss is where dead reckoning left it (MIT CSAIL, "
            "perturbed copy 1: 3 m and 30 deg off), and a prior from it picks the look-alike "
            "place beside it (0 = the peaks ranked by score alone)")
    join_max_ambiguity: float = param(
        1.0, unit="", min=0.0, max=1.0,
        doc="a loop that would tie two map components is refused as 'ambiguous' when a "
            "distinct peak scores at least this fraction of the chosen one, by score alone "
            "(the prior that ranks peaks within one component says nothing across a "
            "tracking loss, where the new segment lies where dead reckoning left it); 1 = "
            "no test (MIT CSAIL's right joins score 0.75-0.99 of a competitor)")
    join_confirm_distance: float = param(
        3.0, unit="m", min=0.0,
        doc="... path between the current keyframes of two confirming loops (consecutive "
            "keyframes see the same walls: their loops are one piece of evidence)")
    join_agree_xy: float = param(
        0.3, unit="m", min=0.0,
        doc="two joining loops agree when the relative pose of their current keyframes "
            "through the segment's own chain and through the loops differ by at most this "
            "plus join_agree_per_metre times the distance between them ...")
    join_agree_theta: float = param(math.radians(3.0), unit="rad", min=0.0,
                                    doc="... and by at most this in heading ...")
    join_agree_per_metre: float = param(
        0.02, unit="m/m", min=0.0,
        doc="... (the drift of the chains between the two loops: per metre of their "
            "separation, each side) ...")
    join_agree_theta_per_metre: float = param(
        0.005, unit="rad/m", min=0.0, doc="... and in heading this per metre of it")
    # ---- back end
    optimize_on_loop: bool = param(
        True, unit="", doc="adjust the keyframe poses as a pose graph after every loop")
    robust_kernel: str = param(
        "dcs", unit="", choices=KERNELS,
        doc="robust kernel of the loop edges (dynamic covariance scaling, Cauchy, Huber, "
            "none); odometry edges are plain least squares")
    kernel_scale: float = param(
        5.0, unit="chi2", min=1e-6,
        doc="kernel scale: Φ of dcs (loops with a squared Mahalanobis residual below keep "
            "full weight), c² of cauchy and huber")
    outlier_chi2: float = param(
        16.27, unit="chi2(3)", min=0.0,
        doc="after the robust solve a new loop with a squared Mahalanobis residual above this "
            "is taken out of the graph ('rejected_by_graph'; chi2(3) at 0.999)")
    graph_max_iterations: int = param(30, unit="iterations", min=1,
                                      doc="Gauss-Newton iterations per solve")
    # ---- the filter
    update_filter: bool = param(
        True, unit="",
        doc="a loop also updates the EKF, as a re-observation of the feature its keyframe "
            "is anchored to (SLAM runs)")
    filter_gate: float = param(
        0.0, unit="chi2(3)", min=0.0,
        doc="a loop is applied to the EKF only when its squared Mahalanobis distance from "
            "the filter's prediction of the anchor feature is below this; 0 = every loop "
            "the closer accepted (after a long drift the filter is overconfident and a "
            "chi2 gate turns the right loops away: loop world, 23 of 24)")

    # The paper has no loop closure.
    PAPER: ClassVar[dict] = {"enabled": False, "optimize_on_loop": False}

    def __post_init__(self) -> None:
        check_section(self)

    def icp_config(self) -> ICPConfig:
        """The scan matcher's parameters for a loop: from the correlative search's pose (a
        cell and a heading step away) to the final pose and covariance."""
        return ICPConfig(
            voxel_size=1.0, max_points_per_voxel=400, kiss_distance=0.5,
            coarse_distance=max(0.3, self.icp_fine_distance), fine_distance=self.icp_fine_distance,
            normal_radius=self.icp_normal_radius, normal_neighbors=12, min_points=4,
            min_inlier_ratio=0.0, max_correction_xy=0.5, max_correction_theta=math.radians(10.0))

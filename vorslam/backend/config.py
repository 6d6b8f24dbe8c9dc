"""Parameters of the estimator back end (one frozen dataclass, validated when built)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from vorslam.params import check_section, param

KINDS = ("graph", "ekf")
LANDMARK_KERNELS = ("none", "huber", "cauchy")
REANCHOR = ("step", "loops", "never")


@dataclass(frozen=True)
class BackendConfig:
    """Which estimator gives the run's answer, and the factor graph's settings."""

    kind: str = param(
        "graph", unit="", choices=KINDS,
        doc="'graph': one factor graph (GTSAM iSAM2) over every processed scan's pose and "
            "the corner features holds every motion, corner association and loop, and gives "
            "the final answer; 'ekf': the EKF alone (the paper's filter)")
    reanchor: str = param(
        "step", unit="", choices=REANCHOR,
        doc="when the EKF's means are set from the graph: after every 'step' (the robot and "
            "the features observed), only after 'loops' (every feature), or 'never'")
    reanchor_nearby: str = param(
        "auto", unit="", choices=("auto", "on", "off"),
        doc="with reanchor = 'step', also set every feature within reach of the scan (its "
            "farthest return plus 1 m) from the graph; 'auto': when the prediction is "
            "wheel odometry. Moving the robot but not its unseen neighbours puts them where "
            "the next scans do not find them (arched corridor, 5 seeds, nn, loops off: 66 "
            "duplicate features per run and recall 0.951 with the observed features only, "
            "6.8 and 0.982 with these); with laser odometry it was not better (Intel 910 "
            "0.0174 against 0.0167 m) and the loop world's laser-odometry test ended at "
            "0.44 m instead of below 0.2 m")
    landmark_kernel: str = param(
        "none", unit="", choices=LANDMARK_KERNELS,
        doc="robust kernel of the corner-association factors; none by default: at a "
            "revisit the right re-observations carry the drift as residual and a kernel "
            "turns them down (loop world, seed 7, laser odometry: final ATE 0.078 m plain, "
            "0.118 m Huber 10σ, 0.263 m Huber 3σ, 0.386 m Cauchy 3σ)")
    landmark_kernel_scale: float = param(
        3.0, unit="sigma", min=0.1,
        doc="the kernel's threshold on a corner factor's Mahalanobis residual")
    corner_floor_xy: float = param(
        0.0, unit="m", min=0.0,
        doc="standard deviation added in quadrature to a corner factor's x and y, online "
            "and in the final solve; off: online it changes the loop decisions (whole Intel "
            "log, 0.015 m with corner_floor_phi 0.02: 66 more loops accepted, one late "
            "revisit bent, relations 0.117 ± 0.420 m against 0.0201 m; Intel 910 0.0159 m) "
            "— final_corner_floor_* weighs the final solve alone")
    corner_floor_phi: float = param(
        0.0, unit="rad", min=0.0,
        doc="standard deviation added in quadrature to a corner factor's bisector "
            "direction, online and in the final solve")
    final_corner_floor: str = param(
        "auto", unit="", choices=("auto", "on", "off"),
        doc="whether final_corner_floor_* apply; 'auto': on real logs, off on simulated "
            "ones, whose readings carry independent noise only (no error a wall's points "
            "share, so the floor would only discard information: square room, nn, paper "
            "noise, seed 2, final ATE 4.9 mm without it, 7.3 mm with it)")
    final_corner_floor_xy: float = param(
        0.01, unit="m", min=0.0,
        doc="standard deviation added in quadrature to every corner factor's x and y in "
            "the final solve only (the online graph and its loop and association decisions "
            "unchanged). A corner's covariance comes from its two line fits with independent "
            "range noise, so it shrinks with the walls' points; the part of the error they "
            "share (a range bias, a wall that is not flat) does not, and it repeats in every "
            "scan that sees the corner from about the same place, yet each scan's factor "
            "counts it again. The floor is the range noise of one reading (1 cm, the SICK "
            "and near URG-04LX σ of the segmentation's noise models). Relations, final, "
            "0 → this floor (with final_corner_floor_phi): Intel 910 0.0174 → 0.0164 m, "
            "MIT CSAIL 0.0347 → 0.0343 m, Freiburg 079 0.0383 → 0.0359 m, whole Intel "
            "0.0201 → 0.0187 m (0.34 → 0.30°). 0.02 m and 0.05 rad were better still on all four "
            "(0.0164, 0.0341, 0.0352, 0.0176 m) but have no such derivation; 0 = off")
    final_corner_floor_phi: float = param(
        0.014, unit="rad", min=0.0,
        doc="... and to its bisector direction: that 1 cm at the two ends of a 1 m wall, "
            "independently (√2 · 0.01 m / 1 m)")
    relinearize_threshold: float = param(
        0.01, unit="m or rad", min=1e-6,
        doc="iSAM2 relinearizes a variable whose update exceeds this")
    relinearize_skip: int = param(
        1, unit="updates", min=1,
        doc="iSAM2 checks for variables to relinearize every this many updates (a loop's "
            "updates always do). 10, GTSAM's default, makes the whole Intel log's updates "
            "4x cheaper (replayed: 0.62 against 2.30 ms median, estimates within 3.5 mm) "
            "but MIT CSAIL then misses its end-of-run closure (relations 0.367 against "
            "0.038 m): every update checks")
    update_every: int = param(
        1, unit="scans", min=1,
        doc="one iSAM2 update per this many plain steps (their factors wait and go in "
            "together; the EKF is re-anchored from the graph at each update; a loop, a "
            "fix, a second map segment or any read of the graph updates at once). 1: with 5 "
            "the back end's CPU halves (MIT CSAIL 5.7 -> 2.4 s; replaying the whole Intel "
            "log's graph 79 -> 35 s), but the EKF re-anchored only every fifth step "
            "associates worse: Intel 910 0.0190 against 0.0174 m, MIT CSAIL 0.0383 against "
            "0.0347 m, its perturbed copies 1 and 2 0.070 and 0.073 against 0.032 and "
            "0.036 m")
    partial_relinearization_check: bool = param(
        False, unit="",
        doc="iSAM2 looks for variables to relinearize only below the cliques whose "
            "variables moved (GTSAM's enablePartialRelinearizationCheck) instead of in the "
            "whole tree at every update. Off: replaying the whole Intel log's graph it costs "
            "42.5 s of CPU against 79.4 s, but in the runs MIT CSAIL ends at 0.0722 m "
            "against 0.0347 m and its first perturbed copy at 0.186 against 0.032 m "
            "(variables left unrelinearized deep in the tree; Intel 910 0.0172 against "
            "0.0174 m)")
    loop_iterations: int = param(
        3, unit="updates", min=0,
        doc="extra iSAM2 iterations after a loop factor (a metre-sized correction is not "
            "linear enough for one Gauss-Newton step)")
    final_solve: bool = param(
        True, unit="",
        doc="a batch Levenberg-Marquardt solve of the whole graph at the end of the run; "
            "kept only when it lowers the graph's cost")
    retract_chi2: float = param(
        16.27, unit="chi2(3)", min=0.0,
        doc="after the final solve a corner factor whose squared Mahalanobis residual "
            "exceeds this is removed and the graph solved again: its association is "
            "'retracted' in associations.csv (χ²(3) at 0.999; 0 = never)")
    final_max_iterations: int = param(
        100, unit="iterations", min=1, doc="iterations of the final batch solve")
    prior_sigma: float = param(
        1e-4, unit="m and rad", min=1e-9,
        doc="standard deviation of the prior that holds the first pose (the world frame)")

    segments: bool = param(
        True, unit="",
        doc="a tracking loss (tracking.*) starts a new map segment: no motion factor across "
            "the loss, a weak prior on the new segment's first pose, the EKF's robot "
            "covariance inflated; loops, re-observed features or fixes join the segments "
            "(segments.csv)")
    segment_wheel_tracked: bool = param(
        False, unit="",
        doc="also start a segment when the laser odometry failed while the wheel odometry "
            "went on (off: the loss is reported, the chain goes on with the wheels' motion "
            "and the failure covariance the laser odometry gives it — Freiburg 079: laser "
            "odometry failing at scan 4146 split off a segment that never rejoined, "
            "relations 0.164 m)")
    segment_prior_xy: float = param(
        100.0, unit="m", min=1e-3,
        doc="standard deviation of the weak prior that holds a new segment's first pose (it "
            "keeps the graph determinate; a join overrides it)")
    segment_prior_theta: float = param(
        3.0, unit="rad", min=1e-3, doc="its heading's standard deviation")
    loss_inflation_xy: float = param(
        0.3, unit="m", min=0.0,
        doc="at a tracking loss this standard deviation is added to the EKF's robot x and y "
            "(the dead-reckoned pose is that much less sure); more admits aliases: 1 m made "
            "a 4 s blackout in the arched corridor match arches one bay back (ATE 1.2 m "
            "against 0.03 m)")
    loss_inflation_theta: float = param(
        0.2, unit="rad", min=0.0, doc="... and this to its heading")
    bridge_gaps: bool = param(
        False, unit="",
        doc="a scan gap the wheel odometry went on through keeps its dead-reckoned motion as "
            "a factor, its covariance grown by loss_inflation_*: the new segment starts tied "
            "to the old one ('odometry'; arched corridor, 10 s blackout, fixes only in the "
            "first and last 20 %: final ATE 0.12 m bridged, 1.25 m not); off: no motion "
            "factor across any loss")
    relocalise_scans: int = param(
        0, unit="scans", min=0,
        doc="the first this many scans of a new segment are each registered against the "
            "older segments' dense map until two finds agree (a loop factor then joins "
            "them: 'relocalised'); 0 = off, the default: in the arched corridor's kidnaps "
            "every find was refused as ambiguous or, once accepted, wrong (two bays of "
            "arches back, the same over two scans); 10 is a reasonable value where places "
            "are distinct")
    relocalise_xy: float = param(
        3.0, unit="m", min=0.0,
        doc="half width of that search around the dead-reckoned pose (the loop closer's "
            "correlative search and acceptance tests; not a global search)")
    relocalise_theta: float = param(
        1.0, unit="rad", min=0.0, doc="... and of its headings")
    relocalise_agreement_xy: float = param(
        0.1, unit="m", min=0.0,
        doc="a relocalisation is taken only when two finds agree with the segment's own "
            "motion between them to this ...")
    relocalise_agreement_theta: float = param(
        0.035, unit="rad", min=0.0, doc="... and this (a single find in the arched "
                                         "corridor's arches fitted one bay back)")
    relocalise_max_range: float = param(
        10.0, unit="m", min=0.0,
        doc="only the scan's points within this range are registered (the search's field "
            "covers what they reach: on the Freiburg campus an attempt with every point "
            "took 1.2 s of CPU; 0 = all)")
    relocalise_search: str = param(
        "global", unit="", choices=("window", "global"),
        doc="'window': each scan is searched within relocalise_xy / relocalise_theta of the "
            "dead-reckoned pose; 'global': after a kidnap (where dead reckoning says nothing) "
            "place recognition without a prior — every relocalise_global_stride-th scan is "
            "searched over the bounding box of the older segments' poses at every heading "
            "(vorslam.relocalise.relocalise_global) — and the window after other losses "
            "(searched globally, all three loop-world blackouts joined 21 m off: the first "
            "corner, unmapped, found in the start corner). The default: in the simulated "
            "kidnaps (3 seeds × 3 worlds × 2 kidnaps) global relocalised 2 at the true place "
            "and no other, the window made 1 wrong join (arched corridor); used only when "
            "relocalise_scans > 0")
    relocalise_global_stride: int = param(
        5, unit="scans", min=1,
        doc="a global search is attempted on every this-many-th pose of the segment (two "
            "finds that agree, this many scans apart, join it)")
    relocalise_global_resolution: float = param(
        0.1, unit="m", min=0.01,
        doc="cell (and likelihood width) of the global search's coarse field")
    relocalise_global_angle_step: float = param(
        0.035, unit="rad", min=0.001, doc="heading step of its coarse search (2°)")
    relocalise_global_margin: float = param(
        1.0, unit="m", min=0.0,
        doc="the coarse window is the bounding box of the older segments' poses grown by this")
    relocalise_global_context: float = param(
        6.0, unit="m", min=0.0,
        doc="the global search places the scan together with the new segment's own map "
            "within this distance of the robot (a wider view is less often alike "
            "elsewhere; ICP registers the scan alone); 0 = the scan alone")
    relocalise_global_candidates: int = param(
        4, unit="peaks", min=2,
        doc="coarse peaks refined by the fine search: the best and its distinct rivals, the "
            "ambiguity test's competitors")
    relocalise_global_min_score: float = param(
        0.4, unit="", min=0.0, max=1.0,
        doc="coarse peaks scoring below this (mean likelihood) are not sought")
    relocalise_global_max_cells: int = param(
        20_000_000, unit="cells × headings", min=1,
        doc="a coarse window of more cells × headings is searched at a coarser cell, so that "
            "an attempt's cost stays bounded on a large map")
    relocalise_global_consistency_xy: float = param(
        1.0, unit="m", min=0.0,
        doc="every unambiguous place a global search gave the segment (also those ICP then "
            "refused) must agree with the segment's own motion to this ...: a find that "
            "contradicts an earlier one is refused (office floor: a second session, its first "
            "finds true but refused by ICP on a sparse map, later joined 13.6 m off, turned "
            "180°, at a look-alike corridor)")
    relocalise_global_consistency_theta: float = param(
        0.2, unit="rad", min=0.0, doc="... and this")
    relocalise_session_scans: int = param(
        50, unit="scans", min=0,
        doc="a continued map's new session (vorslam run LOG --map STATE) searches the saved "
            "map globally over its first this many scans, whatever relocalise_scans and "
            "relocalise_search say (0: as a segment after any loss)")

    fuse_segments: bool = param(
        True, unit="",
        doc="once map segments are joined, the features a newer segment mapped again that "
            "an older one of its component has are fused (vorslam.backend.fusion): paired "
            "by the joint-compatibility test on the graph's joint marginal, same kind and "
            "opening angle, dense maps passing the shape check; an identity factor ties the "
            "two landmarks, the newer leaves the filter, its local map goes to the older "
            "(summary.json counts.fused, associations.csv reason fused_into:ID)")
    fuse_within_segment: bool = param(
        False, unit="",
        doc="also fuse two features of one segment that are one corner (a corner mapped "
            "again a few scans after it was first mapped; with fuse_segments). Off by "
            "default: in the tracking study it fused 18 such pairs, none wrong, without "
            "moving the ATE, and on Intel 910 (9 fusions, before fuse_unique) the final "
            "error went from 0.01674 to 0.01699 m")
    fuse_gate_probability: float = param(
        0.99, unit="", min=0.5, max=0.999999,
        doc="χ² probability of the fusion's individual and joint gates")
    fuse_max_distance: float = param(
        3.0, unit="m", min=0.0,
        doc="landmarks farther apart than this in the graph's estimate are never fused "
            "(and not brought into the joint marginal)")
    fuse_unique: bool = param(
        True, unit="",
        doc="an attempt's pairing is refused when another, in which no feature keeps its "
            "partner, pairs as many (a periodic place the uncertainty cannot tell apart: "
            "arches a bay apart)")
    fuse_max_landmarks: int = param(
        80, unit="landmarks", min=2,
        doc="at most this many landmarks (the nearest pairs first) go into one attempt's "
            "joint marginal, which grows as its square")
    fuse_interval: int = param(
        10, unit="scans", min=1,
        doc="while a joined component has segments, fusion is tried again every this many "
            "scans (the join's estimate improves as fixes come in); also at the join and "
            "before the final solve")
    fuse_sigma_xy: float = param(
        0.01, unit="m", min=1e-6, doc="standard deviation of a fusion factor's x and y")
    fuse_sigma_phi: float = param(
        0.01, unit="rad", min=1e-6, doc="... and of its bisector direction")
    fuse_reject_chi2: float = param(
        16.27, unit="chi2(3)", min=0.0,
        doc="a fusion factor left with a squared Mahalanobis residual above this after its "
            "solve is removed and the two features stay apart (χ²(3) at 0.999)")
    fuse_kernel: str = param(
        "none", unit="", choices=LANDMARK_KERNELS,
        doc="robust kernel of the fusion factors; none by default: a fusion is added while "
            "its two landmarks are still apart (a join's error), and a kernel of the tight "
            "factor turned the right ones down (every fusion of a corridor run was left "
            "above the χ² gate with Cauchy 3σ); fuse_reject_chi2 removes wrong ones")
    fuse_kernel_scale: float = param(
        3.0, unit="sigma", min=0.1, doc="its threshold on the factor's Mahalanobis residual")

    # The paper's method is the EKF alone.
    PAPER: ClassVar[dict] = {"kind": "ekf"}

    def __post_init__(self) -> None:
        check_section(self)

"""Parameters of the particle-filter baselines (``--method fastslam2`` / ``ufastslam``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from vorslam.params import param


@dataclass(frozen=True)
class FastSLAMConfig:
    """Particle filters: particles, resampling, association, unscented proposal, ES."""

    particles: int = param(
        40, unit="particles", min=1, max=100000,
        doc="number of particles N (the iterated-UPF paper, docs/method.md ref. 6: FastSLAM "
            "needed 40 where the iterated unscented filter needed 10)")
    resample_threshold: float = param(
        0.6, unit="N", min=0.0, max=1.0,
        doc="resample (systematic) only when N_eff = 1/sum(w^2) drops below this fraction "
            "of N (Li et al. 2008: 0.6; 1 = every step, 0 = never)")
    new_feature_log_likelihood: float = param(
        -5.0, unit="log(1/(m^2 rad))",
        doc="log p0: an observation whose most likely gated feature has a lower "
            "log-likelihood becomes a new feature, and every unmatched observation "
            "multiplies the particle's weight by p0 (FastSLAM's new-feature likelihood); "
            "the association section's gate and descriptor tests apply first. -5 is about a "
            "corner uniform over the sensor's view (8 m x 8 m x 2 pi: log 1/400 = -6); on "
            "the corridor -10 and -5 gave the same runs, 0 and above more duplicates")
    distinct_test: bool = param(
        True, unit="",
        doc="a would-be new feature must also pass the position-only distinctness test of "
            "docs/method.md step 8 against the particle's features (else it is rejected)")
    data_association: str = param(
        "ml", unit="", choices=("ml", "oracle"),
        doc="'ml': per-particle maximum likelihood; 'oracle': simulator truth (tests only; "
            "the run must be given an oracle)")
    candidate_radius: float = param(
        1.5, unit="m", min=0.1,
        doc="features farther than this (plus the particles' spread) from every observed "
            "corner are not considered for association (a cheap prefilter before the gate)")
    process_noise_scale: float = param(
        1.0, unit="", min=0.0,
        doc="the motion model's standard deviations (ekf section or laser odometry) are "
            "multiplied by this for the particles' prediction")
    observation_noise_scale: float = param(
        1.0, unit="", min=0.0,
        doc="the corners' standard deviations are multiplied by this (> 1 flattens the "
            "likelihood when few particles must cover a peaked posterior)")
    alpha: float = param(
        1.0, unit="", min=1e-4, max=10.0,
        doc="unscented transform: spread of the sigma points (lambda = alpha^2 (L + kappa) "
            "- L)")
    beta: float = param(
        2.0, unit="", min=0.0,
        doc="unscented transform: prior knowledge of the distribution (2 = Gaussian)")
    kappa: float = param(
        0.0, unit="", min=0.0,
        doc="unscented transform: secondary spread parameter (0 = 3 - L for the 3-D pose)")
    proposal_iterations: int = param(
        3, unit="iterations", min=1, max=50,
        doc="ufastslam: iterations of the sigma-point measurement update of the proposal "
            "(the iterated update of docs/method.md ref. 6; 1 = the plain unscented "
            "proposal). fastslam2 "
            "linearises once (Montemerlo's FastSLAM 2.0)")
    evolution: bool = param(
        False, unit="",
        doc="after each resampling, move particles by the evolution strategy of Li et al. 2008 "
            "(crossover and mutation of poses, accepted by their likelihood)")
    crossover_p1: float = param(
        0.85, unit="", min=0.0, max=1.0,
        doc="ES: crossover probability of pairs below the mean fitness (Li et al. 2008, eq. 19)")
    crossover_p2: float = param(
        0.65, unit="", min=0.0, max=1.0,
        doc="ES: crossover probability of the fittest pair (Li et al. 2008, eq. 19)")
    mutation_p1: float = param(
        0.1, unit="", min=0.0, max=1.0,
        doc="ES: mutation probability p_m1 of Li et al. 2008, eq. 19")
    mutation_p2: float = param(
        0.001, unit="", min=0.0, max=1.0,
        doc="ES: mutation probability p_m2 of Li et al. 2008, eq. 19 (lost in the paper's text; "
            "the adaptive-GA value)")
    evolution_sigma_xy: float = param(
        0.01, unit="m", min=0.0,
        doc="ES: std of the position noise of crossover and mutation")
    evolution_sigma_theta: float = param(
        math.radians(0.5), unit="rad", min=0.0,
        doc="ES: std of the heading noise of crossover and mutation")
    seed: int = param(
        0, unit="", min=0,
        doc="seed of the filter's own random generator (sampling, resampling, ES): the "
            "same seed gives the same run")

    PAPER = {}


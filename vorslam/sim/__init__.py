"""Simulation: world files, ray-cast laser, odometry noise, ground truth.

The public API (docs/method.md section 5; ``vorslam simulate`` is a thin wrapper over it)::

    world = load_world("data/worlds/arched_corridor.geojson")
    run = simulate(world, np.random.default_rng(1))      # in memory: poses, odometry, scans
    write_simulation(run, "out")                          # log.clf, groundtruth.tum, corners.csv
    simulate(world, 1, blackouts=[TimeWindow(15, 10)],    # disturbances for tracking tests
             kidnaps=[Kidnap(75, (2.0, 0.0, 0.785))], fixes=FixModel(rate=1.0, sigma=0.5))
"""

from vorslam.sim.corners import TrueCorners, true_corners
from vorslam.sim.laser import LaserModel, cast_rays, scan_ranges
from vorslam.sim.motion import NOISE_PROFILES, OdometryNoise, odometry_noise, true_poses
from vorslam.sim.simulate import (
    SCAN_PERIOD,
    FixModel,
    Kidnap,
    Simulation,
    TimeWindow,
    simulate,
    write_simulation,
)
from vorslam.sim.world import World, load_world, world_from_geojson

__all__ = [
    "NOISE_PROFILES", "SCAN_PERIOD", "FixModel", "Kidnap", "LaserModel", "OdometryNoise",
    "Simulation", "TimeWindow", "TrueCorners", "World", "cast_rays", "load_world",
    "odometry_noise", "scan_ranges", "simulate", "true_corners", "true_poses",
    "world_from_geojson", "write_simulation",
]

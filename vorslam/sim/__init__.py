"""Simulation: world files, ray-cast laser, odometry noise, ground truth."""

"""An association-accuracy experiment on a world of your own.

    python examples/custom_world_association.py [--seeds 3] [--steps 200]

Builds a world in code (a corridor with evenly spaced pillars: look-alike corners),
writes it as a world file, simulates it with several seeds, runs the methods nn, jcbb and
vorslam on each log and prints their association precision, recall and ATE.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

import vorslam


def pillared_corridor(length: float = 30.0, width: float = 3.0, pitch: float = 2.0) -> dict:
    """A GeoJSON world (docs/method.md section 5): two walls, square pillars along one of them."""
    half = width / 2
    walls = [
        {"type": "Feature", "properties": {"role": "wall"},
         "geometry": {"type": "Polygon", "coordinates": [[
             [-1, half], [length + 1, half], [length + 1, half + 0.3], [-1, half + 0.3],
             [-1, half]]]}},
        {"type": "Feature", "properties": {"role": "wall"},
         "geometry": {"type": "Polygon", "coordinates": [[
             [-1, -half - 0.3], [length + 1, -half - 0.3], [length + 1, -half],
             [-1, -half], [-1, -half - 0.3]]]}},
        {"type": "Feature", "properties": {"role": "wall"},
         "geometry": {"type": "Polygon", "coordinates": [[
             [-1, -half - 0.3], [-0.7, -half - 0.3], [-0.7, half + 0.3], [-1, half + 0.3],
             [-1, -half - 0.3]]]}},
    ]
    for x in np.arange(pitch, length, pitch):
        walls.append({"type": "Feature", "properties": {"role": "wall"},
                      "geometry": {"type": "Polygon", "coordinates": [[
                          [x, half - 0.25], [x + 0.3, half - 0.25], [x + 0.3, half + 0.01],
                          [x, half + 0.01], [x, half - 0.25]]]}})
    path = {"type": "Feature", "properties": {"role": "path", "speed": 0.15},
            "geometry": {"type": "LineString", "coordinates": [[0.0, -0.3], [length - 1, -0.3]]}}
    return {"type": "FeatureCollection", "features": [*walls, path]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--noise", default="paper")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        world_file = tmp / "pillars.geojson"
        world_file.write_text(json.dumps(pillared_corridor()))
        world = vorslam.load_world(world_file)
        print(f"world: {len(world.corners)} true corners")
        print("| method | seed | precision | recall | wrong | ATE m |")
        print("|---|---|---|---|---|---|")
        for seed in range(args.seeds):
            sim_dir = tmp / f"sim{seed}"
            vorslam.write_simulation(
                vorslam.simulate(world, seed, steps=args.steps, noise=args.noise), sim_dir)
            for method in ("nn", "jcbb", "vorslam"):
                config = vorslam.with_overrides(vorslam.preset("default"),
                                                {"pipeline.method": method})
                run_dir = tmp / f"run{seed}-{method}"
                vorslam.run_log(sim_dir / "log.clf", run_dir, config)
                report = vorslam.evaluate_run_truth(run_dir, sim_dir).as_dict()
                a = report["association"]
                print(f"| {method} | {seed} | {a['precision']:.3f} | {a['recall']:.3f} | "
                      f"{a['wrong_accepted']} | {report['trajectory']['ate_rmse_m']:.3f} |")


if __name__ == "__main__":
    main()

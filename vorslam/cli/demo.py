"""``vorslam demo``: a guided tour on the simulated arched corridor.

The demo is a list of stages run in order on one shared :class:`DemoRun`; each stage does
its work, records what it wrote, and returns the lines to print. Later stages (the SLAM run,
its evaluation and figures) are appended to :data:`STAGES`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

WORLD = "arched_corridor"
SEED = 1
SCAN_TO_DRAW = 100


@dataclass
class DemoRun:
    """What the stages share: the output folder, and what earlier stages produced."""

    out_dir: Path
    seed: int = SEED
    results: dict[str, Any] = field(default_factory=dict)
    written: list[Path] = field(default_factory=list)


def simulate_stage(run: DemoRun) -> list[str]:
    """Simulate the arched corridor and write the log and ground truth to ``DIR/sim``."""
    from vorslam.sim.simulate import simulate, write_simulation
    from vorslam.sim.worlds import standard_world

    world = standard_world(WORLD)
    simulation = simulate(world, run.seed)
    sim_dir = run.out_dir / "sim"
    paths = write_simulation(simulation, sim_dir)
    run.results["world"] = world
    run.results["simulation"] = simulation
    run.results["sim_dir"] = sim_dir
    run.written += list(paths.values())
    return [f"simulated {len(simulation)} scans in {world.name} "
            f"({simulation.distance_driven:.1f} m, {len(world.corners)} true corners, "
            f"seed {run.seed}) -> {sim_dir}/"]


def figure_stage(run: DemoRun) -> list[str]:
    """Draw the world, true and odometry paths, true corners and one scan to ``demo.png``."""
    from vorslam.plot.world import save_simulation_figure

    path = save_simulation_figure(run.results["simulation"], run.out_dir / "demo.png",
                                  scan_index=SCAN_TO_DRAW)
    run.written.append(path)
    return [f"drew the world, the paths, the true corners and scan {SCAN_TO_DRAW} -> {path}"]


STAGES: list[tuple[str, Callable[[DemoRun], list[str]]]] = [
    ("simulate", simulate_stage),
    ("figure", figure_stage),
]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo", help="simulate the arched corridor and draw it (a guided tour)",
        description="Simulate the arched corridor (seed 1), write the log and its ground "
                    "truth to DIR/sim/, and draw DIR/demo.png.")
    parser.add_argument("-o", "--output", default="demo_out", metavar="DIR",
                        help="output folder (default: demo_out)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    demo = DemoRun(out_dir=Path(args.output))
    demo.out_dir.mkdir(parents=True, exist_ok=True)
    for name, stage in STAGES:
        for line in stage(demo):
            print(f"[{name}] {line}")
    print(f"results in {demo.out_dir}/")
    return 0

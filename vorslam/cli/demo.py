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
    steps: int | None = None
    results: dict[str, Any] = field(default_factory=dict)
    written: list[Path] = field(default_factory=list)


def simulate_stage(run: DemoRun) -> list[str]:
    """Simulate the arched corridor and write the log and ground truth to ``DIR/sim``."""
    from vorslam.sim.simulate import simulate, write_simulation
    from vorslam.sim.worlds import standard_world

    world = standard_world(WORLD)
    simulation = simulate(world, run.seed, steps=run.steps)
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


def slam_stage(run: DemoRun) -> list[str]:
    """Run the full method (vorslam: joint compatibility with shape checks, deferred
    decisions, local maps) on the simulated log."""
    from vorslam.config import preset
    from vorslam.runner import run_log

    run_dir = run.out_dir / "run"
    result = run_log(run.results["sim_dir"] / "log.clf", run_dir, preset("default"))
    run.results["run_dir"] = run_dir
    summary = result.summary
    return [f"ran vorslam over {summary['scans']} scans: {summary['features']} features, "
            f"{summary['wall_time_s']:.1f} s -> {run_dir}/"]


def evaluate_stage(run: DemoRun) -> list[str]:
    """Evaluate the run against the simulation's truth (also written to eval.json)."""
    from vorslam.cli.eval import evaluate_run_truth
    from vorslam.io.results import atomic_write_json

    report = evaluate_run_truth(run.results["run_dir"], run.results["sim_dir"]).as_dict()
    atomic_write_json(run.results["run_dir"] / "eval.json", {"truth": report})
    t, a = report["trajectory"], report["association"]
    nees = report.get("consistency", {}).get("nees_mean")
    return [f"trajectory error (ATE, trajectory.tum) {t['ate_rmse_m']:.3f} m, last pose "
            f"{t['final_error_m']:.3f} m off"
            + (f", robot NEES {nees:.2f} (3 expected)" if nees is not None else ""),
            f"associations: {a['accepted']} accepted, {a['wrong_accepted']} wrong, "
            f"{a['deferred']} deferred, precision {a['precision']:.4f}, "
            f"recall {a['recall']:.4f}, {a['duplicate_features']} duplicate features",
            f"NN proposed {a['nn_wrong']} wrong pairs: "
            f"{len(a['nn_wrong_accepted_steps'])} steps with one accepted, "
            f"{len(a['nn_wrong_deferred_steps'])} deferred, "
            f"{len(a['nn_wrong_retracted_steps'])} retracted by the final solve, "
            f"{len(a['nn_wrong_caught_steps'])} caught by the checks"]


def partition_stage(run: DemoRun) -> list[str]:
    """Draw the Voronoi partition with the local maps, and the paper's Fig. 7."""
    from vorslam.cli.plot import vsvb
    from vorslam.io.runs import read_run_maps, read_sim_truth
    from vorslam.plot.partition import partition_figure, save_figure

    run_dir, sim_dir = run.results["run_dir"], run.results["sim_dir"]
    figure = partition_figure(read_run_maps(run_dir), read_sim_truth(sim_dir))
    written = save_figure(figure, [run.out_dir / "partition.png"])
    written += save_figure(vsvb(run_dir, str(sim_dir)), [run.out_dir / "vsvb.png"])
    run.written += written
    return [f"drew the Voronoi partition -> {written[0]}",
            f"drew VS/VB over the steps (the paper's Fig. 7, NN's wrong pairs marked "
            f"accepted / deferred / caught) -> {written[1]}"]


STAGES: list[tuple[str, Callable[[DemoRun], list[str]]]] = [
    ("simulate", simulate_stage),
    ("figure", figure_stage),
    ("slam", slam_stage),
    ("evaluate", evaluate_stage),
    ("plots", partition_stage),
]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo", help="the whole system on the simulated arched corridor (a guided tour)",
        description="Simulate the arched corridor (seed 1) into DIR/sim/, draw it "
                    "(DIR/demo.png), run the full method on it (DIR/run/), evaluate it "
                    "against the truth and draw the Voronoi partition (DIR/partition.png) and "
                    "the VS/VB curves of the paper's Fig. 7 (DIR/vsvb.png).")
    parser.add_argument("-o", "--output", default="demo_out", metavar="DIR",
                        help="output folder (default: demo_out)")
    parser.add_argument("--steps", type=int, metavar="N",
                        help="simulate only N scans (default: the whole path, 516 scans)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    demo = DemoRun(out_dir=Path(args.output), steps=args.steps)
    demo.out_dir.mkdir(parents=True, exist_ok=True)
    for name, stage in STAGES:
        for line in stage(demo):
            print(f"[{name}] {line}")
    print(f"results in {demo.out_dir}/")
    return 0

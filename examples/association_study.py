"""Association study, part 2: the accuracy tables from a batch of
``examples/association_study.toml``.

    vorslam batch examples/association_study.toml -o out/association
    python examples/association_study.py out/association

Per world, odometry-noise profile and method: wrong associations accepted (total and
worst seed), precision, recall, unknown checks, duplicate features, ATE, final pose error
and ms per step (mean and worst seed). Writes ``DIR/association_tables.md``.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np


def load(batch_dir: Path) -> list[dict]:
    """The batch's finished jobs with their association counts from eval.json."""
    with (batch_dir / "results.csv").open(newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r["status"] == "ok"]
    for row in rows:
        report = batch_dir / row["job_id"] / "eval.json"
        association = {}
        if report.is_file():
            association = json.loads(report.read_text()).get("truth", {}).get("association", {})
        row["unknown_checks"] = association.get("unknown_checks", np.nan)
    return rows


def number(row: dict, key: str) -> float:
    try:
        return float(row[key])
    except (KeyError, TypeError, ValueError):
        return float("nan")


def tables(rows: list[dict]) -> str:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in rows:
        label = row["method"] if row["variant"] in ("", "default") else \
            f"{row['method']} ({row['variant']} config)"
        groups[(row["world"], row["noise"], label)].append(row)
    out = []
    for world in sorted({k[0] for k in groups}):
        for noise in sorted({k[1] for k in groups if k[0] == world}):
            out.append(f"\n#### {world}, odometry noise `{noise}`\n")
            out.append("| method | seeds | wrong accepted (total / worst seed) | precision "
                       "(mean / worst) | recall (mean / worst) | unknown checks | duplicate "
                       "features | ATE m (mean / worst) | final error m (mean / worst) | "
                       "ms per step |")
            out.append("|---|---|---|---|---|---|---|---|---|---|")
            for (w, n, label), members in sorted(groups.items()):
                if w != world or n != noise:
                    continue
                wrong = np.array([number(r, "assoc_wrong") for r in members])
                precision = np.array([number(r, "assoc_precision") for r in members])
                recall = np.array([number(r, "assoc_recall") for r in members])
                unknown = np.array([number(r, "unknown_checks") for r in members])
                duplicates = np.array([number(r, "assoc_duplicates") for r in members])
                ate = np.array([number(r, "ate_rmse_m") for r in members])
                final = np.array([number(r, "final_error_m") for r in members])
                ms = np.array([number(r, "ms_per_step") for r in members])
                out.append(
                    f"| {label} | {len(members)} | {int(np.nansum(wrong))} / "
                    f"{int(np.nanmax(wrong))} | {np.nanmean(precision):.4f} / "
                    f"{np.nanmin(precision):.4f} | {np.nanmean(recall):.4f} / "
                    f"{np.nanmin(recall):.4f} | {np.nanmean(unknown):.1f} | "
                    f"{np.nanmean(duplicates):.1f} | {np.nanmean(ate):.3f} / "
                    f"{np.nanmax(ate):.3f} | {np.nanmean(final):.3f} / {np.nanmax(final):.3f} | "
                    f"{np.nanmedian(ms):.1f} |")
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("batch_dir", type=Path)
    args = parser.parse_args()
    text = tables(load(args.batch_dir))
    (args.batch_dir / "association_tables.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()

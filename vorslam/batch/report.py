"""The results of a batch: ``results.csv`` (one row per job) and ``results.md`` (counts,
means over seeds per configuration, failures), both rewritten atomically as jobs finish."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vorslam.batch.plan import Plan

PARAM_COLUMNS = ("job_id", "input", "world", "seed", "noise", "steps", "log", "method",
                 "variant")
STATUS_COLUMNS = ("status", "error", "reused")
METRIC_COLUMNS = (
    "scans", "features", "ate_rmse_m", "ate_max_m", "final_error_m",
    "final_heading_error_deg", "nees_mean", "nees_inside_95", "assoc_precision",
    "assoc_recall", "assoc_accepted", "assoc_wrong", "assoc_duplicates",
    "assoc_right_but_rejected", "nn_wrong", "rel_used", "rel_trans_mean_m", "rel_trans_std_m",
    "rel_rot_mean_deg", "rel_rot_std_deg", "ref_ate_rmse_m", "ref_final_error_m",
)
"""Columns that depend only on the job's parameters: equal whichever worker ran the job."""
RESOURCE_COLUMNS = ("ms_per_step", "run_wall_s", "job_wall_s", "job_cpu_s", "peak_memory_mb",
                    "worker")
"""Columns that measure the machine (time, memory, where it ran)."""

# What results.md averages over seeds, with its heading.
SUMMARY_METRICS = (
    ("ate_rmse_m", "ATE m"), ("final_error_m", "final m"), ("nees_mean", "NEES"),
    ("assoc_precision", "precision"), ("assoc_recall", "recall"), ("assoc_wrong", "wrong"),
    ("assoc_duplicates", "dupl."), ("rel_trans_mean_m", "rel. m"),
    ("rel_rot_mean_deg", "rel. deg"), ("ref_ate_rmse_m", "ref. ATE m"),
    ("ms_per_step", "ms/step"), ("peak_memory_mb", "peak MB"),
)


def columns(plan: Plan) -> list[str]:
    """The columns of ``results.csv``: parameters, grid keys, status, metrics, resources."""
    return [*PARAM_COLUMNS, *plan.grid_keys, *STATUS_COLUMNS, *METRIC_COLUMNS,
            *RESOURCE_COLUMNS]


def cell(value: Any) -> str:
    """A value as CSV text: floats with all their digits, None and NaN empty."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "" if math.isnan(value) else repr(value)
    return str(value)


def results_csv_text(plan: Plan, rows: Sequence[dict[str, Any]]) -> str:
    """``results.csv`` as text (header line, then one line per row)."""
    names = columns(plan)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(names)
    for row in rows:
        writer.writerow([cell(row.get(name)) for name in names])
    return buffer.getvalue()


def read_results_csv(path: str | Path) -> list[dict[str, str]]:
    """``results.csv`` as a list of ``{column: text}`` rows."""
    with open(path, encoding="utf-8", newline="") as handle:
        return list(csv.DictReader(handle))


def _number(value: Any) -> float | None:
    if value is None or value == "" or isinstance(value, bool):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(number) else number


def _mean_std(values: list[float]) -> str:
    if not values:
        return ""
    mean = sum(values) / len(values)
    if len(values) == 1:
        return f"{mean:.4g}"
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1))
    return f"{mean:.4g} ± {std:.2g}"


def results_md_text(plan: Plan, rows: Sequence[dict[str, Any]], *, state: str,
                    elapsed_s: float) -> str:
    """``results.md``: counts, per-configuration means ± std over seeds, failures."""
    count = {status: sum(1 for r in rows if r.get("status") == status)
             for status in ("ok", "failed", "not run")}
    reused = sum(1 for r in rows if r.get("reused") is True)
    lines = [f"# Batch `{plan.name}`", "",
             f"Plan `{plan.path}`: {len(rows)} jobs — {count['ok']} ok ({reused} from an "
             f"earlier run), {count['failed']} failed, {count['not run']} not run; "
             f"{state}, {elapsed_s:.1f} s. Every job's row is in `results.csv`; its files "
             "are in its folder.", ""]
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        if row.get("status") != "ok":
            continue
        key = (row.get("input"), row.get("noise"), row.get("method"), row.get("variant"),
               *(row.get(k) for k in plan.grid_keys))
        groups.setdefault(key, []).append(row)
    shown = [(name, title) for name, title in SUMMARY_METRICS
             if any(_number(r.get(name)) is not None for r in rows)]
    if groups:
        heads = ["input", "noise", "method", "variant", *plan.grid_keys, "runs",
                 *(title for _, title in shown)]
        keep = [k for k, head in enumerate(heads[:4 + len(plan.grid_keys)])
                if any(key[k] not in (None, "") for key in groups)]
        keep += list(range(4 + len(plan.grid_keys), len(heads)))
        lines += ["## Means ± std over seeds (jobs with status ok)", "",
                  "| " + " | ".join(heads[k] for k in keep) + " |",
                  "|" + "---|" * len(keep)]
        for key, members in groups.items():
            values = [cell(v) for v in key] + [str(len(members))]
            for name, _ in shown:
                numbers = [n for n in (_number(r.get(name)) for r in members) if n is not None]
                values.append(_mean_std(numbers))
            lines.append("| " + " | ".join(values[k] for k in keep) + " |")
        lines.append("")
    failed = [r for r in rows if r.get("status") == "failed"]
    if failed:
        lines += ["## Failed jobs", "", "Tracebacks are in each job's `job.json`.", ""]
        for row in failed:
            error = str(row.get("error", "")).replace("\n", " ")
            lines.append(f"- `{row['job_id']}`: {error}")
        lines.append("")
    return "\n".join(lines)

"""Timing figures: per-step cost against map size."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path


def plot_scaling(sizes: Sequence[int], medians_ms: Mapping[str, Sequence[float]],
                 path: str | Path, title: str = "EKF cost per step") -> Path:
    """Log-log plot of median ms per operation against the number of features; saves ``path``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=120)
    ax = fig.add_subplot()
    for name, values in medians_ms.items():
        ax.loglog(sizes, values, "o-", label=name)
    n = list(sizes)
    reference = [medians_ms[next(iter(medians_ms))][-1] * (k / n[-1]) ** 2 for k in n]
    ax.loglog(n, reference, "k:", lw=1, label="∝ n² (reference)")
    ax.set_xlabel("features n")
    ax.set_ylabel("median time per call (ms)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path

"""The paper's Fig. 7: VS and 0.5·VB (and the ICP outlier fraction) over the steps of a
run, with their thresholds, and the steps where NN's proposal was wrong."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure


def per_step_maximum(steps: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The steps ``(K,)`` with a finite value and the largest value ``(K,)`` at each."""
    steps = np.asarray(steps, dtype=int)
    values = np.asarray(values, dtype=float)
    finite = np.isfinite(values)
    if not finite.any():
        return np.zeros(0, dtype=int), np.zeros(0)
    unique, inverse = np.unique(steps[finite], return_inverse=True)
    best = np.full(len(unique), -np.inf)
    np.maximum.at(best, inverse, values[finite])
    return unique, best


# How NN's wrong proposals ended (vorslam eval's nn_wrong_*_steps): colour, marker, label.
OUTCOMES = {
    "accepted": ("tab:red", "v", "NN wrong, accepted (a wrong match)"),
    "deferred": ("tab:orange", "D", "NN wrong, deferred"),
    "retracted": ("tab:brown", "s", "NN wrong, accepted then retracted by the final solve"),
    "caught": ("tab:purple", "o", "NN wrong, caught (rejected or re-paired right)"),
}


def vsvb_figure(steps: np.ndarray, vs: np.ndarray, vb: np.ndarray, icp_outlier: np.ndarray,
                thresholds: dict[str, float], nn_wrong_steps: Sequence[int] = (),
                title: str = "Environment visibility of the proposed pairs",
                outcomes: dict[str, Sequence[int]] | None = None) -> Figure:
    """Fig. 7 of the paper from association rows (all ``(M,)``): per step the largest VS
    (m²) and 0.5·VB (rad) with their thresholds; the ICP outlier fraction on a second
    (right) axis; steps where NN's proposal was wrong shaded, and, with ``outcomes``
    (``accepted``/``deferred``/``retracted``/``caught`` -> steps), marked by what the run
    did with it."""
    fig = Figure(figsize=(10, 4.8), dpi=100)
    ax = fig.add_subplot()
    s_vs, m_vs = per_step_maximum(steps, vs)
    s_vb, m_vb = per_step_maximum(steps, 0.5 * np.asarray(vb, dtype=float))
    ax.plot(s_vs, m_vs, color="0.35", lw=1.0, label="VS (m², left axis)")
    ax.plot(s_vb, m_vb, color="tab:blue", lw=1.0, ls=":", label="0.5·VB (rad, left axis)")
    if "vs_max" in thresholds:
        ax.axhline(thresholds["vs_max"], color="0.35", lw=1, ls="-", alpha=0.6,
                   label=f"VS threshold {thresholds['vs_max']:.2f} m²")
    if "vb_max" in thresholds:
        ax.axhline(0.5 * thresholds["vb_max"], color="tab:blue", lw=1, ls="--", alpha=0.6,
                   label=f"0.5·VB threshold {0.5 * thresholds['vb_max']:.2f} rad")
    wrong = sorted({int(s) for s in nn_wrong_steps}
                   | {int(s) for v in (outcomes or {}).values() for s in v})
    for k, step in enumerate(wrong):
        ax.axvspan(step - 0.5, step + 0.5, color="tab:red", alpha=0.15,
                   label="NN proposal wrong" if k == 0 else None)
    # Outcome markers in a strip above the axes (x in steps, y in axes fractions), so
    # they cover no curve or threshold; a step can hold several outcomes (one per
    # observation), each on its own row.
    strip = ax.get_xaxis_transform()
    for row, (name, (color, marker, label)) in enumerate(OUTCOMES.items()):
        marked = sorted({int(s) for s in (outcomes or {}).get(name, ())})
        if marked:
            ax.plot(marked, np.full(len(marked), 1.025 + 0.04 * row), ls="none",
                    marker=marker, ms=5, color=color, transform=strip, clip_on=False,
                    label=f"{label}: {len(marked)} steps")
    ax.set_xlabel("step")
    ax.set_ylabel("VS (m²), 0.5·VB (rad)")
    ax.set_title(title, pad=28 if outcomes else 6)
    s_icp, m_icp = per_step_maximum(steps, icp_outlier)
    handles, labels = ax.get_legend_handles_labels()
    if len(s_icp):
        green = "tab:green"
        twin = ax.twinx()
        # Points, not a line: the ICP fitness runs only on some steps (where VS/VB does
        # not decide), and a line would draw values across the steps without one.
        twin.plot(s_icp, m_icp, color=green, ls="none", marker=".", ms=3, alpha=0.8,
                  label="ICP outlier fraction (right axis)")
        if "icp_outlier_max" in thresholds:
            value = thresholds["icp_outlier_max"]
            twin.axhline(value, color=green, ls="--", lw=1, alpha=0.6,
                         label=f"ICP outlier threshold {value:.2f} (right axis)")
            # The value where it is read: on the right axis, in its colour.
            twin.annotate(f"{value:.2f}", xy=(1.0, value), xycoords=("axes fraction", "data"),
                          xytext=(4, 0), textcoords="offset points", color=green,
                          va="center", ha="left", fontsize=8)
        twin.set_ylabel("ICP outlier fraction", color=green)
        twin.tick_params(axis="y", colors=green)
        twin.spines["right"].set_color(green)
        twin.set_ylim(0, 1)
        more_h, more_l = twin.get_legend_handles_labels()
        handles, labels = handles + more_h, labels + more_l
    ax.grid(True, alpha=0.3)
    # The legend below the axes: inside them it covered the threshold lines.
    rows = -(-len(labels) // 3)
    fig.legend(handles, labels, loc="lower center", fontsize=8, ncol=3, frameon=False)
    fig.tight_layout(rect=(0.0, 0.045 * rows + 0.02, 1.0, 1.0))
    return fig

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


def vsvb_figure(steps: np.ndarray, vs: np.ndarray, vb: np.ndarray, icp_outlier: np.ndarray,
                thresholds: dict[str, float], nn_wrong_steps: Sequence[int] = (),
                title: str = "Environment visibility of the proposed pairs") -> Figure:
    """Fig. 7 of the paper from association rows (all ``(M,)``): per step the largest VS
    (m²) and 0.5·VB (rad) with their thresholds; the ICP outlier fraction on a second
    axis; steps where NN's proposal was wrong shaded."""
    fig = Figure(figsize=(10, 4.2), dpi=100)
    ax = fig.add_subplot()
    s_vs, m_vs = per_step_maximum(steps, vs)
    s_vb, m_vb = per_step_maximum(steps, 0.5 * np.asarray(vb, dtype=float))
    ax.plot(s_vs, m_vs, color="0.35", lw=1.0, label="VS (m²)")
    ax.plot(s_vb, m_vb, color="tab:blue", lw=1.0, ls=":", label="0.5·VB (rad)")
    if "vs_max" in thresholds:
        ax.axhline(thresholds["vs_max"], color="0.35", lw=1, ls="-", alpha=0.6,
                   label=f"VS threshold {thresholds['vs_max']:.2f}")
    if "vb_max" in thresholds:
        ax.axhline(0.5 * thresholds["vb_max"], color="tab:blue", lw=1, ls="--", alpha=0.6,
                   label=f"0.5·VB threshold {0.5 * thresholds['vb_max']:.2f}")
    for k, step in enumerate(sorted(set(int(s) for s in nn_wrong_steps))):
        ax.axvspan(step - 0.5, step + 0.5, color="tab:red", alpha=0.25,
                   label="NN proposal wrong" if k == 0 else None)
    ax.set_xlabel("step")
    ax.set_ylabel("VS, 0.5·VB")
    ax.set_title(title)
    s_icp, m_icp = per_step_maximum(steps, icp_outlier)
    handles, labels = ax.get_legend_handles_labels()
    if len(s_icp):
        twin = ax.twinx()
        twin.plot(s_icp, m_icp, color="tab:green", lw=0.8, alpha=0.8, label="ICP outliers")
        if "icp_outlier_max" in thresholds:
            twin.axhline(thresholds["icp_outlier_max"], color="tab:green", ls="--", lw=1,
                         alpha=0.6, label=f"ICP threshold {thresholds['icp_outlier_max']:.2f}")
        twin.set_ylabel("ICP outlier fraction")
        twin.set_ylim(0, 1)
        more_h, more_l = twin.get_legend_handles_labels()
        handles, labels = handles + more_h, labels + more_l
    ax.legend(handles, labels, loc="upper left", fontsize=8, ncol=3)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig

"""One scan as the corner extractor sees it: points, line segments, corners with their 95 %
covariance ellipses and ``phi`` arrows, the robot at the origin (robot frame).

Figures are made with :class:`matplotlib.figure.Figure` directly (no ``pyplot``), so
drawing needs no display and leaves no global state behind.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse, Polygon

from vorslam.plot.style import kind_colour, kind_marker

# chi-square(2) quantile of 0.95: the 95 % position ellipse is x^T C^-1 x = 5.991
CHI2_2_95 = 5.991464547107979


def covariance_ellipse(mean_xy: np.ndarray, cov_xy: np.ndarray,
                       quantile: float = CHI2_2_95, **style) -> Ellipse:
    """The ellipse ``(p - mean)ᵀ C⁻¹ (p - mean) = quantile`` of a ``(2, 2)`` covariance (m²)."""
    values, vectors = np.linalg.eigh(0.5 * (cov_xy + cov_xy.T))
    values = np.maximum(values, 0.0)
    width, height = 2.0 * np.sqrt(quantile * values[::-1])
    angle = np.degrees(np.arctan2(vectors[1, 1], vectors[0, 1]))
    return Ellipse(xy=tuple(mean_xy), width=width, height=height, angle=angle, **style)


def draw_scan(
    ax: Axes,
    extraction,  # segmentation.Extraction
    *,
    arrow_length: float = 0.3,
    ellipse_scale: float = 1.0,
    title: str | None = None,
) -> None:
    """Draw one :class:`segmentation.Extraction` on ``ax`` (robot frame, m, equal aspect).

    Args:
        ax: the axes to draw on.
        extraction: what :func:`segmentation.extract` returned for the scan.
        arrow_length: length of the ``phi`` arrows, m.
        ellipse_scale: the 95 % ellipses are drawn this many times larger (they are a few
            millimetres across at short range; 1 = true size).
        title: the axes title.
    """
    points = extraction.points
    if len(points):
        ax.scatter(points[:, 0], points[:, 1], s=2, c="0.55", lw=0, label="points",
                   zorder=1)
    segments = extraction.segments
    if len(segments):
        ax.add_collection(LineCollection(np.stack((segments.start, segments.end), axis=1),
                                         colors="k", linewidths=1.4, label="segments",
                                         zorder=2))
    corners = extraction.corners
    for kind in ("concave", "convex"):
        colour = kind_colour(kind)
        mine = np.flatnonzero(corners.kind == kind)
        if not mine.size:
            continue
        xy = corners.xy[mine]
        ax.scatter(xy[:, 0], xy[:, 1], s=28, c=colour, marker=kind_marker(kind), zorder=4,
                   label=f"{kind} corners")
        for k in mine:
            ax.add_patch(covariance_ellipse(
                corners.xy[k], corners.cov[k][:2, :2] * ellipse_scale**2, fill=False,
                edgecolor=colour, linewidth=1.0, zorder=3))
            direction = arrow_length * np.array([np.cos(corners.phi[k]), np.sin(corners.phi[k])])
            ax.annotate("", xy=tuple(corners.xy[k] + direction), xytext=tuple(corners.xy[k]),
                        arrowprops={"arrowstyle": "->", "color": colour, "lw": 1.2}, zorder=4)
    # the robot at the origin, heading along +x
    ax.add_patch(Polygon([(0.15, 0.0), (-0.08, 0.08), (-0.08, -0.08)], closed=True,
                         facecolor="tab:green", edgecolor="k", zorder=5, label="robot"))
    ax.set_aspect("equal")
    reach = np.vstack((points, np.zeros((1, 2)))) if len(points) else np.zeros((1, 2))
    low, high = reach.min(axis=0) - 0.3, reach.max(axis=0) + 0.3
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_xlabel("x (m, robot frame)")
    ax.set_ylabel("y (m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(loc="upper right", fontsize=7, markerscale=1.5)
    if title:
        ax.set_title(title, fontsize=9)


def scan_figure(extraction, *, title: str | None = None, ellipse_scale: float = 1.0,
                size: tuple[float, float] = (7.0, 6.0)) -> Figure:
    """A new figure with :func:`draw_scan` of ``extraction``."""
    fig = Figure(figsize=size, layout="constrained")
    draw_scan(fig.add_subplot(), extraction, title=title, ellipse_scale=ellipse_scale)
    return fig


def save_scan_figure(extraction, path: str | Path, *, title: str | None = None,
                     ellipse_scale: float = 1.0, dpi: int = 150) -> Path:
    """Draw ``extraction`` and save it to ``path`` (format by suffix: png, svg, pdf)."""
    path = Path(path)
    scan_figure(extraction, title=title, ellipse_scale=ellipse_scale).savefig(path, dpi=dpi)
    return path

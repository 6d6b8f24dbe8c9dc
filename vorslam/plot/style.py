"""What every figure shares: the colour and marker of each corner kind, so a concave corner
looks the same in the scan, world and partition figures."""

from __future__ import annotations

KIND_COLOURS = {"concave": "tab:blue", "convex": "tab:red"}
"""Corner kind -> colour (a room corner blue, a pillar or door edge red)."""
KIND_MARKERS = {"concave": "o", "convex": "D"}
"""Corner kind -> marker (circle, diamond)."""
UNKNOWN_KIND_COLOUR = "0.5"
UNKNOWN_KIND_MARKER = "s"


def kind_colour(kind: str) -> str:
    """The colour of a corner of ``kind`` (``concave`` / ``convex``; grey otherwise)."""
    return KIND_COLOURS.get(kind, UNKNOWN_KIND_COLOUR)


def kind_marker(kind: str) -> str:
    """The marker of a corner of ``kind`` (``concave`` / ``convex``; a square otherwise)."""
    return KIND_MARKERS.get(kind, UNKNOWN_KIND_MARKER)

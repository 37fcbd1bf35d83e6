"""The one palette of every topmos picture: a colour per class, per MOS state, per box state and
for the ego, chosen so that no two marks that can appear in one picture look alike.

Rules: the MOS "moving" red is used by nothing else (no class colour, no box is red); boxes are
drawn in dark outline colours that no class uses, under the points; classes take well separated
hues (checked by :func:`min_distance` in the tests).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from topmos.data.classes import MOS_MOVING, MOS_STATIC, MOS_UNKNOWN, Cls

RGB = tuple[float, float, float]


def hex_rgb(code: str) -> RGB:
    """``"#rrggbb"`` -> (r, g, b) in 0..1."""
    code = code.lstrip("#")
    return tuple(int(code[i : i + 2], 16) / 255 for i in (0, 2, 4))  # type: ignore[return-value]


#: RGB per MOS state: moving a saturated red drawn large and on top, unknown amber, static grey
MOS_COLORS: dict[int, RGB] = {
    MOS_STATIC: hex_rgb("#b0b0b0"),
    MOS_MOVING: hex_rgb("#e6001a"),
    MOS_UNKNOWN: hex_rgb("#ffa000"),
}
MOS_NAMES = {MOS_STATIC: "static", MOS_MOVING: "moving", MOS_UNKNOWN: "unknown"}

#: RGB per internal class (ground muted, objects saturated; none close to the moving red)
CLASS_COLORS: dict[int, RGB] = {
    Cls.UNLABELED: hex_rgb("#e3e3e3"),
    Cls.ROAD: hex_rgb("#9e9e9e"),
    Cls.SIDEWALK: hex_rgb("#c994c7"),
    Cls.TERRAIN: hex_rgb("#a6d96a"),
    Cls.BUILDING: hex_rgb("#c8a165"),
    Cls.POLE: hex_rgb("#e6e600"),
    Cls.VEGETATION: hex_rgb("#1a9641"),
    Cls.TRUNK: hex_rgb("#8c510a"),
    Cls.FENCE: hex_rgb("#66c2a5"),
    Cls.CAR: hex_rgb("#1f5fd6"),
    Cls.TRUCK: hex_rgb("#00bcd4"),
    Cls.CYCLIST: hex_rgb("#c51bc5"),
    Cls.PEDESTRIAN: hex_rgb("#ff7f00"),
    Cls.EGO: hex_rgb("#000000"),
    Cls.CYCLE_PARKED: hex_rgb("#7b3294"),
    Cls.OTHER_MOVABLE: hex_rgb("#ffff99"),
}

#: outline colour per box state (MOS state of the box): black / grey lines, unlike the points
BOX_COLORS: dict[int, RGB] = {
    MOS_MOVING: hex_rgb("#000000"),  # black, thick: the object whose points are red
    MOS_UNKNOWN: hex_rgb("#000000"),  # black, dashed
    MOS_STATIC: hex_rgb("#707070"),  # grey, thin
}
BOX_NAMES = {MOS_MOVING: "moving box", MOS_UNKNOWN: "unknown-speed box", MOS_STATIC: "static box"}
BOX_STYLE = {MOS_MOVING: ("-", 1.3), MOS_UNKNOWN: ("--", 1.0), MOS_STATIC: ("-", 0.5)}

#: the ego (sensor) marker: an arrow along the ego's heading (from the poses)
EGO_COLOR: RGB = hex_rgb("#000000")


def colors_from_labels(labels: np.ndarray, table: Mapping[int, RGB]) -> np.ndarray:
    """(N,) labels -> (N, 3) RGB by ``table`` (0.5 grey for a label not in it)."""
    out = np.full((len(labels), 3), 0.5)
    for value, rgb in table.items():
        out[labels == value] = rgb
    return out


def min_distance(colors: Mapping[int, RGB] | list[RGB]) -> float:
    """The smallest RGB (0..1) Euclidean distance between two colours of ``colors``."""
    vals = np.array(list(colors.values()) if isinstance(colors, Mapping) else colors, float)
    d = np.linalg.norm(vals[:, None] - vals[None], axis=-1)
    d[np.diag_indices(len(vals))] = np.inf
    return float(d.min())

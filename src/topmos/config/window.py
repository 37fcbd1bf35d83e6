"""The two shapes every stage shares: an axis-aligned :class:`Box` and the :class:`SampleWindow`.

A :class:`SampleWindow` says which scans make one 4D sample around a keyframe ``k`` (paper
Sec. 3.1): the encoder input ``k, k - s, ..., k - (n_input - 1) s`` and the adjacent target scans
``k - n_past s .. k + n_future s`` (``s`` = ``stride``), each filtered by ``min_range`` around its
own sensor (and, with ``ego_box``, without the points inside the ego-vehicle box, also in the
scan's own sensor frame) and cropped to ``crop`` in the current sensor frame. Pre-processing,
pre-training, fine-tuning and evaluation all take one; the overlap cache stores the one it was
built with.

A :class:`Box` is written ``[[xmin, xmax], [ymin, ymax], [zmin, zmax]]`` (metres, bounds
inclusive) in YAML, overrides and checkpoints; it is the crop of a window and the bounded area of
the dense baselines (4DOcc, UnO).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import ConfigDict, Field, model_serializer, model_validator

from topmos.config.base import Config

Pair = tuple[float, float]


class Box(Config):
    """An axis-aligned box: ``x``, ``y``, ``z`` are (min, max) in metres, min < max."""

    model_config = ConfigDict(frozen=True)

    x: Pair
    y: Pair
    z: Pair

    @model_validator(mode="before")
    @classmethod
    def _from_pairs(cls, value: Any) -> Any:
        if isinstance(value, Box):
            return value
        if isinstance(value, list | tuple):
            if len(value) == 3 and all(isinstance(p, list | tuple) and len(p) == 2 for p in value):
                return {"x": value[0], "y": value[1], "z": value[2]}
            raise ValueError(
                f"a box is [[xmin, xmax], [ymin, ymax], [zmin, zmax]] (metres), got {value!r}"
            )
        return value

    @model_validator(mode="after")
    def _ordered(self) -> Box:
        for axis, (lo, hi) in zip("xyz", self.pairs, strict=True):
            if not lo < hi:
                raise ValueError(f"box {axis} range ({lo}, {hi}): min must be < max")
        return self

    @model_serializer
    def _serialize(self) -> list[list[float]]:
        return [list(p) for p in self.pairs]

    @property
    def pairs(self) -> tuple[Pair, Pair, Pair]:
        """((xmin, xmax), (ymin, ymax), (zmin, zmax))."""
        return (self.x, self.y, self.z)

    @property
    def lower(self) -> tuple[float, float, float]:
        """(xmin, ymin, zmin)."""
        return (self.x[0], self.y[0], self.z[0])

    @property
    def upper(self) -> tuple[float, float, float]:
        """(xmax, ymax, zmax)."""
        return (self.x[1], self.y[1], self.z[1])

    @staticmethod
    def parse(text: str) -> Box | None:
        """A box from ``"xmin,xmax,ymin,ymax,zmin,zmax"`` (the CLI form), or None for ``none``."""
        if text.strip().lower() == "none":
            return None
        try:
            v = [float(t) for t in text.split(",")]
        except ValueError:
            v = []
        if len(v) != 6:
            raise ValueError(f"expected xmin,xmax,ymin,ymax,zmin,zmax (m) or none, got {text!r}")
        return Box(x=(v[0], v[1]), y=(v[2], v[3]), z=(v[4], v[5]))


#: the paper's bounded area, as 4DOcc / UnO: x, y in [-70, 70] m, z in [-4.5, 4.5] m
PAPER_CROP = Box(x=(-70.0, 70.0), y=(-70.0, 70.0), z=(-4.5, 4.5))

#: The TOP authors' ego-vehicle boxes, each in its dataset's LiDAR frame (their loaders remove the
#: points inside from every scan of a pre-training sample): nuScenes LIDAR_TOP (x right, y
#: forward) |x| <= 0.865 m, -1.5 <= y <= 2.5 m; KITTI Velodyne (x forward, y left)
#: -1.56 <= x <= 2.75 m, |y| <= 1.05 m. Their boxes have no z limit; z in [-5, 5] m (own sensor
#: frame) covers the whole height of the +-4.5 m crop.
EGO_BOXES: dict[str, Box] = {
    "nuscenes": Box(x=(-0.865, 0.865), y=(-1.5, 2.5), z=(-5.0, 5.0)),
    "kitti": Box(x=(-1.56, 2.75), y=(-1.05, 1.05), z=(-5.0, 5.0)),
}

#: an ego box setting: a Box, ``"auto"`` (each sequence's, i.e. its dataset's) or None (keep all)
EgoBox = Box | Literal["auto"] | None

#: the window fields (a settings file written before the ``window`` section has them flat)
WINDOW_FIELDS = (
    "n_input",
    "n_past",
    "n_future",
    "stride",
    "crop",
    "min_range",
    "full_window",
    "ego_box",
)


class SampleWindow(Config):
    """Which scans form the 4D sample of a keyframe, and the area kept (module docstring)."""

    n_input: int = Field(6, ge=1)  # input scans incl. the current one
    n_past: int = Field(6, ge=0)  # adjacent past scans (targets)
    n_future: int = Field(6, ge=0)  # adjacent future scans (targets)
    stride: int = Field(1, ge=1)  # scan step (KITTI at 10 Hz: 5 gives 2 Hz)
    crop: Box | None = PAPER_CROP  # current sensor frame, inclusive; None = no crop
    min_range: float = Field(0.0, ge=0.0)  # m around each scan's own sensor
    full_window: bool = True  # only keyframes with all input, past and future scans (as TOP)
    # points inside this box (each scan's own sensor frame, inclusive) are removed from every
    # scan; "auto": the sequence's own (its dataset's, EGO_BOXES); None: every point is kept
    ego_box: EgoBox = None

    def keyframes(self, n_scans: int) -> list[int]:
        """Scan indices of a sequence of ``n_scans`` that are keyframes under this window: all of
        them, or with ``full_window`` those with every input, past and future scan present."""
        if not self.full_window:
            return list(range(n_scans))
        back = max(self.n_input - 1, self.n_past) * self.stride
        ahead = self.n_future * self.stride
        return list(range(back, n_scans - ahead))

    @property
    def scans_needed(self) -> int:
        """Scans a sequence needs for one keyframe: with ``full_window`` the keyframe, the scans
        before it (inputs or past targets, whichever reach further) and the future targets."""
        if not self.full_window:
            return 1
        return (max(self.n_input - 1, self.n_past) + self.n_future) * self.stride + 1

    def too_few_scans(self, lengths: dict[str, int]) -> str | None:
        """None when a sequence of ``lengths`` ({name: scans}) has a keyframe; else one line
        saying how many scans the longest has and how many one window needs."""
        if any(self.keyframes(n) for n in lengths.values()):
            return None
        name, n = max(lengths.items(), key=lambda kv: kv[1], default=("none", 0))
        back = max(self.n_input - 1, self.n_past) * self.stride
        where = (
            f"sequence {name} has {n} scans"
            if len(lengths) == 1
            else (f"the longest of {len(lengths)} sequences ({name}) has {n} scans")
        )
        return (
            f"no keyframes: {where}, one window needs {self.scans_needed} ({back} before the "
            f"keyframe, {self.n_future * self.stride} after: {self.n_input} input, "
            f"{self.n_past} past, {self.n_future} future scans at stride {self.stride}); use a "
            "shorter window (n_past, n_future, n_input, stride) or more scans"
        )

    def describe(self) -> str:
        """One line of what this window applies to a scan (printed by ``predict``, which takes
        the checkpoint's window rather than options of its own)."""
        crop = (
            "no crop"
            if self.crop is None
            else "crop "
            + " ".join(
                f"{a}[{lo:g}, {hi:g}]" for a, (lo, hi) in zip("xyz", self.crop.pairs, strict=True)
            )
            + " m"
        )
        if self.ego_box is None:
            ego = "no ego box"
        else:
            ego = "the dataset's ego box" if self.ego_box == "auto" else "an ego box"
        return (
            f"{self.n_input} input scans at stride {self.stride}, {crop}, "
            f"min_range {self.min_range:g} m, {ego}"
        )

    def for_targets(self) -> SampleWindow:
        """The part that fixes the adjacent scans of a sample (what an overlap-cache entry is
        computed from): no encoder input besides the current scan, every keyframe."""
        return self.model_copy(update={"n_input": 1, "full_window": False})

    def resolved(self, ego_box: Box | None) -> SampleWindow:
        """This window with ``ego_box: auto`` replaced by ``ego_box`` (the dataset's box)."""
        if self.ego_box != "auto":
            return self
        return self.model_copy(update={"ego_box": ego_box})

    def for_inputs(self) -> SampleWindow:
        """The encoder input only, no adjacent target scans (MOS fine-tuning and inference)."""
        return self.model_copy(update={"n_past": 0, "n_future": 0})


class Windowed(Config):
    """A config with a ``window`` section. Settings written before that section existed (old
    checkpoints, cache ``params.json``, ``--set data.n_past=0``) give its fields flat; they are
    moved into ``window`` (a flat value wins over the same field in ``window``)."""

    window: SampleWindow = SampleWindow()

    @model_validator(mode="before")
    @classmethod
    def _lift_flat_window(cls, value: Any) -> Any:
        if not isinstance(value, dict) or not any(k in value for k in WINDOW_FIELDS):
            return value
        value = dict(value)
        window = value.get("window", {})
        window = window.model_dump() if isinstance(window, SampleWindow) else dict(window)
        for key in WINDOW_FIELDS:
            if key in value:
                window[key] = value.pop(key)
        value["window"] = window
        return value

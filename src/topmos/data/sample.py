"""The 4D sample builder: the scans around one keyframe, all in the current scan's sensor frame.

For scan index ``k`` of a sequence, :class:`SampleBuilder` returns a :class:`Sample4D` with

* ``current``: scan ``k`` cropped to the bounded area, in its own sensor frame, with its labels,
  ego mask and boxes (unchanged, the boxes are not cropped);
* the encoder input: the ``n_input`` scans ``k, k - s, ..., k - (n_input - 1) s`` (``s`` =
  ``stride``) stacked as ``input_points`` (M, 3) float32 with ``input_time`` (M,) int16 =
  0 for the current scan, -1, -2, ... for earlier ones (in units of ``stride`` scan steps). The
  first ``len(current)`` rows are exactly ``current.points`` in the same order; and their
  ``input_intensity`` (M,) float32 in [0, 1] (:func:`unit_intensity` of each scan);
* ``adjacent``: the ``n_past`` scans before and ``n_future`` scans after ``k`` (same stride) with
  their sensor origins in the current frame: the pre-training targets.

Cropping: every scan is first filtered in *its own* sensor frame, by ``min_range`` around its
sensor and, with an ``ego_box``, by removing the points inside that box (both remove each scan's
own ego returns), then transformed into the current frame and cropped to ``crop`` (a
:class:`~topmos.config.window.Box`, bounds inclusive) in the current sensor frame.

The builder of a run's :class:`~topmos.config.window.SampleWindow` is
``SampleBuilder.from_window(sequence, window)`` (``ego_box: auto`` is the sequence's own box,
:attr:`Sequence.ego_box`; :func:`resolve_window` resolves it for a whole run).

Sequence ends: scans that would fall before the first or after the last scan are simply absent, so
near the ends ``input_time`` has fewer distinct values and ``adjacent`` is shorter. Nothing is
padded or repeated.

Loaded scans are kept in an LRU cache (per builder, i.e. per sequence), so iterating a sequence in
order loads each scan once.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from topmos.config.window import PAPER_CROP, Box, SampleWindow
from topmos.data.scan import Scan, Sequence

#: a crop: a Box, or its ((xmin, xmax), (ymin, ymax), (zmin, zmax)) pairs
Crop = Box | tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


def unit_intensity(intensity: np.ndarray, divisor: float | None = None) -> np.ndarray:
    """(N,) float32 intensity in [0, 1]: nuScenes' 0..255 divided by 255, KITTI's remission
    (already in [0, 1]) as it is. ``divisor`` None: per scan, 255 if any value exceeds 1, else 1
    (the rule of ALSO's intensity target)."""
    inten = np.asarray(intensity, np.float32)
    if divisor is None:
        divisor = 255.0 if len(inten) and float(inten.max()) > 1.0 else 1.0
    return np.clip(inten / np.float32(divisor), 0.0, 1.0).astype(np.float32)


@dataclass
class AdjacentScan:
    """A past or future scan expressed in the current sensor frame.

    points: (Nj, 3) float32, current sensor frame.
    origin: (3,) float64, the adjacent scan's sensor position in the current frame.
    offset: scan offset from the current one in stride steps (-n_past..-1, 1..n_future).
    time: seconds relative to the current scan (negative in the past).
    """

    points: np.ndarray
    origin: np.ndarray
    offset: int
    time: float


@dataclass
class Sample4D:
    """One 4D training/inference sample around scan ``index`` of ``sequence`` (see module doc)."""

    sequence: str
    index: int
    current: Scan
    input_points: np.ndarray
    input_time: np.ndarray
    adjacent: list[AdjacentScan]
    input_intensity: np.ndarray | None = None  # (M,) float32 in [0, 1]; None: not loaded

    @property
    def n_current(self) -> int:
        return len(self.current)


def as_box(crop: Crop | None) -> Box | None:
    """``crop`` as a :class:`Box` (pairs are converted), or None."""
    return None if crop is None else Box.model_validate(crop)


def crop_mask(points: np.ndarray, crop: Crop | None) -> np.ndarray:
    """(N,) bool: points (N, 3) inside the axis-aligned ``crop`` box (inclusive)."""
    box = as_box(crop)
    if box is None:
        return np.ones(len(points), bool)
    (x0, x1), (y0, y1), (z0, z1) = box.pairs
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)


def range_mask(points: np.ndarray, min_range: float) -> np.ndarray:
    """(N,) bool: points (N, 3) at least ``min_range`` m from the sensor (all when 0)."""
    if min_range > 0:
        return np.einsum("ij,ij->i", points, points) >= min_range**2
    return np.ones(len(points), bool)


def own_frame_mask(points: np.ndarray, min_range: float, ego_box: Crop | None) -> np.ndarray:
    """(N,) bool: points (N, 3, own sensor frame) kept by ``min_range`` and outside ``ego_box``."""
    keep = range_mask(points, min_range)
    if ego_box is not None:
        keep &= ~crop_mask(points, ego_box)
    return keep


def current_mask(points: np.ndarray, window: SampleWindow) -> np.ndarray:
    """(N,) bool: the points of a scan (N, 3, its own sensor frame) that the builder of ``window``
    keeps as the current scan of a sample (``min_range`` and ``ego_box``, then ``crop``). The
    window's ``ego_box`` must be resolved (not ``auto``, see :func:`resolve_window`)."""
    if window.ego_box == "auto":
        raise ValueError("current_mask: resolve the window's ego_box 'auto' first")
    return own_frame_mask(points, window.min_range, window.ego_box) & crop_mask(points, window.crop)


def resolve_window(window: SampleWindow, sequences: list[Sequence]) -> SampleWindow:
    """``window`` with ``ego_box: auto`` replaced by the sequences' own box (the same for all of
    them: one run reads one dataset; ValueError naming them otherwise)."""
    if window.ego_box != "auto":
        return window
    boxes = {repr(getattr(s, "ego_box", None)) for s in sequences}
    if len(boxes) > 1:
        raise ValueError(
            "ego_box 'auto': the sequences have different ego boxes ("
            + "; ".join(f"{s.name}: {getattr(s, 'ego_box', None)}" for s in sequences[:4])
            + "); give data.window.ego_box explicitly"
        )
    return window.resolved(getattr(sequences[0], "ego_box", None) if sequences else None)


class SampleBuilder:
    """Builds :class:`Sample4D` objects for every scan index of one sequence.

    sequence: any :class:`~topmos.data.scan.Sequence`.
    n_input: scans in the encoder input, the current one included (paper: 6).
    n_past / n_future: adjacent scans before / after the current one (paper: 6 / 6).
    stride: scan step between consecutive used scans (nuScenes keyframes: 1; KITTI 10 Hz: 5 -> 2 Hz).
    crop: bounded area in the current sensor frame (a Box or its pairs), or None for no crop.
    min_range: drop points closer than this (m) to their own sensor.
    ego_box: drop the points inside this box (each scan's own sensor frame), or None.
    cache_size: loaded scans kept (default: enough for an in-order sweep to load each scan once).
    """

    def __init__(
        self,
        sequence: Sequence,
        n_input: int = 6,
        n_past: int = 6,
        n_future: int = 6,
        stride: int = 1,
        crop: Crop | None = PAPER_CROP,
        min_range: float = 0.0,
        cache_size: int | None = None,
        ego_box: Crop | None = None,
    ):
        if n_input < 1:
            raise ValueError(f"n_input must be >= 1, got {n_input}")
        if n_past < 0 or n_future < 0:
            raise ValueError(f"n_past/n_future must be >= 0, got {n_past}/{n_future}")
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.sequence = sequence
        self.n_input, self.n_past, self.n_future = n_input, n_past, n_future
        self.stride = stride
        self.crop = as_box(crop)
        self.min_range = float(min_range)
        self.ego_box = as_box(ego_box)
        window = max(n_input - 1, n_past) + n_future + 1
        self.cache_size = cache_size if cache_size is not None else window + 1
        self._cache: OrderedDict[int, tuple[Scan, np.ndarray, np.ndarray]] = OrderedDict()
        self._poses = sequence.poses()
        self._times = sequence.timestamps()
        self.loads = 0  # number of scans read from the sequence (for tests / benchmarks)

    @classmethod
    def from_window(
        cls, sequence: Sequence, window: SampleWindow, cache_size: int | None = None
    ) -> SampleBuilder:
        """The builder of ``sequence`` for a :class:`SampleWindow` (``full_window`` is not the
        builder's business: it chooses keyframes, see :meth:`SampleWindow.keyframes`;
        ``ego_box: auto`` is the sequence's own box)."""
        ego_box = window.resolved(getattr(sequence, "ego_box", None)).ego_box
        assert ego_box != "auto"
        return cls(
            sequence,
            n_input=window.n_input,
            n_past=window.n_past,
            n_future=window.n_future,
            stride=window.stride,
            crop=window.crop,
            min_range=window.min_range,
            cache_size=cache_size,
            ego_box=ego_box,
        )

    def __len__(self) -> int:
        return len(self.sequence)

    def full_scan(self, i: int) -> Scan:
        """Scan ``i`` as the sequence gives it (uncropped, all labels), from the builder's cache."""
        return self._scan(i)[0]

    def current_mask(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which points of a scan (N, 3, own sensor frame) a sample keeps as its current
        scan (``min_range``, ``ego_box``, ``crop``)."""
        return own_frame_mask(points, self.min_range, self.ego_box) & crop_mask(points, self.crop)

    def _scan(self, i: int) -> tuple[Scan, np.ndarray, np.ndarray, np.ndarray]:
        """Scan ``i``, its own-frame mask (min range, ego box), its kept points as a (3, N)
        float32 array and their (N,) :func:`unit_intensity` (cached).

        The transposed copy makes the per-sample transform a (3,3)@(3,N) product and the crop
        tests run on contiguous rows (several times faster than on (N, 3) columns).
        """
        hit = self._cache.get(i)
        if hit is not None:
            self._cache.move_to_end(i)
            return hit
        scan = self.sequence[i]
        self.loads += 1
        keep = own_frame_mask(scan.points, self.min_range, self.ego_box)
        pts = scan.points if keep.all() else scan.points[keep]
        inten = unit_intensity(scan.intensity)
        entry = (scan, keep, np.ascontiguousarray(pts.T), inten if keep.all() else inten[keep])
        self._cache[i] = entry
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return entry

    def _in_current(self, j: int, cur_inv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Nj, 3) float32 points of scan j (own-frame filtered, cropped) in the current frame,
        that scan's (3,) float64 sensor origin in the current frame and the points' (Nj,)
        :func:`unit_intensity`."""
        _, _, pts_t, inten = self._scan(j)
        T = cur_inv @ self._poses[j]  # sensor j -> current sensor, float64
        out = T[:3, :3].astype(np.float32) @ pts_t
        out += T[:3, 3].astype(np.float32)[:, None]
        if self.crop is not None:
            (x0, x1), (y0, y1), (z0, z1) = self.crop.pairs
            x, y, z = out
            m = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)
            out = out[:, m]
            inten = inten[m]
        return np.ascontiguousarray(out.T), T[:3, 3].copy(), inten

    def __getitem__(self, k: int) -> Sample4D:
        n = len(self)
        if k < 0:
            k += n
        if not 0 <= k < n:
            raise IndexError(
                f"sequence {self.sequence.name!r}: sample {k} out of range (0..{n - 1})"
            )
        scan, keep, _, _ = self._scan(k)
        in_current = keep & crop_mask(scan.points, self.crop)
        current = scan.select(in_current)
        cur_inv = np.linalg.inv(self._poses[k])

        parts = [current.points]
        times = [np.zeros(len(current), np.int16)]
        intens = [unit_intensity(scan.intensity)[in_current]]
        for t in range(1, self.n_input):
            j = k - t * self.stride
            if j < 0:
                break
            pts, _, inten = self._in_current(j, cur_inv)
            parts.append(pts)
            times.append(np.full(len(pts), -t, np.int16))
            intens.append(inten)

        adjacent: list[AdjacentScan] = []
        for off in [*range(-self.n_past, 0), *range(1, self.n_future + 1)]:
            j = k + off * self.stride
            if not 0 <= j < n:
                continue
            pts, origin, _ = self._in_current(j, cur_inv)
            adjacent.append(AdjacentScan(pts, origin, off, float(self._times[j] - self._times[k])))

        return Sample4D(
            sequence=self.sequence.name,
            index=k,
            current=current,
            input_points=np.ascontiguousarray(np.concatenate(parts), dtype=np.float32),
            input_time=np.concatenate(times),
            adjacent=adjacent,
            input_intensity=np.concatenate(intens),
        )

    def __iter__(self):
        for k in range(len(self)):
            yield self[k]


class KeyframeSamples:
    """Base of the map-style datasets of (sequence position, scan index) items: one
    :class:`SampleBuilder` per sequence with ``window``, built on first use (in each process: the
    data-loader workers build their own). A key is an item index, or ``(item, epoch)`` as the
    training sampler yields it (every draw of an item then depends on the epoch too)."""

    def __init__(
        self, sequences: list[Sequence], window: SampleWindow, keyframes: list[tuple[int, int]]
    ):
        self.sequences = sequences
        self.window = window
        self.keyframes = keyframes
        self._builders: dict[int, SampleBuilder] = {}

    def __len__(self) -> int:
        return len(self.keyframes)

    def builder(self, s: int) -> SampleBuilder:
        """The sample builder of sequence position ``s``."""
        b = self._builders.get(s)
        if b is None:
            b = SampleBuilder.from_window(self.sequences[s], self.window)
            self._builders[s] = b
        return b

    def locate(self, key: int | tuple[int, int]) -> tuple[int, int, int, int]:
        """``(item, epoch, sequence position, scan index)`` of a key."""
        item, epoch = (key, 0) if isinstance(key, int | np.integer) else key
        s, k = self.keyframes[int(item)]
        return int(item), int(epoch), s, k

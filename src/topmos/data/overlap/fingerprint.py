"""What an overlap-cache entry was computed from: the fingerprint of its input scans.

Two things decide an entry's samples, and the cache records both, separately:

* its **key** (:func:`topmos.data.overlap.format.entry_key`): the settings (beam divergence,
  thresholds, caps, seed, the window's past / future scans, stride, crop, min range, format
  version), the same for every entry of a sequence; ``params.json`` holds them;
* its **fingerprint** (:func:`window_fingerprint`, stored in the entry's header): the data, i.e.
  the points and the pose of every scan the entry is computed from (the keyframe and its adjacent
  scans, :func:`window_scans`), hashed. Not file names, sizes or times: a re-estimated
  ``poses.txt`` (KISS-ICP), a replaced scan, or a changed calibration (KITTI poses go through
  ``calib.txt``) changes the fingerprint of exactly the entries whose window saw the change.

A scan's digest (:func:`scan_digest`) is the SHA-256 of its ``(N, 3)`` float32 points as the
reader returns them (finite rows, sensor frame) and its ``(4, 4)`` float64 sensor -> world pose;
the window fingerprint hashes the ``(offset, digest)`` list. Intensity, labels and timestamps are
not inputs of the overlap samples and are not covered.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from topmos.config import SampleWindow
from topmos.data.scan import Scan, Sequence

#: bump when what a fingerprint covers changes (entries are then recomputed)
FINGERPRINT_VERSION = 1


def scan_digest(scan: Scan) -> str:
    """SHA-256 (hex) of a scan's points (N, 3) float32 and pose (4, 4) float64."""
    h = hashlib.sha256(b"topmos.scan.v1")
    pts = np.ascontiguousarray(scan.points, dtype="<f4")
    pose = np.ascontiguousarray(scan.pose, dtype="<f8")
    h.update(f"{pts.shape};".encode())
    h.update(pts.data)
    h.update(pose.data)
    return h.hexdigest()


def window_scans(window: SampleWindow, k: int, n_scans: int) -> list[tuple[int, int]]:
    """``(offset, scan index)`` of the scans the entry of keyframe ``k`` is computed from: the
    keyframe (offset 0) and its adjacent scans (offsets in stride steps) inside the sequence."""
    w = window
    out = [(0, k)]
    for off in [*range(-w.n_past, 0), *range(1, w.n_future + 1)]:
        j = k + off * w.stride
        if 0 <= j < n_scans:
            out.append((off, j))
    return out


def window_fingerprint(digests: list[tuple[int, str]]) -> str:
    """The fingerprint (32 hex digits) of an entry from its scans' ``(offset, digest)``."""
    text = json.dumps({"version": FINGERPRINT_VERSION, "scans": digests}, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


class InputFingerprints:
    """Fingerprints of the keyframes of one sequence under ``window``.

    Each scan is read (``load``, default ``sequence[j]``; pass a sample builder's ``full_scan``
    to share its loaded scans) and hashed once while keyframes are visited in order (an LRU of
    ``cache_size`` digests, default one window).
    """

    def __init__(
        self,
        sequence: Sequence,
        window: SampleWindow,
        load: Callable[[int], Scan] | None = None,
        cache_size: int | None = None,
    ):
        self.sequence = sequence
        self.window = window
        self.n = len(sequence)
        self.load = load or sequence.__getitem__
        span = (window.n_past + window.n_future) * window.stride + 1
        self.cache_size = cache_size or span + 1
        self._digests: OrderedDict[int, str] = OrderedDict()

    def scan(self, j: int) -> str:
        """The digest of scan ``j``."""
        d = self._digests.get(j)
        if d is None:
            d = scan_digest(self.load(j))
            self._digests[j] = d
            while len(self._digests) > self.cache_size:
                self._digests.popitem(last=False)
        else:
            self._digests.move_to_end(j)
        return d

    def __call__(self, k: int) -> str:
        """The fingerprint of keyframe ``k``'s entry."""
        return window_fingerprint(
            [(off, self.scan(j)) for off, j in window_scans(self.window, k, self.n)]
        )

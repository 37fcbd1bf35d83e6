"""The on-disk format of an overlap cache: entry files, their key, and the manifest.

Layout of a cache folder ``CACHE``::

    CACHE/params.json                     the PreprocessConfig, format version and beam divergence
                                          per sequence the cache was built with
    CACHE/entries/<sequence>/<index>.top  one entry per keyframe (format below)
    CACHE/manifest.json                   per keyframe: class counts before / after capping, bytes
    CACHE/manifest/shard-I-of-K.json      what shard I wrote or found (merged into manifest.json)

An entry stores, per sample: ``beam_index`` (row of the current, cropped scan), ``slot`` (index
into ``Sample4D.adjacent``), ``distance`` (m along the current beam), ``label`` (0 free,
1 occupied, 2 unknown) and ``confidence``; positions are recomputed from the current beam and are
never stored. Samples are ordered by (label, beam_index, slot, distance), which compresses well.
Entry format: 8 magic bytes, a little-endian uint64 header length, a UTF-8 JSON header (key,
settings, class counts, the slot -> scan offset table, and per array dtype / shape / encoding /
byte range), then the zlib-compressed arrays (float arrays byte-shuffled, ``beam_index`` delta
coded per label). The header holds the CRC-32 of the payload, so truncated or corrupt entries are
detected. The bytes are a pure function of the inputs and settings (no timestamps), so an
interrupted and resumed run gives a byte-identical cache.

Keying: every setting that changes an entry (:func:`entry_settings`: ``beam_divergence``
actually used, ``lambda_occ``, ``max_range``, ``min_confidence``, ``k_free``, ``k_unknown``,
``seed``, the window's ``n_past``, ``n_future``, ``stride``, ``crop``, ``min_range``, ``ego_box``,
``coplanarity_normal``, the sample budget ``max_samples`` and the format version) goes into a
hash stored in every entry.
``window.n_input`` and ``window.full_window`` only choose which keyframes are processed and are not
part of the key. Settings added after format 1 enter the key only when they differ from what every
earlier cache was computed with (:data:`LATER_KEYED`), so caches built before stay valid.
"""

from __future__ import annotations

import hashlib
import json
import struct
import urllib.parse
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from topmos.config import PreprocessConfig
from topmos.errors import UserError
from topmos.geometry.occupancy import beam_points
from topmos.geometry.overlap import LABEL_NAMES
from topmos.io import atomic_write

FORMAT_VERSION = 1
MAGIC = b"TOPOVL\x00\x01"
ENTRY_SUFFIX = ".top"


class CacheError(UserError):
    """An overlap cache is missing, corrupt, or was built with other settings (names the path)."""


#: settings keyed since format 1 -> the value every cache of before was computed with (a cache
#: key leaves them out at that value, so those caches stay valid)
LATER_KEYED: dict[str, Any] = {"ego_box": None, "coplanarity_normal": "unit", "max_samples": None}


def entry_settings(config: PreprocessConfig, beam_divergence: float) -> dict[str, Any]:
    """The settings that determine an entry (in its header, hashed into its key), flat: every
    field but ``window.n_input`` / ``window.full_window``, with the beam divergence used. The
    window's ``ego_box`` must be resolved (the preprocessing resolves ``auto`` first)."""
    if config.window.ego_box == "auto":
        raise CacheError("entry_settings: resolve the window's ego_box 'auto' first")
    d = config.model_dump(mode="json", exclude={"window"})
    window = config.window.for_targets().model_dump(mode="json")
    d.update({k: v for k, v in window.items() if k not in ("n_input", "full_window")})
    if config.occupied_budget() is None:
        d["max_samples"] = None  # no budget (none given, or a class kept whole)
    for name, before in LATER_KEYED.items():
        if name in d and d[name] == before:
            del d[name]
    d["beam_divergence"] = float(beam_divergence)
    d["format_version"] = FORMAT_VERSION
    return d


def cache_params(config: PreprocessConfig, thetas: dict[str, float]) -> dict[str, Any]:
    """What ``params.json`` holds: format version, the config, beam divergence per sequence."""
    return {
        "format_version": FORMAT_VERSION,
        "settings": config.model_dump(mode="json"),
        "thetas": dict(thetas),
    }


def read_params(path: Path, rebuild_hint: str = "rebuild it with `topmos preprocess`") -> dict:
    """:func:`cache_params` of the ``params.json`` at ``path`` (a file written before the config
    had its ``window`` section reads the same); CacheError naming the file if unusable."""
    try:
        raw = json.loads(Path(path).read_text())
        if raw.get("format_version") != FORMAT_VERSION:
            raise CacheError(
                f"{path}: cache format {raw.get('format_version')}, this topmos reads "
                f"{FORMAT_VERSION}; {rebuild_hint}"
            )
        config = PreprocessConfig.model_validate(raw["settings"])
        thetas = {str(k): float(v) for k, v in raw["thetas"].items()}
    except CacheError:
        raise
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CacheError(f"{path}: unreadable ({exc}); {rebuild_hint}") from exc
    return cache_params(config, thetas)


def entry_key(keyed: dict[str, Any]) -> str:
    """Hash (16 hex digits) of the keyed settings of an entry."""
    text = json.dumps(keyed, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class CachedOverlap:
    """The stored overlap samples of one keyframe (all arrays (K,)).

    beam_index int32 (row of the cropped current scan), slot uint8 (index into
    ``Sample4D.adjacent``), distance float32 (m along the current beam), label uint8,
    confidence float32; ``offsets`` (n_adjacent,) int: scan offset of each slot.
    """

    sequence: str
    index: int
    beam_index: np.ndarray
    slot: np.ndarray
    distance: np.ndarray
    label: np.ndarray
    confidence: np.ndarray
    offsets: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def adjacent_slot(self) -> np.ndarray:
        return self.slot

    def __len__(self) -> int:
        return len(self.beam_index)

    def positions(self, current_points: np.ndarray) -> np.ndarray:
        """(K, 3) float32 sample positions in the current sensor frame."""
        return beam_points(current_points, self.beam_index, self.distance)


# -- entry encoding -------------------------------------------------------------------------------

_ARRAYS = {  # name -> stored dtype
    "beam_index": "<i4",
    "slot": "u1",
    "distance": "<f4",
    "label": "u1",
    "confidence": "<f2",
}


def _encode_array(name: str, x: np.ndarray) -> tuple[bytes, str]:
    x = np.ascontiguousarray(x, dtype=np.dtype(_ARRAYS[name]))
    if name == "beam_index":
        # sorted within each label group: store differences (small numbers)
        d = np.diff(x, prepend=np.int32(0)).astype("<i4")
        return zlib.compress(d.tobytes(), 6), "delta"
    if x.dtype.itemsize > 1:  # byte-shuffle: the slowly varying high bytes compress well
        raw = x.view(np.uint8).reshape(-1, x.dtype.itemsize).T.tobytes()
        return zlib.compress(raw, 6), "shuffle"
    return zlib.compress(x.tobytes(), 6), "raw"


def _decode_array(buf: bytes, spec: dict[str, Any]) -> np.ndarray:
    dt = np.dtype(spec["dtype"])
    raw = zlib.decompress(buf)
    n = int(spec["length"])
    if spec["encoding"] == "shuffle":
        x = np.frombuffer(raw, np.uint8).reshape(dt.itemsize, n).T.copy().view(dt).reshape(n)
    else:
        x = np.frombuffer(raw, dt).copy()
    if spec["encoding"] == "delta":
        x = np.cumsum(x, dtype=np.int64).astype(dt)
    if len(x) != n:
        raise ValueError(f"array {spec['name']} has {len(x)} values, header says {n}")
    return x


def encode_entry(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    """Entry bytes (deterministic) of one keyframe's arrays and header fields."""
    payload = []
    specs = []
    offset = 0
    for name in _ARRAYS:
        buf, enc = _encode_array(name, arrays[name])
        specs.append(
            {
                "name": name,
                "dtype": _ARRAYS[name],
                "length": len(arrays[name]),
                "encoding": enc,
                "offset": offset,
                "nbytes": len(buf),
            }
        )
        payload.append(buf)
        offset += len(buf)
    body = b"".join(payload)
    head = dict(header, arrays=specs, payload_bytes=len(body), crc32=zlib.crc32(body))
    hbytes = json.dumps(head, sort_keys=True, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<Q", len(hbytes)) + hbytes + body


def read_header(path: Path) -> tuple[dict[str, Any], int]:
    """(header, offset of the payload) of an entry; CacheError if unreadable or truncated."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            start = f.read(16)
            if len(start) < 16 or start[:8] != MAGIC:
                raise CacheError(f"{path}: not an overlap cache entry (bad magic or too short)")
            (hlen,) = struct.unpack("<Q", start[8:])
            if hlen > size:
                raise CacheError(f"{path}: truncated entry (header length {hlen} > file size)")
            header = json.loads(f.read(hlen))
    except OSError as exc:
        raise CacheError(f"{path}: cannot read entry: {exc}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CacheError(f"{path}: corrupt entry header: {exc}") from exc
    expect = 16 + hlen + int(header.get("payload_bytes", -1))
    if size != expect:
        raise CacheError(f"{path}: truncated or padded entry ({size} bytes, expected {expect})")
    return header, 16 + hlen


def decode_entry(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(header, arrays) of an entry file; CacheError naming the file when anything is wrong."""
    header, start = read_header(path)
    with open(path, "rb") as f:
        f.seek(start)
        body = f.read()
    if zlib.crc32(body) != header["crc32"]:
        raise CacheError(f"{path}: corrupt entry (payload checksum mismatch)")
    arrays = {}
    try:
        for spec in header["arrays"]:
            buf = body[spec["offset"] : spec["offset"] + spec["nbytes"]]
            arrays[spec["name"]] = _decode_array(buf, spec)
    except (KeyError, ValueError, zlib.error) as exc:
        raise CacheError(f"{path}: corrupt entry: {exc}") from exc
    return header, arrays


def entry_is_valid(path: Path, key: str, full: bool = True) -> bool:
    """True if ``path`` is a complete entry with this key (``full``: also check the CRC)."""
    try:
        header, start = read_header(path)
        if header.get("key") != key:
            return False
        if full:
            with open(path, "rb") as f:
                f.seek(start)
                return zlib.crc32(f.read()) == header["crc32"]
        return True
    except (CacheError, KeyError, TypeError, ValueError):
        return False


def entry_path(root: Path, sequence: str, index: int) -> Path:
    """CACHE/entries/<sequence, %-quoted so any name is one folder>/<index>.top"""
    folder = urllib.parse.quote(sequence, safe="-_.")
    return Path(root) / "entries" / folder / f"{index:06d}{ENTRY_SUFFIX}"


def write_manifest(root: Path | str) -> dict[str, Any]:
    """Merge the shard manifests into ``manifest.json`` (atomic) and return it."""
    root = Path(root)
    merged: dict[str, Any] = {}
    for f in sorted((root / "manifest").glob("shard-*.json")):
        try:
            merged.update(json.loads(f.read_text()))
        except (OSError, json.JSONDecodeError):
            continue  # a shard manifest being replaced; --verify rebuilds from the entries

    def natural(item: tuple[str, Any]) -> tuple[str, int]:
        name, _, idx = item[0].rpartition("/")
        return name, int(idx) if idx.isdigit() else -1

    body = {
        "keyframes": dict(sorted(merged.items(), key=natural)),
        "totals": _totals(merged.values()),
    }
    atomic_write(
        root / "manifest.json", json.dumps(body, indent=1, sort_keys=True).encode(), fsync=True
    )
    return body


def _totals(stats: Iterable[dict[str, Any]]) -> dict[str, Any]:
    t: dict[str, Any] = {"keyframes": 0, "bytes": 0}
    t["before"] = dict.fromkeys(LABEL_NAMES, 0)
    t["after"] = dict.fromkeys(LABEL_NAMES, 0)
    for s in stats:
        t["keyframes"] += 1
        t["bytes"] += int(s.get("bytes", 0))
        for n in LABEL_NAMES:
            t["before"][n] += int(s["before"][n])
            t["after"][n] += int(s["after"][n])
    return t

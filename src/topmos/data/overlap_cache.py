"""The TOP pre-processing pipeline and its on-disk cache of temporal overlapping samples.

For every keyframe ``k`` of every sequence, the 4D sample builder gives the current scan (cropped,
current sensor frame) and its adjacent scans (default 6 past + 6 future, in the current frame).
:func:`compute_entry` runs :func:`topmos.geometry.overlap.temporal_overlap` against each adjacent
scan, keeps **every occupied sample** and seeded random subsets of the free and unknown ones,
capped at ``k_free`` and ``k_unknown`` times the occupied count (``None`` = all), and
:func:`preprocess` stores one entry file per keyframe.

Layout of a cache folder ``CACHE``::

    CACHE/params.json                     the settings (and the key) the cache was built with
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

Keying: every setting that changes an entry (``beam_divergence`` actually used, ``lambda_occ``,
``max_range``, ``min_confidence``, ``k_free``, ``k_unknown``, ``seed``, ``n_past``, ``n_future``,
``stride``, ``crop``, ``min_range`` and the format version) goes into a hash stored in every entry.
Opening a cache with other settings is an error unless ``overwrite`` is given (then stale entries
are recomputed, never reused). ``n_input`` and ``full_window`` only choose which keyframes are
processed and are not part of the key.

Robustness: entries are written to a temporary file and renamed (atomic); a rerun skips every
valid entry (header parses, key matches, size and CRC are right) and recomputes missing, stale,
truncated or corrupt ones; ``num_shards``/``shard`` split the keyframes between independent
processes (SLURM arrays, torchrun ranks); ``workers`` runs a process pool inside one shard.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import time
import urllib.parse
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from topmos.config import Config
from topmos.data.sample import DEFAULT_CROP, Sample4D, SampleBuilder
from topmos.data.scan import Sequence
from topmos.geometry.occupancy import balanced_subsample
from topmos.geometry.overlap import LABEL_NAMES, temporal_overlap

FORMAT_VERSION = 1
MAGIC = b"TOPOVL\x00\x01"
ENTRY_SUFFIX = ".top"
CHUNK_KEYFRAMES = 4  # consecutive keyframes per task: the builder reuses loaded scans

Pair = tuple[float, float]


class CacheError(ValueError):
    """An overlap cache is missing, corrupt, or was built with other settings (names the path)."""


class PreprocessSettings(Config):
    """Settings of the TOP pre-processing (every field but the last two changes the entries)."""

    beam_divergence: float | None = Field(None, gt=0.0, lt=1.5)  # rad; None: each sequence's
    lambda_occ: float = Field(0.9, gt=0.0, lt=1.0)
    max_range: float = Field(100.0, gt=0.0)
    min_confidence: float = Field(0.1, gt=0.0, le=1.0)
    k_free: float | None = Field(10.0, ge=0.0)  # cap: free <= k_free * occupied; None = all
    k_unknown: float | None = Field(5.0, ge=0.0)  # cap: unknown <= k_unknown * occupied
    seed: int = 0
    n_past: int = Field(6, ge=0)
    n_future: int = Field(6, ge=0)
    stride: int = Field(1, ge=1)
    crop: tuple[Pair, Pair, Pair] | None = DEFAULT_CROP
    min_range: float = Field(0.0, ge=0.0)
    # keyframe selection only (not part of the key):
    n_input: int = Field(6, ge=1)
    full_window: bool = True  # only keyframes with all input, past and future scans

    def keyed(self, beam_divergence: float) -> dict[str, Any]:
        """The settings that determine an entry, with the beam divergence actually used."""
        d = self.model_dump(mode="json", exclude={"n_input", "full_window"})
        d["beam_divergence"] = float(beam_divergence)
        d["format_version"] = FORMAT_VERSION
        return d


def entry_key(keyed: dict[str, Any]) -> str:
    """Hash (16 hex digits) of the keyed settings of an entry."""
    text = json.dumps(keyed, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def keyframe_indices(n_scans: int, s: PreprocessSettings) -> list[int]:
    """Scan indices of a sequence that get an entry."""
    if not s.full_window:
        return list(range(n_scans))
    back = max(s.n_input - 1, s.n_past) * s.stride
    ahead = s.n_future * s.stride
    return list(range(back, n_scans - ahead))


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
        p = np.asarray(current_points, dtype=np.float64)[self.beam_index]
        d = p / np.linalg.norm(p, axis=1, keepdims=True)
        return (d * self.distance[:, None]).astype(np.float32)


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


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# -- computing one entry --------------------------------------------------------------------------


def keyframe_rng(seed: int, sequence: str, index: int) -> np.random.Generator:
    """The generator of one keyframe's capping: independent of workers, shards and resumes."""
    return np.random.default_rng([seed, zlib.crc32(sequence.encode()), index])


def compute_entry(
    sample: Sample4D, beam_divergence: float, settings: PreprocessSettings
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, stats) of one keyframe: overlap samples against every adjacent scan, capped.

    arrays: beam_index, slot, distance, label, confidence (see :class:`CachedOverlap`), ordered by
    (label, beam_index, slot, distance). stats: class counts before / after capping and sizes.
    """
    cur = sample.current.points
    parts = []
    for slot, adj in enumerate(sample.adjacent):
        s = temporal_overlap(
            cur,
            adj.points,
            adj.origin,
            beam_divergence,
            lambda_occ=settings.lambda_occ,
            max_range=settings.max_range,
            min_confidence=settings.min_confidence,
            sort=False,  # the capped subset is sorted below
        )
        parts.append((s, np.full(len(s), slot, np.uint8)))
    if parts:
        beam = np.concatenate([p[0].beam_index for p in parts])
        slot_a = np.concatenate([p[1] for p in parts])
        dist = np.concatenate([p[0].distance for p in parts])
        label = np.concatenate([p[0].label for p in parts])
        conf = np.concatenate([p[0].confidence for p in parts])
    else:
        beam, slot_a = np.zeros(0, np.int32), np.zeros(0, np.uint8)
        dist, label, conf = np.zeros(0, np.float32), np.zeros(0, np.uint8), np.zeros(0, np.float32)
    before = np.bincount(label, minlength=3)
    rng = keyframe_rng(settings.seed, sample.sequence, sample.index)
    keep = balanced_subsample(label, rng, settings.k_free, settings.k_unknown)
    order = keep[np.lexsort((dist[keep], slot_a[keep], beam[keep], label[keep]))]
    arrays = {
        "beam_index": beam[order],
        "slot": slot_a[order],
        "distance": dist[order],
        "label": label[order],
        "confidence": conf[order],
    }
    after = np.bincount(arrays["label"], minlength=3)
    stats = {
        "n_current": len(cur),
        "n_adjacent": len(sample.adjacent),
        "offsets": [int(a.offset) for a in sample.adjacent],
        "before": {n: int(before[k]) for k, n in enumerate(LABEL_NAMES)},
        "after": {n: int(after[k]) for k, n in enumerate(LABEL_NAMES)},
    }
    return arrays, stats


# -- the pipeline ---------------------------------------------------------------------------------


def entry_path(root: Path, sequence: str, index: int) -> Path:
    """CACHE/entries/<sequence, %-quoted so any name is one folder>/<index>.top"""
    folder = urllib.parse.quote(sequence, safe="-_.")
    return Path(root) / "entries" / folder / f"{index:06d}{ENTRY_SUFFIX}"


@dataclass
class _Job:
    out: Path
    settings: PreprocessSettings
    sequences: list[Sequence]
    keys: list[str]
    thetas: list[float]


_JOB: _Job | None = None  # set in pool workers (fork) or in-process


def _init_worker(job: _Job) -> None:
    global _JOB
    _JOB = job


def _run_chunk(seq_pos: int, indices: list[int]) -> list[tuple[str, int, dict[str, Any]]]:
    """Compute and write the entries of consecutive keyframes of one sequence."""
    job = _JOB
    assert job is not None
    s = job.settings
    seq = job.sequences[seq_pos]
    builder = SampleBuilder(
        seq,
        n_input=1,  # the encoder input is not needed here
        n_past=s.n_past,
        n_future=s.n_future,
        stride=s.stride,
        crop=s.crop,
        min_range=s.min_range,
    )
    done = []
    for k in indices:
        sample = builder[k]
        arrays, stats = compute_entry(sample, job.thetas[seq_pos], s)
        header = {
            "key": job.keys[seq_pos],
            "sequence": seq.name,
            "index": int(k),
            "settings": s.keyed(job.thetas[seq_pos]),
            "stats": stats,
        }
        data = encode_entry(header, arrays)
        path = entry_path(job.out, seq.name, k)
        for stale in path.parent.glob(f"{path.name}.tmp-*"):
            stale.unlink(missing_ok=True)  # left by a killed run
        atomic_write(path, data)
        done.append((seq.name, int(k), dict(stats, bytes=len(data))))
    return done


@dataclass
class PreprocessReport:
    """What one :func:`preprocess` call did (this shard only)."""

    keyframes: int = 0  # in this shard
    computed: int = 0
    skipped: int = 0  # valid entries already present
    repaired: int = 0  # present but stale / truncated / corrupt, recomputed
    bytes: int = 0  # entry bytes of this shard's keyframes
    before: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LABEL_NAMES, 0))
    after: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LABEL_NAMES, 0))
    seconds: float = 0.0

    def add(self, stats: dict[str, Any]) -> None:
        self.bytes += int(stats.get("bytes", 0))
        for n in LABEL_NAMES:
            self.before[n] += int(stats["before"][n])
            self.after[n] += int(stats["after"][n])


def _sequence_theta(seq: Sequence, settings: PreprocessSettings) -> float:
    theta = settings.beam_divergence
    if theta is None:
        theta = float(getattr(seq, "beam_divergence", 0.0) or 0.0)
    if not theta > 0:
        raise CacheError(
            f"sequence {seq.name!r}: beam divergence is {theta}; give a positive "
            "--beam-divergence (rad)"
        )
    return float(theta)


def _check_params(out: Path, params: dict[str, Any], overwrite: bool) -> None:
    path = out / "params.json"
    if path.exists() and not overwrite:
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CacheError(f"{path}: unreadable ({exc}); pass overwrite to rebuild") from exc
        if old != params:
            diff = sorted(
                k
                for k in set(old.get("settings", {})) | set(params["settings"])
                if old.get("settings", {}).get(k) != params["settings"].get(k)
            )
            if old.get("thetas") != params["thetas"]:
                diff.append("beam_divergence (per sequence)")
            raise CacheError(
                f"{path}: the cache was built with other settings ({', '.join(diff) or 'format'}); "
                "use another --out folder or --overwrite (stale entries are then recomputed)"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(path, (json.dumps(params, indent=1, sort_keys=True) + "\n").encode())


def preprocess(
    sequences: list[Sequence],
    out: Path | str,
    settings: PreprocessSettings | None = None,
    workers: int = 1,
    num_shards: int = 1,
    shard: int = 0,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | bool = True,
) -> PreprocessReport:
    """Compute the overlap entries of every keyframe of ``sequences`` (this shard's share).

    out: the cache folder. workers: processes (1 = in this process). num_shards / shard: this
    call handles the keyframe chunks ``c`` with ``c % num_shards == shard``. progress: True for a
    rich progress bar with ETA, False for none, or a callback ``(done, total)``.
    Returns a :class:`PreprocessReport`; writes manifest.json (see the module docstring).
    """
    t0 = time.perf_counter()
    settings = settings or PreprocessSettings()
    out = Path(out)
    if num_shards < 1 or not 0 <= shard < num_shards:
        raise ValueError(f"shard {shard} of {num_shards}: need num_shards >= 1, 0 <= shard < K")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    names = [s.name for s in sequences]
    if len(set(names)) != len(names) or any(not n for n in names):
        raise CacheError(f"{out}: sequence names must be unique and non-empty, got {names}")
    thetas = [_sequence_theta(s, settings) for s in sequences]
    keys = [entry_key(settings.keyed(t)) for t in thetas]
    params = {
        "format_version": FORMAT_VERSION,
        "settings": settings.model_dump(mode="json"),
        "thetas": dict(zip(names, thetas, strict=True)),
    }
    _check_params(out, params, overwrite)

    # chunks of consecutive keyframes, dealt round-robin to the shards
    chunks: list[tuple[int, list[int]]] = []
    for pos, seq in enumerate(sequences):
        ks = keyframe_indices(len(seq), settings)
        for c in range(0, len(ks), CHUNK_KEYFRAMES):
            chunks.append((pos, ks[c : c + CHUNK_KEYFRAMES]))
    mine = [ch for c, ch in enumerate(chunks) if c % num_shards == shard]

    report = PreprocessReport(keyframes=sum(len(ks) for _, ks in mine))
    manifest: dict[str, dict[str, Any]] = {}
    todo: list[tuple[int, list[int]]] = []
    for pos, ks in mine:
        need = []
        for k in ks:
            path = entry_path(out, names[pos], k)
            if entry_is_valid(path, keys[pos]):
                header, _ = read_header(path)
                stats = dict(header["stats"], bytes=path.stat().st_size)
                manifest[f"{names[pos]}/{k}"] = stats
                report.skipped += 1
                report.add(stats)
            else:
                report.repaired += int(path.exists())
                need.append(k)
        if need:
            todo.append((pos, need))

    job = _Job(out, settings, list(sequences), keys, thetas)
    total = sum(len(ks) for _, ks in todo)
    with _Executor(job, todo, workers) as executor, _progress(progress, total) as advance:
        for results in executor:
            for name, k, stats in results:
                manifest[f"{name}/{k}"] = stats
                report.computed += 1
                report.add(stats)
            advance(len(results))

    shard_file = out / "manifest" / f"shard-{shard}-of-{num_shards}.json"
    atomic_write(shard_file, json.dumps(manifest, sort_keys=True).encode())
    write_manifest(out)
    report.seconds = time.perf_counter() - t0
    return report


class _Executor:
    """Runs the chunks in this process or in a process pool; entering it forks the workers and
    submits every chunk *before* the progress bar starts its thread. Iterate for the results."""

    def __init__(self, job: _Job, todo: list[tuple[int, list[int]]], workers: int):
        self.job, self.todo, self.workers = job, todo, workers
        self.pool = None
        self.futures: list = []

    def __enter__(self) -> _Executor:
        if self.workers > 1 and len(self.todo) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            methods = mp.get_all_start_methods()
            ctx = mp.get_context("fork" if "fork" in methods else "spawn")
            self.pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=ctx,
                initializer=_init_worker,
                initargs=(self.job,),
            )
            self.futures = [self.pool.submit(_run_chunk, pos, ks) for pos, ks in self.todo]
        return self

    def __iter__(self) -> Iterable[list]:
        if self.pool is None:
            _init_worker(self.job)
            for pos, ks in self.todo:
                yield _run_chunk(pos, ks)
            return
        from concurrent.futures import as_completed

        for fut in as_completed(self.futures):
            yield fut.result()

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            for f in self.futures:
                f.cancel()
            self.pool.shutdown(wait=True)


class _progress:
    """Context manager giving an ``advance(n)`` function (rich bar with ETA, callback or none)."""

    def __init__(self, progress: Callable[[int, int], None] | bool, total: int):
        self.progress, self.total, self.done = progress, total, 0
        self.bar = None

    def __enter__(self) -> Callable[[int], None]:
        if self.progress is True and self.total:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(
                TextColumn("preprocess"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
            )
            self.bar.start()
            self.task = self.bar.add_task("keyframes", total=self.total)

        def advance(n: int) -> None:
            self.done += n
            if self.bar is not None:
                self.bar.update(self.task, completed=self.done)
            elif callable(self.progress):
                self.progress(self.done, self.total)

        return advance

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.stop()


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
    atomic_write(root / "manifest.json", json.dumps(body, indent=1, sort_keys=True).encode())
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


# -- reading and verifying ------------------------------------------------------------------------


class OverlapCache:
    """Read access to a cache folder made by :func:`preprocess` (for training).

    >>> cache = OverlapCache("cache/")               # doctest: +SKIP
    >>> cache.check_builder(n_past=6, n_future=6, stride=1, crop=crop, min_range=0.0)
    >>> entry = cache.load("scene-0001", 12)         # CachedOverlap
    """

    def __init__(self, path: Path | str):
        self.root = Path(path)
        pfile = self.root / "params.json"
        if not pfile.is_file():
            raise CacheError(
                f"{self.root}: not an overlap cache (no params.json); run `topmos preprocess`"
            )
        try:
            self.params = json.loads(pfile.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CacheError(f"{pfile}: unreadable: {exc}") from exc
        if self.params.get("format_version") != FORMAT_VERSION:
            raise CacheError(
                f"{pfile}: cache format {self.params.get('format_version')}, this topmos reads "
                f"{FORMAT_VERSION}; rebuild it with `topmos preprocess`"
            )
        self.settings = PreprocessSettings.model_validate(self.params["settings"])
        self.thetas: dict[str, float] = self.params["thetas"]
        self._keys = {n: entry_key(self.settings.keyed(t)) for n, t in self.thetas.items()}

    def key(self, sequence: str) -> str:
        if sequence not in self._keys:
            raise CacheError(
                f"{self.root}: sequence {sequence!r} is not in this cache "
                f"(has {', '.join(sorted(self._keys)) or 'none'})"
            )
        return self._keys[sequence]

    def keyframes(self) -> list[tuple[str, int]]:
        """(sequence, index) of every entry file present (not checked; see :meth:`verify`)."""
        out = []
        for name in sorted(self._keys):
            folder = entry_path(self.root, name, 0).parent
            if folder.is_dir():
                for f in sorted(folder.glob(f"*{ENTRY_SUFFIX}")):
                    if f.stem.isdigit():
                        out.append((name, int(f.stem)))
        return out

    def __contains__(self, item: tuple[str, int]) -> bool:
        return entry_path(self.root, item[0], item[1]).is_file()

    def check_builder(
        self,
        n_past: int | None = None,
        n_future: int | None = None,
        stride: int | None = None,
        crop: Any = "unset",
        min_range: float | None = None,
        **expected: Any,
    ) -> None:
        """Raise CacheError if the cache was built with other settings than those given."""
        want: dict[str, Any] = dict(expected)
        for k, v in (("n_past", n_past), ("n_future", n_future), ("stride", stride)):
            if v is not None:
                want[k] = v
        if min_range is not None:
            want["min_range"] = float(min_range)
        if crop != "unset":
            want["crop"] = None if crop is None else [list(map(float, c)) for c in crop]
        have = self.settings.model_dump(mode="json")
        bad = []
        for k, v in want.items():
            if k not in have:
                raise CacheError(f"{self.root}: unknown cache setting {k!r}")
            h = have[k]
            if isinstance(h, list):
                h = [list(x) for x in h]
            if h != v and not (isinstance(v, float | int) and h == float(v)):
                bad.append(f"{k}: cache {h}, requested {v}")
        if bad:
            raise CacheError(
                f"{self.root}: built with other settings ({'; '.join(bad)}); rebuild it with "
                "`topmos preprocess` and the run's settings"
            )

    def load(self, sequence: str, index: int) -> CachedOverlap:
        """The entry of keyframe ``index`` of ``sequence``; CacheError if missing/corrupt/stale."""
        key = self.key(sequence)
        path = entry_path(self.root, sequence, int(index))
        if not path.is_file():
            have = sorted(i for name, i in self.keyframes() if name == sequence)
            hint = (
                f"the cache has keyframes {have[0]}..{have[-1]} of {sequence}"
                if have
                else f"the cache has no keyframe of {sequence}"
            )
            if self.settings.full_window:
                hint += (
                    f" (only keyframes with a full window of {self.settings.n_input} input, "
                    f"{self.settings.n_past} past and {self.settings.n_future} future scans are "
                    "pre-processed unless `--all-keyframes`)"
                )
            raise CacheError(
                f"{path}: no overlap entry for {sequence}/{index}; {hint}. If the run was "
                "interrupted, run `topmos preprocess` again to complete the cache"
            )
        header, arrays = decode_entry(path)
        if header.get("key") != key:
            raise CacheError(
                f"{path}: entry built with other settings than {self.root}/params.json"
            )
        stats = header["stats"]
        return CachedOverlap(
            sequence=sequence,
            index=int(index),
            beam_index=arrays["beam_index"],
            slot=arrays["slot"],
            distance=arrays["distance"],
            label=arrays["label"],
            confidence=arrays["confidence"].astype(np.float32),
            offsets=np.asarray(stats["offsets"], dtype=np.int64),
            stats=stats,
        )

    def verify(self, expected: Iterable[tuple[str, int]] | None = None) -> list[str]:
        """Problems found (empty = fine): every entry decoded, checked and its values validated;
        ``expected`` keyframes missing. Rewrites manifest.json from the entries."""
        problems: list[str] = []
        manifest: dict[str, Any] = {}
        wmin = self.settings.min_confidence
        for name, k in self.keyframes():
            path = entry_path(self.root, name, k)
            try:
                e = self.load(name, k)
            except CacheError as exc:
                problems.append(str(exc))
                continue
            n_adj = int(e.stats["n_adjacent"])
            checks = [
                (len(e) == sum(e.stats["after"].values()), "sample count differs from its stats"),
                (bool(np.all(e.label <= 2)), "labels outside 0..2"),
                (bool(np.all(e.slot < max(n_adj, 1))), "slot beyond the adjacent scans"),
                (bool(np.all(e.beam_index < e.stats["n_current"])), "beam index beyond the scan"),
                (bool(np.all(e.beam_index >= 0)), "negative beam index"),
                (bool(np.all(np.isfinite(e.distance) & (e.distance >= 0))), "bad distances"),
                (
                    bool(np.all((e.confidence >= wmin - 1e-3) & (e.confidence <= 1))),
                    "bad confidence",
                ),
            ]
            bad = [msg for ok, msg in checks if not ok]
            if bad:
                problems.append(f"{path}: {', '.join(bad)}")
                continue
            manifest[f"{name}/{k}"] = dict(e.stats, bytes=path.stat().st_size)
        if expected is not None:
            have = set(self.keyframes())
            missing = [f"{n}/{k}" for n, k in expected if (n, k) not in have]
            if missing:
                shown = ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
                problems.append(f"{self.root}: {len(missing)} keyframes not pre-processed: {shown}")
        # the verified entries become the manifest
        (self.root / "manifest").mkdir(exist_ok=True)
        for f in (self.root / "manifest").glob("shard-*.json"):
            f.unlink()
        atomic_write(
            self.root / "manifest" / "shard-0-of-1.json",
            json.dumps(manifest, sort_keys=True).encode(),
        )
        write_manifest(self.root)
        return problems

    def manifest(self) -> dict[str, Any]:
        path = self.root / "manifest.json"
        if not path.is_file():
            return write_manifest(self.root)
        return json.loads(path.read_text())

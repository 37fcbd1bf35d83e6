"""The TOP pre-processing of a dataset folder (``topmos preprocess``), verifying a cache, and a
picture of one keyframe's overlap samples (``topmos show-overlap``)."""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from topmos.config import ConfigError, PreprocessConfig
from topmos.data.overlap.cache import OverlapCache
from topmos.data.overlap.compute import compute_entry
from topmos.data.overlap.format import CachedOverlap, CacheError, write_manifest
from topmos.data.overlap.preprocess import PreprocessReport, preprocess
from topmos.data.readers import DatasetError
from topmos.data.registry import open_dataset
from topmos.data.sample import SampleBuilder
from topmos.data.scan import Sequence
from topmos.io import ProgressArg, atomic_write, check_output_dir
from topmos.viz.overlap import plot_overlap_bev


@dataclass(frozen=True)
class DatasetSelection:
    """Which sequences of which dataset: its folder, reader (None: detect), split (None: all) and
    reader options."""

    path: Path
    kind: str | None = None
    split: str | None = None
    options: dict[str, Any] | None = None

    def sequences(self) -> list[Sequence]:
        ds = open_dataset(self.path, self.kind, **(self.options or {}))
        return ds.sequences(self.split)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "kind": self.kind,
            "split": self.split,
            "options": {
                k: v if isinstance(v, bool | int | float | None) else str(v)
                for k, v in (self.options or {}).items()
            },
        }


#: the dataset a cache was last built from (``--verify`` checks the inputs against it)
SOURCE_FILE = "source.json"


def read_source(cache: str | Path) -> DatasetSelection | None:
    """The :class:`DatasetSelection` recorded in a cache's ``source.json`` (None: none there)."""
    path = Path(cache) / SOURCE_FILE
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        return DatasetSelection(Path(d["path"]), d.get("kind"), d.get("split"), d.get("options"))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CacheError(f"{path}: unreadable ({exc}); delete it or pass DATA") from exc


@dataclass
class PreprocessResult:
    """What :func:`run_preprocess` did in this shard, and the cache's manifest so far (all
    shards)."""

    report: PreprocessReport
    manifest: dict[str, Any]


def run_preprocess(
    data: DatasetSelection,
    out: str | Path,
    config: PreprocessConfig,
    workers: int = 1,
    num_shards: int = 1,
    shard: int = 0,
    overwrite: bool = False,
    progress: ProgressArg = True,
) -> PreprocessResult:
    """Pre-process the sequences of ``data`` into the cache folder ``out`` (this shard's share;
    see :func:`topmos.data.overlap.preprocess.preprocess`)."""
    if shard >= num_shards:
        raise ConfigError(f"shard {shard} must be < num_shards {num_shards}")
    check_output_dir(out, "cache folder")  # an unusable --out fails before the data are read
    sequences = data.sequences()
    lengths = {s.name: len(s) for s in sequences}
    short = config.window.too_few_scans(lengths)
    if short is not None:  # else the run would write an empty cache and say nothing
        raise DatasetError(f"{data.path}: {short}")
    skipped = [n for n, k in lengths.items() if not config.window.keyframes(k)]
    if skipped:
        warnings.warn(
            f"{data.path}: {len(skipped)} of {len(lengths)} sequences have no keyframe (fewer "
            f"than the {config.window.scans_needed} scans one window needs): "
            + ", ".join(f"{n} ({lengths[n]} scans)" for n in skipped[:5])
            + (" ..." if len(skipped) > 5 else ""),
            stacklevel=2,
        )
    report = preprocess(
        sequences,
        out,
        config,
        workers=workers,
        num_shards=num_shards,
        shard=shard,
        overwrite=overwrite,
        progress=progress,
    )
    atomic_write(Path(out) / SOURCE_FILE, json.dumps(data.to_dict(), indent=1) + "\n")
    return PreprocessResult(report, write_manifest(out))


@dataclass
class VerifyResult:
    """The problems :func:`verify_cache` found (empty: fine), the valid entries, the manifest
    rebuilt from them, and the dataset the inputs were checked against (None: not checked)."""

    problems: list[str]
    entries: int
    manifest: dict[str, Any]
    checked_against: DatasetSelection | None = None


def verify_cache(cache_path: str | Path, data: DatasetSelection | None = None) -> VerifyResult:
    """Decode and check every entry of a cache and the fingerprints of their input scans against
    ``data`` (default: the dataset of the cache's ``source.json``, if it still exists); report
    the dataset's keyframes that have no entry. Rewrites the manifest from the valid entries."""
    cache = OverlapCache(cache_path)
    if data is None:
        data = read_source(cache_path)
        if data is not None and not data.path.is_dir():
            data = None  # the dataset moved: only the entries themselves can be checked
    expected = sequences = None
    if data is not None:
        sequences = data.sequences()
        window = cache.window
        expected = [(s.name, k) for s in sequences for k in window.keyframes(len(s))]
    problems = cache.verify(expected, sequences)
    return VerifyResult(problems, len(cache.keyframes()), cache.manifest(), data)


@dataclass
class OverlapPicture:
    """A written overlap picture and how many samples it shows (per class: ``drawn``)."""

    path: Path
    samples: int
    drawn: dict[str, int]


def show_overlap(
    data: DatasetSelection,
    out: str | Path,
    scan: int,
    sequence: str | None = None,
    slot: int | None = None,
    cache: str | Path | None = None,
    config: PreprocessConfig | None = None,
    extent: float = 50.0,
) -> OverlapPicture:
    """A BEV of one keyframe's overlap samples coloured free / occupied / unknown.

    The samples come from the cache folder ``cache`` or are computed with ``config``; ``slot``
    shows one adjacent scan only. DatasetError / ConfigError / CacheError name what is wrong.
    """
    seqs = data.sequences()
    if not seqs:
        raise DatasetError(f"{data.path}: no sequences")
    by = {s.name: s for s in seqs}
    if sequence is not None and sequence not in by:
        raise DatasetError(f"{data.path}: no sequence {sequence!r}; have {', '.join(by)}")
    seq = by[sequence] if sequence is not None else seqs[0]
    entry: CachedOverlap | None = None
    if cache is not None:
        c = OverlapCache(cache)
        config = c.config
        entry = c.load(seq.name, scan)
        c.check_inputs([seq], [(seq.name, scan)], data=data.path)  # drawn over today's scans
    config = config or PreprocessConfig()
    builder = SampleBuilder.from_window(seq, config.window.for_targets())
    if not 0 <= scan < len(builder):
        raise ConfigError(f"--scan {scan}: sequence {seq.name!r} has scans 0..{len(builder) - 1}")
    sample = builder[scan]
    if slot is not None and not 0 <= slot < len(sample.adjacent):
        raise ConfigError(f"--slot {slot}: the keyframe has {len(sample.adjacent)} adjacent scans")
    if entry is None:
        theta = config.beam_divergence or seq.beam_divergence
        if not theta:
            raise CacheError(f"sequence {seq.name!r}: no beam divergence; give one (rad)")
        arrays, stats = compute_entry(sample, theta, config)
        entry = CachedOverlap(
            seq.name, scan, **arrays, offsets=np.asarray(stats["offsets"]), stats=stats
        )
    keep = np.ones(len(entry), bool)
    origins = np.array([a.origin for a in sample.adjacent]).reshape(-1, 3)
    what = f"{seq.name} scan {scan}, {len(sample.adjacent)} adjacent scans"
    if slot is not None:
        keep = entry.slot == slot
        origins = origins[slot : slot + 1]
        what = f"{seq.name} scan {scan}, adjacent offset {sample.adjacent[slot].offset:+d}"
    capped = ", ".join(
        f"{k} <= {v:g} x occupied" for k, v in (("free", config.k_free), ("unknown", config.k_unknown))
        if v is not None
    )  # fmt: skip
    budget = config.occupied_budget()
    if budget is not None:
        capped = f"budget {config.max_samples:,}, occupied <= {budget:,}, " + capped
    what += f"\nsamples as stored: {capped or 'no cap'}\ndrawn: a sample stratified by class"
    pos = entry.positions(sample.current.points)[keep]
    path, drawn = plot_overlap_bev(
        sample.current.points, pos, entry.label[keep], out, origins, extent, title=what
    )
    return OverlapPicture(path, int(keep.sum()), drawn)

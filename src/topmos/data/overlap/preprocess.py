"""The TOP pre-processing pipeline: every keyframe's overlap entry into a cache folder.

For every keyframe ``k`` of every sequence (:meth:`SampleWindow.keyframes`), the 4D sample builder
gives the current scan (cropped, current sensor frame) and its adjacent scans (default 6 past +
6 future, in the current frame); :func:`~topmos.data.overlap.compute.compute_entry` gives its
samples and :func:`preprocess` stores one entry file per keyframe
(:mod:`~topmos.data.overlap.format`).

Opening a cache folder with other settings is an error unless ``overwrite`` is given (then stale
entries are recomputed, never reused). Robustness: entries are written atomically
(:func:`topmos.io.atomic_write`); a rerun skips every valid entry (header parses, key matches,
size and CRC are right) and recomputes missing, stale, truncated or corrupt ones;
``num_shards``/``shard`` split the keyframes between independent processes (SLURM arrays,
torchrun ranks); ``workers`` runs a process pool inside one shard.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from topmos.config import PreprocessConfig
from topmos.data.overlap.compute import compute_entry
from topmos.data.overlap.format import (
    CacheError,
    cache_params,
    encode_entry,
    entry_is_valid,
    entry_key,
    entry_path,
    entry_settings,
    read_header,
    read_params,
    write_manifest,
)
from topmos.data.sample import SampleBuilder, resolve_window
from topmos.data.scan import Sequence
from topmos.geometry.overlap import LABEL_NAMES
from topmos.io import Progress, ProgressArg, atomic_write, remove_stale_temps

CHUNK_KEYFRAMES = 4  # consecutive keyframes per task: the builder reuses loaded scans


@dataclass
class _Job:
    out: Path
    config: PreprocessConfig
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
    config = job.config
    seq = job.sequences[seq_pos]
    builder = SampleBuilder.from_window(seq, config.window.for_targets())
    done = []
    for k in indices:
        sample = builder[k]
        arrays, stats = compute_entry(sample, job.thetas[seq_pos], config)
        header = {
            "key": job.keys[seq_pos],
            "sequence": seq.name,
            "index": int(k),
            "settings": entry_settings(config, job.thetas[seq_pos]),
            "stats": stats,
        }
        data = encode_entry(header, arrays)
        path = entry_path(job.out, seq.name, k)
        remove_stale_temps(path)  # left by a killed run
        atomic_write(path, data, fsync=True)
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


def _sequence_theta(seq: Sequence, config: PreprocessConfig) -> float:
    theta = config.beam_divergence
    if theta is None:
        theta = float(getattr(seq, "beam_divergence", 0.0) or 0.0)
    if not theta > 0:
        raise CacheError(
            f"sequence {seq.name!r}: beam divergence is {theta}; give a positive "
            "--beam-divergence (rad)"
        )
    return float(theta)


def _check_params(out: Path, params: dict[str, Any], overwrite: bool) -> None:
    """Write ``params.json``, or check that the one there has the same settings."""
    path = out / "params.json"
    if path.exists() and not overwrite:
        old = read_params(path, rebuild_hint="pass overwrite to rebuild")
        if old != params:
            diff = _differences(old["settings"], params["settings"])
            if old["thetas"] != params["thetas"]:
                diff.append("beam_divergence (per sequence)")
            raise CacheError(
                f"{path}: the cache was built with other settings ({', '.join(diff) or 'format'}); "
                "use another --out folder or --overwrite (stale entries are then recomputed)"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps(params, indent=1, sort_keys=True) + "\n", fsync=True)


def _differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the settings that differ between two nested mappings."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out


def preprocess(
    sequences: list[Sequence],
    out: Path | str,
    config: PreprocessConfig | None = None,
    workers: int = 1,
    num_shards: int = 1,
    shard: int = 0,
    overwrite: bool = False,
    progress: ProgressArg = True,
) -> PreprocessReport:
    """Compute the overlap entries of every keyframe of ``sequences`` (this shard's share).

    out: the cache folder. workers: processes (1 = in this process). num_shards / shard: this
    call handles the keyframe chunks ``c`` with ``c % num_shards == shard``. progress: True for a
    rich progress bar with ETA, False for none, or a callback ``(done, total)``.
    Returns a :class:`PreprocessReport`; writes manifest.json (:mod:`~topmos.data.overlap.format`).
    """
    t0 = time.perf_counter()
    config = config or PreprocessConfig()
    # the cache records the ego box actually used ("auto": the sequences' own)
    config = config.model_copy(update={"window": resolve_window(config.window, list(sequences))})
    out = Path(out)
    if num_shards < 1 or not 0 <= shard < num_shards:
        raise ValueError(f"shard {shard} of {num_shards}: need num_shards >= 1, 0 <= shard < K")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    names = [s.name for s in sequences]
    if len(set(names)) != len(names) or any(not n for n in names):
        raise CacheError(f"{out}: sequence names must be unique and non-empty, got {names}")
    thetas = [_sequence_theta(s, config) for s in sequences]
    keys = [entry_key(entry_settings(config, t)) for t in thetas]
    params = cache_params(config, dict(zip(names, thetas, strict=True)))
    _check_params(out, params, overwrite)

    # chunks of consecutive keyframes, dealt round-robin to the shards
    chunks: list[tuple[int, list[int]]] = []
    for pos, seq in enumerate(sequences):
        ks = config.window.keyframes(len(seq))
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

    job = _Job(out, config, list(sequences), keys, thetas)
    total = sum(len(ks) for _, ks in todo)
    with (
        _Executor(job, todo, workers) as executor,
        Progress("preprocess", total, progress) as bar,
    ):
        for results in executor:
            for name, k, stats in results:
                manifest[f"{name}/{k}"] = stats
                report.computed += 1
                report.add(stats)
            bar.advance(len(results))

    shard_file = out / "manifest" / f"shard-{shard}-of-{num_shards}.json"
    atomic_write(shard_file, json.dumps(manifest, sort_keys=True).encode(), fsync=True)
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

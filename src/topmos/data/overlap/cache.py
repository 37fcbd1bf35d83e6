"""Reading an overlap cache (for training) and verifying it (``topmos preprocess --verify``)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from topmos.config import PreprocessConfig, SampleWindow
from topmos.data.overlap.format import (
    ENTRY_SUFFIX,
    CachedOverlap,
    CacheError,
    decode_entry,
    entry_key,
    entry_path,
    entry_settings,
    read_params,
    write_manifest,
)
from topmos.io import atomic_write


class OverlapCache:
    """Read access to a cache folder made by :func:`~topmos.data.overlap.preprocess.preprocess`.

    >>> cache = OverlapCache("cache/")               # doctest: +SKIP
    >>> cache.check_window(run_config.data.window)
    >>> entry = cache.load("scene-0001", 12)         # CachedOverlap
    """

    def __init__(self, path: Path | str):
        self.root = Path(path)
        pfile = self.root / "params.json"
        if not pfile.is_file():
            raise CacheError(
                f"{self.root}: not an overlap cache (no params.json); run `topmos preprocess`"
            )
        self.params = read_params(pfile)
        self.config = PreprocessConfig.model_validate(self.params["settings"])
        self.thetas: dict[str, float] = self.params["thetas"]
        self._keys = {n: entry_key(entry_settings(self.config, t)) for n, t in self.thetas.items()}

    @property
    def window(self) -> SampleWindow:
        """The sample window the cache was built with."""
        return self.config.window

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

    def check_window(self, window: SampleWindow) -> None:
        """Raise CacheError unless ``window`` has the adjacent scans the cache was built with
        (:meth:`SampleWindow.for_targets`: n_past, n_future, stride, crop, min_range, ego_box;
        an ``ego_box: auto`` must be resolved first, :func:`topmos.data.sample.resolve_window`)."""
        if window.ego_box == "auto":
            raise CacheError(f"{self.root}: check_window needs the run's resolved ego_box")
        have, want = self.window.for_targets(), window.for_targets()
        if have == want:
            return
        a, b = have.model_dump(mode="json"), want.model_dump(mode="json")
        bad = [f"{k}: cache {a[k]}, requested {b[k]}" for k in a if a[k] != b[k]]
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
            w = self.window
            if w.full_window:
                hint += (
                    f" (only keyframes with a full window of {w.n_input} input, "
                    f"{w.n_past} past and {w.n_future} future scans are "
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
        wmin = self.config.min_confidence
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
            fsync=True,
        )
        write_manifest(self.root)
        return problems

    def manifest(self) -> dict[str, Any]:
        path = self.root / "manifest.json"
        if not path.is_file():
            return write_manifest(self.root)
        return json.loads(path.read_text())

"""Data for pre-training: (sequence, keyframe) pairs -> augmented 4D inputs + method targets.

One item (in a data-loader worker, numpy only)::

    rng     = default_rng([seed, epoch, item])        # reproducible whatever the worker layout
    sample  = SampleBuilder(sequence, ...)[keyframe]   # current-frame 4D sample
    aug     = Augmentation.sample(rng, augment)        # ONE transform for inputs and targets
    points  = aug.input_points(sample.input_points, rng)
    targets = task.make_targets(sample, aug, rng, cache_entry)

:class:`PretrainCollate` stacks a batch: input points with their time and batch index, the rows
of every sample's current points (``current_index``, sample 0's first: the order the methods'
beam indices assume) and ``task.collate(...)``.

:class:`EpochSampler` shuffles per epoch with a seeded permutation, splits the items over DDP
ranks itself (Lightning's ``set_epoch`` hook gives it the epoch) and yields ``(item, epoch)`` so
that each item's random draws depend only on the seed, the epoch and the item.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from topmos.config import DataSettings, PretrainConfig
from topmos.data.overlap.cache import OverlapCache
from topmos.data.overlap.format import CacheError
from topmos.data.readers import DatasetError
from topmos.data.registry import open_sequences
from topmos.data.sample import KeyframeSamples, resolve_window
from topmos.data.scan import Sequence
from topmos.geometry.augment import Augmentation, AugmentConfig
from topmos.models.batch import collate_inputs
from topmos.pretext.base import PretextTask


class PretrainDataset(KeyframeSamples, Dataset):
    """Augmented 4D samples and their pre-training targets.

    sequences: the sequences to draw keyframes from.
    task: the pre-training method (only its numpy ``make_targets`` runs here).
    keyframes: (sequence position, scan index) pairs; default: the window's keyframes
        (:meth:`SampleWindow.keyframes`); with a cache they must all have an entry (CacheError
        with the coverage otherwise) unless ``allow_partial`` (then the covered ones are used).
    cache: an overlap cache with ``load(sequence_name, index)`` (methods that need one).
    """

    def __init__(
        self,
        sequences: list[Sequence],
        task: PretextTask,
        data: DataSettings,
        augment: AugmentConfig,
        seed: int = 0,
        cache: Any | None = None,
        keyframes: list[tuple[int, int]] | None = None,
        allow_partial: bool = False,
        data_path: str | Path | None = None,
    ):
        if task.needs_overlap_cache and cache is None:
            raise CacheError(
                f"method {task.name!r} needs the overlap cache: run `topmos preprocess DATA --out "
                "CACHE` and pass --cache CACHE"
            )
        self.sequences = sequences
        self.task = task
        self.data = data
        self.augment = augment
        self.seed = int(seed)
        self.cache = cache
        self.allow_partial = allow_partial
        self.data_path = data_path
        self.coverage: tuple[int, int] | None = None  # (covered, selected) keyframes of the cache
        if keyframes is None:
            keyframes = self._default_keyframes()
        if not keyframes:
            w = data.window
            short = w.too_few_scans({s.name: len(s) for s in sequences})
            raise DatasetError(
                f"no training keyframes: {short.removeprefix('no keyframes: ')}"
                if short is not None
                else "no training keyframes: the overlap cache has no entries for the "
                f"sequences' keyframes ({w.n_input} input, {w.n_past} past, {w.n_future} future "
                f"scans, stride {w.stride})"
            )
        super().__init__(sequences, data.window, keyframes)

    def _default_keyframes(self) -> list[tuple[int, int]]:
        keys = [
            (s, k)
            for s, seq in enumerate(self.sequences)
            for k in self.data.window.keyframes(len(seq))
        ]
        if self.task.needs_overlap_cache and self.cache is not None:
            names = [(self.sequences[s].name, k) for s, k in keys]
            check = getattr(self.cache, "check_coverage", None)
            if check is not None:  # an OverlapCache: a partial one only when allowed
                covered = set(check(names, self.allow_partial, self.data_path))
            else:  # a cache object of a test or a program: what it has
                covered = set(self.cache.keyframes())
            keys = [key for key, name in zip(keys, names, strict=True) if name in covered]
            self.coverage = (len(keys), len(names))
        if self.data.max_samples is not None and len(keys) > self.data.max_samples:
            rng = np.random.default_rng([self.seed, 7])
            pick = np.sort(rng.choice(len(keys), self.data.max_samples, replace=False))
            keys = [keys[i] for i in pick]
        return keys

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        item, epoch, s, k = self.locate(key)
        rng = np.random.default_rng([self.seed, epoch, item])
        sample = self.builder(s)[k]
        aug = Augmentation.sample(rng, self.augment)
        points = aug.input_points(sample.input_points, rng).astype(np.float32)
        entry = None
        if self.task.needs_overlap_cache:
            entry = self.cache.load(sample.sequence, k)
        targets = self.task.make_targets(sample, aug, rng, entry)
        return {
            "points": points,
            "time": np.asarray(sample.input_time, dtype=np.int64),
            "intensity": sample.input_intensity,
            "n_current": int(sample.n_current),
            "targets": targets,
            "key": (sample.sequence, int(k)),
        }


class PretrainCollate:
    """Batch items of :class:`PretrainDataset` (picklable: runs in the workers).

    Returns the batched 4D input (:func:`topmos.models.batch.collate_inputs`: ``points``,
    ``time_index``, ``batch_index``, ``current_index``, ``n_current``, ``keys``) and ``targets``
    (``task.collate``).
    """

    def __init__(self, task: PretextTask):
        self.task = task

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, Any]:
        batch = collate_inputs(items)
        n_cur = [it["n_current"] for it in items]
        batch["targets"] = self.task.collate([it["targets"] for it in items], n_cur)
        return batch


class EpochSampler(Sampler):
    """Seeded per-epoch shuffling split over ``num_replicas`` ranks; yields ``(item, epoch)``.

    Like ``DistributedSampler`` (the index list is padded by wrapping around so every rank gets
    the same number of items) but the epoch travels with each index.
    """

    def __init__(
        self, n: int, shuffle: bool = True, seed: int = 0, num_replicas: int = 1, rank: int = 0
    ):
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} not in [0, {num_replicas})")
        self.n, self.shuffle, self.seed = int(n), shuffle, int(seed)
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return -(-self.n // self.num_replicas)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        if self.shuffle:
            order = np.random.default_rng([self.seed, 1, self.epoch]).permutation(self.n)
        else:
            order = np.arange(self.n)
        total = len(self) * self.num_replicas
        order = np.resize(order, total)  # wraps around to pad
        for i in order[self.rank : total : self.num_replicas]:
            yield int(i), self.epoch


def seed_worker(worker_id: int) -> None:
    """Seed numpy/random in a worker from torch's per-worker seed (items use their own rng)."""
    import random

    s = torch.initial_seed() % 2**32
    np.random.seed(s)  # noqa: NPY002 - for third-party code that uses the global generator
    random.seed(s)


def open_overlap_cache(cache_path: str | Path, data: DataSettings) -> OverlapCache:
    """Open the overlap cache and check it was built with the run's sample window."""
    cache = OverlapCache(cache_path)
    cache.check_window(data.window)
    return cache


class PretrainDataModule(L.LightningDataModule):
    """Lightning wrapper: builds the dataset in ``setup`` and the seeded, DDP-aware loader.

    Data come from ``data_path`` (opened with the registry, ``config.data`` selects split and
    sequences) or, for programmatic use, from ``sequences`` given directly; the overlap cache
    from ``cache_path`` (checked against the run's builder settings) or a ``cache`` object with
    ``keyframes()`` and ``load(sequence, index)``.
    """

    def __init__(
        self,
        config: PretrainConfig,
        task: PretextTask,
        data_path: str | Path | None = None,
        cache_path: str | Path | None = None,
        sequences: list[Sequence] | None = None,
        cache: Any | None = None,
        allow_partial: bool = False,
    ):
        super().__init__()
        if data_path is None and sequences is None:
            raise ValueError("PretrainDataModule: give data_path or sequences")
        self.allow_partial = allow_partial
        self.config = config
        self.task = task
        self.data_path = Path(data_path) if data_path is not None else None
        self.cache_path = Path(cache_path) if cache_path is not None else None
        self._sequences = sequences
        self._cache = cache
        self.dataset: PretrainDataset | None = None
        self.data: DataSettings | None = None  # config.data with the window resolved (setup)

    def setup(self, stage: str | None = None) -> None:
        if self.dataset is not None:
            return
        cfg = self.config
        if self._sequences is not None:
            seqs = self._sequences
        else:
            seqs = open_sequences(self.data_path, cfg.data)
        # ego_box "auto": the dataset's box, resolved once for the run (and its cache check)
        data = cfg.data.model_copy(update={"window": resolve_window(cfg.data.window, seqs)})
        self.data = data
        cache = self._cache
        if self.task.needs_overlap_cache and cache is None:
            if self.cache_path is None:
                raise CacheError(
                    f"method {cfg.method!r} needs the overlap cache: pass --cache CACHE "
                    "(made by `topmos preprocess`)"
                )
            cache = open_overlap_cache(self.cache_path, data)
        self.dataset = PretrainDataset(
            seqs,
            self.task,
            data,
            cfg.augment.build(),
            seed=cfg.train.seed,
            cache=cache,
            allow_partial=self.allow_partial,
            data_path=self.data_path,
        )
        if self.task.needs_overlap_cache and hasattr(cache, "check_inputs"):
            # no training on targets of an old trajectory: every entry used must have been
            # computed from the scans (points and poses) the data hold now
            keys = [(seqs[s].name, k) for s, k in self.dataset.keyframes]
            cache.check_inputs(seqs, keys, data=self.data_path, progress=cfg.train.progress_bar)

    def train_dataloader(self) -> DataLoader:
        assert self.dataset is not None, "setup() first"
        trainer = self.trainer
        replicas = trainer.world_size if trainer is not None else 1
        rank = trainer.global_rank if trainer is not None else 0
        sampler = EpochSampler(
            len(self.dataset), True, self.config.train.seed, num_replicas=replicas, rank=rank
        )
        workers = self.config.train.num_workers
        return DataLoader(
            self.dataset,
            batch_size=self.config.train.batch_size,
            sampler=sampler,
            collate_fn=PretrainCollate(self.task),
            num_workers=workers,
            worker_init_fn=seed_worker,
            persistent_workers=False,
            pin_memory=torch.cuda.is_available(),
            drop_last=False,
        )

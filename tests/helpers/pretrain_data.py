"""Helpers of the pre-training tests: a tiny synthetic set on disk (KITTI layout) + its cache.

One simulated street (nuscenes-small sensor, 10 keyframes), every 3rd point kept so a 4D sample
has ~3k points; 2 input scans, 2 past + 2 future adjacent scans, a 25 m crop: 6 keyframes with a
full window. :func:`build_tiny_dataset` takes about a second; :func:`tiny_top` is TOP on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from topmos.config import PreprocessConfig, SampleWindow, build
from topmos.data.overlap.preprocess import preprocess
from topmos.data.registry import open_dataset
from topmos.data.scan import InMemorySequence
from topmos.data.simulator import simulate_keyframes
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.training.datamodule import PretrainDataModule
from topmos.training.module import PretrainModule

CROP = ((-25.0, 25.0), (-25.0, 25.0), (-4.5, 4.5))
N_INPUT, N_PAST, N_FUTURE = 2, 2, 2

#: --set overrides that make a cpu-small run match the fixture and stay tiny
TINY = [
    f"data.window.n_input={N_INPUT}",
    f"data.window.n_past={N_PAST}",
    f"data.window.n_future={N_FUTURE}",
    "data.window.crop=[[-25, 25], [-25, 25], [-4.5, 4.5]]",
    "data.max_samples=null",
    "model.engine=torch",
    "model.out_dim=32",
    "pretext.decoder_hidden=[32, 16]",
    "pretext.max_recon_beams=256",
    "pretext.max_overlap_samples=2000",
    "train.num_workers=0",
    "train.progress_bar=false",
    "train.cpu_threads=1",
]


def tiny_sequence(seed: int = 0, n: int = 10) -> InMemorySequence:
    seq = simulate_keyframes("nuscenes-small", n, seed=seed)
    scans = [s.select(np.arange(len(s)) % 3 == 0) for s in seq.scans]
    return InMemorySequence(scans, name=seq.name, beam_divergence=seq.beam_divergence)


def build_tiny_dataset(base: Path) -> tuple[Path, Path]:
    """Write the tiny set under ``base``: (data root in KITTI layout, overlap cache)."""
    root = base / "tiny_kitti"
    write_kitti_sequence(tiny_sequence(), root, 0)
    cache = base / "tiny_cache"
    settings = PreprocessConfig(
        window=SampleWindow(
            n_past=N_PAST, n_future=N_FUTURE, n_input=N_INPUT, crop=CROP, ego_box="auto"
        )
    )
    preprocess(open_dataset(root).sequences("train"), cache, settings, progress=False)
    return root, cache


def tiny_top(root: Path, cache: Path) -> tuple[PretrainModule, PretrainDataModule]:
    """TOP on the tiny set (``cpu-small`` + :data:`TINY`): its module and set-up data module."""
    cfg = build("pretrain", "cpu-small", overrides=TINY)
    module = PretrainModule(cfg)
    dm = PretrainDataModule(cfg, module.task, root, cache)
    dm.setup("fit")
    return module, dm

"""Fixtures of the reliability tests (issue 10): a crafted checkpoint, topmos-written runs,
custom scan folders."""

from __future__ import annotations

import os
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.helpers.mos_scene import make_sequence, small_config


class RunsCode:
    """Unpickling this calls ``os.system("touch MARKER")``: what a hostile checkpoint does."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def crafted_checkpoint(path: Path, marker: Path) -> Path:
    """A plausible checkpoint (state_dict, hyper_parameters) whose pickle runs a command."""
    torch.save(
        {
            "state_dict": {"net.encoder.final.weight": torch.zeros(2, 2)},
            "hyper_parameters": {"config": {"model": {}}, "payload": RunsCode(marker)},
        },
        path,
    )
    return path


def write_scan_folder(folder: Path, n: int = 3, seed: int = 4, suffix: str = ".npy") -> Path:
    """A custom scan folder: ``n`` scans of the MOS test scene and their ``poses.txt``."""
    folder.mkdir(parents=True, exist_ok=True)
    seq = make_sequence(n, seed=seed)
    rows = []
    for i, scan in enumerate(seq):
        if suffix == ".npy":
            np.save(folder / f"{i:03d}.npy", scan.points)
        else:
            np.hstack([scan.points, np.zeros((len(scan), 1), np.float32)]).astype("<f4").tofile(
                folder / f"{i:03d}.bin"
            )
        rows.append(" ".join(f"{v:.17g}" for v in scan.pose[:3].ravel()))
    (folder / "poses.txt").write_text("\n".join(rows) + "\n")
    return folder


@pytest.fixture(scope="session")
def finetune_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run folder of a one-epoch ``fit_mos`` on the tiny MOS scene (checkpoints written by
    topmos' own Lightning hooks)."""
    from topmos.training.finetune import fit_mos

    out = tmp_path_factory.mktemp("ft") / "run"
    cfg = small_config(
        "train.epochs=1", "augment.enabled=false", "data.max_samples=2", "fewshot.val_max_scans=2"
    )
    fit_mos(cfg, [make_sequence(4, seed=1, name="a")], [make_sequence(3, seed=3, name="v")], out)
    return out


def flip_tensor_byte(path: Path, out: Path, record: int = 0, offset: int = 5) -> Path:
    """Copy the torch file ``path`` to ``out`` with one bit flipped inside a tensor's bytes."""
    import struct
    import zipfile

    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        infos = sorted(
            (i for i in z.infolist() if "/data/" in i.filename and i.file_size > offset),
            key=lambda i: -i.file_size,
        )
    info = infos[record]
    n, m = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    raw[info.header_offset + 30 + n + m + offset] ^= 0x10
    out.write_bytes(bytes(raw))
    return out

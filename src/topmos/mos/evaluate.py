"""Running a fine-tuned MOS network over scans: the evaluation runner and its helpers.

:func:`evaluate_model` runs the network over sequences and pools the paper's metrics
(:class:`~topmos.evaluation.metrics.MOSMetrics`); predictions are mapped back onto the full scans
(:func:`full_scan_prediction`: points outside the crop or inside ``min_range`` count as predicted
static, state -1 "not predicted") and can be handed to a writer per scan. The fine-tuning
validation uses the same :func:`update_metrics`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader

from topmos.config import ConfigError, DataSettings
from topmos.data.scan import Sequence
from topmos.evaluation.metrics import MOSMetrics, MOSReport
from topmos.io import Progress
from topmos.models.mos_head import MOSNet
from topmos.models.quiet import quiet_libraries
from topmos.mos.dataset import MOSCollate, MOSDataset


class ScanWriter(Protocol):
    """Receives the full-scan int8 state (1 / 0 / -1) of every evaluated scan."""

    def write(self, sequence: str, index: int, pred: np.ndarray) -> Path: ...


#: CPU threads of the network at inference (evaluate, predict) when neither ``--threads`` nor the
#: checkpoint's ``train.cpu_threads`` says otherwise: beside other CPU load one thread was within
#: 2x of the best choice whatever OMP_WAIT_POLICY says, while 2 threads with OpenMP's default
#: waiting were 9-16x slower than 1 (benchmarks/threads.py, docs/reliability.md)
DEFAULT_INFERENCE_THREADS = 1


@contextmanager
def cpu_threads(threads: int | None = None, configured: int | None = None) -> Iterator[int]:
    """Run the block with ``threads`` torch CPU threads (else ``configured``, else
    :data:`DEFAULT_INFERENCE_THREADS`); yields the number used and restores the previous one."""
    n = int(threads or configured or DEFAULT_INFERENCE_THREADS)
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(before)


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` -> CUDA when available, else CPU (and the understood library noise silenced)."""
    quiet_libraries()
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {device!r} requested but torch sees no CUDA device")
    return torch.device(device)


def full_scan_prediction(
    moving: np.ndarray, mask: np.ndarray, num_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Predictions of the network's current points on the whole scan.

    moving: (N_in,) bool, prediction of the points that entered the network, in scan order.
    mask: (num_points,) bool, which points of the scan entered the network.
    Returns ``(pred_moving (num_points,) bool, state (num_points,) int8)`` with state 1 moving,
    0 static, -1 not predicted (outside the crop / inside min_range).
    """
    if int(mask.sum()) != len(moving):
        raise ValueError(f"{len(moving)} predictions for {int(mask.sum())} masked points")
    pred = np.zeros(num_points, bool)
    pred[mask] = moving
    state = np.full(num_points, -1, np.int8)
    state[mask] = moving.astype(np.int8)
    return pred, state


def update_metrics(
    metrics: MOSMetrics, batch: dict[str, Any], logits: Tensor, threshold_logit: float = 0.0
) -> list[tuple[str, int, np.ndarray]]:
    """Add the batch's scans to ``metrics``; returns ``(sequence, index, state)`` per scan with the
    full-scan int8 state (1 moving, 0 static, -1 not predicted). Scans without labels are only
    predicted."""
    moving = (logits > threshold_logit).cpu().numpy()
    out = []
    start = 0
    for (seq, idx), n, info in zip(
        batch["keys"], batch["n_current"].tolist(), batch["eval"], strict=True
    ):
        pred, state = full_scan_prediction(
            moving[start : start + n], info["mask"], info["num_points"]
        )
        start += n
        if "mos" in info:
            metrics.update(
                pred,
                info["mos"],
                info["ego_mask"],
                info["object_index"],
                info["groups"],
                name=info["name"],
            )
        out.append((seq, idx, state))
    return out


def evaluate_model(
    net: MOSNet,
    sequences: list[Sequence],
    data: DataSettings,
    threshold: float = 0.5,
    batch_size: int = 1,
    num_workers: int = 0,
    device: torch.device | str = "cpu",
    keyframes: list[tuple[int, int]] | None = None,
    writer: ScanWriter | None = None,
    keep: set[tuple[str, int]] | None = None,
    progress: bool = True,
    description: str = "evaluate",
    console: Any = None,
) -> tuple[MOSReport, dict[tuple[str, int], np.ndarray], int]:
    """Run ``net`` over the scans of ``sequences`` (all, or ``keyframes``) and pool the metrics.

    Returns ``(report, kept, num_scans)``; ``kept`` maps each ``(sequence, index)`` in ``keep`` to
    its full-scan int8 state (1 moving, 0 static, -1 not predicted). ``writer`` receives every
    scan's state. Labelled scans enter the metrics; unlabelled ones are only predicted.
    """
    ds = MOSDataset(
        sequences, data, augment=None, keyframes=keyframes, evaluation=True, require_labels=False
    )
    p = float(threshold)
    logit = float(np.log(p / (1.0 - p)))
    metrics = MOSMetrics()
    kept: dict[tuple[str, int], np.ndarray] = {}

    def score(batch: dict[str, Any], logits: Tensor) -> None:
        for seq, idx, state in update_metrics(metrics, batch, logits, logit):
            if writer is not None:
                writer.write(seq, idx, state)
            if keep is not None and (seq, idx) in keep:
                kept[(seq, idx)] = state

    run_network(net, ds, score, batch_size, num_workers, device, progress, description, console)
    return metrics.compute(), kept, len(ds)


def run_network(
    net: torch.nn.Module,
    dataset: MOSDataset,
    on_batch: Callable[[dict[str, Any], Tensor], None],
    batch_size: int = 1,
    num_workers: int = 0,
    device: torch.device | str = "cpu",
    progress: bool = True,
    description: str = "evaluate",
    console: Any = None,
) -> None:
    """Call ``on_batch(batch, logits)`` for every batch of an evaluation dataset, in order.

    The network runs under inference mode on ``device``, in eval mode meanwhile (its training flag
    is restored afterwards, also when ``on_batch`` raises); ``on_batch`` runs outside inference
    mode, so an error there leaves no mode behind.
    """
    dev = torch.device(device)
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        collate_fn=MOSCollate(),
        num_workers=num_workers,
        pin_memory=dev.type == "cuda",
    )
    feeds = getattr(getattr(getattr(net, "encoder", None), "config", None), "input_features", None)

    def extra(batch: dict[str, Any]) -> dict[str, Any]:
        """The intensity, for an encoder whose inputs read it (other nets take four tensors)."""
        if feeds in (None, "constant") or batch.get("intensity") is None:
            return {}
        return {"intensity": batch["intensity"].to(dev)}

    was_training = net.training
    net.eval()
    net.to(dev)
    try:
        with Progress(description, len(dataset), progress, console) as bar:
            for batch in loader:
                with torch.inference_mode():
                    logits = net(
                        batch["points"].to(dev),
                        batch["time_index"].to(dev),
                        batch["batch_index"].to(dev),
                        batch["current_index"].to(dev),
                        **extra(batch),
                    )
                on_batch(batch, logits)
                bar.advance(len(batch["keys"]))
    finally:
        net.train(was_training)

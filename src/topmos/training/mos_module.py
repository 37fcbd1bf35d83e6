"""The MOS fine-tuning LightningModule, encoder initialisation and checkpoint loading.

``training_step``: encoder + MOS head on the batch's 4D input, binary cross-entropy on the current
points whose label is known (``mos != -1``); the pooled train IoU of the epoch (labelled points,
threshold ``loss.threshold``) is logged as ``train/iou``.

``validation_step``: predictions are mapped back onto the full scans and accumulated in a
:class:`~topmos.evaluation.metrics.MOSMetrics` (points that never entered the network count as
predicted static); at the end of the epoch ``val/recall_obj``, ``val/iou_wo`` and ``val/iou`` are
logged and the report is kept in :attr:`MOSModule.val_report` for checkpoint selection.

Optimiser: Adam, lr ``optim.lr`` multiplied by ``optim.lr_decay`` after every epoch or every step
(``optim.lr_decay_unit``). The whole :class:`FinetuneConfig` is stored in the checkpoint's
hyper-parameters (``hparams["config"]``), so a checkpoint alone rebuilds its network
(:func:`load_mos_checkpoint`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from topmos.evaluation.metrics import MOSMetrics, MOSReport
from topmos.models.encoder import EXPORT_FORMAT, EncoderConfig, SparseUNet4D
from topmos.models.mos_head import MOSNet
from topmos.training.finetune_config import FinetuneConfig

FINETUNE_PREFIX = "net."
ENCODER_PREFIXES = ("encoder.", "net.encoder.")  # pre-training module / fine-tuning module
ARCH_FIELDS = ("plan", "stem_channels", "planes", "in_channels", "out_dim")


class InitError(ValueError):
    """An ``--init`` file cannot initialise the encoder; the message names the file and keys."""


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


class MOSModule(L.LightningModule):
    """Encoder + MOS head. ``config``: a FinetuneConfig or its ``model_dump(mode="json")``."""

    def __init__(self, config: FinetuneConfig | dict[str, Any]):
        super().__init__()
        if isinstance(config, FinetuneConfig):
            config = config.model_dump(mode="json")
        self.save_hyperparameters({"config": config})
        self.cfg = FinetuneConfig.model_validate(config)
        self.net = MOSNet(self.cfg.model, self.cfg.head)
        self.val_metrics = MOSMetrics()
        self.val_report: MOSReport | None = None
        self._train_counts = torch.zeros(3, dtype=torch.long)  # tp, fp, fn of the epoch
        self.train_iou_history: list[float] = []  # pooled train IoU of each epoch (this process)

    @property
    def threshold_logit(self) -> float:
        p = self.cfg.loss.threshold
        return float(np.log(p / (1.0 - p)))

    def forward(self, batch: dict[str, Any]) -> Tensor:
        """(sum N_b,) moving logits of the batch's current points (``current_index`` order)."""
        return self.net(
            batch["points"], batch["time_index"], batch["batch_index"], batch["current_index"]
        )

    def bce(self, logits: Tensor, labels: Tensor) -> Tensor:
        """Mean binary cross-entropy over the labelled points (labels 0/1; -1 ignored)."""
        keep = labels >= 0
        if not bool(keep.any()):
            return logits.sum() * 0.0  # a batch of only unknown points: no gradient, no NaN
        pw = self.cfg.loss.pos_weight
        pos_weight = None if pw is None else torch.tensor(pw, device=logits.device)
        return F.binary_cross_entropy_with_logits(
            logits[keep], labels[keep].to(logits.dtype), pos_weight=pos_weight
        )

    # -- training ------------------------------------------------------------------------------
    def on_train_epoch_start(self) -> None:
        self._train_counts = torch.zeros(3, dtype=torch.long, device=self.device)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        logits = self(batch)
        labels = batch["targets"]
        loss = self.bce(logits, labels)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"non-finite fine-tuning loss {loss.item()} at step {self.global_step} "
                f"(samples {batch['keys']}); lower optim.lr or check the data"
            )
        with torch.no_grad():
            keep = labels >= 0
            pred = (logits > self.threshold_logit) & keep
            gt = (labels == 1) & keep
            tp = (pred & gt).sum()
            counts = torch.stack([tp, pred.sum() - tp, gt.sum() - tp])
            self._train_counts = self._train_counts.to(counts.device) + counts
        bs = len(batch["keys"])
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=bs)
        return loss

    def on_train_epoch_end(self) -> None:
        counts = self._train_counts
        if self.trainer is not None and self.trainer.world_size > 1:
            counts = self.all_gather(counts).sum(0)
        tp, fp, fn = (int(c) for c in counts)
        iou = tp / (tp + fp + fn) if tp + fp + fn > 0 else 0.0
        self.train_iou_history.append(iou)
        self.log("train/iou", iou, on_step=False, on_epoch=True, prog_bar=True, batch_size=1)

    # -- validation ----------------------------------------------------------------------------
    def on_validation_epoch_start(self) -> None:
        self.val_metrics = MOSMetrics()

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        logits = self(batch)
        update_metrics(self.val_metrics, batch, logits, self.threshold_logit)

    def on_validation_epoch_end(self) -> None:
        metrics = self.val_metrics
        if self.trainer is not None and self.trainer.world_size > 1:
            gathered: list[Any] = [None] * self.trainer.world_size
            torch.distributed.all_gather_object(gathered, metrics)
            metrics = MOSMetrics(metrics.size_bins)
            for m in gathered:
                metrics.merge(m)
        report = metrics.compute()
        self.val_report = report
        for name in ("recall_obj", "iou_wo", "iou"):
            v = getattr(report, name)
            # NaN (e.g. no moving object in the validation scans) is logged as -1: never "best"
            self.log(
                f"val/{name}", -1.0 if np.isnan(v) else v, prog_bar=name != "iou", batch_size=1
            )

    # -- optimiser -----------------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        o = self.cfg.optim
        opt = torch.optim.Adam(
            self.parameters(), lr=o.lr, betas=o.betas, weight_decay=o.weight_decay
        )
        gamma = o.lr_decay
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda n: gamma**n)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": o.lr_decay_unit}}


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


# --- weights in and out -------------------------------------------------------------------------


def _load_any(path: Path) -> Any:
    if not path.is_file():
        raise InitError(f"{path}: no such checkpoint or encoder file")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise InitError(f"{path}: not a readable torch file ({type(exc).__name__}: {exc})") from exc


def encoder_weights(path: str | Path) -> tuple[dict[str, Tensor], dict[str, Any] | None, str]:
    """The encoder ``state_dict`` in a file: ``(state, encoder config dict or None, source)``.

    Accepts an ``export-encoder`` file (``topmos.training.export``), a pre-training Lightning
    checkpoint (keys ``encoder.*``) or a fine-tuning checkpoint (keys ``net.encoder.*``); heads and
    decoders are dropped. Checkpoints are pickles: load only files you trust.
    """
    path = Path(path)
    obj = _load_any(path)
    if not isinstance(obj, dict):
        raise InitError(f"{path}: expected a checkpoint mapping, got {type(obj).__name__}")
    if obj.get("format") == EXPORT_FORMAT:
        from topmos.training.export import ExportError, read_export

        try:
            exp = read_export(path)
        except ExportError as exc:
            raise InitError(str(exc)) from exc
        return dict(exp["state_dict"]), dict(exp["config"]), "encoder export"
    if "state_dict" not in obj or not isinstance(obj["state_dict"], dict):
        raise InitError(
            f"{path}: neither a topmos encoder export nor a Lightning checkpoint (no 'state_dict')"
        )
    sd = obj["state_dict"]
    cfg = ((obj.get("hyper_parameters") or {}).get("config") or {}).get("model")
    for prefix in sorted(ENCODER_PREFIXES, key=len, reverse=True):
        state = {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}
        if state:
            kind = (
                "fine-tuning checkpoint" if prefix == "net.encoder." else "pre-training checkpoint"
            )
            return state, cfg if isinstance(cfg, dict) else None, kind
    raise InitError(
        f"{path}: the checkpoint holds no encoder weights (no keys starting with "
        f"{' or '.join(ENCODER_PREFIXES)}; first keys: {list(sd)[:5]})"
    )


def init_encoder(encoder: SparseUNet4D, path: str | Path) -> str:
    """Load only the encoder weights of ``path`` into ``encoder`` (strict); returns the source kind.

    Raises :class:`InitError` listing the missing, unexpected and wrongly shaped keys when the
    weights do not fit, with the architecture differences between the file's encoder config and
    ``encoder.config`` when the file records one.
    """
    path = Path(path)
    state, src_cfg, kind = encoder_weights(path)
    own = encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} (model {tuple(own[k].shape)})"
        for k in set(own) & set(state)
        if tuple(state[k].shape) != tuple(own[k].shape)
    )
    if missing or unexpected or wrong:
        hint = ""
        if src_cfg is not None:
            try:
                theirs = EncoderConfig.model_validate(src_cfg)
                diffs = [
                    f"model.{f}={getattr(theirs, f)!r} (config: {getattr(encoder.config, f)!r})"
                    for f in ARCH_FIELDS
                    if getattr(theirs, f) != getattr(encoder.config, f)
                ]
                if diffs:
                    hint = "; the file's encoder was built with " + ", ".join(diffs)
            except Exception:  # noqa: BLE001 - the hint is optional
                pass

        def show(xs: list[str]) -> str:
            return f"{len(xs)} {xs[:10]}{' ...' if len(xs) > 10 else ''}"

        raise InitError(
            f"{path} ({kind}): encoder weights do not fit the fine-tuning encoder: "
            f"missing keys {show(missing)}, unexpected keys {show(unexpected)}, "
            f"shape mismatches {show(wrong)}{hint}"
        )
    encoder.load_state_dict(state, strict=True)
    return kind


def load_mos_checkpoint(
    path: str | Path, engine: str | None = None
) -> tuple[MOSNet, FinetuneConfig]:
    """The fine-tuned network (eval mode, CPU) and its config from a ``topmos finetune`` checkpoint.

    ``engine`` overrides the stored sparse engine (``torch``, ``spconv`` or ``auto``).
    """
    path = Path(path)
    obj = _load_any(path)
    hp = obj.get("hyper_parameters") if isinstance(obj, dict) else None
    if not isinstance(hp, dict) or "config" not in hp or "state_dict" not in obj:
        raise InitError(
            f"{path}: not a `topmos finetune` checkpoint (no hyper_parameters.config / state_dict)"
        )
    try:
        cfg = FinetuneConfig.model_validate(hp["config"])
    except Exception as exc:  # noqa: BLE001
        raise InitError(f"{path}: not a fine-tuning checkpoint (config: {exc})") from exc
    model_cfg = cfg.model if engine is None else cfg.model.model_copy(update={"engine": engine})
    net = MOSNet(model_cfg, cfg.head)
    state = {
        k[len(FINETUNE_PREFIX) :]: v
        for k, v in obj["state_dict"].items()
        if k.startswith(FINETUNE_PREFIX)
    }
    result = net.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise InitError(
            f"{path}: weights do not fit the stored config: missing {result.missing_keys[:10]}, "
            f"unexpected {result.unexpected_keys[:10]}"
        )
    net.eval()
    return net, cfg

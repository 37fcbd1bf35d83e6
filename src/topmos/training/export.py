"""Export the pre-trained encoder from a Lightning checkpoint, and load it back.

The export file (``torch.save``, loadable with ``weights_only=True``) is the encoder's own
:meth:`~topmos.models.encoder.SparseUNet4D.export` mapping::

    {"format": "topmos.encoder", "version": 1,
     "config": EncoderConfig as a plain dict,      # rebuilds the exact network
     "state_dict": {name: tensor},                 # encoder weights only, decoder dropped
     "source": {"checkpoint": ..., "method": ..., "global_step": ..., "epoch": ...}}

Fine-tuning loads it with :func:`topmos.mos.checkpoint.load_encoder` (or takes the encoder weights
of any checkpoint, :func:`topmos.mos.checkpoint.init_encoder`). Only the encoder transfers: the pretext decoder
(and any neck a baseline adds) is not part of the export.
"""

from __future__ import annotations

from pathlib import Path

import torch

from topmos.config import EncoderConfig
from topmos.io import atomic_write
from topmos.models.encoder import EXPORT_FORMAT, EXPORT_VERSION, SparseUNet4D
from topmos.mos.checkpoint import ExportError, load_encoder_state

ENCODER_PREFIX = "encoder."


def find_checkpoint(path: str | Path) -> Path:
    """A checkpoint file from a file, a ``ckpt`` folder or a run folder (its ``last.ckpt``)."""
    p = Path(path)
    if p.is_file():
        return p
    for cand in (p / "last.ckpt", p / "ckpt" / "last.ckpt"):
        if cand.is_file():
            return cand
    if p.is_dir():
        ckpts = sorted(p.glob("*.ckpt")) or sorted((p / "ckpt").glob("*.ckpt"))
        if ckpts:
            return ckpts[-1]
        raise ExportError(f"{p}: no checkpoint (*.ckpt) in this folder or its ckpt/ subfolder")
    raise ExportError(f"{p}: no such checkpoint file or run folder")


def export_encoder(ckpt_path: str | Path, out_path: str | Path) -> Path:
    """Write the encoder of a pre-training checkpoint to ``out_path`` (atomically).

    ``ckpt_path``: a ``.ckpt`` file, or a run / ``ckpt`` folder (its ``last.ckpt``). Returns the
    output path. Checkpoints are pickles: load only files you trust.
    """
    ckpt = find_checkpoint(ckpt_path)
    try:
        obj = torch.load(ckpt, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ExportError(
            f"{ckpt}: not a readable checkpoint ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(obj, dict) or "state_dict" not in obj:
        raise ExportError(f"{ckpt}: not a Lightning checkpoint (no 'state_dict')")
    hparams = obj.get("hyper_parameters") or {}
    run_cfg = hparams.get("config")
    if not isinstance(run_cfg, dict) or "model" not in run_cfg:
        raise ExportError(
            f"{ckpt}: the checkpoint has no topmos pre-training config (hyper_parameters.config"
            ".model); was it written by `topmos pretrain`?"
        )
    try:
        enc_cfg = EncoderConfig.model_validate(run_cfg["model"])
    except Exception as exc:  # noqa: BLE001
        raise ExportError(f"{ckpt}: invalid encoder config: {exc}") from exc
    state = {
        k[len(ENCODER_PREFIX) :]: v.detach().cpu()
        for k, v in obj["state_dict"].items()
        if k.startswith(ENCODER_PREFIX)
    }
    if not state:
        raise ExportError(f"{ckpt}: no '{ENCODER_PREFIX}*' weights in the checkpoint")
    # check the weights rebuild the network before writing anything
    encoder = SparseUNet4D(enc_cfg.model_copy(update={"engine": "torch"}))
    load_encoder_state(encoder, state, ckpt)
    out = {
        "format": EXPORT_FORMAT,
        "version": EXPORT_VERSION,
        "config": enc_cfg.model_dump(mode="json"),
        "state_dict": state,
        "source": {
            "checkpoint": str(ckpt),
            "method": str(run_cfg.get("method", "")),
            "global_step": int(obj.get("global_step", -1)),
            "epoch": int(obj.get("epoch", -1)),
        },
    }
    return atomic_write(out_path, lambda f: torch.save(out, f))

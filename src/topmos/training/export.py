"""Export the pre-trained encoder from a Lightning checkpoint, and load it back.

The export file (``torch.save``, loadable with ``weights_only=True``) is the encoder's own
:meth:`~topmos.models.encoder.SparseUNet4D.export` mapping::

    {"format": "topmos.encoder", "version": 1,
     "config": EncoderConfig as a plain dict,      # rebuilds the exact network
     "state_dict": {name: tensor},                 # encoder weights only, decoder dropped
     "source": {"checkpoint": ..., "method": ..., "global_step": ..., "epoch": ...}}

Fine-tuning loads it with :func:`load_encoder`. Only the encoder transfers: the pretext decoder
(and any neck a baseline adds) is not part of the export.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from topmos.models.encoder import EXPORT_FORMAT, EXPORT_VERSION, EncoderConfig, SparseUNet4D

ENCODER_PREFIX = "encoder."


class ExportError(ValueError):
    """A checkpoint or an encoder file is missing or malformed; the message names the file."""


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
    _load_state(encoder, state, ckpt)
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
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp{os.getpid()}")
    torch.save(out, tmp)
    os.replace(tmp, out_path)
    return out_path


def read_export(path: str | Path) -> dict[str, Any]:
    """The checked export mapping of an encoder file (see the module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise ExportError(f"{p}: no such encoder file")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise ExportError(
            f"{p}: not a topmos encoder file ({type(exc).__name__}: {exc}); export one with "
            "`topmos export-encoder RUN_DIR/ckpt encoder.pt`"
        ) from exc
    if not isinstance(obj, dict) or obj.get("format") != EXPORT_FORMAT:
        fmt = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        hint = (
            " (a Lightning checkpoint? run `topmos export-encoder` on it)"
            if (isinstance(obj, dict) and "state_dict" in obj and "format" not in obj)
            else ""
        )
        raise ExportError(f"{p}: not a topmos encoder export (format {fmt!r}){hint}")
    version = obj.get("version")
    if not isinstance(version, int) or version < 1:
        raise ExportError(f"{p}: encoder export without a valid version ({version!r})")
    if version > EXPORT_VERSION:
        raise ExportError(
            f"{p}: encoder export version {version} is newer than this topmos supports "
            f"({EXPORT_VERSION}); upgrade topmos"
        )
    for key in ("config", "state_dict"):
        if not isinstance(obj.get(key), dict):
            raise ExportError(f"{p}: encoder export has no '{key}' mapping")
    return obj


def load_encoder(path: str | Path, engine: str | None = None) -> SparseUNet4D:
    """Rebuild the exported encoder (weights loaded, strict). ``engine`` overrides the stored one."""
    p = Path(path)
    obj = read_export(p)
    try:
        cfg = EncoderConfig.model_validate(obj["config"])
    except Exception as exc:  # noqa: BLE001
        raise ExportError(f"{p}: invalid encoder config in the export: {exc}") from exc
    if engine is not None:
        cfg = cfg.model_copy(update={"engine": engine})
    encoder = SparseUNet4D(cfg)
    _load_state(encoder, obj["state_dict"], p)
    return encoder


def _load_state(encoder: SparseUNet4D, state: dict[str, torch.Tensor], where: Path) -> None:
    own = encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
        for k in set(own) & set(state)
        if tuple(state[k].shape) != tuple(own[k].shape)
    )
    if missing or unexpected or wrong:
        raise ExportError(
            f"{where}: encoder weights do not match the stored config: "
            f"missing {missing[:8]}{'...' if len(missing) > 8 else ''}, "
            f"unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}, "
            f"wrong shapes {wrong[:8]}"
        )
    encoder.load_state_dict(state, strict=True)

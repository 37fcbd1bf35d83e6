"""Loading weights: encoder exports, pre-training and fine-tuning checkpoints.

* :func:`read_export` / :func:`load_encoder`: an ``export-encoder`` file (``torch.save`` of
  :meth:`~topmos.models.encoder.SparseUNet4D.export`, loadable with ``weights_only=True``),
  written by :func:`topmos.training.export.export_encoder`;
* :func:`encoder_weights` / :func:`init_encoder`: the encoder weights of any of those files (an
  export, a pre-training or a fine-tuning checkpoint) into a fine-tuning encoder, strictly;
* :func:`init_input_features` / :func:`adopt_input_features`: the encoder input features an
  ``--init`` file was trained with, and the fine-tuning config that uses them (a config that asks
  for other ones is an error naming both);
* :func:`load_finetuned`: the fine-tuned network, its :class:`FinetuneConfig` and its task (MOS
  or semantic segmentation, with the label space) from a ``topmos finetune`` checkpoint (what
  evaluation and prediction start from); :func:`load_mos_checkpoint` for MOS ones only.

Every file is read with :func:`topmos.mos.torchfile.safe_load` (``weights_only=True``, content
checksum verified): a file whose pickle asks for code is refused, naming the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from topmos.config import EncoderConfig, FinetuneConfig
from topmos.config.model import INPUT_CHANNELS
from topmos.data.label_spaces import LabelSpace, label_space
from topmos.models.encoder import EXPORT_FORMAT, EXPORT_VERSION, SparseUNet4D
from topmos.models.mos_head import MOSNet
from topmos.models.semseg_head import SemsegNet
from topmos.mos.torchfile import CheckpointError, safe_load

FINETUNE_PREFIX = "net."
ENCODER_PREFIXES = ("encoder.", "net.encoder.")  # pre-training module / fine-tuning module
ARCH_FIELDS = ("plan", "stem_channels", "planes", "in_channels", "out_dim")


class InitError(CheckpointError):
    """An ``--init`` file cannot initialise the encoder; the message names the file and keys."""


class ExportError(CheckpointError):
    """A checkpoint or an encoder file is missing or malformed; the message names the file."""


def state_mismatch(
    module: torch.nn.Module, state: dict[str, Tensor]
) -> tuple[list[str], list[str], list[str]]:
    """(missing keys, unexpected keys, shape mismatches) of ``state`` against ``module``."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = sorted(
        f"{k} {tuple(state[k].shape)} (model {tuple(own[k].shape)})"
        for k in set(own) & set(state)
        if tuple(state[k].shape) != tuple(own[k].shape)
    )
    return missing, unexpected, wrong


def read_export(path: str | Path) -> dict[str, Any]:
    """The checked export mapping of an encoder file (see the module docstring)."""
    p = Path(path)
    return check_export(safe_load(p, "encoder", ExportError), p)


def check_export(obj: Any, p: Path) -> dict[str, Any]:
    """``obj`` (a loaded file) if it is a valid encoder export, else ExportError naming ``p``."""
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
    load_encoder_state(encoder, obj["state_dict"], p)
    return encoder


def load_encoder_state(encoder: SparseUNet4D, state: dict[str, Tensor], where: Path) -> None:
    """Load ``state`` into ``encoder`` (strict); ExportError naming ``where`` if it does not fit."""
    missing, unexpected, wrong = state_mismatch(encoder, state)
    if missing or unexpected or wrong:
        raise ExportError(
            f"{where}: encoder weights do not match the stored config: "
            f"missing {missing[:8]}{'...' if len(missing) > 8 else ''}, "
            f"unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}, "
            f"wrong shapes {wrong[:8]}"
        )
    encoder.load_state_dict(state, strict=True)


def _load_any(path: Path) -> Any:
    return safe_load(path, "checkpoint or encoder", InitError)


def encoder_weights(path: str | Path) -> tuple[dict[str, Tensor], dict[str, Any] | None, str]:
    """The encoder ``state_dict`` in a file: ``(state, encoder config dict or None, source)``.

    Accepts an ``export-encoder`` file (:func:`read_export`), a pre-training Lightning
    checkpoint (keys ``encoder.*``) or a fine-tuning checkpoint (keys ``net.encoder.*``); heads and
    decoders are dropped. Loaded safely (:func:`~topmos.mos.torchfile.safe_load`).
    """
    path = Path(path)
    obj = _load_any(path)
    if not isinstance(obj, dict):
        raise InitError(f"{path}: expected a checkpoint mapping, got {type(obj).__name__}")
    if obj.get("format") == EXPORT_FORMAT:
        try:
            exp = check_export(obj, path)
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


def _inputs_of(cfg: dict[str, Any] | None) -> str:
    """The ``input_features`` a stored encoder config records (files without it: constant)."""
    return str((cfg or {}).get("input_features", "constant"))


def init_input_features(path: str | Path) -> str:
    """The encoder input features (``model.input_features``) the weights in ``path`` were trained
    with: an export, a pre-training or a fine-tuning checkpoint (a file recording none: the
    constant input of every file written before the setting existed)."""
    return _inputs_of(encoder_weights(path)[1])


def adopt_input_features(config: FinetuneConfig, path: str | Path) -> FinetuneConfig:
    """``config`` with the input features of the encoder in ``path``.

    A config that sets ``model.input_features`` explicitly to other features is an
    :class:`InitError` naming both; one that leaves it at its default takes the file's."""
    theirs = init_input_features(path)
    ours = config.model.input_features
    if theirs == ours:
        return config
    if "input_features" in config.model.model_fields_set:
        raise InitError(
            f"{path}: the encoder was trained with model.input_features={theirs!r}, the "
            f"fine-tuning config sets model.input_features={ours!r}; set it to {theirs!r} or "
            "leave it unset (the file's is then used)"
        )
    model = config.model.model_copy(
        update={"input_features": theirs, "in_channels": INPUT_CHANNELS[theirs]}
    )
    return config.model_copy(update={"model": model})


def init_encoder(encoder: SparseUNet4D, path: str | Path) -> str:
    """Load only the encoder weights of ``path`` into ``encoder`` (strict); returns the source kind.

    Raises :class:`InitError` listing the missing, unexpected and wrongly shaped keys when the
    weights do not fit, with the architecture differences between the file's encoder config and
    ``encoder.config`` when the file records one.
    """
    path = Path(path)
    state, src_cfg, kind = encoder_weights(path)
    theirs, ours = _inputs_of(src_cfg), encoder.config.input_features
    if theirs != ours:  # 1-channel inputs fit each other's weights: the shapes cannot tell
        raise InitError(
            f"{path} ({kind}): the encoder was trained with model.input_features={theirs!r}, the "
            f"fine-tuning encoder takes model.input_features={ours!r}; fine-tune with "
            f"--set model.input_features={theirs}"
        )
    missing, unexpected, wrong = state_mismatch(encoder, state)
    if missing or unexpected or wrong:
        diffs: list[str] = []
        if src_cfg is not None:
            try:
                theirs = EncoderConfig.model_validate(src_cfg)
                diffs = [
                    f"model.{f}={getattr(theirs, f)!r} (config: {getattr(encoder.config, f)!r})"
                    for f in ARCH_FIELDS
                    if getattr(theirs, f) != getattr(encoder.config, f)
                ]
            except Exception:  # noqa: BLE001 - the hint is optional
                pass
        # the useful line first: what differs and the option that fixes it; the keys after
        lead = f"{path} ({kind}): encoder weights do not fit the fine-tuning encoder"
        if diffs:
            fix = " ".join(
                f"--set model.{f}={getattr(theirs, f)}"
                for f in ARCH_FIELDS
                if getattr(theirs, f) != getattr(encoder.config, f) and f == "plan"
            )
            lead += f": the file's encoder was built with {', '.join(diffs)}"
            lead += f"; fine-tune with the same settings ({fix or 'the same model.* settings'})"

        def show(xs: list[str]) -> str:
            return f"{len(xs)} {xs[:3]}{' ...' if len(xs) > 3 else ''}"

        raise InitError(
            f"{lead}. Details: missing keys {show(missing)}, unexpected keys {show(unexpected)}, "
            f"shape mismatches {show(wrong)}"
        )
    encoder.load_state_dict(state, strict=True)
    return kind


@dataclass
class FinetunedModel:
    """A ``topmos finetune`` checkpoint's network (eval mode, CPU), config and task.

    task: ``mos`` (``net`` a :class:`MOSNet`, one moving logit per point) or ``semseg`` (``net`` a
    :class:`SemsegNet` over the classes of ``label_space``; None for MOS).
    """

    net: MOSNet | SemsegNet
    config: FinetuneConfig
    task: str
    label_space: LabelSpace | None = None


def read_finetune_checkpoint(path: str | Path) -> tuple[dict[str, Any], FinetuneConfig, str]:
    """``(checkpoint mapping, FinetuneConfig, task)`` of a ``topmos finetune`` checkpoint.

    The task is the hyper-parameter ``task`` (written by the semantic module) or the config's
    ``task``; checkpoints from before the semantic task are MOS ones.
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
    task = hp.get("task", cfg.task)
    if task != cfg.task:
        raise InitError(f"{path}: hyper-parameter task {task!r} but config task {cfg.task!r}")
    return obj, cfg, str(task)


def _load_net(net: torch.nn.Module, obj: dict[str, Any], path: Path) -> None:
    """The fine-tuning module's ``net.*`` weights into ``net`` (strict), then eval mode."""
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


def load_finetuned(path: str | Path, engine: str | None = None) -> FinetunedModel:
    """The network of any ``topmos finetune`` checkpoint, MOS or semantic segmentation.

    ``engine`` overrides the stored sparse engine (``torch``, ``spconv`` or ``auto``). A semantic
    checkpoint names its label space (``hyper_parameters.label_space`` and
    ``config.semseg.label_space``); its head is sized from the space and ``config.semseg.head``.
    """
    path = Path(path)
    obj, cfg, task = read_finetune_checkpoint(path)
    model_cfg = cfg.model if engine is None else cfg.model.model_copy(update={"engine": engine})
    if task == "semseg":
        name = obj["hyper_parameters"].get("label_space") or cfg.semseg.label_space
        try:
            space = label_space(str(name))
        except ValueError as exc:
            raise InitError(f"{path}: semantic checkpoint: {exc}") from exc
        semseg_net = SemsegNet(model_cfg, space.num_valid, cfg.semseg.head)
        _load_net(semseg_net, obj, path)
        return FinetunedModel(semseg_net, cfg, task, space)
    net = MOSNet(model_cfg, cfg.head)
    _load_net(net, obj, path)
    return FinetunedModel(net, cfg, task)


def load_mos_checkpoint(
    path: str | Path, engine: str | None = None
) -> tuple[MOSNet, FinetuneConfig]:
    """The fine-tuned MOS network (eval mode, CPU) and its config from a ``topmos finetune``
    checkpoint; a semantic-segmentation checkpoint is refused (use :func:`load_finetuned`).

    ``engine`` overrides the stored sparse engine (``torch``, ``spconv`` or ``auto``).
    """
    model = load_finetuned(path, engine)
    if not isinstance(model.net, MOSNet):
        space = model.label_space.name if model.label_space is not None else "?"
        raise InitError(f"{path}: a semantic-segmentation checkpoint ({space}), not a MOS one")
    return model.net, model.config

"""Profiles as data, and the one function that builds a run's config: :func:`build`.

A profile is a YAML file shipped with the package, ``topmos/config/profiles/<kind>-<name>.yaml``
(kinds: ``preprocess``, ``pretrain``, ``finetune``; names: ``paper``, ``cpu-small``). It holds
what differs from the config's defaults; a ``pretrain`` profile also has a ``methods`` section
with what each pre-training method sets on top (its authors' schedule, the scans it needs), a
``finetune`` profile a ``tasks`` section with what each fine-tuning task sets on top (``mos``,
``semseg``: e.g. the paper trains semantic segmentation for 300 epochs, MOS for 400).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, Literal

import yaml

from topmos.config.base import (
    Config,
    ConfigError,
    Overrides,
    apply_overrides,
    deep_merge,
    parse_override,
    read_yaml_mapping,
    validate,
)
from topmos.config.finetune import FinetuneConfig
from topmos.config.preprocess import PreprocessConfig
from topmos.config.pretrain import PretrainConfig

Kind = Literal["preprocess", "pretrain", "finetune"]
#: kind -> its config class
KINDS: dict[str, type[Config]] = {
    "preprocess": PreprocessConfig,
    "pretrain": PretrainConfig,
    "finetune": FinetuneConfig,
}
DEFAULT_METHOD = "top"
DEFAULT_TASK = "mos"
#: kind -> (the key that picks a section, the profile section holding one mapping per choice,
#: the default choice)
SECTIONS: dict[str, tuple[str, str, str]] = {
    "pretrain": ("method", "methods", DEFAULT_METHOD),
    "finetune": ("task", "tasks", DEFAULT_TASK),
}


def _folder() -> Any:
    return resources.files("topmos.config") / "profiles"


def profile_names(kind: str) -> list[str]:
    """The profiles shipped for ``kind``, e.g. ``["cpu-small", "paper"]``."""
    prefix = f"{kind}-"
    return sorted(
        f.name[len(prefix) : -len(".yaml")]
        for f in _folder().iterdir()
        if f.name.startswith(prefix) and f.name.endswith(".yaml")
    )


def profile_mapping(kind: str, profile: str) -> dict[str, Any]:
    """The raw mapping of profile ``profile`` of ``kind`` (a fresh copy)."""
    if kind not in KINDS:
        raise ConfigError(f"unknown config kind {kind!r}; available: {', '.join(KINDS)}")
    names = profile_names(kind)
    if profile not in names:
        raise ConfigError(f"unknown profile {profile!r} for {kind}; available: {', '.join(names)}")
    text = (_folder() / f"{kind}-{profile}.yaml").read_text()
    return yaml.safe_load(text) or {}


def method_names(profile: str = "paper") -> list[str]:
    """Pre-training methods with a section in the ``pretrain`` profile ``profile``."""
    return sorted(profile_mapping("pretrain", profile).get("methods", {}))


def task_names(profile: str = "paper") -> list[str]:
    """Fine-tuning tasks with a section in the ``finetune`` profile ``profile``."""
    return sorted(profile_mapping("finetune", profile).get("tasks", {}))


def build(
    kind: Kind,
    profile: str = "paper",
    path: str | Path | None = None,
    overrides: Overrides = None,
) -> Any:
    """The validated config of ``kind``: profile, then the YAML file ``path``, then ``overrides``.

    overrides: ``"key=value"`` text (``--set``) or ``(key, typed value)`` pairs (the CLI's own
    options), applied in order (see :data:`topmos.config.base.Overrides`). For ``pretrain`` the
    method is the ``method`` override, else the file's ``method``, else ``top``; its section of the
    profile is merged before the file. ``finetune`` picks its ``task`` (default ``mos``) from the
    ``tasks`` section the same way. A file may not name another profile or method than the
    command, nor another task. Errors are :class:`ConfigError` naming the file and the key.
    """
    data = profile_mapping(kind, profile)
    cls = KINDS[kind]
    items = list(overrides.items() if isinstance(overrides, dict) else (overrides or []))
    items = [parse_override(i) if isinstance(i, str) else i for i in items]
    loaded = read_yaml_mapping(path) if path is not None else {}
    asked: dict[str, Any] = {}
    if "profile" in cls.model_fields:
        asked["profile"] = profile
    if kind in SECTIONS:
        key, section, default = SECTIONS[kind]
        given = [v for k, v in items if k == key]
        choice = given[-1] if given else loaded.get(key, default)
        choices = data.pop(section, {})
        if choice not in choices:
            what = "pre-training method" if kind == "pretrain" else "fine-tuning task"
            raise ConfigError(f"unknown {what} {choice!r}; available: {', '.join(sorted(choices))}")
        deep_merge(data, choices[choice] or {})
        asked[key] = choice
    for key, want in asked.items():
        if key in loaded and loaded[key] != want:
            raise ConfigError(
                f"{path}: {key} is {loaded[key]!r} but the command asked for {want!r}; "
                "pass it on the command line instead"
            )
    data.update(asked)
    deep_merge(data, loaded)
    apply_overrides(data, items)
    return validate(cls, data, path)

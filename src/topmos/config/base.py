"""The base of every topmos config: a small typed (pydantic) model, YAML files, dotted overrides.

Every config in topmos derives from :class:`Config`: unknown keys and bad values are errors that
name the key. A config is built from (in order of priority, lowest first) its defaults or a
profile (:func:`topmos.config.build`), an optional YAML file, and dotted overrides: ``key=value``
text from the command line (``--set model.voxel_size=0.2``, the value parsed as YAML) or
``(key, value)`` pairs with typed values (what the CLI's own options set).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Self, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from topmos.io import atomic_write


class ConfigError(ValueError):
    """A configuration value or file is wrong; the message names the file and the key."""


class Config(BaseModel):
    """Base class: unknown keys are an error (a typo must not be silently ignored)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @classmethod
    def load(cls, path: str | Path | None = None, overrides: Overrides = None) -> Self:
        """Build the config from defaults, an optional YAML file and dotted overrides."""
        data: dict[str, Any] = read_yaml_mapping(path) if path is not None else {}
        apply_overrides(data, overrides)
        return validate(cls, data, path)

    def to_yaml(self, path: str | Path | None = None) -> str:
        """The config as YAML text (every field, JSON types); also written to ``path`` if given."""
        text = yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)
        if path is not None:
            atomic_write(path, text)
        return text


#: dotted overrides: ``"key=value"`` text (value parsed as YAML) or ``(key, typed value)`` pairs,
#: applied in order; a mapping is taken as its ``(key, value)`` items
Overrides = Iterable[str | tuple[str, Any]] | Mapping[str, Any] | None


C = TypeVar("C", bound=BaseModel)


def validate(cls: type[C], data: dict[str, Any], path: str | Path | None = None) -> C:
    """``cls.model_validate(data)``; a ConfigError naming the file (if any) and the key instead."""
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}invalid config:\n{exc}") from exc


def read_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """The mapping in YAML file ``path`` ({} for an empty file); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        loaded = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if loaded is not None and not isinstance(loaded, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(loaded).__name__}")
    return loaded or {}


def apply_overrides(data: dict[str, Any], overrides: Overrides) -> dict[str, Any]:
    """Apply dotted overrides (see :data:`Overrides`) to the mapping ``data`` in place."""
    items = overrides.items() if isinstance(overrides, Mapping) else (overrides or [])
    for item in items:
        apply_override(data, item)
    return data


def parse_override(item: str) -> tuple[str, Any]:
    """``"a.b=value"`` -> ``("a.b", value)`` with the value parsed as YAML (``3``, ``[1,2]``)."""
    if "=" not in item:
        raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. train.epochs=3")
    key, raw = item.split("=", 1)
    try:
        return key.strip(), yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {item!r}: value is not valid YAML: {exc}") from exc


def apply_override(data: dict[str, Any], item: str | tuple[str, Any]) -> None:
    """Apply one override in place: ``"a.b.c=value"`` text or an ``("a.b.c", value)`` pair."""
    key, value = parse_override(item) if isinstance(item, str) else item
    parts = [p for p in key.split(".") if p]
    if not parts:
        raise ConfigError(f"override {item!r}: empty key")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {item!r}: {part!r} is not a section")
        node = child
    node[parts[-1]] = value


def deep_merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """Merge ``extra`` into ``base`` in place (nested mappings merged, other values replaced)."""
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            deep_merge(base[key], value)
        else:
            base[key] = copy.deepcopy(value)
    return base

"""The pre-training methods by ``--method`` name: the one place a method is registered.

A new method is one module (a :class:`~topmos.pretext.base.PretextTask` subclass with its
:class:`~topmos.pretext.base.PretextConfig`), one entry below, and one section per profile in
``topmos/config/profiles/pretrain-*.yaml`` (its schedule; a test checks that both lists agree).
"""

from __future__ import annotations

from topmos.config import ConfigError, PretrainConfig
from topmos.pretext.also import AlsoTask
from topmos.pretext.base import PretextConfig, PretextTask
from topmos.pretext.occ4d import Occ4DTask
from topmos.pretext.top import TOPTask
from topmos.pretext.uno import UnoTask

#: name -> method class
PRETEXT: dict[str, type[PretextTask]] = {
    cls.name: cls for cls in (TOPTask, AlsoTask, Occ4DTask, UnoTask)
}


def get_pretext(name: str) -> type[PretextTask]:
    """The method class registered as ``name``."""
    if name not in PRETEXT:
        raise ValueError(
            f"unknown pre-training method {name!r}; available: {', '.join(sorted(PRETEXT))}"
        )
    return PRETEXT[name]


def available_pretext() -> list[str]:
    return sorted(PRETEXT)


def pretext_settings(config: PretrainConfig) -> PretextConfig:
    """The run's ``pretext`` section validated by its method's ``config_class``."""
    cls = get_pretext(config.method).config_class
    try:
        return cls.model_validate(config.pretext)
    except ValueError as exc:
        raise ConfigError(f"invalid 'pretext' settings for {config.method!r}:\n{exc}") from exc

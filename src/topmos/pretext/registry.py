"""The pre-training methods by ``--method`` name: the one place a method is registered.

A new method is one module (a :class:`~topmos.pretext.base.PretextTask` subclass with its
:class:`~topmos.pretext.base.PretextConfig`), one entry below, and one section per profile in
``topmos/config/profiles/pretrain-*.yaml`` (its schedule; a test checks that both lists agree).
"""

from __future__ import annotations

from pydantic import ValidationError

from topmos.config import ConfigError, PretrainConfig
from topmos.config.base import validation_message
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
    """The run's ``pretext`` section validated by its method's ``config_class``.

    A method setting ``time_slices`` left unset (the dense baselines' neck) becomes the run's
    ``data.window.n_input``: the neck has one channel group per input scan.
    """
    cls = get_pretext(config.method).config_class
    try:
        settings = cls.model_validate(config.pretext)
    except ValidationError as exc:
        raise ConfigError(
            f"invalid 'pretext' settings for {config.method!r}: {validation_message(exc)}"
        ) from exc
    if "time_slices" in cls.model_fields:
        n_input = config.data.window.n_input
        slices = getattr(settings, "time_slices", None)
        if slices is None:
            settings = settings.model_copy(update={"time_slices": n_input})
        elif slices < n_input:
            raise ConfigError(
                f"pretext.time_slices={slices} is less than data.window.n_input={n_input}: "
                f"the {config.method} neck needs one slice per input scan"
            )
    return settings

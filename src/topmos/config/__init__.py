"""Every setting of topmos, as small typed (pydantic) configs, and the profiles that fill them.

* :mod:`~topmos.config.base`: :class:`Config` (unknown keys are errors), YAML files, overrides;
* :mod:`~topmos.config.window`: the shared :class:`Box` and :class:`SampleWindow`;
* :mod:`~topmos.config.model`, :mod:`~topmos.config.data`: the encoder / MOS and semantic heads
  and the data sections;
* :mod:`~topmos.config.preprocess`, :mod:`~topmos.config.pretrain`,
  :mod:`~topmos.config.finetune`: one config per job;
* :mod:`~topmos.config.profiles`: YAML profiles (package data) and :func:`build`.

No module here imports torch or a dataset reader: every layer may use these types.
"""

from topmos.config.base import Config, ConfigError, Overrides
from topmos.config.data import AugmentSettings, DataSettings
from topmos.config.finetune import (
    PAPER_FRACTIONS,
    SELECTION_METRICS,
    TASK_SELECTION_METRICS,
    FewShotSettings,
    FinetuneConfig,
    FinetuneOptim,
    LossSettings,
    SemsegSettings,
)
from topmos.config.model import CHANNEL_PLANS, EncoderConfig, MOSHeadConfig, SemsegHeadConfig
from topmos.config.preprocess import PreprocessConfig
from topmos.config.pretrain import OptimSettings, PretrainConfig, TrainSettings
from topmos.config.profiles import build, method_names, profile_names
from topmos.config.window import EGO_BOXES, PAPER_CROP, Box, SampleWindow

__all__ = [
    "CHANNEL_PLANS",
    "EGO_BOXES",
    "PAPER_CROP",
    "PAPER_FRACTIONS",
    "SELECTION_METRICS",
    "TASK_SELECTION_METRICS",
    "AugmentSettings",
    "Box",
    "Config",
    "ConfigError",
    "DataSettings",
    "EncoderConfig",
    "FewShotSettings",
    "FinetuneConfig",
    "FinetuneOptim",
    "LossSettings",
    "MOSHeadConfig",
    "OptimSettings",
    "Overrides",
    "PreprocessConfig",
    "PretrainConfig",
    "SampleWindow",
    "SemsegHeadConfig",
    "SemsegSettings",
    "TrainSettings",
    "build",
    "method_names",
    "profile_names",
]

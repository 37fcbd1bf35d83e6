"""topmos: TOP (Temporal Overlapping Prediction) for LiDAR moving object segmentation.

Layers (imports point down this list only; ``lint-imports`` checks it, see
docs/architecture.md)::

    cli/                  parse, call one pipeline, print
    pipelines/            the jobs end to end: simulate, preprocess, pretrain, finetune, ...
    training/             Lightning modules, data modules, the fine-tuning fit
    mos/                  the MOS dataset, checkpoint loading, the evaluation runner
    pretext/  viz/        one file per pre-training method; every picture
    models/   evaluation/ sparse engine, encoder, heads; pure metrics, prediction files
    data/                 scans, readers, simulator, sample builder, overlap cache
    config/               typed settings and their YAML profiles
    geometry/  io.py      numpy only: rays, overlap, occupancy; atomic writes, progress
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("topmos")  # the installed distribution's, i.e. pyproject.toml's
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"

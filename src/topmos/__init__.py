"""topmos: TOP (Temporal Overlapping Prediction) for LiDAR moving object segmentation.

Layers (imports point down this list only)::

    geometry/   numpy only: rays, poses, overlap, occupancy
    data/       scans, readers, simulator, sample builder, caches
    models/     sparse engine, encoder, heads
    pretext/    one file per pre-training method behind one interface
    training/   evaluation/
    cli/

``viz`` holds every picture and may be called from any layer above ``data``.
"""

__version__ = "0.1.0"

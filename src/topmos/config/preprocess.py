"""Settings of the TOP pre-processing (paper Sec. 3.2): the temporal overlap of every keyframe.

Every field changes the cache entries except ``window.n_input`` and ``window.full_window``, which
only choose the keyframes that get one (see :mod:`topmos.data.overlap`).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from topmos.config.window import Windowed


class PreprocessConfig(Windowed):
    """Overlap search and capping settings, and the sample window the cache is built with."""

    beam_divergence: float | None = Field(None, gt=0.0, lt=1.5)  # rad; None: each sequence's
    lambda_occ: float = Field(0.9, gt=0.0, lt=1.0)
    max_range: float = Field(100.0, gt=0.0)
    min_confidence: float = Field(0.1, gt=0.0, le=1.0)
    k_free: float | None = Field(10.0, ge=0.0)  # cap: free <= k_free * occupied; None = all
    k_unknown: float | None = Field(5.0, ge=0.0)  # cap: unknown <= k_unknown * occupied
    seed: int = 0
    # the reference plane's normal in the coplanarity test: "unit" (normalised, the paper's words
    # "unit normal vector") or "unnormalised" (its formula d_i x a/|a| as written, the TOP
    # authors' code; admits more pairs)
    coplanarity_normal: Literal["unit", "unnormalised"] = "unit"

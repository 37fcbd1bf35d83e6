"""Settings of the TOP pre-processing (paper Sec. 3.2): the temporal overlap of every keyframe.

Every field changes the cache entries except ``window.n_input`` and ``window.full_window``, which
only choose the keyframes that get one (see :mod:`topmos.data.overlap`).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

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
    # per-keyframe budget of stored samples (None: no budget). It is shared 1 : k_free :
    # k_unknown (10 : 5 : 1 free : unknown : occupied with the paper's caps): at most
    # B = floor(max_samples / (1 + k_free + k_unknown)) occupied samples, then the caps on what
    # is kept; each class a seeded uniform subset (docs/overlap.md, "The sample budget")
    max_samples: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _budget_needs_caps(self) -> PreprocessConfig:
        if self.max_samples is None:
            return self
        if self.k_free is None or self.k_unknown is None:
            raise ValueError(
                "max_samples (a per-keyframe sample budget) needs k_free and k_unknown "
                "(the budget is shared in their ratios); set both or max_samples: null"
            )
        if self.max_samples < 1 + self.k_free + self.k_unknown:
            raise ValueError(
                f"max_samples {self.max_samples} < 1 + k_free + k_unknown "
                f"({1 + self.k_free + self.k_unknown:g}): the budget holds no occupied sample"
            )
        return self

    def occupied_budget(self) -> int | None:
        """B: the most occupied samples an entry keeps (None: all)."""
        if self.max_samples is None:
            return None
        assert self.k_free is not None and self.k_unknown is not None
        return int(self.max_samples // (1.0 + self.k_free + self.k_unknown))

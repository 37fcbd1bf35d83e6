"""Settings of the TOP pre-processing (paper Sec. 3.2): the temporal overlap of every keyframe.

Every field changes the cache entries except ``window.n_input`` and ``window.full_window``, which
only choose the keyframes that get one (see :mod:`topmos.data.overlap`).
"""

from __future__ import annotations

from typing import Any, Literal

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
    # is kept; each class a seeded uniform subset (docs/overlap.md, "The sample budget"). With
    # k_free or k_unknown None (keep all) there is no budget: max_samples is dropped
    max_samples: int | None = Field(None, ge=1)

    @model_validator(mode="before")
    @classmethod
    def _no_budget_without_caps(cls, data: Any) -> Any:
        # keeping all of a class ('all', None) leaves no ratio to share a budget in: no budget
        if isinstance(data, dict) and (
            ("k_free" in data and data["k_free"] is None)
            or ("k_unknown" in data and data["k_unknown"] is None)
        ):
            data = {k: v for k, v in data.items() if k != "max_samples"}
        return data

    @model_validator(mode="after")
    def _budget_holds_an_occupied_sample(self) -> PreprocessConfig:
        if self.max_samples is not None and self.k_free is not None and self.k_unknown is not None:
            if self.max_samples < 1 + self.k_free + self.k_unknown:
                raise ValueError(
                    f"max_samples {self.max_samples} < 1 + k_free + k_unknown "
                    f"({1 + self.k_free + self.k_unknown:g}): the budget holds no occupied sample"
                )
        return self

    def occupied_budget(self) -> int | None:
        """B: the most occupied samples an entry keeps (None: all)."""
        if self.max_samples is None or self.k_free is None or self.k_unknown is None:
            return None
        return int(self.max_samples // (1.0 + self.k_free + self.k_unknown))

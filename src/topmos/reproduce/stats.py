"""Statistics of the reproduction: several seeds per cell, paired against the scratch baseline.

The design is paired: for one seed every initialisation is fine-tuned on the same labelled subset
(``fewshot.seed``) with the same training seed and tested on the same test scans, so the
difference ``init - scratch`` of one seed removes the subset's luck, and the spread of those
differences over seeds is what an interval has to beat.

* :func:`summarize`: mean, sample standard deviation (``ddof=1``) and count of a cell's values;
* :func:`paired_difference`: the per-seed differences ``a_i - b_i``, their mean, a two-sided
  Student-t interval over seeds and how many seeds show each sign;
* :class:`ScanRecords` and :func:`bootstrap_difference`: the evaluation's own noise. Each
  evaluation keeps per-scan counts (TP / FP / FN / TN with and without ego points, the objects'
  recalls); resampling the test scans with replacement (the same draws for both inits and every
  seed) and recomputing the pooled metrics gives a percentile interval of the mean difference
  that holds the trained models fixed and varies only the test set;
* :func:`significant_winner`: the rule for bold: the best mean of a column is bold only when its
  paired t-interval against every other row of the column excludes zero.

Pure numpy (and scipy for the t quantile); metrics are fractions in [0, 1], NaN where undefined.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy import stats as sps

#: the metrics a :class:`ScanRecords` can recompute under resampling
BOOTSTRAP_METRICS = ("recall_obj", "iou_wo", "iou", "pred_moving_share")


@dataclass(frozen=True)
class Summary:
    """Mean, sample standard deviation (``ddof=1``; NaN for fewer than 2 values) and the number
    of finite values of one cell."""

    mean: float
    std: float
    n: int

    def to_dict(self) -> dict[str, Any]:
        return {k: _json(v) for k, v in asdict(self).items()}


def _finite(values: Sequence[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64).ravel()
    return a[np.isfinite(a)]


def _json(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def summarize(values: Sequence[float] | np.ndarray) -> Summary:
    """The :class:`Summary` of ``values`` (NaN values are left out and not counted)."""
    a = _finite(values)
    if len(a) == 0:
        return Summary(math.nan, math.nan, 0)
    std = float(a.std(ddof=1)) if len(a) > 1 else math.nan
    return Summary(float(a.mean()), std, int(len(a)))


@dataclass(frozen=True)
class PairedDifference:
    """``a - b`` over paired seeds: mean, sample s.d., the two-sided t interval at
    ``confidence`` (NaN bounds for fewer than 2 pairs) and the sign counts.

    ``bootstrap_low`` / ``bootstrap_high``: the percentile interval of the same mean difference
    under resampling of the test scans (:func:`bootstrap_difference`), when computed.
    """

    mean: float
    std: float
    n: int
    low: float
    high: float
    positive: int
    negative: int
    confidence: float = 0.95
    bootstrap_low: float = math.nan
    bootstrap_high: float = math.nan
    differences: tuple[float, ...] = field(default=())

    @property
    def excludes_zero(self) -> bool:
        """The t interval lies strictly on one side of zero."""
        return bool(self.low > 0.0 or self.high < 0.0)

    @property
    def bootstrap_excludes_zero(self) -> bool:
        return bool(self.bootstrap_low > 0.0 or self.bootstrap_high < 0.0)

    def to_dict(self) -> dict[str, Any]:
        d = {k: _json(v) for k, v in asdict(self).items() if k != "differences"}
        d["differences"] = [_json(float(x)) for x in self.differences]
        d["excludes_zero"] = self.excludes_zero
        return d


def t_interval(
    values: Sequence[float] | np.ndarray, confidence: float = 0.95
) -> tuple[float, float]:
    """Two-sided Student-t interval of the mean of ``values`` (NaN, NaN for fewer than 2)."""
    a = _finite(values)
    if len(a) < 2:
        return math.nan, math.nan
    half = float(sps.t.ppf(0.5 + confidence / 2.0, len(a) - 1)) * float(a.std(ddof=1))
    half /= math.sqrt(len(a))
    m = float(a.mean())
    return m - half, m + half


def paired_difference(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
) -> PairedDifference:
    """The paired difference ``a_i - b_i`` (``a`` and ``b`` aligned by seed; pairs with a NaN on
    either side are dropped)."""
    av = np.asarray(a, dtype=np.float64).ravel()
    bv = np.asarray(b, dtype=np.float64).ravel()
    if av.shape != bv.shape:
        raise ValueError(f"paired values must align: {av.shape} vs {bv.shape}")
    d = av - bv
    d = d[np.isfinite(d)]
    s = summarize(d)
    low, high = t_interval(d, confidence)
    return PairedDifference(
        mean=s.mean,
        std=s.std,
        n=s.n,
        low=low,
        high=high,
        positive=int(np.count_nonzero(d > 0)),
        negative=int(np.count_nonzero(d < 0)),
        confidence=confidence,
        differences=tuple(float(x) for x in d),
    )


@dataclass
class ScanRecords:
    """Per-scan counts of one evaluation, enough to recompute every pooled metric on any
    resampling of the scans.

    keys: (S,) scan identifiers ``"<sequence>/<index>"`` in evaluation order.
    conf_wo / conf: (S, 4) int64 TP, FP, FN, TN without / with ego points (unknown excluded).
    obj_scan: (M,) int64 scan position of each ground-truth moving object; obj_points /
    obj_tp: (M,) its counted points and true positives (``docs/metrics.md``).
    """

    keys: np.ndarray
    conf_wo: np.ndarray
    conf: np.ndarray
    obj_scan: np.ndarray
    obj_points: np.ndarray
    obj_tp: np.ndarray

    def __post_init__(self) -> None:
        self.keys = np.asarray(self.keys).astype(str)
        s = len(self.keys)
        self.conf_wo = np.asarray(self.conf_wo, np.int64).reshape(s, 4)
        self.conf = np.asarray(self.conf, np.int64).reshape(s, 4)
        self.obj_scan = np.asarray(self.obj_scan, np.int64).ravel()
        self.obj_points = np.asarray(self.obj_points, np.int64).ravel()
        self.obj_tp = np.asarray(self.obj_tp, np.int64).ravel()
        if not len(self.obj_scan) == len(self.obj_points) == len(self.obj_tp):
            raise ValueError("obj_scan, obj_points and obj_tp must have one entry per object")
        if len(self.obj_scan) and (self.obj_scan.min() < 0 or self.obj_scan.max() >= s):
            raise ValueError("obj_scan holds a scan position outside the records")

    @property
    def num_scans(self) -> int:
        return len(self.keys)

    def save(self) -> dict[str, np.ndarray]:
        """The arrays, for ``np.savez``."""
        return {
            "keys": self.keys,
            "conf_wo": self.conf_wo,
            "conf": self.conf,
            "obj_scan": self.obj_scan,
            "obj_points": self.obj_points,
            "obj_tp": self.obj_tp,
        }

    @staticmethod
    def load(arrays: Mapping[str, np.ndarray]) -> ScanRecords:
        return ScanRecords(**{k: np.asarray(arrays[k]) for k in ScanRecords.__dataclass_fields__})

    def metrics(self, weights: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Every metric of :data:`BOOTSTRAP_METRICS` under scan ``weights`` (B, S) (how often
        each scan is drawn); None: each scan once. Returns name -> (B,) (or () without weights).
        """
        single = weights is None
        w = np.ones((1, self.num_scans)) if single else np.asarray(weights, np.float64)
        if w.ndim != 2 or w.shape[1] != self.num_scans:
            raise ValueError(f"weights must be (B, {self.num_scans}), got {w.shape}")

        def pooled_iou(c: np.ndarray) -> np.ndarray:
            tp = w @ c[:, 0]
            den = w @ (c[:, 0] + c[:, 1] + c[:, 2])
            return _safe_div(tp, den)

        recall = self.obj_tp / np.maximum(self.obj_points, 1)
        r_scan = np.bincount(self.obj_scan, weights=recall, minlength=self.num_scans)
        m_scan = np.bincount(self.obj_scan, minlength=self.num_scans).astype(np.float64)
        c = self.conf_wo
        out = {
            "recall_obj": _safe_div(w @ r_scan, w @ m_scan),
            "iou_wo": pooled_iou(self.conf_wo),
            "iou": pooled_iou(self.conf),
            "pred_moving_share": _safe_div(w @ (c[:, 0] + c[:, 1]), w @ c.sum(axis=1)),
        }
        return {k: v[0] for k, v in out.items()} if single else out


def _safe_div(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    num = np.asarray(num, np.float64)
    den = np.asarray(den, np.float64)
    out = np.full(np.broadcast(num, den).shape, np.nan)
    ok = den > 0
    np.divide(num, den, out=out, where=ok)
    return out


def bootstrap_weights(keys: np.ndarray, n_boot: int, seed: int = 0) -> np.ndarray:
    """(n_boot, S) draw counts of S scans resampled with replacement; the generator is seeded by
    ``seed`` and the scan keys, so every evaluation of the same scans gets the same draws."""
    keys = np.asarray(keys).astype(str)
    digest = hashlib.sha256("\n".join(keys.tolist()).encode()).digest()
    rng = np.random.default_rng([seed, int.from_bytes(digest[:8], "little")])
    s = len(keys)
    if s == 0:
        return np.zeros((n_boot, 0))
    return rng.multinomial(s, np.full(s, 1.0 / s), size=n_boot).astype(np.float64)


def bootstrap_difference(
    a: Sequence[ScanRecords],
    b: Sequence[ScanRecords],
    metric: str,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Percentile interval of the mean over seeds of ``metric(a_i) - metric(b_i)`` when the
    test scans are resampled (the same draws for ``a_i`` and ``b_i``, which must hold the same
    scans). Returns ``(point estimate, low, high)``; NaN where undefined."""
    if metric not in BOOTSTRAP_METRICS:
        raise ValueError(f"unknown metric {metric!r}; one of {BOOTSTRAP_METRICS}")
    if len(a) != len(b):
        raise ValueError(f"paired records must align: {len(a)} vs {len(b)} seeds")
    if not a:
        return math.nan, math.nan, math.nan
    d, point = _bootstrap_mean_differences(a, b, metric, n_boot, seed)
    if len(d) == 0:
        return point, math.nan, math.nan
    tail = 100.0 * (1.0 - confidence) / 2.0
    return point, float(np.percentile(d, tail)), float(np.percentile(d, 100.0 - tail))


def _bootstrap_mean_differences(
    a: Sequence[ScanRecords], b: Sequence[ScanRecords], metric: str, n_boot: int, seed: int
) -> tuple[np.ndarray, float]:
    """(n_boot,) mean over seeds of the resampled differences (finite ones), and the point
    estimate (the mean of the unresampled differences)."""
    diffs, points = [], []
    for ra, rb in zip(a, b, strict=True):
        if ra.keys.shape != rb.keys.shape or not np.array_equal(ra.keys, rb.keys):
            raise ValueError("paired evaluations must hold the same test scans in the same order")
        w = bootstrap_weights(ra.keys, n_boot, seed)
        diffs.append(ra.metrics(w)[metric] - rb.metrics(w)[metric])
        points.append(float(ra.metrics()[metric] - rb.metrics()[metric]))
    d = np.mean(np.stack(diffs), axis=0)
    return d[np.isfinite(d)], float(np.mean(points))


def bootstrap_difference_sd(
    a: Sequence[ScanRecords],
    b: Sequence[ScanRecords],
    metric: str,
    n_boot: int = 1000,
    seed: int = 0,
) -> float:
    """Standard deviation of the mean paired difference under resampling of the test scans
    (the same draws for every seed: the part of the test split's noise that seeds do not
    average out when all seeds are tested on the same scans)."""
    if metric not in BOOTSTRAP_METRICS:
        raise ValueError(f"unknown metric {metric!r}; one of {BOOTSTRAP_METRICS}")
    if len(a) != len(b):
        raise ValueError(f"paired records must align: {len(a)} vs {len(b)} seeds")
    if not a:
        return math.nan
    d, _ = _bootstrap_mean_differences(a, b, metric, n_boot, seed)
    return float(d.std(ddof=1)) if len(d) > 1 else math.nan


def minimum_detectable_effect(
    seed_sd: float,
    n: int,
    test_sd: float = 0.0,
    alpha: float = 0.05,
    power: float = 0.8,
) -> tuple[float, float]:
    """The smallest true paired difference a cell detects, and the half-width of its interval.

    The mean paired difference over ``n`` seeds has the standard error
    ``se = sqrt(seed_sd**2 / n + test_sd**2)``: ``seed_sd``, the s.d. of the per-seed
    differences (training, subset and per-seed test noise), and ``test_sd``, the bootstrap s.d.
    of the mean difference over the test scans (the test split's own noise, which seeds tested
    on the same scans share; 0 to leave it out). A two-sided test at level ``alpha`` with
    ``n - 1`` degrees of freedom then rejects zero with probability ``power`` when the true
    difference is at least ``(t_{1 - alpha / 2} + t_{power}) * se`` (the first number); the
    ``1 - alpha`` interval's half-width is ``t_{1 - alpha / 2} * se`` (the second: an observed
    difference beyond it excludes zero). NaN for fewer than 2 seeds or an undefined spread.
    """
    if n < 2 or not math.isfinite(seed_sd) or not math.isfinite(test_sd):
        return math.nan, math.nan
    se = math.sqrt(seed_sd**2 / n + test_sd**2)
    t_a = float(sps.t.ppf(1.0 - alpha / 2.0, n - 1))
    t_b = float(sps.t.ppf(power, n - 1))
    return (t_a + t_b) * se, t_a * se


def bootstrap_std(records: ScanRecords, metric: str, n_boot: int = 1000, seed: int = 0) -> float:
    """Standard deviation of ``metric`` of one evaluation under resampling of its test scans: the
    evaluation noise of a single number."""
    v = records.metrics(bootstrap_weights(records.keys, n_boot, seed))[metric]
    v = v[np.isfinite(v)]
    return float(v.std(ddof=1)) if len(v) > 1 else math.nan


def significant_winner(
    values: Mapping[str, Sequence[float]], confidence: float = 0.95
) -> str | None:
    """The row whose mean is highest, if its paired t interval against every other row excludes
    zero (rows aligned by seed); else None. Rows without a finite value are ignored."""
    means = {k: summarize(v).mean for k, v in values.items()}
    means = {k: m for k, m in means.items() if math.isfinite(m)}
    if len(means) < 2:
        return None
    best = max(means, key=lambda k: means[k])
    for other in means:
        if other != best and not paired_difference(values[best], values[other], confidence).low > 0:
            return None
    return best


def is_degenerate(pred_share: float, true_share: float, factor: float = 5.0) -> bool:
    """A selection that marks far too much moving: the share of points predicted moving is
    above ``factor`` times the true share (or above one half)."""
    if not (math.isfinite(pred_share) and math.isfinite(true_share)):
        return False
    return pred_share > 0.5 or pred_share > factor * true_share

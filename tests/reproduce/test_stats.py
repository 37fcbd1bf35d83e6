"""The paired statistics of the reproduction on hand-made numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topmos.reproduce.stats import (
    ScanRecords,
    bootstrap_difference,
    bootstrap_std,
    bootstrap_weights,
    is_degenerate,
    paired_difference,
    significant_winner,
    summarize,
    t_interval,
)

# two-sided 95 % Student t quantiles (tables): df 1, 2, 4
T975 = {1: 12.706205, 2: 4.302653, 4: 2.776445}


def test_summarize_by_hand() -> None:
    s = summarize([0.1, 0.2, 0.6])
    assert s.mean == pytest.approx(0.3)
    # deviations -0.2, -0.1, 0.3 -> squares 0.14, / (n - 1) = 0.07
    assert s.std == pytest.approx(math.sqrt(0.07))
    assert s.n == 3
    one = summarize([0.4, float("nan")])
    assert one.n == 1 and one.mean == pytest.approx(0.4) and math.isnan(one.std)
    assert summarize([]).n == 0 and math.isnan(summarize([]).mean)


def test_paired_difference_interval_and_signs_by_hand() -> None:
    a = [0.30, 0.42, 0.33]
    b = [0.29, 0.40, 0.30]  # differences 0.01, 0.02, 0.03: mean 0.02, s.d. 0.01
    d = paired_difference(a, b)
    assert d.mean == pytest.approx(0.02)
    assert d.std == pytest.approx(0.01)
    half = T975[2] * 0.01 / math.sqrt(3)
    assert (d.low, d.high) == (pytest.approx(0.02 - half), pytest.approx(0.02 + half))
    assert d.positive == 3 and d.negative == 0 and d.n == 3
    # three positive seeds out of three, and still no finding: half = 0.0248 > 0.02
    assert d.low < 0 < d.high and not d.excludes_zero
    five = paired_difference([0.30, 0.42, 0.33, 0.35, 0.31], [0.29, 0.40, 0.30, 0.33, 0.29])
    assert five.low > 0 and five.excludes_zero


def test_interval_crossing_zero_is_not_excluding() -> None:
    d = paired_difference([0.5, 0.4, 0.6, 0.5, 0.45], [0.45, 0.42, 0.5, 0.52, 0.44])
    diffs = np.array([0.05, -0.02, 0.1, -0.02, 0.01])
    half = T975[4] * diffs.std(ddof=1) / math.sqrt(5)
    assert d.low == pytest.approx(diffs.mean() - half)
    assert d.high == pytest.approx(diffs.mean() + half)
    assert d.low < 0 < d.high and not d.excludes_zero
    assert (d.positive, d.negative) == (3, 2)


def test_pairs_with_nan_are_dropped_and_one_pair_has_no_interval() -> None:
    d = paired_difference([0.5, float("nan"), 0.7], [0.4, 0.3, float("nan")])
    assert d.n == 1 and d.mean == pytest.approx(0.1)
    assert math.isnan(d.low) and math.isnan(d.high) and not d.excludes_zero
    with pytest.raises(ValueError, match="align"):
        paired_difference([1, 2], [1, 2, 3])


def test_t_interval_two_values() -> None:
    lo, hi = t_interval([1.0, 3.0])
    half = T975[1] * math.sqrt(2.0) / math.sqrt(2)
    assert (lo, hi) == (pytest.approx(2 - half), pytest.approx(2 + half))


def test_significant_winner_only_when_every_interval_excludes_zero() -> None:
    clear = {
        "scratch": [0.20, 0.22, 0.21, 0.23],
        "top": [0.30, 0.33, 0.31, 0.32],
        "also": [0.25, 0.26, 0.24, 0.27],
    }
    assert significant_winner(clear) == "top"
    # top has the best mean but ties with uno on one seed: its interval vs uno crosses zero
    close = {**clear, "uno": [0.33, 0.28, 0.30, 0.34]}
    assert summarize(close["top"]).mean > summarize(close["uno"]).mean
    assert paired_difference(close["top"], close["uno"]).low < 0
    assert significant_winner(close) is None
    # one seed: never a winner
    assert significant_winner({"a": [0.9], "b": [0.1]}) is None


def _records(
    conf_wo: list[tuple[int, int, int, int]], objects: list[tuple[int, int, int]]
) -> ScanRecords:
    """Records of len(conf_wo) scans; objects (scan, points, tp)."""
    s = len(conf_wo)
    conf = [(tp + 1, fp, fn, tn) for tp, fp, fn, tn in conf_wo]  # one ego TP per scan
    o = np.array(objects, dtype=np.int64).reshape(-1, 3)
    return ScanRecords(
        keys=np.array([f"seq/{i}" for i in range(s)]),
        conf_wo=np.array(conf_wo),
        conf=np.array(conf),
        obj_scan=o[:, 0],
        obj_points=o[:, 1],
        obj_tp=o[:, 2],
    )


def test_scan_records_pool_by_hand() -> None:
    r = _records([(2, 1, 1, 10), (0, 3, 2, 20)], [(0, 4, 2), (0, 2, 2), (1, 3, 0)])
    m = r.metrics()
    assert m["iou_wo"] == pytest.approx(2 / (2 + 4 + 3))
    assert m["iou"] == pytest.approx(4 / (4 + 4 + 3))
    assert m["recall_obj"] == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert m["pred_moving_share"] == pytest.approx(6 / 39)
    # weights: scan 1 drawn twice, scan 0 never
    w = np.array([[0.0, 2.0]])
    mw = r.metrics(w)
    assert mw["iou_wo"][0] == pytest.approx(0.0)
    assert mw["recall_obj"][0] == pytest.approx(0.0)
    w2 = np.array([[2.0, 0.0]])
    assert r.metrics(w2)["recall_obj"][0] == pytest.approx(0.75)


def test_bootstrap_draws_depend_on_the_scans_only() -> None:
    keys = np.array(["a/0", "a/1", "b/0"])
    w1 = bootstrap_weights(keys, 50, seed=3)
    w2 = bootstrap_weights(keys.copy(), 50, seed=3)
    assert np.array_equal(w1, w2)
    assert (w1.sum(axis=1) == 3).all()
    assert not np.array_equal(w1, bootstrap_weights(np.array(["a/0", "a/1", "b/1"]), 50, seed=3))


def test_bootstrap_difference_zero_for_identical_and_positive_for_dominating() -> None:
    base = [(2, 1, 3, 50), (1, 2, 2, 40), (3, 0, 1, 60), (0, 1, 2, 30)]
    objs = [(0, 5, 2), (1, 3, 1), (2, 4, 3), (3, 2, 0)]
    a = _records(base, objs)
    point, lo, hi = bootstrap_difference([a, a], [a, a], "iou_wo", n_boot=200)
    assert point == 0 and lo == 0 and hi == 0
    # b finds one more object point on every scan (one FN becomes a TP): better everywhere
    better = [(tp + 1, fp, fn - 1, tn) for tp, fp, fn, tn in base]
    objs_b = [(s, p, min(p, t + 1)) for s, p, t in objs]
    b = _records(better, objs_b)
    point, lo, hi = bootstrap_difference([b], [a], "recall_obj", n_boot=300)
    assert point == pytest.approx(b.metrics()["recall_obj"] - a.metrics()["recall_obj"])
    assert 0 < lo <= point <= hi
    point, lo, hi = bootstrap_difference([b], [a], "iou_wo", n_boot=300)
    assert 0 < lo <= hi
    with pytest.raises(ValueError, match="same test scans"):
        bootstrap_difference([a], [_records(base[:3], objs[:3])], "iou_wo")


def test_bootstrap_std_shrinks_with_more_scans() -> None:
    rng = np.random.default_rng(0)

    def records(n: int) -> ScanRecords:
        tp = rng.integers(0, 10, n)
        conf = [(int(t), int(rng.integers(0, 5)), int(rng.integers(0, 5)), 100) for t in tp]
        return _records(conf, [(i, 10, int(rng.integers(0, 11))) for i in range(n)])

    assert bootstrap_std(records(400), "iou_wo", 300) < bootstrap_std(records(16), "iou_wo", 300)


def test_degenerate_selection_flag() -> None:
    assert is_degenerate(0.97, 0.06)  # nearly everything predicted moving
    assert is_degenerate(0.35, 0.05)  # 7x the true share
    assert not is_degenerate(0.08, 0.05)
    assert not is_degenerate(float("nan"), 0.05)


def test_minimum_detectable_effect_by_hand() -> None:
    from topmos.reproduce.stats import minimum_detectable_effect

    # 3 seeds, per-seed differences with s.d. 10 points, no test-split term:
    # t_0.975(2) = 4.302653, t_0.80(2) = 1.060660 (Student-t tables)
    mde, half = minimum_detectable_effect(0.10, 3)
    assert half == pytest.approx(4.302653 * 0.10 / 3**0.5, rel=1e-5)
    assert mde == pytest.approx((4.302653 + 1.060660) * 0.10 / 3**0.5, rel=1e-5)
    # 4 seeds and the test split's shared noise (bootstrap s.d. 2 points of the mean difference):
    # se = sqrt(0.1^2 / 4 + 0.02^2) = 0.0538516; t_0.975(3) = 3.182446, t_0.80(3) = 0.978472
    mde, half = minimum_detectable_effect(0.10, 4, 0.02)
    assert mde == pytest.approx((3.182446 + 0.978472) * 0.0538516, rel=1e-5)
    assert half == pytest.approx(3.182446 * 0.0538516, rel=1e-5)
    # more seeds shrink it; one seed cannot detect anything
    assert minimum_detectable_effect(0.10, 20)[0] < minimum_detectable_effect(0.10, 10)[0] < mde
    assert all(math.isnan(x) for x in minimum_detectable_effect(0.10, 1))


def test_bootstrap_sd_of_the_mean_difference() -> None:
    from topmos.reproduce.stats import bootstrap_difference_sd

    rng = np.random.default_rng(3)

    def records(tp: np.ndarray) -> ScanRecords:
        s = len(tp)
        conf = np.stack([tp, np.full(s, 5), np.full(s, 5), np.full(s, 100)], axis=1)
        return ScanRecords(
            np.array([f"q/{i}" for i in range(s)]), conf, conf, np.arange(s), tp + 5, tp
        )

    a = records(rng.integers(0, 20, 40))
    # the same model on both sides: no difference under any resampling
    assert bootstrap_difference_sd([a], [a], "iou_wo") == 0.0
    b = records(rng.integers(0, 20, 40))
    sd1 = bootstrap_difference_sd([a], [b], "iou_wo", n_boot=400)
    # two seeds with the same pair: the mean of two identical resampled differences, same s.d.
    assert bootstrap_difference_sd([a, a], [b, b], "iou_wo", n_boot=400) == pytest.approx(sd1)
    assert 0.0 < sd1 < 0.2

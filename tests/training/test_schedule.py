"""The pre-training learning-rate schedule, by hand."""

from __future__ import annotations

import math

import pytest

from topmos.training.schedule import warmup_cosine


def test_warmup_cosine_by_hand():
    total, a, b = 1000, 5e-6, 5e-5
    assert warmup_cosine(0, total, a, b) == pytest.approx(a)
    assert warmup_cosine(10, total, a, b) == pytest.approx((a + b) / 2)  # half of 2 % warm-up
    assert warmup_cosine(20, total, a, b) == pytest.approx(b)
    mid = 20 + (total - 20) / 2
    assert warmup_cosine(mid, total, a, b) == pytest.approx(b / 2)
    assert warmup_cosine(total, total, a, b) == pytest.approx(0.0, abs=1e-15)
    q = 20 + (total - 20) / 4
    want = 1e-6 + (b - 1e-6) * 0.5 * (1 + math.cos(math.pi / 4))
    assert warmup_cosine(q, total, a, b, lr_min=1e-6) == pytest.approx(want)
    lrs = [warmup_cosine(s, total, a, b) for s in range(total + 1)]
    assert max(lrs) == pytest.approx(b) and lrs.index(max(lrs)) == 20
    assert all(x >= y for x, y in zip(lrs[20:], lrs[21:], strict=False))  # monotone decay

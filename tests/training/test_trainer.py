"""Trainer helpers: the pointer to bf16-mixed, native-bf16 detection."""

from __future__ import annotations

import pytest
import torch

from topmos.training import trainer
from topmos.training.trainer import bf16_hint, cpu_has_native_bf16


def test_bf16_hint_only_for_float32_top_on_a_native_bf16_cpu():
    hint = bf16_hint("top", "cpu", "32-true", native_bf16=True)
    assert hint is not None and "--set train.precision=bf16-mixed" in hint
    assert bf16_hint("top", "cpu", "32", native_bf16=True) == hint
    for args in [
        ("top", "cpu", "32-true", False),  # emulated bf16: no gain expected
        ("top", "cpu", "bf16-mixed", True),  # already chosen
        ("top", "gpu", "32-true", True),
        ("also", "cpu", "32-true", True),  # measured for TOP only
    ]:
        assert bf16_hint(*args[:3], native_bf16=args[3]) is None, args


@pytest.mark.parametrize(
    ("avx512", "amx", "expected"), [(False, False, False), (True, False, True), (False, True, True)]
)
def test_native_bf16_is_either_cpu_feature(monkeypatch, avx512, amx, expected):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    assert cpu_has_native_bf16() is expected


def test_native_bf16_without_the_torch_probes(monkeypatch):
    monkeypatch.delattr(torch.cpu, "_is_avx512_bf16_supported", raising=False)
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported", raising=False)
    assert trainer.cpu_has_native_bf16() is False

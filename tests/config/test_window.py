"""The shared shapes: :class:`Box` and :class:`SampleWindow`, and reading settings written before
the ``window`` section existed."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from topmos.config import PAPER_CROP, Box, DataSettings, PreprocessConfig, SampleWindow


def test_box_is_written_as_pairs_and_read_back():
    b = Box.model_validate([[-1, 2], [-3, 4], [-5, 6]])
    assert b.pairs == ((-1.0, 2.0), (-3.0, 4.0), (-5.0, 6.0))
    assert b.lower == (-1.0, -3.0, -5.0) and b.upper == (2.0, 4.0, 6.0)
    assert b.model_dump(mode="json") == [[-1.0, 2.0], [-3.0, 4.0], [-5.0, 6.0]]
    assert Box.model_validate(b.model_dump()) == b
    assert Box.parse("-1,2,-3,4,-5,6") == b and Box.parse("none") is None
    with pytest.raises(ValidationError, match="min must be < max"):
        Box(x=(1, 1), y=(0, 1), z=(0, 1))
    with pytest.raises(ValidationError, match=r"\[\[xmin, xmax\]"):
        Box.model_validate([-70, -70, -5, 70, 70, 5])  # one tuple order only
    with pytest.raises(ValueError, match="xmin,xmax"):
        Box.parse("1,2,3")


def test_window_keyframes_and_parts():
    w = SampleWindow(n_input=3, n_past=2, n_future=1, stride=2)
    # back = max(n_input - 1, n_past) * stride = 4, ahead = n_future * stride = 2
    assert w.keyframes(10) == [4, 5, 6, 7]
    assert SampleWindow(n_input=6, n_past=0, n_future=6).keyframes(13) == [5, 6]
    assert w.model_copy(update={"full_window": False}).keyframes(3) == [0, 1, 2]
    t = w.for_targets()
    assert (t.n_input, t.full_window, t.n_past, t.n_future, t.stride) == (1, False, 2, 1, 2)
    i = w.for_inputs()
    assert (i.n_input, i.n_past, i.n_future) == (3, 0, 0)
    assert SampleWindow().crop == PAPER_CROP


def test_flat_window_fields_of_older_settings_are_read():
    old = {"n_past": 0, "n_future": 0, "full_window": False, "crop": None, "split": "val"}
    d = DataSettings.model_validate(old)
    assert d.split == "val" and d.window == SampleWindow(
        n_past=0, n_future=0, full_window=False, crop=None
    )
    # a cache params.json of before: flat settings
    p = PreprocessConfig.model_validate({"n_past": 2, "crop": [[-1, 1], [-1, 1], [-1, 1]]})
    assert p.window.n_past == 2 and p.window.crop == Box(x=(-1, 1), y=(-1, 1), z=(-1, 1))
    # a flat value wins over the same field of the window section
    d = DataSettings.model_validate({"window": {"n_past": 3, "n_input": 2}, "n_past": 1})
    assert (d.window.n_past, d.window.n_input) == (1, 2)
    with pytest.raises(ValidationError):
        DataSettings.model_validate({"window": {"n_pats": 3}})


def test_describe_names_what_the_window_applies():
    w = SampleWindow(n_input=4, stride=5, crop=[[-10, 10], [-20, 20], [-3, 1.5]], min_range=2.5)
    text = w.describe()
    assert text == (
        "4 input scans at stride 5, crop x[-10, 10] y[-20, 20] z[-3, 1.5] m, min_range 2.5 m, "
        "no ego box"
    )
    assert "no crop" in SampleWindow(crop=None).describe()
    assert SampleWindow(ego_box="auto").describe().endswith("the dataset's ego box")


def test_too_few_scans_says_how_many_it_has_and_needs():
    """The paper's 2 Hz window (stride 5, 6 input, 6 past, 6 future scans) needs 30 scans before
    and after a keyframe: 61 in all. 60 scans give none, and the message says both numbers."""
    w = SampleWindow(stride=5)
    assert w.scans_needed == 61
    assert w.keyframes(61) == [30] and w.keyframes(60) == []
    assert w.too_few_scans({"drive": 61}) is None
    msg = w.too_few_scans({"drive": 60})
    assert (
        "sequence drive has 60 scans, one window needs 61 (30 before the keyframe, 30 after" in msg
    )
    many = w.too_few_scans({"a": 12, "b": 40})
    assert "the longest of 2 sequences (b) has 40 scans, one window needs 61" in many
    # the inputs reaching further than the past targets set the scans before
    assert SampleWindow(n_input=10, n_past=2, n_future=1, stride=2).scans_needed == 9 * 2 + 2 + 1
    assert SampleWindow(full_window=False).scans_needed == 1

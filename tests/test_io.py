"""The one atomic write and the one progress helper."""

from __future__ import annotations

import pytest

from topmos.io import Progress, atomic_path, atomic_write, remove_stale_temps, temp_path


def test_atomic_write_bytes_text_and_writer(tmp_path):
    p = tmp_path / "sub" / "a.bin"
    assert atomic_write(p, b"\x00\x01") == p and p.read_bytes() == b"\x00\x01"
    atomic_write(p, "héllo")  # text is UTF-8
    assert p.read_bytes() == "héllo".encode()
    atomic_write(p, lambda f: f.write(b"xyz"), fsync=True)
    assert p.read_bytes() == b"xyz"
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.bin"]  # no temporary left


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    p = tmp_path / "a.json"
    atomic_write(p, "old")

    def broken(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(p, broken)
    assert p.read_text() == "old" and sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]
    with pytest.raises(FileNotFoundError, match="produced no file"), atomic_path(p):
        pass  # a writer that wrote nothing
    assert p.read_text() == "old"


def test_temporaries_are_hidden_and_stale_ones_removed(tmp_path):
    p = tmp_path / "000001.label"
    t = temp_path(p)
    assert t.parent == tmp_path and t.name.startswith(".") and not t.name.endswith(".label")
    (tmp_path / ".000001.label.tmp123").write_bytes(b"x")
    (tmp_path / ".000002.label.tmp123").write_bytes(b"y")
    remove_stale_temps(p)
    assert sorted(x.name for x in tmp_path.iterdir()) == [".000002.label.tmp123"]


def test_progress_callback_and_silence():
    seen = []
    with Progress("job", 5, lambda done, total: seen.append((done, total))) as bar:
        bar.advance(2)
        bar.update(completed=4, description="writing")
        bar.advance()
    assert seen == [(2, 5), (4, 5), (5, 5)] and bar.description == "writing"
    with Progress("job", 3, False) as bar:
        bar.advance(3)
    assert bar.done == 3

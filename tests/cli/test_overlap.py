"""`topmos preprocess` (and `--verify`) and `show-overlap` (the cache itself: data/overlap/)."""

from __future__ import annotations

from typer.testing import CliRunner

from topmos.cli import app
from topmos.data.overlap.cache import OverlapCache
from topmos.data.overlap.format import entry_path

runner = CliRunner()


def test_preprocess_verify_and_show_overlap(tmp_path):
    data, cache = tmp_path / "data", tmp_path / "cache"
    r = runner.invoke(
        app,
        ["simulate", str(data), "--preset", "nuscenes-small", "--scans", "12", "--keyframes-only"],
    )
    assert r.exit_code == 0, r.output
    args = ["preprocess", str(data), "--out", str(cache), "--n-past", "1", "--n-future", "1"]
    args += ["--n-input", "1", "--k-free", "all", "--quiet"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "computed" in r.output and "MiB per keyframe" in r.output
    c = OverlapCache(cache)
    assert c.config.k_free is None and len(c.keyframes()) > 0
    assert c.window.n_past == 1 and c.window.n_input == 1  # the typed options set the window
    r = runner.invoke(app, args)  # second run: nothing to do
    assert r.exit_code == 0 and " 0 computed" in r.output, r.output
    r = runner.invoke(app, ["preprocess", "--verify", str(cache)])
    assert r.exit_code == 0 and "ok" in r.output, r.output
    # other theta without --overwrite: refused, naming the setting
    r = runner.invoke(app, [*args, "--beam-divergence", "0.01"])
    assert r.exit_code == 1 and "beam_divergence" in r.output
    name, k = c.keyframes()[0]
    entry_path(cache, name, k).write_bytes(b"garbage")
    r = runner.invoke(app, ["preprocess", "--verify", str(cache)])
    assert r.exit_code == 1 and "not an overlap cache entry" in r.output
    png = tmp_path / "ov.png"
    r = runner.invoke(
        app,
        ["show-overlap", str(data), str(png), "--scan", "2", "--n-past", "1", "--n-future", "1"],
    )
    assert r.exit_code == 0, r.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = runner.invoke(
        app, ["show-overlap", str(data), str(png), "--scan", "2", "--n-past", "1", "--slot", "9"]
    )
    assert r.exit_code == 1 and "slot 9" in r.output

"""The pre-processing pipeline and cache: content, resume, keying, sharding, workers, verify."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from topmos.config import PreprocessConfig, SampleWindow
from topmos.data.overlap.cache import OverlapCache
from topmos.data.overlap.compute import compute_entry
from topmos.data.overlap.format import CacheError, entry_key, entry_path, entry_settings
from topmos.data.overlap.preprocess import preprocess
from topmos.data.sample import SampleBuilder
from topmos.data.scan import InMemorySequence, Scan
from topmos.geometry.overlap import FREE, OCCUPIED, UNKNOWN


def _cast(origin, dirs, spheres):
    """Ray-cast ground z=-1.7 and spheres; points relative to origin (sensor frame, no yaw)."""
    t = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore"):
        tg = (-1.7 - origin[2]) / dirs[:, 2]
    t = np.where(tg > 0, np.minimum(t, tg), t)
    for centre, radius in spheres:
        oc = origin - np.asarray(centre)
        b = dirs @ oc
        disc = b * b - (oc @ oc - radius**2)
        with np.errstate(invalid="ignore"):
            ts = -b - np.sqrt(disc)
        t = np.where((disc > 0) & (ts > 0), np.minimum(t, ts), t)
    ok = np.isfinite(t) & (t < 60)
    return dirs[ok] * t[ok, None]


def _sequence(name: str, n_scans: int = 7, seed: int = 0) -> InMemorySequence:
    rng = np.random.default_rng(seed)
    scans = []
    for k in range(n_scans):
        origin = np.array([1.2 * k, 0.1 * k, 0.0])
        el = np.deg2rad(np.linspace(-20, 2, 8))[:, None] + rng.normal(0, 1e-3, (8, 60))
        az = np.linspace(-np.pi, np.pi, 60, endpoint=False)[None] + rng.normal(0, 1e-3, (8, 60))
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) + 0 * az], -1)
        spheres = [
            ((6.0, 4.0, -0.5), 1.5),
            ((10.0, -5.0, -1.0), 2.0),
            ((3.0 + 1.5 * k, -2.5, -1.0), 0.8),
        ]
        pts = _cast(origin, d.reshape(-1, 3), spheres)
        pose = np.eye(4)
        pose[:3, 3] = origin
        scans.append(Scan(pts, np.zeros(len(pts)), 0.5 * k, pose, name=f"{name}/{k}"))
    return InMemorySequence(scans, name=name, beam_divergence=0.02)


SETTINGS = PreprocessConfig(
    window=SampleWindow(n_past=2, n_future=2, n_input=1, crop=None), k_free=3.0, k_unknown=2.0
)


@pytest.fixture(scope="module")
def seqs():
    return [_sequence("seq-a", seed=1), _sequence("seq-b", n_scans=6, seed=2)]


def test_sequence_names_with_slashes(tmp_path):
    seq = _sequence("drive/2024 run", n_scans=5, seed=4)
    preprocess([seq], tmp_path, SETTINGS, progress=False)
    cache = OverlapCache(tmp_path)
    assert cache.keyframes() == [("drive/2024 run", 2)]
    assert len(cache.load("drive/2024 run", 2)) > 0
    assert [p.name for p in (tmp_path / "entries").iterdir()] == ["drive%2F2024%20run"]


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted((root / "entries").rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory, seqs):
    root = tmp_path_factory.mktemp("ref")
    rep = preprocess(seqs, root, SETTINGS, progress=False)
    return root, rep


def test_entries_hold_the_capped_overlap_samples(reference, seqs):
    root, rep = reference
    expected = [(s.name, k) for s in seqs for k in SETTINGS.window.keyframes(len(s))]
    assert rep.keyframes == rep.computed == len(expected) == 5
    cache = OverlapCache(root)
    assert cache.keyframes() == sorted(expected)
    seq = seqs[0]
    k = SETTINGS.window.keyframes(len(seq))[0]
    entry = cache.load(seq.name, k)
    sample = SampleBuilder(seq, n_input=1, n_past=2, n_future=2, crop=None)[k]
    arrays, stats = compute_entry(sample, 0.02, SETTINGS)
    for name in ("beam_index", "slot", "distance", "label"):
        np.testing.assert_array_equal(getattr(entry, name), arrays[name])
    np.testing.assert_allclose(entry.confidence, arrays["confidence"], atol=1e-3)
    b, a = stats["before"], stats["after"]
    assert b["occupied"] > 0 and b["free"] > a["free"]
    assert a["occupied"] == b["occupied"]  # every occupied sample kept
    assert a["free"] == min(b["free"], int(3.0 * b["occupied"]))
    assert a["unknown"] == min(b["unknown"], int(2.0 * b["occupied"]))
    assert entry.offsets.tolist() == [-2, -1, 1, 2]
    assert entry.beam_index.max() < len(sample.current)
    # the samples sit on the current beams at their distances, labels per slot make sense
    pos = entry.positions(sample.current.points)
    np.testing.assert_allclose(np.linalg.norm(pos, axis=1), entry.distance, rtol=1e-5)
    assert set(np.unique(entry.label).tolist()) <= {FREE, OCCUPIED, UNKNOWN}
    man = json.loads((root / "manifest.json").read_text())
    assert man["totals"]["keyframes"] == 5
    assert man["keyframes"][f"{seq.name}/{k}"]["before"] == b
    assert man["totals"]["after"] == rep.after and rep.bytes == man["totals"]["bytes"] > 0


def test_rerun_is_a_noop(tmp_path, seqs, reference):
    root = tmp_path / "c"
    preprocess(seqs, root, SETTINGS, progress=False)
    first = _files(root)
    mtimes = {p: p.stat().st_mtime_ns for p in (root / "entries").rglob("*.top")}
    rep = preprocess(seqs, root, SETTINGS, progress=False)
    assert rep.computed == 0 and rep.skipped == 5 and rep.repaired == 0
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert _files(root) == first == _files(reference[0])  # deterministic bytes


def test_interrupted_run_resumes_to_an_identical_cache(tmp_path, seqs, reference):
    root = tmp_path / "c"

    class Crash(RuntimeError):
        pass

    def crash_after_first(done, total):
        raise Crash  # as if killed after the first chunk was written

    with pytest.raises(Crash):
        preprocess(seqs, root, SETTINGS, progress=crash_after_first)
    partial = list((root / "entries").rglob("*.top"))
    assert 0 < len(partial) < 5
    # damage: a truncated entry, a corrupt byte, a stray temporary file
    preprocess(seqs, root, SETTINGS, progress=False)
    e1 = entry_path(root, "seq-a", 2)
    e1.write_bytes(e1.read_bytes()[:-20])
    e2 = entry_path(root, "seq-b", 2)
    raw = bytearray(e2.read_bytes())
    raw[-5] ^= 0xFF
    e2.write_bytes(bytes(raw))
    (e2.parent / f".{e2.name}.tmp99999").write_bytes(b"partial")  # a killed writer's
    with pytest.raises(CacheError, match="checksum|truncated|corrupt"):
        OverlapCache(root).load("seq-b", 2)
    problems = OverlapCache(root).verify()
    assert len(problems) == 2 and any("seq-a" in p for p in problems)
    rep = preprocess(seqs, root, SETTINGS, progress=False)
    assert rep.repaired == 2 and rep.computed == 2 and rep.skipped == 3
    assert _files(root) == _files(reference[0])
    assert OverlapCache(root).verify() == []


def test_changed_theta_is_not_reused(tmp_path, seqs):
    root = tmp_path / "c"
    preprocess(seqs, root, SETTINGS, progress=False)
    other = SETTINGS.model_copy(update={"beam_divergence": 0.01})
    with pytest.raises(CacheError, match="beam_divergence"):
        preprocess(seqs, root, other, progress=False)
    before = _files(root)
    rep = preprocess(seqs, root, other, overwrite=True, progress=False)
    assert rep.computed == 5 and rep.skipped == 0
    after = _files(root)
    assert before.keys() == after.keys() and all(before[k] != after[k] for k in before)
    assert OverlapCache(root).thetas == {"seq-a": 0.01, "seq-b": 0.01}
    # a cap change is keyed too
    with pytest.raises(CacheError, match="k_free"):
        preprocess(seqs, root, other.model_copy(update={"k_free": None}), progress=False)


def test_shards_and_workers_give_the_same_cache(tmp_path, seqs, reference):
    root = tmp_path / "c"
    r0 = preprocess(seqs, root, SETTINGS, num_shards=2, shard=0, progress=False)
    r1 = preprocess(seqs, root, SETTINGS, num_shards=2, shard=1, progress=False)
    assert r0.computed + r1.computed == 5 and min(r0.computed, r1.computed) > 0
    assert _files(root) == _files(reference[0])
    man = json.loads((root / "manifest.json").read_text())
    assert man["totals"]["keyframes"] == 5
    pooled = tmp_path / "p"
    preprocess(seqs, pooled, SETTINGS, workers=2, progress=False)
    assert _files(pooled) == _files(reference[0])
    with pytest.raises(ValueError, match="shard"):
        preprocess(seqs, root, SETTINGS, num_shards=2, shard=2, progress=False)


def test_loader_checks(reference):
    root, _ = reference
    cache = OverlapCache(root)
    cache.check_window(SampleWindow(n_past=2, n_future=2, crop=None))  # n_input: keyframes only
    with pytest.raises(CacheError, match="n_past"):
        cache.check_window(SampleWindow(n_past=6, n_future=2, crop=None))
    with pytest.raises(CacheError, match="crop"):
        cache.check_window(SampleWindow(n_past=2, n_future=2, crop=((-1, 1), (-1, 1), (-1, 1))))
    with pytest.raises(
        CacheError, match="no overlap entry for seq-a/0; the cache has keyframes 2..4"
    ):
        cache.load("seq-a", 0)
    with pytest.raises(CacheError, match="not in this cache"):
        cache.load("nope", 3)
    with pytest.raises(CacheError, match="params.json"):
        OverlapCache(root / "entries")
    problems = cache.verify(expected=[("seq-a", 0)])
    assert len(problems) == 1 and "not pre-processed" in problems[0]


def test_entry_keys_and_old_params_json_are_those_of_before_the_window_section(tmp_path, seqs):
    """Caches built before the settings had a ``window`` section stay valid: the entry key (a hash
    of the flat keyed settings) is the one that code computed (values recorded from it), and its
    flat ``params.json`` opens and is accepted by a rerun with the same settings."""
    assert entry_key(entry_settings(PreprocessConfig(), 0.003)) == "d1a2713d8df0ec0e"
    window = SampleWindow(
        n_past=2, n_future=1, crop=None, stride=5, min_range=1.5, n_input=3, full_window=False
    )
    cfg = PreprocessConfig(window=window, k_free=None, seed=4)
    assert entry_key(entry_settings(cfg, 0.002)) == "f0dbe7c237e86662"
    root = tmp_path / "c"
    preprocess(seqs, root, SETTINGS, progress=False)
    params = json.loads((root / "params.json").read_text())
    flat = dict(params["settings"])
    flat.update(flat.pop("window"))  # the layout of before
    (root / "params.json").write_text(json.dumps(dict(params, settings=flat)))
    cache = OverlapCache(root)
    assert cache.config == SETTINGS and cache.load("seq-a", 2).stats["n_adjacent"] > 0
    rep = preprocess(seqs, root, SETTINGS, progress=False)
    assert rep.computed == 0 and rep.skipped == rep.keyframes

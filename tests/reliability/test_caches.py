"""Issue 10, item 2: caches keyed by their inputs (overlap cache and nuScenes label cache)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.helpers.pretrain_data import CROP, N_FUTURE, N_INPUT, N_PAST, TINY, tiny_sequence
from topmos.cli import app
from topmos.config import PreprocessConfig, SampleWindow, build
from topmos.data.overlap.cache import OverlapCache
from topmos.data.overlap.format import CacheError, entry_path
from topmos.data.overlap.preprocess import preprocess
from topmos.data.registry import open_dataset
from topmos.data.writers.kitti import write_kitti_sequence
from topmos.pipelines.preprocess import DatasetSelection, run_preprocess, verify_cache
from topmos.pipelines.pretrain import run_pretrain
from topmos.training.datamodule import PretrainDataModule
from topmos.training.module import PretrainModule

runner = CliRunner()
SETTINGS = PreprocessConfig(
    window=SampleWindow(
        n_past=N_PAST, n_future=N_FUTURE, n_input=N_INPUT, crop=CROP, ego_box="auto"
    )
)
#: the keyframes of the tiny set (10 scans, 2 past + 2 future, 2 input scans): 2..7
KEYFRAMES = list(range(2, 8))


@pytest.fixture
def tiny(tmp_path):
    """(data root, cache) of the tiny set, pre-processed through the pipeline (source.json)."""
    root = tmp_path / "data"
    write_kitti_sequence(tiny_sequence(), root, 0)
    cache = tmp_path / "cache"
    run_preprocess(DatasetSelection(root, split="train"), cache, SETTINGS, progress=False)
    return root, cache


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted((root / "entries").rglob("*.top"))}


def _move_scan(root, index, dx=0.5):
    """Re-estimate the pose of one scan (as KISS-ICP would): shift it ``dx`` m along x."""
    poses = root / "sequences" / "00" / "poses.txt"
    lines = poses.read_text().splitlines()
    vals = [float(v) for v in lines[index].split()]
    vals[3] += dx
    lines[index] = " ".join(f"{v:.17g}" for v in vals)
    poses.write_text("\n".join(lines) + "\n")


def test_changed_poses_recompute_exactly_the_affected_entries(tiny, tmp_path):
    root, cache = tiny
    before = _files(cache)
    _move_scan(root, 5)  # scan 5 is in the windows of keyframes 3..7 (offsets -2..+2)
    # --verify (no DATA given: the dataset of source.json) names the stale entries
    res = verify_cache(cache)
    stale = sorted(p for p in res.problems if "stale" in p)
    assert res.checked_against is not None and len(stale) == 5, res.problems
    assert all("changed" in p for p in stale) and not any("000002.top" in p for p in stale)
    r = runner.invoke(app, ["preprocess", "--verify", str(cache)])
    assert r.exit_code == 1 and "stale entry of 00/3" in r.output and "checked against" in r.output
    # a rerun recomputes those five, says so, and gives the cache a fresh build would
    rep = run_preprocess(DatasetSelection(root, split="train"), cache, SETTINGS, progress=False)
    assert (rep.report.changed, rep.report.computed, rep.report.skipped) == (5, 5, 1)
    fresh = tmp_path / "fresh"
    preprocess(open_dataset(root).sequences("train"), fresh, SETTINGS, progress=False)
    after = _files(cache)
    assert after == _files(fresh)
    key2 = entry_path(cache, "00", 2).relative_to(cache)
    assert after[key2] == before[key2] and all(after[k] != before[k] for k in after if k != key2)
    assert verify_cache(cache).problems == []
    # --overwrite is not needed, and the CLI says what happened
    _move_scan(root, 2, dx=-0.25)  # keyframes 2..4
    args = ["preprocess", str(root), "--out", str(cache), "--n-past", "2", "--n-future", "2"]
    args += ["--n-input", "2", "--crop", "-25,25,-25,25,-4.5,4.5", "--quiet", "--split", "train"]
    args += ["--max-samples", "none"]  # the cache above was built without a budget
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert (
        "3 computed (3 because their input scans changed, 0 repaired), 3 already valid" in r.output
    )


def test_pretrain_refuses_a_stale_entry(tiny, tmp_path):
    root, cache = tiny
    _move_scan(root, 9)  # the last adjacent scan of keyframe 7 only
    cfg = build("pretrain", "cpu-small", overrides=[*TINY, "train.epochs=1"])
    out = tmp_path / "run"
    with pytest.raises(CacheError) as err:
        run_pretrain(cfg, root, cache, out, accelerator="cpu")
    msg = str(err.value)
    assert "stale overlap entry of keyframe 00/7" in msg and "000007.top" in msg
    assert f"topmos preprocess {root} --out {cache}" in msg and "\n" not in msg
    assert not list(out.rglob("*.ckpt"))
    # an entry written before fingerprints is refused the same way
    _move_scan(root, 9, dx=-0.5)  # back to the original trajectory: valid again
    OverlapCache(cache).check_inputs(open_dataset(root).sequences("train"))


def test_partial_cache_is_refused_unless_allowed(tiny, tmp_path):
    root, cache = tiny
    for k in (3, 6):
        entry_path(cache, "00", k).unlink()  # as a killed preprocess leaves it
    cfg = build("pretrain", "cpu-small", overrides=[*TINY, "train.epochs=1"])
    module = PretrainModule(cfg)
    with pytest.raises(CacheError, match=r"covers 4 of 6 selected keyframes \(66\.7 %\)") as err:
        PretrainDataModule(cfg, module.task, root, cache).setup("fit")
    assert "00/3, 00/6" in str(err.value) and "--allow-partial" in str(err.value)
    dm = PretrainDataModule(cfg, module.task, root, cache, allow_partial=True)
    dm.setup("fit")
    assert len(dm.dataset) == 4 and dm.dataset.coverage == (4, 6)
    args = ["pretrain", str(root), "--cache", str(cache), "--out", str(tmp_path / "r")]
    args += ["--profile", "cpu-small", *[a for t in TINY for a in ("--set", t)]]
    r = runner.invoke(app, args)
    assert r.exit_code == 1 and "covers 4 of 6" in r.output and "Traceback" not in r.output


def test_pretrain_resumes_from_an_epoch_checkpoint(tiny, tmp_path):
    root, cache = tiny
    cfg = build("pretrain", "cpu-small", overrides=[*TINY, "train.epochs=1"])
    out = tmp_path / "run"
    first = run_pretrain(cfg, root, cache, out, accelerator="cpu")
    assert first.global_step == 3
    epoch = sorted((out / "ckpt").glob("epoch*.ckpt"))[0]
    (out / "ckpt" / "last.ckpt").write_bytes(b"")  # a killed copy: resume from the epoch file
    with pytest.raises(Exception, match="empty file"):
        run_pretrain(cfg, root, cache, out, resume=True, accelerator="cpu")
    cfg2 = build("pretrain", "cpu-small", overrides=[*TINY, "train.epochs=2"])
    again = run_pretrain(cfg2, root, cache, out, resume=epoch, accelerator="cpu")
    assert again.global_step == 6
    assert len(list((out / "csv").glob("version_*/metrics.csv"))) == 2  # both starts kept


# --- the nuScenes label cache -------------------------------------------------------------------


@pytest.fixture
def nus_labels(tmp_path):
    pytest.importorskip("nuscenes")
    from tests.helpers.readers_synth import make_sequence
    from topmos.data.writers.nuscenes import write_nuscenes
    from topmos.pipelines.labels import build_label_cache

    root = tmp_path / "nus"
    seqs = [make_sequence(n_scans=21, seed=0), make_sequence(n_scans=11, seed=1, ego_speed=0.0)]
    write_nuscenes(seqs, root, version="v1.0-mini")
    stats = build_label_cache(root, "v1.0-mini", progress=False)
    return root, stats


def test_nuscenes_label_cache_knows_its_inputs(nus_labels):
    import json

    from topmos.data.readers import DatasetError
    from topmos.data.readers.nuscenes import NuScenesDataset
    from topmos.pipelines.labels import build_label_cache

    root, stats = nus_labels
    assert stats["computed"] == 5 and stats["reused"] == 0  # 3 + 2 keyframes
    again = build_label_cache(root, "v1.0-mini", progress=False)
    assert (again["computed"], again["changed"], again["reused"]) == (0, 0, 5)
    ds = NuScenesDataset(root)
    seq = ds.sequence("scene-0061")
    # move the ego pose of the second keyframe's sample data (a re-localised trajectory)
    tables = root / "v1.0-mini"
    sd = next(s for s in json.loads((tables / "sample_data.json").read_text())
              if s["token"] == seq.sd_tokens[1])  # fmt: skip
    poses = json.loads((tables / "ego_pose.json").read_text())
    for p in poses:
        if p["token"] == sd["ego_pose_token"]:
            p["translation"][0] += 0.3
    (tables / "ego_pose.json").write_text(json.dumps(poses))
    seq = NuScenesDataset(root).sequence("scene-0061")
    seq[0]  # untouched keyframe 0: its inputs (incl. the next sweep's pose) are unchanged
    with pytest.raises(DatasetError, match=r"stale cached labels of scene-0061 keyframe 1"):
        seq[1]
    rebuilt = build_label_cache(root, "v1.0-mini", progress=False)
    assert rebuilt["changed"] >= 1 and rebuilt["computed"] == 0
    assert rebuilt["changed"] + rebuilt["reused"] == 5
    NuScenesDataset(root).sequence("scene-0061")[1]  # fresh again
    # a started cache that lacks a scene is refused unless allow_partial
    (root / "topmos_labels" / "v1.0-mini" / "scene-0103.npz").unlink()
    with pytest.raises(
        DatasetError, match=r"has no labels for scene-0103 keyframe 0 .*covers 1 of 2"
    ):
        NuScenesDataset(root).sequence("scene-0103")[0]
    lab = NuScenesDataset(root, allow_partial=True).sequence("scene-0103")[0]
    assert lab.mos is not None and len(lab.mos) == len(lab)


def test_nonfinite_nuscenes_pose_is_refused(nus_labels):
    import json

    from topmos.data.readers import DatasetError
    from topmos.data.readers.nuscenes import NuScenesDataset

    root, _ = nus_labels
    path = root / "v1.0-mini" / "ego_pose.json"
    original = path.read_text()
    seq = NuScenesDataset(root).sequence("scene-0061")
    sds = {s["token"]: s for s in json.loads((root / "v1.0-mini" / "sample_data.json").read_text())}
    keyframe = sds[seq.sd_tokens[1]]["ego_pose_token"]
    sweep = sds[sds[seq.sd_tokens[1]]["next"]]["ego_pose_token"]  # gives keyframe 1's ego speed
    for token in (keyframe, sweep):  # read when the scene opens / when its labels are computed
        poses = json.loads(original)
        next(p for p in poses if p["token"] == token)["translation"][1] = float("nan")
        path.write_text(json.dumps(poses))
        with pytest.raises(DatasetError, match=rf"ego_pose\.json: token {token}: non-finite"):
            seq = NuScenesDataset(root, allow_partial=True).sequence("scene-0061")
            seq.compute_labels(1)


def test_shard_rerun_after_partial_kill_matches(tiny, tmp_path):
    """A cache missing entries (a killed run) is completed by a rerun, byte-identical."""
    root, cache = tiny
    reference = _files(cache)
    shutil.rmtree(cache / "entries" / "00")
    rep = run_preprocess(DatasetSelection(root, split="train"), cache, SETTINGS, progress=False)
    assert rep.report.computed == 6 and _files(cache) == reference
    assert np.all([verify_cache(cache).problems == []])

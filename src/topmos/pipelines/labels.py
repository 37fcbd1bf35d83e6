"""The refined nuScenes MOS labels of every keyframe (paper appendix), computed once and cached
(``topmos labels nuscenes``); the rule is :mod:`topmos.data.readers.nuscenes_labels`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from topmos.data.classes import GROUPS, nusc_category_group
from topmos.data.readers.nuscenes import NuScenesDataset
from topmos.data.readers.nuscenes_labels import (
    BOX_MARGIN,
    SHUTTER_WINDOW,
    load_scene_labels,
    save_scene_labels,
)
from topmos.io import Progress, atomic_write


def build_label_cache(
    dataroot: Path | str,
    version: str = "v1.0-mini",
    cache_dir: Path | str | None = None,
    force: bool = False,
    progress: bool = True,
    box_margin: float = BOX_MARGIN,
    shutter_window: tuple[float, float] | None = SHUTTER_WINDOW,
) -> dict[str, Any]:
    """Compute and cache the MOS labels of every keyframe of every scene; returns statistics.

    Scenes already cached with the current rule and settings are skipped (resumable) unless
    ``force``. ``box_margin=0, shutter_window=None`` gives the bare rule (tight boxes only).
    Statistics: points per MOS state, ego points, annotations per (group, state), per scene.
    Also written to ``<cache_dir>/stats.json``.
    """
    ds = NuScenesDataset(
        dataroot,
        version=version,
        label_cache=cache_dir,
        box_margin=box_margin,
        shutter_window=shutter_window,
    )
    out_dir = ds.label_cache
    stats: dict[str, Any] = {
        "version": version,
        "rule": ds.label_rule,
        "keyframes": 0,
        "points": {"static": 0, "moving": 0, "unknown": 0},
        "ego_points": 0,
        "annotations": {g: {"static": 0, "moving": 0, "unknown": 0} for g in GROUPS},
        "scenes": {},
    }
    names = ds.sequence_names()
    with Progress("nuScenes MOS labels", len(names), progress, transient=True) as bar:
        for name in names:
            seq = ds.sequence(name)
            path = out_dir / f"{name}.npz"
            labels = None if force else load_scene_labels(path, ds.label_rule)
            if labels is None or set(labels) != set(seq.sd_tokens):
                labels = {tok: seq.compute_labels(i) for i, tok in enumerate(seq.sd_tokens)}
                save_scene_labels(path, labels, ds.label_rule)
            sc = {"keyframes": len(labels), "moving": 0, "static": 0, "unknown": 0, "ego": 0}
            for lab in labels.values():
                for key, val in (("static", 0), ("moving", 1), ("unknown", -1)):
                    c = int((lab.mos == val).sum())
                    stats["points"][key] += c
                    sc[key] += c
                sc["ego"] += int(lab.ego_mask.sum())
                for tok, st in zip(lab.ann_tokens, lab.ann_state, strict=True):
                    cat = ds.nusc.get("sample_annotation", tok)["category_name"]
                    group = nusc_category_group(cat) or "human"
                    key = {0: "static", 1: "moving", -1: "unknown"}[int(st)]
                    stats["annotations"][group][key] += 1
            stats["keyframes"] += sc["keyframes"]
            stats["ego_points"] += sc["ego"]
            stats["scenes"][name] = sc
            bar.advance()
    atomic_write(out_dir / "stats.json", json.dumps(stats, indent=1))
    return stats

"""nuScenes reader through the official ``nuscenes-devkit`` (``pip install topmos[nuscenes]``).

* One sequence per scene, made of its LIDAR_TOP **keyframes** (2 Hz), in time order.
* Points: x, y, z in the LIDAR_TOP sensor frame (``.pcd.bin``, 5 float32 per point); intensity
  0..255; ``extras["ring"]``.
* Pose (sensor -> global) = ``ego_pose @ calibrated_sensor`` of each keyframe's sample_data.
* Boxes: the keyframe's annotations transformed to the LiDAR frame (the same boxes the devkit's
  ``get_sample_data`` returns, vectorized: tested against it), velocity from ``box_velocity``
  rotated into that frame.
* MOS labels, instance ids and the ego mask: :mod:`topmos.data.readers.nuscenes_labels` (the
  paper's refinement), from the label cache written by ``topmos labels nuscenes`` when present,
  computed on the fly otherwise.
* Semantics: ``extras["lidarseg"]`` (32-class index), ``extras["semantic16"]`` (16-class challenge
  index, :data:`topmos.data.label_spaces.NUSCENES_16`; ``label_space`` ``nuscenes16``) and the
  internal ``semantic`` class. lidarseg records are found by their ``sample_data_token`` field, so
  both token conventions load: the real one (record token = sample_data token, which the devkit's
  ``nusc.get('lidarseg', sd_token)`` relies on) and records with a token of their own.
* Settings (never code edits): ``version`` (``v1.0-mini``, ``v1.0-trainval``, ...; detected when
  the dataroot holds one version) and the split (official lists from
  ``nuscenes.utils.splits.create_splits_scenes`` plus ``<version>/splits.json`` if present; a
  split keeps only the scenes that exist).
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from topmos.config.window import EGO_BOXES
from topmos.data.classes import NUSC_LIDARSEG_NAMES, Cls, nusc_category_group
from topmos.data.label_spaces import NUSCENES_16
from topmos.data.readers import Dataset, DatasetError, check_not_empty, finite_mask
from topmos.data.readers.nuscenes_labels import (
    BOX_MARGIN,
    SHUTTER_WINDOW,
    KeyframeLabels,
    default_cache_dir,
    keyframe_labels,
    load_scene_labels,
    rule_id,
)
from topmos.data.scan import Boxes, Scan, Sequence

NUSC_BEAM_DIVERGENCE = 0.003
REQUIRED_TABLES = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)  # fmt: skip


def _nusc_to_cls_lut() -> np.ndarray:
    """(32,) int16 nuScenes lidarseg index -> internal class."""
    lut = np.zeros(len(NUSC_LIDARSEG_NAMES), np.int16)
    for i, name in enumerate(NUSC_LIDARSEG_NAMES):
        lut[i] = int(category_to_cls(name))
    return lut


def category_to_cls(name: str, attributes: list[str] | None = None) -> Cls:
    """Internal class of a nuScenes category (and attributes, for bicycles)."""
    attributes = attributes or []
    if name == "vehicle.ego":
        return Cls.EGO
    if name == "vehicle.car":
        return Cls.CAR
    if name in ("vehicle.bicycle", "vehicle.motorcycle"):
        return Cls.CYCLE_PARKED if "cycle.without_rider" in attributes else Cls.CYCLIST
    if name.startswith("vehicle."):
        return Cls.TRUCK
    if name.startswith("human."):
        return Cls.PEDESTRIAN
    if name.startswith("movable_object.") or name == "animal":
        return Cls.OTHER_MOVABLE
    return {
        "flat.driveable_surface": Cls.ROAD,
        "flat.other": Cls.ROAD,
        "flat.sidewalk": Cls.SIDEWALK,
        "flat.terrain": Cls.TERRAIN,
        "static.manmade": Cls.BUILDING,
        "static.vegetation": Cls.VEGETATION,
        "static.other": Cls.BUILDING,
        "static_object.bicycle_rack": Cls.FENCE,
    }.get(name, Cls.UNLABELED)


_CLS_LUT = _nusc_to_cls_lut()


def read_pcd_bin(path: Path) -> np.ndarray:
    """All rows (N, 5) float32 of a nuScenes ``.pcd.bin`` (x, y, z, intensity, ring)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: LiDAR file missing")
    size = path.stat().st_size
    if size % 20:
        raise DatasetError(
            f"{path}: file size {size} bytes is not a multiple of 20 (5 float32 per point): "
            "truncated or not a nuScenes LiDAR file"
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, 5)


def quaternions_to_matrices(q: np.ndarray) -> np.ndarray:
    """(M, 4) [w, x, y, z] quaternions -> (M, 3, 3) rotation matrices (normalised first)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _pose(nusc: Any, sd: dict) -> np.ndarray:
    from nuscenes.utils.geometry_utils import transform_matrix
    from pyquaternion import Quaternion

    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    return transform_matrix(ep["translation"], Quaternion(ep["rotation"])) @ transform_matrix(
        cs["translation"], Quaternion(cs["rotation"])
    )


class NuScenesSequence(Sequence):
    """The LIDAR_TOP keyframes of one scene."""

    label_space = NUSCENES_16.name

    def __init__(self, dataset: NuScenesDataset, scene: dict):
        self.dataset = dataset
        self.nusc = dataset.nusc
        self.scene = scene
        self.name = scene["name"]
        self.beam_divergence = dataset.beam_divergence
        self.ego_box = EGO_BOXES["nuscenes"]
        self.sample_tokens: list[str] = []
        tok = scene["first_sample_token"]
        while tok:
            self.sample_tokens.append(tok)
            tok = self.nusc.get("sample", tok)["next"]
        self.sd_tokens = [
            self.nusc.get("sample", t)["data"]["LIDAR_TOP"] for t in self.sample_tokens
        ]
        sds = [self.nusc.get("sample_data", t) for t in self.sd_tokens]
        self._times = np.array([sd["timestamp"] * 1e-6 for sd in sds])
        self._poses = np.stack([_pose(self.nusc, sd) for sd in sds])
        # scene instance ids: 1.. in order of first appearance
        self.instance_ids: dict[str, int] = {}
        for t in self.sample_tokens:
            for ann in self.nusc.get("sample", t)["anns"]:
                inst = self.nusc.get("sample_annotation", ann)["instance_token"]
                self.instance_ids.setdefault(inst, len(self.instance_ids) + 1)

    def __len__(self) -> int:
        return len(self.sd_tokens)

    def timestamps(self) -> np.ndarray:
        return self._times.copy()

    def poses(self) -> np.ndarray:
        return self._poses.copy()

    @cached_property
    def _cached_labels(self) -> dict[str, KeyframeLabels] | None:
        return load_scene_labels(
            self.dataset.label_cache / f"{self.name}.npz", self.dataset.label_rule
        )

    def _points(self, index: int) -> tuple[np.ndarray, np.ndarray | None, Path]:
        """Finite rows (N, 5), their lidarseg labels (N,) or None, and the file path."""
        tok = self.sd_tokens[index]
        path = Path(self.nusc.get_sample_data_path(tok))
        cloud = read_pcd_bin(path)
        seg = None
        seg_rec = self.dataset.lidarseg_file(tok)
        if seg_rec is not None:
            seg = np.fromfile(seg_rec, dtype=np.uint8)
            if len(seg) != len(cloud):
                raise DatasetError(
                    f"{seg_rec}: {len(seg)} lidarseg labels but {path.name} has {len(cloud)} points"
                )
            if len(seg) and int(seg.max()) >= len(NUSC_LIDARSEG_NAMES):
                raise DatasetError(
                    f"{seg_rec}: lidarseg index {int(seg.max())} is not one of the "
                    f"{len(NUSC_LIDARSEG_NAMES)} nuScenes-lidarseg classes"
                )
        ok = finite_mask(cloud[:, :3], path)
        if ok is not None:
            cloud = cloud[ok]
            seg = None if seg is None else seg[ok]
        check_not_empty(len(cloud), path)
        return cloud, seg, path

    def compute_labels(self, index: int) -> KeyframeLabels:
        """The refined MOS labels of keyframe ``index`` (no cache)."""
        cloud, seg, _ = self._points(index)
        return keyframe_labels(
            self.nusc,
            self.sd_tokens[index],
            cloud[:, :3],
            seg,
            self.instance_ids,
            box_margin=self.dataset.box_margin,
            shutter_window=self.dataset.shutter_window,
        )

    def load(self, index: int) -> Scan:
        tok = self.sd_tokens[index]
        cloud, seg, path = self._points(index)
        labels = (self._cached_labels or {}).get(tok)
        if labels is None or len(labels.mos) != len(cloud):
            labels = self.compute_labels(index)
        state = dict(zip(labels.ann_tokens, labels.ann_state.tolist(), strict=True))
        pose = self._poses[index]
        # the keyframe's annotations (what the devkit's get_sample_data returns, same order),
        # moved from the global frame to the LiDAR frame in one vectorized step
        anns = [
            self.nusc.get("sample_annotation", t)
            for t in self.nusc.get("sample", self.sample_tokens[index])["anns"]
        ]
        m = len(anns)
        R_inv = pose[:3, :3].T
        if m:
            trans = np.array([a["translation"] for a in anns], np.float64)
            wlh = np.array([a["size"] for a in anns], np.float64)
            R_box = R_inv @ quaternions_to_matrices(np.array([a["rotation"] for a in anns]))
            center = (trans - pose[:3, 3]) @ pose[:3, :3]
            size = wlh[:, [1, 0, 2]]  # [w, l, h] -> (length, width, height)
            yaw = np.arctan2(R_box[:, 1, 0], R_box[:, 0, 0])
        else:
            center, size, yaw = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        vel = np.zeros((m, 3))
        cls, inst, moving = np.zeros(m, np.int16), np.zeros(m, np.int32), np.zeros(m, np.int8)
        for b, ann in enumerate(anns):
            attrs = [self.nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]]
            vel[b] = R_inv @ self.nusc.box_velocity(ann["token"])
            cls[b] = int(category_to_cls(ann["category_name"], attrs))
            inst[b] = self.instance_ids.get(ann["instance_token"], 0)
            moving[b] = state.get(ann["token"], -1)
        extras = {"ring": cloud[:, 4].copy()}
        semantic = None
        if seg is not None:
            extras["lidarseg"] = seg
            extras[NUSCENES_16.extras_key] = NUSCENES_16.raw_to_train[seg]
            semantic = _CLS_LUT[seg]
            # points of a box take the box's class (which knows e.g. a bicycle's rider attribute)
            if m:
                lut = np.zeros(int(max(inst.max(), labels.instance.max())) + 1, np.int16)
                lut[inst] = cls
                has = labels.instance > 0
                semantic[has] = lut[labels.instance[has]]
        return Scan(
            points=cloud[:, :3],
            intensity=cloud[:, 3],
            timestamp=float(self._times[index]),
            pose=pose,
            semantic=semantic,
            instance=labels.instance,
            mos=labels.mos,
            ego_mask=labels.ego_mask,
            boxes=Boxes(center, size, yaw, vel, cls, inst, moving),
            name=str(path),
            extras=extras,
        )


def _official_splits(version: str) -> dict[str, list[str]]:
    from nuscenes.utils.splits import create_splits_scenes

    scenes = create_splits_scenes(verbose=False)
    if version.endswith("mini"):
        keys = ["mini_train", "mini_val"]
    elif version.endswith("trainval"):
        keys = ["train", "val", "train_detect", "train_track"]
    elif version.endswith("test"):
        keys = ["test"]
    else:
        keys = []
    splits = {k: list(scenes[k]) for k in keys}
    if version.endswith("mini"):
        # on the mini version `train` / `val` mean its mini splits, so commands whose default
        # split is `train` (pre-training, fine-tuning) work on v1.0-mini unchanged
        splits["train"] = splits["mini_train"]
        splits["val"] = splits["mini_val"]
    return splits


class NuScenesDataset(Dataset):
    """A nuScenes dataroot opened with the devkit.

    version: table folder (detected when there is exactly one ``v1.0-*`` folder).
    label_cache: folder of cached MOS labels (default ``<dataroot>/topmos_labels/<version>``).
    box_margin / shutter_window: label-rule settings (see :mod:`.nuscenes_labels`);
    ``box_margin=0, shutter_window=None`` gives the bare rule with tight boxes.
    """

    kind = "nuscenes"

    def __init__(
        self,
        root: Path | str,
        version: str | None = None,
        label_cache: Path | str | None = None,
        beam_divergence: float = NUSC_BEAM_DIVERGENCE,
        verbose: bool = False,
        box_margin: float = BOX_MARGIN,
        shutter_window: tuple[float, float] | None = SHUTTER_WINDOW,
    ):
        super().__init__(root)
        self.box_margin = float(box_margin)
        self.shutter_window = None if shutter_window is None else tuple(shutter_window)
        self.label_rule = rule_id(self.box_margin, self.shutter_window)
        if version is None:
            found = sorted(p.name for p in self.root.glob("v1.0-*") if p.is_dir())
            if len(found) != 1:
                raise DatasetError(
                    f"{self.root}: "
                    + (
                        f"several versions ({', '.join(found)}); choose one with version=..."
                        if found
                        else "no nuScenes table folder (v1.0-mini, v1.0-trainval, ...)"
                    )
                )
            version = found[0]
        self.version = version
        vdir = self.root / version
        missing = [t for t in REQUIRED_TABLES if not (vdir / f"{t}.json").is_file()]
        if missing:
            raise DatasetError(
                f"{vdir}: not a nuScenes table folder, missing "
                + ", ".join(f"{t}.json" for t in missing)
            )
        try:
            from nuscenes.nuscenes import NuScenes
        except ImportError as exc:
            raise DatasetError(
                f"{self.root}: reading nuScenes needs the devkit: pip install 'topmos[nuscenes]'"
            ) from exc
        try:
            self.nusc = NuScenes(version=version, dataroot=str(self.root), verbose=verbose)
        except (KeyError, AssertionError, FileNotFoundError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{vdir}: the devkit could not load the tables: {exc!r}") from exc
        self.beam_divergence = beam_divergence
        self.label_cache = (
            Path(label_cache) if label_cache is not None else default_cache_dir(self.root, version)
        )
        self._scenes = {s["name"]: s for s in self.nusc.scene}
        self._splits = _official_splits(version)
        custom = vdir / "splits.json"
        if custom.is_file():
            self._splits.update({k: list(v) for k, v in json.loads(custom.read_text()).items()})
        # by the sample_data_token field, not the record token: real lidarseg records share the
        # sample_data token, earlier topmos writers gave each record a token of its own
        self._lidarseg = {
            r["sample_data_token"]: self.root / r["filename"]
            for r in getattr(self.nusc, "lidarseg", [])
        }

    def lidarseg_file(self, sd_token: str) -> Path | None:
        return self._lidarseg.get(sd_token)

    def sequence_names(self) -> list[str]:
        return sorted(self._scenes)

    def split_names(self) -> list[str]:
        return list(self._splits)

    def devkit_split(self, split: str) -> str | None:
        """The devkit's name of topmos split ``split`` (the ``eval_set`` of
        ``nuscenes.eval.lidarseg``), or None when no official split has its scenes (a custom
        ``splits.json`` split). On mini versions ``train`` / ``val`` are ``mini_train`` /
        ``mini_val``."""
        from nuscenes.utils.splits import create_splits_scenes

        official = create_splits_scenes(verbose=False)
        mine = self._splits.get(split)
        for name in (split, f"mini_{split}"):
            if name in official and list(official[name]) == mine:
                return name
        return None

    def split_sequence_names(self, split: str) -> list[str]:
        wanted = set(self._splits[split])
        return [n for n in self.sequence_names() if n in wanted]

    def sequence(self, name: str) -> NuScenesSequence:
        if name not in self._scenes:
            raise self._unknown_sequence(name)
        return NuScenesSequence(self, self._scenes[name])

    def category_group(self, name: str) -> str | None:
        return nusc_category_group(name)

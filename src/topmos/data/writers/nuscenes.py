"""Write sequences as a nuScenes-format dataset that the official ``nuscenes-devkit`` loads.

``root/``:

* ``<version>/*.json``: the 13 v1.0 tables (category with the lidarseg ``index``, attribute,
  visibility, instance, sensor, calibrated_sensor, ego_pose, log, scene, sample, sample_data,
  sample_annotation, map) + ``lidarseg.json``.
* ``samples/LIDAR_TOP/<log>__LIDAR_TOP__<us>.pcd.bin`` keyframes and ``sweeps/LIDAR_TOP/...``
  sweeps: float32 (N, 5) x, y, z [m, LIDAR_TOP frame], intensity (0..255), ring (0..31, ascending
  elevation).
* ``lidarseg/<version>/<sample_data_token>_lidarseg.bin``: uint8 per keyframe point in the 32-class
  nuScenes-lidarseg index space (:data:`topmos.data.classes.NUSC_INDEX`, ``vehicle.ego`` = 31);
  each ``lidarseg.json`` record's token is its sample_data token, as in the real dataset.
* ``maps/<token>.png``: a tiny placeholder semantic-prior map (the devkit requires one per log).

One scene (and one log) per sequence. Every ``keyframe_every``-th scan (the simulator's attribute;
1 if absent) is a keyframe with a ``sample``; the others are sweeps whose ``sample_token`` is the
next keyframe's sample (the last keyframe's for trailing sweeps), as in the real data.

Frames: the scan's sensor frame is the LIDAR_TOP frame; ``calibrated_sensor`` (ego <- lidar) is
``sequence.sensor_to_vehicle`` (simulator) or ``sequence.sensor.sensor_to_vehicle()`` when the
sequence carries them, else the
standard nuScenes mount (t = [0.94, 0, 1.84], LiDAR x = ego right, y = ego forward);
``ego_pose`` = scan pose @ inv(calibrated_sensor), so ego_pose x calibrated_sensor gives the
scan pose back. Annotations (keyframes only) are global boxes, size [w, l, h], with instance
chains (prev/next), ``num_lidar_pts`` = the scan's points carrying the instance id, and attributes
derived from the simulated speed with the paper's thresholds (static below / moving above):

* car/truck: ``vehicle.moving`` at speed >= static threshold, else ``vehicle.parked`` if the
  instance never moves in the scene, ``vehicle.stopped`` otherwise;
* pedestrian: ``pedestrian.moving`` at speed >= static threshold, else ``pedestrian.standing``;
* cyclist: ``cycle.with_rider``; rider-less bicycle: ``cycle.without_rider``; other movables: none.

Scene names: for ``*mini`` versions the official mini names (ordered so that small datasets get
a validation scene early: 0061 train, 0103 val, 0553, 0655, 0757, 0796 train, 0916 val, 1077,
1094, 1100 train), then ``scene-9NNN`` (in no official split).
"""

from __future__ import annotations

import hashlib
import json
import struct
import zlib
from pathlib import Path

import numpy as np

from topmos.data.classes import (
    NUSC_INDEX,
    NUSC_LIDARSEG_NAMES,
    SPEED_THRESHOLDS,
    Cls,
)
from topmos.data.scan import Scan, Sequence
from topmos.io import atomic_write

#: mini scenes in the order the writer assigns them (train, val, train x4, val, train x3)
MINI_SCENE_ORDER: tuple[str, ...] = (
    "scene-0061", "scene-0103", "scene-0553", "scene-0655", "scene-0757",
    "scene-0796", "scene-0916", "scene-1077", "scene-1094", "scene-1100",
)  # fmt: skip

#: internal object class -> nuScenes annotation category
CATEGORY_OF_CLS: dict[int, str] = {
    Cls.CAR: "vehicle.car",
    Cls.TRUCK: "vehicle.truck",
    Cls.CYCLIST: "vehicle.bicycle",
    Cls.CYCLE_PARKED: "vehicle.bicycle",
    Cls.PEDESTRIAN: "human.pedestrian.adult",
    Cls.OTHER_MOVABLE: "movable_object.barrier",
}
ATTRIBUTES: tuple[str, ...] = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
)
#: the standard LIDAR_TOP mount without the ~1.4 deg tilt: ego <- lidar
DEFAULT_LIDAR_TO_EGO = np.array(
    [[0.0, 1.0, 0.0, 0.943713], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.84023], [0, 0, 0, 1.0]]
)
_BASE_US = 1_532_402_927_647_951  # a plausible 2018 epoch in microseconds
_SCENE_GAP_US = 60_000_000


def _token(*parts: object) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def rotation_to_quaternion(R: np.ndarray) -> list[float]:
    """(3, 3) rotation matrix -> [w, x, y, z] unit quaternion (pyquaternion order)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return [float(v) for v in q]


def scene_names(version: str, n: int) -> list[str]:
    """Scene names for ``n`` sequences (official mini names first for ``*mini`` versions)."""
    names = list(MINI_SCENE_ORDER) if version.endswith("mini") else []
    names = names[:n]
    names += [f"scene-{9000 + i:04d}" for i in range(len(names), n)]
    if n > 1000:
        raise ValueError(f"at most 1000 scenes can be named, got {n}")
    return names


def _tiny_png() -> bytes:
    """A valid 1x1 grey PNG (the devkit needs a map file per log; it is loaded lazily)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        c = struct.pack(">I", len(data)) + kind + data
        return c + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00\x00"))
        + chunk(b"IEND", b"")
    )


def _ring(scan: Scan, sensor: object | None) -> np.ndarray:
    """(N,) ring index (0 = lowest beam) of each point: from the scan if stored, else elevation."""
    for key in ("ring", "beam"):
        if key in scan.extras:
            return np.asarray(scan.extras[key], np.float32)
    p = scan.points.astype(np.float64)
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    if sensor is not None and hasattr(sensor, "elevations_sorted_rad"):
        table = sensor.elevations_sorted_rad()
    else:
        table = np.deg2rad(-30.67 + 4.0 / 3.0 * np.arange(32))
    idx = np.clip(np.searchsorted(table, el), 1, len(table) - 1)
    nearer_low = np.abs(el - table[idx - 1]) <= np.abs(table[idx] - el)
    return np.where(nearer_low, idx - 1, idx).astype(np.float32)


def _lidarseg(scan: Scan) -> np.ndarray:
    lut = np.zeros(max(int(c) for c in Cls) + 1, np.uint8)
    for c, k in NUSC_INDEX.items():
        lut[int(c)] = k
    if scan.semantic is None:
        return np.zeros(len(scan), np.uint8)
    out = lut[scan.semantic]
    if scan.ego_mask is not None:
        out[scan.ego_mask] = NUSC_INDEX[Cls.EGO]
    return out


def _attribute(cls: int, speed: float, ever_moves: bool) -> str | None:
    if cls in (Cls.CAR, Cls.TRUCK):
        if speed >= SPEED_THRESHOLDS["vehicle"][0]:
            return "vehicle.moving"
        return "vehicle.stopped" if ever_moves else "vehicle.parked"
    if cls == Cls.PEDESTRIAN:
        return (
            "pedestrian.moving" if speed >= SPEED_THRESHOLDS["human"][0] else "pedestrian.standing"
        )
    if cls == Cls.CYCLIST:
        return "cycle.with_rider"
    if cls == Cls.CYCLE_PARKED:
        return "cycle.without_rider"
    return None


def _dump(path: Path, records: list[dict]) -> None:
    atomic_write(path, json.dumps(records, indent=0).encode())


def write_nuscenes(sequences: list[Sequence], root: Path, version: str = "v1.0-mini") -> Path:
    """Write ``sequences`` (one scene each) as a nuScenes dataset under ``root``; returns root.

    The result loads with ``NuScenes(version=version, dataroot=root)``. Existing tables of the
    same version are replaced.
    """
    root = Path(root)
    vdir = root / version
    vdir.mkdir(parents=True, exist_ok=True)
    tables: dict[str, list[dict]] = {
        k: []
        for k in (
            "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
            "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map",
            "lidarseg",
        )
    }  # fmt: skip
    cat_token = {name: _token("category", name) for name in NUSC_LIDARSEG_NAMES}
    tables["category"] = [
        {"token": cat_token[n], "name": n, "description": n.replace(".", " "), "index": i}
        for i, n in enumerate(NUSC_LIDARSEG_NAMES)
    ]
    attr_token = {a: _token("attribute", a) for a in ATTRIBUTES}
    tables["attribute"] = [
        {"token": attr_token[a], "name": a, "description": a.replace(".", " ")} for a in ATTRIBUTES
    ]
    tables["visibility"] = [
        {"token": str(i + 1), "level": lvl, "description": f"visibility of whole object is {lvl}"}
        for i, lvl in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"))
    ]
    sensor_token = _token("sensor", "LIDAR_TOP")
    tables["sensor"] = [{"token": sensor_token, "channel": "LIDAR_TOP", "modality": "lidar"}]
    map_token = _token("map", version)
    map_file = f"maps/{map_token}.png"
    atomic_write(root / map_file, _tiny_png())

    for si, (seq, name) in enumerate(
        zip(sequences, scene_names(version, len(sequences)), strict=True)
    ):
        _write_scene(tables, seq, si, name, version, root, cat_token, attr_token, sensor_token)
    tables["map"] = [
        {
            "token": map_token,
            "log_tokens": [log["token"] for log in tables["log"]],
            "category": "semantic_prior",
            "filename": map_file,
        }
    ]
    for key, records in tables.items():
        _dump(vdir / f"{key}.json", records)
    return root


def _write_scene(
    tables: dict[str, list[dict]],
    seq: Sequence,
    si: int,
    name: str,
    version: str,
    root: Path,
    cat_token: dict[str, str],
    attr_token: dict[str, str],
    sensor_token: str,
) -> None:
    every = int(getattr(seq, "keyframe_every", 1) or 1)
    sensor = getattr(seq, "sensor", None)
    if getattr(seq, "sensor_to_vehicle", None) is not None:
        C = np.asarray(seq.sensor_to_vehicle, np.float64)
    elif sensor is not None and hasattr(sensor, "sensor_to_vehicle"):
        C = np.asarray(sensor.sensor_to_vehicle(), np.float64)
    else:
        C = DEFAULT_LIDAR_TO_EGO
    C_inv = np.linalg.inv(C)
    log_name = f"topmos-sim-{si:04d}-2018-08-01-15-16-36+0800"
    log_token = _token("log", version, si)
    tables["log"].append(
        {
            "token": log_token,
            "logfile": log_name,
            "vehicle": "n015",
            "date_captured": "2018-08-01",
            "location": "singapore-onenorth",
        }
    )
    cs_token = _token("calibrated_sensor", version, si)
    tables["calibrated_sensor"].append(
        {
            "token": cs_token,
            "sensor_token": sensor_token,
            "translation": [float(v) for v in C[:3, 3]],
            "rotation": rotation_to_quaternion(C[:3, :3]),
            "camera_intrinsic": [],
        }
    )
    scene_token = _token("scene", version, si)
    n = len(seq)
    key_idx = list(range(0, n, every))
    if not key_idx:
        raise ValueError(f"sequence {seq.name!r} is empty")
    sd_tok = [_token("sample_data", version, si, i) for i in range(n)]
    sample_tok = {i: _token("sample", version, si, i) for i in key_idx}
    times = seq.timestamps()
    t_us = [_BASE_US + si * _SCENE_GAP_US + int(round((t - times[0]) * 1e6)) for t in times]

    # the instance's max speed over the keyframes decides parked vs stopped
    scans = {i: seq.load(i) for i in key_idx}
    ever_moves: dict[int, bool] = {}
    for scan in scans.values():
        if scan.boxes is not None:
            for inst, sp in zip(scan.boxes.instance, np.nan_to_num(scan.boxes.speed), strict=True):
                lo = SPEED_THRESHOLDS["vehicle"][0]
                ever_moves[int(inst)] = ever_moves.get(int(inst), False) or bool(sp >= lo)

    inst_anns: dict[int, list[dict]] = {}
    inst_cls: dict[int, int] = {}
    for i in range(n):
        scan = scans[i] if i in scans else seq.load(i)
        is_key = i in sample_tok
        nxt_key = next((k for k in key_idx if k >= i), key_idx[-1])
        folder = "samples" if is_key else "sweeps"
        filename = f"{folder}/LIDAR_TOP/{log_name}__LIDAR_TOP__{t_us[i]}.pcd.bin"
        cloud = np.empty((len(scan), 5), np.float32)
        cloud[:, :3] = scan.points
        cloud[:, 3] = scan.intensity
        cloud[:, 4] = _ring(scan, sensor)
        atomic_write(root / filename, cloud.tobytes())
        ego = scan.pose @ C_inv
        tables["ego_pose"].append(
            {
                "token": sd_tok[i],
                "timestamp": t_us[i],
                "translation": [float(v) for v in ego[:3, 3]],
                "rotation": rotation_to_quaternion(ego[:3, :3]),
            }
        )
        tables["sample_data"].append(
            {
                "token": sd_tok[i],
                "sample_token": sample_tok[nxt_key],
                "ego_pose_token": sd_tok[i],
                "calibrated_sensor_token": cs_token,
                "timestamp": t_us[i],
                "fileformat": "pcd",
                "is_key_frame": is_key,
                "height": 0,
                "width": 0,
                "filename": filename,
                "prev": sd_tok[i - 1] if i > 0 else "",
                "next": sd_tok[i + 1] if i + 1 < n else "",
            }
        )
        if not is_key:
            continue
        seg_file = f"lidarseg/{version}/{sd_tok[i]}_lidarseg.bin"
        atomic_write(root / seg_file, _lidarseg(scan).tobytes())
        tables["lidarseg"].append(
            {
                # as in nuScenes-lidarseg: the record's token is its sample_data token (the
                # devkit's evaluator and renderer look records up with get('lidarseg', sd_token))
                "token": sd_tok[i],
                "sample_data_token": sd_tok[i],
                "filename": seg_file,
            }
        )
        k = key_idx.index(i)
        tables["sample"].append(
            {
                "token": sample_tok[i],
                "timestamp": t_us[i],
                "scene_token": scene_token,
                "prev": sample_tok[key_idx[k - 1]] if k > 0 else "",
                "next": sample_tok[key_idx[k + 1]] if k + 1 < len(key_idx) else "",
            }
        )
        boxes = scan.boxes
        if boxes is None:
            continue
        R = scan.pose[:3, :3]
        centers = boxes.center @ R.T + scan.pose[:3, 3]
        speeds = np.nan_to_num(boxes.speed)
        counts = (
            np.bincount(
                scan.instance[scan.instance > 0], minlength=int(boxes.instance.max(initial=0)) + 1
            )
            if scan.instance is not None
            else None
        )
        for b in range(len(boxes)):
            cls = int(boxes.cls[b])
            if cls not in CATEGORY_OF_CLS:
                continue
            inst = int(boxes.instance[b])
            cy, sy = np.cos(boxes.yaw[b]), np.sin(boxes.yaw[b])
            Rb = R @ np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
            attr = _attribute(cls, float(speeds[b]), ever_moves.get(inst, False))
            length, width, height = (float(v) for v in boxes.size[b])
            ann = {
                "token": _token("sample_annotation", version, si, i, inst),
                "sample_token": sample_tok[i],
                "instance_token": _token("instance", version, si, inst),
                "visibility_token": "4",
                "attribute_tokens": [attr_token[attr]] if attr else [],
                "translation": [float(v) for v in centers[b]],
                "size": [width, length, height],
                "rotation": rotation_to_quaternion(Rb),
                "prev": "",
                "next": "",
                "num_lidar_pts": int(counts[inst])
                if counts is not None and inst < len(counts)
                else 0,
                "num_radar_pts": 0,
            }
            inst_anns.setdefault(inst, []).append(ann)
            inst_cls[inst] = cls
    for inst, anns in inst_anns.items():
        for a, b in zip(anns[:-1], anns[1:], strict=True):
            a["next"], b["prev"] = b["token"], a["token"]
        tables["sample_annotation"].extend(anns)
        tables["instance"].append(
            {
                "token": anns[0]["instance_token"],
                "category_token": cat_token[CATEGORY_OF_CLS[inst_cls[inst]]],
                "nbr_annotations": len(anns),
                "first_annotation_token": anns[0]["token"],
                "last_annotation_token": anns[-1]["token"],
            }
        )
    tables["scene"].append(
        {
            "token": scene_token,
            "name": name,
            "description": f"topmos synthetic sequence {seq.name or si}",
            "log_token": log_token,
            "nbr_samples": len(key_idx),
            "first_sample_token": sample_tok[key_idx[0]],
            "last_sample_token": sample_tok[key_idx[-1]],
        }
    )

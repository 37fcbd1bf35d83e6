"""nuScenes MOS labels by the TOP paper's refinement rule (appendix), through the devkit.

Per annotation (keyframe box): speed = horizontal norm of the devkit's ``box_velocity`` (central
difference of the neighbouring annotations' centres; NaN when the instance has a single
annotation, which makes the box unknown). Class-group thresholds (static below / moving above):
human 0.375 / 0.6 m/s, cycle 0.375 / 1.0, vehicle 0.5 / 1.0; other movable objects (cones,
barriers, debris, animals) use the human thresholds.

* ``vehicle.moving`` / ``pedestrian.moving``: moving if speed > moving threshold, else unknown;
* ``vehicle.stopped|parked``, ``pedestrian.standing|sitting_lying_down``, ``cycle.without_rider``:
  static if speed < static threshold, else unknown;
* any other attribute or none: speed alone (static below, moving above, unknown between).

Per point, with lidarseg labels: a point inside a box (devkit ``points_in_box``) takes the box's
state only if its lidarseg class is the box's category (the box is enlarged by
:data:`BOX_MARGIN` on each side for this test, as range noise scatters an object's returns a few
cm outside its tight box; a moving box is also swept along its velocity over
:data:`SHUTTER_WINDOW`, as its returns are spread along its path during the 50 ms sweep: first the
annotated boxes claim points, then the enlarged ones, then the swept ones); object-class points outside a matching
box and ``noise`` points are unknown; static lidarseg classes (flat.*, static.*,
static_object.bicycle_rack) are static; ``vehicle.ego`` (31) points are moving when the ego speed
(central difference of the neighbouring LiDAR sample_data ego poses) is > 1.0 m/s, static when
< 0.5 m/s, unknown between. Without lidarseg: points inside a box take its state, points in the
ego-vehicle footprint (:data:`EGO_BOX`, ego frame) are ego points, all others static.

:func:`topmos.pipelines.labels.build_label_cache` writes the labels of every keyframe once (one
``.npz`` per scene, atomic, resumable) and returns statistics; the reader uses the cache when it
is there.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from topmos.data.classes import (
    EGO_THRESHOLDS,
    MOS_MOVING,
    MOS_STATIC,
    MOS_UNKNOWN,
    NUSC_EGO_INDEX,
    NUSC_LIDARSEG_NAMES,
    SPEED_THRESHOLDS,
    nusc_category_group,
)
from topmos.io import atomic_write

#: bump when the rule changes: caches written by another rule are recomputed
LABEL_RULE = "top-appendix-v3"

MOVING_ATTRIBUTES = frozenset({"vehicle.moving", "pedestrian.moving"})
STATIC_ATTRIBUTES = frozenset(
    {
        "vehicle.stopped",
        "vehicle.parked",
        "pedestrian.standing",
        "pedestrian.sitting_lying_down",
        "cycle.without_rider",
    }
)
#: lidarseg indices that are static scene parts (flat.*, static.*, bicycle racks)
STATIC_LIDARSEG = np.array(
    [i for i, n in enumerate(NUSC_LIDARSEG_NAMES) if n.startswith(("flat.", "static"))], np.int64
)
#: metres added on every side of a box before ``points_in_box`` when lidarseg labels exist: range
#: noise (~2 cm, 1 sigma) puts an object's own returns a few cm outside its tight box; the lidarseg
#: class check keeps the enlarged box from taking road or other objects' points
BOX_MARGIN = 0.1
#: seconds around the annotation time over which an object's returns were captured: a 20 Hz
#: sweep lasts 0.05 s and the LiDAR timestamp marks its end (real nuScenes) or middle (the
#: simulator); +-0.05 s covers both
SHUTTER_WINDOW = (-0.05, 0.05)
#: ego footprint in the ego frame (x fwd from the rear axle, y left, z up from the ground), m:
#: (xmin, xmax, ymin, ymax, zmin, zmax); used only when there are no lidarseg labels
EGO_BOX = (-1.0, 3.4, -1.0, 1.0, -0.5, 2.3)


def box_state(category: str, attributes: list[str], speed: float) -> int:
    """MOS state (0/1/-1) of one annotation from its category, attribute names and speed (m/s)."""
    group = nusc_category_group(category) or "human"
    lo, hi = SPEED_THRESHOLDS[group]
    if not np.isfinite(speed):
        return MOS_UNKNOWN
    if any(a in MOVING_ATTRIBUTES for a in attributes):
        return MOS_MOVING if speed > hi else MOS_UNKNOWN
    if any(a in STATIC_ATTRIBUTES for a in attributes):
        return MOS_STATIC if speed < lo else MOS_UNKNOWN
    if speed < lo:
        return MOS_STATIC
    return MOS_MOVING if speed > hi else MOS_UNKNOWN


def speed_state(speed: float, thresholds: tuple[float, float]) -> int:
    lo, hi = thresholds
    if not np.isfinite(speed):
        return MOS_UNKNOWN
    return MOS_STATIC if speed < lo else MOS_MOVING if speed > hi else MOS_UNKNOWN


def ego_speed(nusc: Any, sd_token: str) -> float:
    """Horizontal ego speed (m/s) at a LiDAR sample_data from the neighbouring ego poses."""
    sd = nusc.get("sample_data", sd_token)
    first = sd["prev"] or sd_token
    last = sd["next"] or sd_token
    if first == last:
        return float("nan")
    a, b = nusc.get("sample_data", first), nusc.get("sample_data", last)
    pa = np.asarray(nusc.get("ego_pose", a["ego_pose_token"])["translation"])
    pb = np.asarray(nusc.get("ego_pose", b["ego_pose_token"])["translation"])
    dt = (b["timestamp"] - a["timestamp"]) * 1e-6
    return float(np.linalg.norm((pb - pa)[:2]) / dt) if dt > 0 else float("nan")


@dataclass
class KeyframeLabels:
    """Labels of one keyframe (N points of its LiDAR file, in file order).

    mos: (N,) int8; instance: (N,) int32 scene instance id (0 none); ego_mask: (N,) bool;
    ann_tokens: (M,) annotation tokens; ann_state: (M,) int8; ann_speed: (M,) float64 m/s;
    ego_speed: m/s.
    """

    mos: np.ndarray
    instance: np.ndarray
    ego_mask: np.ndarray
    ann_tokens: list[str]
    ann_state: np.ndarray
    ann_speed: np.ndarray
    ego_speed: float


def keyframe_labels(
    nusc: Any,
    sd_token: str,
    points: np.ndarray,
    lidarseg: np.ndarray | None,
    instance_ids: dict[str, int],
    boxes: list[Any] | None = None,
    box_margin: float = BOX_MARGIN,
    shutter_window: tuple[float, float] | None = SHUTTER_WINDOW,
) -> KeyframeLabels:
    """Apply the refinement rule to one keyframe.

    points: (N, 3) LIDAR_TOP frame; lidarseg: (N,) uint8 32-class indices or None;
    instance_ids: instance token -> scene instance id; boxes: devkit boxes in the sensor frame
    (``nusc.get_sample_data(sd_token)[1]``), fetched when None; box_margin: metres added on every
    side of a box when lidarseg labels are available (see :data:`BOX_MARGIN`); shutter_window:
    (s, s) times relative to the box time over which a moving box is swept along its velocity
    to catch its rolling-shutter-smeared returns (lidarseg only; None disables it).
    """
    from nuscenes.utils.geometry_utils import points_in_box

    if boxes is None:
        boxes = nusc.get_sample_data(sd_token)[1]
    n = len(points)
    mos = np.full(n, MOS_UNKNOWN, np.int8)
    instance = np.zeros(n, np.int32)
    assigned = np.zeros(n, bool)
    v_ego = ego_speed(nusc, sd_token)
    ego_state = speed_state(v_ego, EGO_THRESHOLDS)
    if lidarseg is not None:
        ego_mask = lidarseg == NUSC_EGO_INDEX
        mos[np.isin(lidarseg, STATIC_LIDARSEG)] = MOS_STATIC
    else:
        cs = nusc.get(
            "calibrated_sensor", nusc.get("sample_data", sd_token)["calibrated_sensor_token"]
        )
        from pyquaternion import Quaternion

        p_ego = points.astype(np.float64) @ Quaternion(
            cs["rotation"]
        ).rotation_matrix.T + np.asarray(cs["translation"])
        x0, x1, y0, y1, z0, z1 = EGO_BOX
        ego_mask = (
            (p_ego[:, 0] >= x0) & (p_ego[:, 0] <= x1) & (p_ego[:, 1] >= y0) & (p_ego[:, 1] <= y1)
            & (p_ego[:, 2] >= z0) & (p_ego[:, 2] <= z1)
        )  # fmt: skip
        mos[:] = MOS_STATIC
    mos[ego_mask] = ego_state
    cat_index = {name: i for i, name in enumerate(NUSC_LIDARSEG_NAMES)}
    pts_t = points.T.astype(np.float64)
    # global -> sensor rotation, to bring box velocities into the frame of the boxes
    sd = nusc.get("sample_data", sd_token)
    from pyquaternion import Quaternion

    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    R_sg = (
        Quaternion(cs["rotation"]).rotation_matrix.T @ Quaternion(ep["rotation"]).rotation_matrix.T
    )
    tokens, states, speeds, inst_ids, vels, cats = [], [], [], [], [], []
    for box in boxes:
        ann = nusc.get("sample_annotation", box.token)
        attrs = [nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]]
        v = nusc.box_velocity(box.token)
        speed = float(np.linalg.norm(v[:2]))
        tokens.append(box.token)
        states.append(box_state(box.name, attrs, speed))
        speeds.append(speed)
        inst_ids.append(instance_ids.get(ann["instance_token"], 0))
        vels.append(R_sg @ v if np.isfinite(v).all() else np.zeros(3))
        cats.append(cat_index.get(box.name, -1))

    def assign(b: int, inside: np.ndarray) -> None:
        inside &= ~assigned & ~ego_mask
        if lidarseg is not None:
            inside &= lidarseg == cats[b]
        mos[inside] = states[b]
        instance[inside] = inst_ids[b]
        assigned[inside] = True

    use_margin = lidarseg is not None and box_margin > 0
    # pass 1: the annotated boxes as they are (the devkit's rule)
    for b, box in enumerate(boxes):
        assign(b, points_in_box(box, pts_t))
    # pass 2 (lidarseg only): the boxes slightly enlarged, for returns pushed out by range noise
    if use_margin:
        for b, box in enumerate(boxes):
            test = box.copy()
            test.wlh = np.asarray(box.wlh, np.float64) + 2.0 * box_margin
            assign(b, points_in_box(test, pts_t))
    # pass 3 (lidarseg only): a moving object's returns are spread along its path over the sweep
    # (rolling shutter), so also test the box shifted along its velocity over shutter_window,
    # in steps no longer than 2 * box_margin so that the enlarged copies overlap
    if use_margin and shutter_window is not None:
        t0, t1 = shutter_window
        for b, box in enumerate(boxes):
            reach = float(np.linalg.norm(vels[b][:2])) * max(abs(t0), abs(t1))
            if reach < box_margin:
                continue
            n_steps = int(np.ceil(np.linalg.norm(vels[b][:2]) * (t1 - t0) / (2 * box_margin))) + 1
            hit = np.zeros(len(points), bool)
            for tau in np.linspace(t0, t1, n_steps):
                test = box.copy()
                test.wlh = np.asarray(box.wlh, np.float64) + 2.0 * box_margin
                test.translate(vels[b] * tau)
                hit |= points_in_box(test, pts_t)
            assign(b, hit)
    return KeyframeLabels(
        mos=mos,
        instance=instance,
        ego_mask=ego_mask,
        ann_tokens=tokens,
        ann_state=np.asarray(states, np.int8),
        ann_speed=np.asarray(speeds, np.float64),
        ego_speed=v_ego,
    )


# --- cache ---------------------------------------------------------------------------------------
def default_cache_dir(dataroot: Path, version: str) -> Path:
    return Path(dataroot) / "topmos_labels" / version


def rule_id(
    box_margin: float = BOX_MARGIN, shutter_window: tuple[float, float] | None = SHUTTER_WINDOW
) -> str:
    """Identifies the rule and its settings; a cache written with another one is recomputed."""
    w = "none" if shutter_window is None else f"{shutter_window[0]:g},{shutter_window[1]:g}"
    return f"{LABEL_RULE};margin={box_margin:g};shutter={w}"


def save_scene_labels(
    path: Path, labels: dict[str, KeyframeLabels], rule: str | None = None
) -> None:
    """Write one scene's keyframe labels atomically (``path`` ends with .npz)."""
    arrays: dict[str, np.ndarray] = {"rule": np.array(rule or rule_id())}
    for tok, lab in labels.items():
        arrays[f"{tok}/mos"] = lab.mos
        arrays[f"{tok}/instance"] = lab.instance
        arrays[f"{tok}/ego_mask"] = lab.ego_mask
        arrays[f"{tok}/ann_tokens"] = np.asarray(lab.ann_tokens, dtype="U64")
        arrays[f"{tok}/ann_state"] = lab.ann_state
        arrays[f"{tok}/ann_speed"] = lab.ann_speed
        arrays[f"{tok}/ego_speed"] = np.array(lab.ego_speed)
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def load_scene_labels(path: Path, rule: str | None = None) -> dict[str, KeyframeLabels] | None:
    """A scene's cached labels, or None when absent or written by another rule / settings."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        if "rule" not in z.files or str(z["rule"]) != (rule or rule_id()):
            return None
        toks = sorted({k.split("/")[0] for k in z.files if "/" in k})
        return {
            t: KeyframeLabels(
                mos=z[f"{t}/mos"],
                instance=z[f"{t}/instance"],
                ego_mask=z[f"{t}/ego_mask"],
                ann_tokens=[str(s) for s in z[f"{t}/ann_tokens"]],
                ann_state=z[f"{t}/ann_state"],
                ann_speed=z[f"{t}/ann_speed"],
                ego_speed=float(z[f"{t}/ego_speed"]),
            )
            for t in toks
        }

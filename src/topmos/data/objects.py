"""The ground-truth moving objects of a scan, as the object metrics count them (paper Sec. 4).

One object = one ground-truth moving object in one scan: a moving box (nuScenes, synthetic data)
or a moving instance (SemanticKITTI). :func:`object_index_from_scan` gives every point its object
id (or -1) and each object its class group, which :class:`topmos.evaluation.metrics.MOSMetrics`
turns into Recall_obj.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import numpy as np

from topmos.data.classes import CLASS_GROUP, MOS_MOVING
from topmos.data.scan import Scan


def object_groups_from_classes(object_cls: Mapping[int, int]) -> dict[int, str | None]:
    """object id -> class group via :data:`topmos.data.classes.CLASS_GROUP` (internal classes)."""
    out: dict[int, str | None] = {}
    for i, c in object_cls.items():
        if int(c) not in CLASS_GROUP:
            raise ValueError(f"object {i}: {c} is not an internal class id (topmos Cls)")
        out[int(i)] = CLASS_GROUP[int(c)]
    return out


def object_index_from_scan(
    scan: Scan,
    source: Literal["auto", "boxes", "instance"] = "auto",
    margin: float = 0.0,
) -> tuple[np.ndarray, dict[int, str | None]]:
    """Ground-truth moving objects of one scan: ``(object_index (N,) int64, id -> class group)``.

    ``boxes`` (nuScenes, synthetic): a point belongs to box k (object id = k, the row in
    ``scan.boxes``) if it lies in that box (first containing box among those with ``moving == 1``,
    enlarged by ``margin`` m) AND its own label is moving (``mos == 1``) AND it is not an ego point.
    Boxes with static/unknown state are not objects; points of a moving box that are labelled static
    or unknown (ground, overlap with a parked car, ambiguous) are not object points.

    ``instance`` (SemanticKITTI): points with ``mos == 1``, an instance id > 0 and not ego; object id
    = ``(semantic << 32) | instance`` (SemanticKITTI instance ids are only unique per class), or the
    instance id alone when ``scan.semantic`` is None (group None then).

    ``auto``: boxes if the scan has at least one box, else instance ids if present, else boxes
    (an empty box list: no objects). A scan with neither is an error.
    """
    where = scan.name or "scan"
    if scan.mos is None:
        raise ValueError(f"{where}: has no MOS labels, cannot define its moving objects")
    n = len(scan)
    if source == "auto":
        if scan.boxes is not None and len(scan.boxes) > 0:
            source = "boxes"
        elif scan.instance is not None:
            source = "instance"
        elif scan.boxes is not None:
            source = "boxes"
        else:
            raise ValueError(f"{where}: has neither boxes nor instance ids to define objects")
    moving_pt = scan.mos == MOS_MOVING
    if scan.ego_mask is not None:
        moving_pt &= ~scan.ego_mask.astype(bool)
    out = np.full(n, -1, np.int64)
    if source == "boxes":
        if scan.boxes is None:
            raise ValueError(f"{where}: has no boxes (source='boxes')")
        rows = np.flatnonzero(scan.boxes.moving == MOS_MOVING)
        if len(rows) == 0 or not moving_pt.any():
            return out, {}
        k = scan.boxes.select(rows).points_inside(scan.points[moving_pt], margin=margin)
        ids = np.where(k >= 0, rows[np.maximum(k, 0)], -1)
        out[moving_pt] = ids
        present = np.unique(ids[ids >= 0])
        groups = object_groups_from_classes({int(i): int(scan.boxes.cls[i]) for i in present})
        return out, groups
    if source == "instance":
        if scan.instance is None:
            raise ValueError(f"{where}: has no instance ids (source='instance')")
        sel = moving_pt & (scan.instance > 0)
        inst = scan.instance.astype(np.int64)
        if scan.semantic is None:
            out[sel] = inst[sel]
            return out, {int(i): None for i in np.unique(out[sel])}
        sem = scan.semantic.astype(np.int64)
        if sel.any() and sem[sel].min() < 0:
            raise ValueError(f"{where}: negative semantic class on a moving point")
        out[sel] = (sem[sel] << 32) | inst[sel]
        present = np.unique(out[sel])
        return out, object_groups_from_classes({int(i): int(i) >> 32 for i in present})
    raise ValueError(f"{where}: unknown object source {source!r} (auto, boxes, instance)")

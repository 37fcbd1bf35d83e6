"""An independent, slow all-pairs reference for temporal_overlap, written from the conventions.

Every current beam is compared with every adjacent beam (no pencil, no window, no hashing).
"""

from __future__ import annotations

import numpy as np

from topmos.geometry.overlap import (
    DEGENERATE_M2,
    MIN_BEAM_RANGE,
    PARALLEL_EPS,
    STATIC_BASELINE,
)


def reference_overlap(
    current_points: np.ndarray,
    adjacent_points: np.ndarray,
    a: np.ndarray,
    theta: float,
    lambda_occ: float = 0.9,
    max_range: float = 100.0,
    min_confidence: float = 0.1,
    normal: str = "unit",
) -> dict[str, np.ndarray]:
    P = np.asarray(current_points, np.float64)
    Q = np.asarray(adjacent_points, np.float64)
    a = np.asarray(a, np.float64)
    static = np.linalg.norm(a) < STATIC_BASELINE
    rows: list[tuple] = []
    for i in range(len(P)):
        r_i = np.linalg.norm(P[i])
        if r_i < MIN_BEAM_RANGE:
            continue
        d_i = P[i] / r_i
        rel = Q - a
        r_j = np.linalg.norm(rel, axis=1)
        good = r_j >= MIN_BEAM_RANGE
        d_j = np.zeros_like(rel)
        d_j[good] = rel[good] / r_j[good, None]
        c = d_j @ d_i
        alpha = np.arccos(np.clip(c, -1.0, 1.0))
        s_proj = Q @ d_i  # p_j . d_i
        if static:
            pair = good & (alpha <= theta)
            for j in np.flatnonzero(pair):
                s1, s2 = r_i, s_proj[j]
                for s in (s1, s2, (s1 + s2) / 2):
                    rows.append((i, j, s, 2, d_i, d_j[j], r_j[j]))
            continue
        n = np.cross(d_i, a)
        if np.linalg.norm(n) <= PARALLEL_EPS * np.linalg.norm(a):
            continue
        # the unit normal, or the paper's formula as written: d_i x a/|a| (length |d_i x a|/|a|)
        n = n / np.linalg.norm(n) if normal == "unit" else n / np.linalg.norm(a)
        pair = good & (np.abs(d_j @ n) <= np.sin(theta / 2))
        for j in np.flatnonzero(pair):
            m = np.cross(d_i, d_j[j])
            m2 = float(m @ m)
            s_q = float(np.cross(a, d_j[j]) @ m) / m2 if m2 > DEGENERATE_M2 else None
            if alpha[j] > theta:
                if s_q is None:
                    continue
                rows.append((i, j, s_q, 1, d_i, d_j[j], r_j[j]))
            else:
                if s_q is None:
                    continue
                q = s_q * d_i
                S, T = np.sin(np.arctan2(np.sqrt(m2), c[j]) / 2), np.tan(theta / 2)
                b = (s_q * (S + T) - np.linalg.norm(q - a) * T) / (S + 2 * T)
                s1, s2 = r_i, s_proj[j]
                for s in (s1, s2, (s1 + s2) / 2, (s1 + s_q) / 2, (s2 + s_q) / 2):
                    if b <= s <= s_q:
                        rows.append((i, j, s, 2, d_i, d_j[j], r_j[j]))
    out: dict[str, list] = {
        k: []
        for k in ("beam_index", "adjacent_index", "distance", "label", "confidence", "scenario")
    }
    for i, j, s, scen, d_i, d_j, r_j in rows:
        u = float((s * d_i - a) @ d_j)
        w = 1.0 if u <= r_j else float(np.exp(-(u - r_j)))
        if not (0 <= s <= max_range and 0 <= u <= max_range and w >= min_confidence):
            continue
        if u < r_j:
            label = 0
        elif w >= lambda_occ:
            label = 1
        else:
            label = 2
        for k, v in zip(out, (i, j, s, label, w, scen), strict=True):
            out[k].append(v)
    res = {k: np.asarray(v) for k, v in out.items()}
    if len(res["beam_index"]) == 0:
        return {k: np.zeros(0) for k in res}
    order = np.lexsort((res["distance"], res["adjacent_index"], res["beam_index"]))
    return {k: v[order] for k, v in res.items()}

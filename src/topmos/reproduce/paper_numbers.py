"""The numbers the paper reports (percent), for the labelled ``paper`` column of a paper-scale
report. Facts from TOP (ICCV 2025): Tables 1-4 and the appendix IoU table.

Layout: ``TABLE1[fraction][init] = (Recall_obj, IoU_w/o)`` under Recall_obj selection, then
``(Recall_obj, IoU_w/o)`` under IoU_w/o selection; the same for ``TABLE2`` (SemanticKITTI
transfer); ``TABLE3[init] = mIoU``; ``TABLE4[variant]`` as Table 1; ``IOU[fraction][init] =
(Recall_obj, IoU_w/o, IoU)`` under Recall_obj selection.
"""

from __future__ import annotations

Row = tuple[float, float, float, float]

TABLE1: dict[float, dict[str, Row]] = {
    0.05: {
        "scratch": (24.27, 34.96, 23.20, 35.05),
        "also": (18.68, 31.65, 17.57, 31.97),
        "occ4d": (22.14, 33.39, 21.02, 33.81),
        "uno": (25.23, 34.31, 22.62, 34.90),
        "top": (25.75, 35.94, 25.75, 35.94),
    },
    0.1: {
        "scratch": (24.98, 36.44, 22.98, 38.06),
        "also": (27.32, 35.74, 22.47, 38.33),
        "occ4d": (24.31, 36.01, 23.83, 37.46),
        "uno": (26.38, 36.56, 22.00, 37.17),
        "top": (28.03, 36.95, 24.69, 38.06),
    },
    0.2: {
        "scratch": (25.59, 44.25, 24.52, 45.05),
        "also": (26.68, 40.84, 25.81, 42.33),
        "occ4d": (26.01, 42.21, 24.58, 43.11),
        "uno": (28.14, 43.63, 26.78, 43.97),
        "top": (28.45, 44.30, 27.29, 44.52),
    },
    0.5: {
        "scratch": (29.80, 49.29, 29.80, 49.29),
        "also": (30.72, 47.34, 28.06, 48.10),
        "occ4d": (29.20, 46.73, 28.19, 48.19),
        "uno": (29.54, 48.59, 28.81, 48.76),
        "top": (30.58, 49.80, 30.58, 49.80),
    },
}

TABLE2: dict[float, dict[str, Row]] = {
    0.1: {
        "scratch": (37.22, 41.22, 33.97, 42.81),
        "also": (9.21, 7.33, 9.21, 7.76),
        "occ4d": (8.54, 13.35, 8.15, 13.45),
        "uno": (36.66, 35.03, 27.83, 37.41),
        "top": (44.68, 43.29, 43.36, 49.37),
    },
    0.2: {
        "scratch": (47.41, 47.38, 45.39, 48.77),
        "also": (23.37, 23.02, 23.37, 23.02),
        "occ4d": (25.61, 35.83, 25.23, 36.24),
        "uno": (45.48, 42.09, 43.77, 46.09),
        "top": (58.45, 50.21, 58.45, 50.21),
    },
    0.5: {
        "scratch": (53.13, 56.35, 48.20, 59.20),
        "also": (49.82, 57.07, 44.27, 60.25),
        "occ4d": (39.23, 44.48, 38.36, 44.87),
        "uno": (53.61, 54.97, 52.73, 57.06),
        "top": (55.81, 58.85, 52.11, 61.55),
    },
}

TABLE3: dict[str, float] = {
    "scratch": 50.55,
    "also": 50.26,
    "occ4d": 47.49,
    "uno": 48.06,
    "top": 50.97,
}

TABLE4: dict[float, dict[str, Row]] = {
    0.05: {
        "top_overlap": (24.56, 34.79, 22.64, 35.35),
        "top": (25.75, 35.94, 25.75, 35.94),
    }
}

IOU: dict[float, dict[str, tuple[float, float, float]]] = {
    0.1: {"scratch": (24.98, 36.44, 68.89), "top": (28.03, 36.95, 70.28)},
    0.2: {"scratch": (25.59, 44.25, 63.68), "top": (28.45, 44.30, 68.13)},
}

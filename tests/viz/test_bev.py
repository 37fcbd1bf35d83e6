"""BEV pictures (viz/bev.py, viz/palette.py): a known scene rendered, colours read back at the
pixels of known points and box edges; the legend names every mark; the ego heading."""

from __future__ import annotations

import numpy as np
import pytest

from topmos.data.classes import MOS_MOVING, MOS_STATIC, MOS_UNKNOWN, Cls
from topmos.data.scan import Boxes, Scan
from topmos.viz.bev import heading_from_poses, scan_bev_figure
from topmos.viz.palette import BOX_COLORS, CLASS_COLORS, MOS_COLORS, min_distance


def _scene() -> Scan:
    """A static wall of points at y=-8, a moving car of points at (10, 10) inside a moving box, an
    unknown-speed box far from any point, one unknown point at (-10, 10)."""
    wall = np.stack([np.linspace(-15, 15, 300), np.full(300, -8.0), np.zeros(300)], 1)
    car = np.stack(np.meshgrid(np.linspace(9.5, 10.5, 6), np.linspace(9.5, 10.5, 6)), -1)
    car = np.concatenate([car.reshape(-1, 2), np.zeros((36, 1))], 1)
    unknown = np.array([[-10.0, 10.0, 0.0]])
    pts = np.concatenate([wall, car, unknown]).astype(np.float32)
    mos = np.r_[np.full(300, MOS_STATIC), np.full(36, MOS_MOVING), [MOS_UNKNOWN]].astype(np.int8)
    sem = np.r_[np.full(300, Cls.BUILDING), np.full(36, Cls.CAR), [Cls.PEDESTRIAN]]
    boxes = Boxes(
        center=np.array([[10.0, 10.0, 0.0], [-10.0, -14.0, 0.0]]),
        size=np.array([[4.0, 4.0, 1.5], [4.0, 4.0, 1.5]]),
        yaw=np.zeros(2),
        velocity=np.zeros((2, 3)),
        cls=np.array([Cls.CAR, Cls.CAR], np.int16),
        instance=np.array([1, 2], np.int32),
        moving=np.array([MOS_MOVING, MOS_UNKNOWN], np.int8),
    )
    return Scan(pts, np.zeros(len(pts), np.float32), 0.0, np.eye(4), semantic=sem.astype(np.int16),
                mos=mos, ego_mask=np.zeros(len(pts), bool), boxes=boxes)  # fmt: skip


def _pixel(fig, ax, x: float, y: float) -> np.ndarray:
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3] / 255.0
    px, py = ax.transData.transform((x, y))
    return img[int(round(img.shape[0] - py)), int(round(px))]


def _near(rgb: np.ndarray, ref: tuple[float, float, float], tol: float = 0.08) -> bool:
    return bool(np.abs(rgb - np.asarray(ref)).max() < tol)


def _legend(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_mos_picture_colours_at_known_points_and_box_edges():
    import matplotlib.pyplot as plt

    fig, ax = scan_bev_figure(_scene(), color_by="mos", extent=20.0, point_size=30.0,
                              heading=np.array([0.0, 1.0]))  # fmt: skip
    try:
        assert _near(_pixel(fig, ax, 10.0, 10.0), MOS_COLORS[MOS_MOVING])  # the moving car
        assert _near(_pixel(fig, ax, 0.0, -8.0), MOS_COLORS[MOS_STATIC])  # the wall
        assert _near(_pixel(fig, ax, -10.0, 10.0), MOS_COLORS[MOS_UNKNOWN])
        # the moving box's left edge (x = 8) far from its points, and the unknown-speed box
        assert _near(_pixel(fig, ax, 8.0, 10.0), BOX_COLORS[MOS_MOVING], 0.25)
        assert _near(_pixel(fig, ax, -12.0, -14.0), BOX_COLORS[MOS_UNKNOWN], 0.35)
        assert _near(_pixel(fig, ax, 5.0, 5.0), (1.0, 1.0, 1.0))  # nothing there
        # moving points are drawn over the box's heading tick (centre -> front edge, y = 10)
        assert _near(_pixel(fig, ax, 10.3, 10.0), MOS_COLORS[MOS_MOVING])
        names = _legend(ax)
        assert {"static", "moving", "unknown", "moving box", "unknown-speed box"} <= set(names)
        assert "ego, heading from poses" in names
        legend_box = ax.get_legend().get_window_extent()
        assert legend_box.x0 >= ax.get_window_extent().x1  # outside the axes: hides nothing
    finally:
        plt.close(fig)


def test_class_picture_rings_moving_points_and_names_classes():
    import matplotlib.pyplot as plt

    fig, ax = scan_bev_figure(_scene(), color_by="class", extent=20.0, point_size=30.0)
    try:
        assert _near(_pixel(fig, ax, 0.0, -8.0), CLASS_COLORS[Cls.BUILDING])
        names = _legend(ax)
        assert {"building", "car", "pedestrian", "moving point (ring)"} <= set(names)
        assert "ego (heading unknown)" in names
    finally:
        plt.close(fig)


def test_palette_colours_are_distinct():
    assert min_distance(MOS_COLORS) > 0.5
    # no class looks like the moving red (class pictures ring moving points in it)
    assert min_distance([*CLASS_COLORS.values(), MOS_COLORS[MOS_MOVING]]) > 0.2
    for a, b in [(Cls.PEDESTRIAN, Cls.CYCLIST), (Cls.BUILDING, Cls.OTHER_MOVABLE),
                 (Cls.SIDEWALK, Cls.CYCLE_PARKED)]:  # fmt: skip
        assert np.linalg.norm(np.subtract(CLASS_COLORS[a], CLASS_COLORS[b])) > 0.3


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:2, 3] = x, y
    return t


def test_heading_from_poses_in_the_sensor_frame():
    # driving along world +y with the sensor's x axis along world +y (yaw 90 deg): forward = +x
    poses = np.stack([_pose(0, 0, np.pi / 2), _pose(0, 1, np.pi / 2), _pose(0, 2, np.pi / 2)])
    for i in range(3):
        assert heading_from_poses(poses, i) == pytest.approx([1.0, 0.0], abs=1e-9)
    # a nuScenes-like sensor (x right, y forward: yaw 0 while driving along world +y): +y
    poses = np.stack([_pose(0, 0, 0.0), _pose(0, 0.5, 0.0)])
    assert heading_from_poses(poses, 1) == pytest.approx([0.0, 1.0], abs=1e-9)
    assert heading_from_poses(np.stack([np.eye(4), np.eye(4)]), 0) is None  # standing still

import numpy as np
import pytest

from topmos.geometry.raycast import (
    box_corners,
    box_normals,
    cylinder_corners,
    cylinder_normals,
    grid_candidates,
    nearest_hits,
    ray_box_pairs,
    ray_boxes,
    ray_cylinder_pairs,
    ray_cylinders,
    ray_plane,
)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_ray_hits_ground_plane_at_hand_computed_range():
    o = np.array([0.0, 0.0, 2.0])
    d = _unit([1.0, 0.0, -1.0])
    assert ray_plane(o, d, [0, 0, 1], 0.0) == pytest.approx(2.0 * np.sqrt(2.0))
    # gently sloped ground z = 0.05 x, i.e. -0.05 x + z = 0: from height 2 along -z -> 2
    n = _unit([-0.05, 0.0, 1.0])
    assert ray_plane(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0, -1]), n, 0.0) == pytest.approx(
        2.0
    )
    # the same sloped plane hit horizontally at x = 2 / 0.05 = 40
    assert ray_plane(o, np.array([1.0, 0, 0]), n, 0.0) == pytest.approx(40.0)
    # pointing away / parallel: no hit
    assert np.isinf(ray_plane(o, np.array([0.0, 0, 1]), [0, 0, 1], 0.0))
    assert np.isinf(ray_plane(o, np.array([1.0, 0, 0]), [0, 0, 1], 0.0))


def test_ray_hits_oriented_box_at_hand_computed_range():
    o = np.zeros(3)
    d = np.array([1.0, 0.0, 0.0])
    c = np.array([10.0, 0.0, 0.0])
    half = np.array([2.0, 1.0, 1.0])
    assert ray_box_pairs(o, d, c, half, 0.0) == pytest.approx(8.0)
    # rotated by 90 degrees: the 1 m half width now faces the ray
    assert ray_box_pairs(o, d, c, half, np.pi / 2) == pytest.approx(9.0)
    # rotated by 45 degrees, a unit cube presents its vertical edge at x = 10 - sqrt(2)
    assert ray_box_pairs(o, d, c, np.ones(3), np.pi / 4) == pytest.approx(10.0 - np.sqrt(2.0))
    # from above onto the top face
    assert ray_box_pairs(
        np.array([10.0, 0, 5]), np.array([0.0, 0, -1]), c, half, 0.3
    ) == pytest.approx(4.0)
    # passing beside, behind the origin, and from inside: misses
    assert np.isinf(ray_box_pairs(np.array([0.0, 3.0, 0]), d, c, half, 0.0))
    assert np.isinf(ray_box_pairs(o, -d, c, half, 0.0))
    assert np.isinf(ray_box_pairs(c, d, c, half, 0.0))


def test_ray_hits_cylinder_at_hand_computed_range():
    o = np.array([0.0, 0.0, 1.0])
    d = np.array([1.0, 0.0, 0.0])
    xy, r, z0, z1 = np.array([5.0, 0.0]), 1.0, 0.0, 2.0
    assert ray_cylinder_pairs(o, d, xy, r, z0, z1) == pytest.approx(4.0)
    # off-axis by 0.6 m: chord entry at x = 5 - sqrt(1 - 0.36) = 4.2
    assert ray_cylinder_pairs(np.array([0.0, 0.6, 1.0]), d, xy, r, z0, z1) == pytest.approx(4.2)
    # from above through the top cap
    assert ray_cylinder_pairs(
        np.array([5.0, 0.2, 10.0]), np.array([0.0, 0, -1]), xy, r, z0, z1
    ) == pytest.approx(8.0)
    # a rising ray passes above the 2 m top
    assert np.isinf(ray_cylinder_pairs(np.zeros(3), _unit([5.0, 0.0, 5.0]), xy, r, z0, z1))
    assert np.isinf(ray_cylinder_pairs(o, -d, xy, r, z0, z1))


def test_dense_matrices_match_pairwise_calls():
    rng = np.random.default_rng(1)
    o = rng.normal(size=(7, 3))
    d = _unit(rng.normal(size=(7, 3)))
    c = rng.normal(size=(5, 3)) * 5
    h = rng.uniform(0.5, 2, (5, 3))
    yaw = rng.uniform(-np.pi, np.pi, 5)
    D = ray_boxes(o, d, c, h, yaw, chunk=10)  # several chunks
    for i in range(7):
        for k in range(5):
            assert D[i, k] == ray_box_pairs(o[i], d[i], c[k], h[k], yaw[k])
    r = rng.uniform(0.3, 2, 5)
    C = ray_cylinders(o, d, c[:, :2], r, c[:, 2] - 1, c[:, 2] + 1)
    for i in range(7):
        for k in range(5):
            assert C[i, k] == ray_cylinder_pairs(
                o[i], d[i], c[k, :2], r[k], c[k, 2] - 1, c[k, 2] + 1
            )


def test_grid_broad_phase_equals_brute_force_nearest_hit():
    """Culling + nearest_hits must give exactly the brute-force nearest hit of every grid ray."""
    rng = np.random.default_rng(0)
    el = np.sort(np.deg2rad(rng.uniform(-30, 12, 24)))
    n_cols = 180
    az = np.arange(n_cols) * 2 * np.pi / n_cols
    dirs = np.stack(
        [
            np.cos(az)[:, None] * np.cos(el),
            np.sin(az)[:, None] * np.cos(el),
            np.ones((n_cols, 1)) * np.sin(el),
        ],
        -1,
    ).reshape(-1, 3)
    kb = 40
    center = np.column_stack([rng.uniform(-30, 30, (kb, 2)), rng.uniform(-2, 3, kb)])
    half = rng.uniform(0.3, 4, (kb, 3))
    yaw = rng.uniform(-np.pi, np.pi, kb)
    # special cases: straddling azimuth 0, straddling +-pi, and the origin above a box (ego roof)
    center[:3] = [[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
    half[:3] = [[1.0, 2.0, 1.0], [1.0, 2.0, 1.0], [2.0, 1.0, 0.3]]
    kc = 30
    cxy = rng.uniform(-25, 25, (kc, 2))
    cr = rng.uniform(0.1, 2, kc)
    z0 = rng.uniform(-3, 0, kc)
    z1 = z0 + rng.uniform(0.5, 6, kc)
    o = np.zeros(3)
    rb, pb = grid_candidates(box_corners(center, half, yaw), el, n_cols)
    rc, pc = grid_candidates(cylinder_corners(cxy, cr, z0, z1), el, n_cols)
    assert len(rb) < len(dirs) * kb / 2  # the broad phase actually culls
    tb = ray_box_pairs(o, dirs[rb], center[pb], half[pb], yaw[pb])
    tc = ray_cylinder_pairs(o, dirs[rc], cxy[pc], cr[pc], z0[pc], z1[pc])
    t, k = nearest_hits(
        np.concatenate([rb, rc]), np.concatenate([tb, tc]), np.concatenate([pb, pc + kb]), len(dirs)
    )
    dense = np.concatenate(
        [ray_boxes(o, dirs, center, half, yaw), ray_cylinders(o, dirs, cxy, cr, z0, z1)], 1
    )
    ref_t = dense.min(1)
    np.testing.assert_array_equal(t, ref_t)
    hit = np.isfinite(ref_t)
    assert hit.sum() > 500
    np.testing.assert_array_equal(k[hit], dense[hit].argmin(1))
    assert (k[~hit] == -1).all()


def test_nearest_hits_keeps_the_nearest_per_ray():
    ray = np.array([0, 0, 1, 2, 2, 2])
    t = np.array([5.0, 3.0, np.inf, 7.0, 2.0, 9.0])
    prim = np.array([10, 11, 12, 13, 14, 15])
    tb, kb = nearest_hits(ray, t, prim, 4)
    assert tb.tolist() == [3.0, np.inf, 2.0, np.inf]
    assert kb.tolist() == [11, -1, 14, -1]


def test_grid_candidates_column_window_restricts_pairs():
    el = np.deg2rad(np.linspace(-20, 10, 8))
    n_cols = 36
    # box straddling azimuth 0 (columns 35, 0, 1) and one at 90 deg
    center = np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    half = np.array([[0.5, 2.5, 2.0], [0.5, 0.5, 2.0]])
    corners = box_corners(center, half, np.zeros(2))
    ray, prim = grid_candidates(corners, el, n_cols)
    cols0 = set((ray[prim == 0] // len(el)).tolist())
    assert cols0 == {35, 0, 1}
    window = np.array([[0, 2], [0, 5]])  # keeps columns 0, 1 of box 0; nothing of box 1
    ray_w, prim_w = grid_candidates(corners, el, n_cols, col_window=window)
    assert set((ray_w // len(el)).tolist()) == {0, 1} and set(prim_w.tolist()) == {0}
    wrap = np.array([[30, 36], [9, 10]])  # column 35 only; column 9 of box 1
    ray_x, prim_x = grid_candidates(corners, el, n_cols, col_window=wrap)
    assert set((ray_x[prim_x == 0] // len(el)).tolist()) == {35}
    assert set((ray_x[prim_x == 1] // len(el)).tolist()) == {9}


def test_surface_normals_at_hand_computed_points():
    # a 4 x 2 x 1 box (half 2, 1, 0.5) turned by 90 degrees: its local +x face looks along +y
    c, h, yaw = np.array([[10.0, 0.0, 0.5]]), np.array([[2.0, 1.0, 0.5]]), np.array([np.pi / 2])
    pts = np.array([[10.3, 2.0, 0.4], [11.0, -0.5, 0.2], [9.8, 0.1, 1.0]])
    n = box_normals(pts, np.repeat(c, 3, 0), np.repeat(h, 3, 0), np.repeat(yaw, 3))
    np.testing.assert_allclose(n, [[0, 1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # a cylinder of radius 0.5 at (3, 4) from z 0 to 2: side, top cap, bottom cap
    pts = np.array([[3.0, 3.5, 1.0], [3.1, 4.1, 2.0], [3.0, 4.2, 0.0]])
    n = cylinder_normals(
        pts, np.array([[3.0, 4.0]] * 3), np.full(3, 0.5), np.zeros(3), np.full(3, 2.0)
    )
    np.testing.assert_allclose(n, [[0, -1, 0], [0, 0, 1], [0, 0, -1]], atol=1e-12)

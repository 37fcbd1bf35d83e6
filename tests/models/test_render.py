import numpy as np
import pytest
import torch

from topmos.geometry.grid import BoxGrid
from topmos.models.render import render_depth, traverse


def _reference_segments(o, e, grid):
    """Slow reference: march in tiny steps, group consecutive samples by cell."""
    o = (np.asarray(o, float) - grid.lower) / grid.cell
    e = (np.asarray(e, float) - grid.lower) / grid.cell
    v = (e - o) / np.linalg.norm(e - o)
    n = np.array(grid.shape_xyz)
    ts = np.arange(0, 4 * n.sum(), 1e-3)
    pos = o + ts[:, None] * v
    inside = np.all((pos >= 0) & (pos < n), axis=1)
    cells, lengths = [], []
    for p, ok in zip(pos, inside, strict=True):
        if not ok:
            continue
        c = tuple(np.floor(p).astype(int))
        if cells and cells[-1] == c:
            lengths[-1] += 1e-3
        else:
            cells.append(c)
            lengths.append(1e-3)
    return cells, np.array(lengths)


def test_traversal_matches_marching_reference():
    grid = BoxGrid((-2.0, -1.0, -0.5), (2.0, 1.5, 1.0), 0.5)
    rng = np.random.default_rng(0)
    o = rng.uniform([-2, -1, -0.5], [2, 1.5, 1.0], size=(6, 3))
    e = o + rng.normal(size=(6, 3)) * 2
    seg = traverse(torch.tensor(o), torch.tensor(e), grid)
    nx, ny, _ = grid.shape_xyz
    for i in range(len(o)):
        cells, lengths = _reference_segments(o[i], e[i], grid)
        m = seg.length[i] > 1e-6
        got = seg.cell[i][m].numpy()
        ref = [(c[2] * ny + c[1]) * nx + c[0] for c in cells]
        assert got.tolist() == ref
        np.testing.assert_allclose(seg.length[i][m].numpy(), lengths, atol=3e-3)
        # the segments tile the ray from the grid entry to the grid exit
        total = seg.t_entry[i] + seg.length[i].sum()
        assert total.item() == pytest.approx(seg.t_exit[i].item(), abs=1e-9)


def test_single_occupied_cell_expected_depth():
    # 1 m cells; a ray along +x through the centre row; only cell x=3 has density
    grid = BoxGrid((0.0, 0.0, 0.0), (6.0, 3.0, 2.0), 1.0)
    sigma = torch.zeros((1, *grid.shape_zyx), dtype=torch.float64)
    s = 1.7
    sigma[0, 1, 1, 3] = s
    o = torch.tensor([[0.25, 1.5, 1.5]], dtype=torch.float64)
    e = torch.tensor([[4.0, 1.5, 1.5]], dtype=torch.float64)
    r = render_depth(sigma, o, e, grid)
    # terminates at the exit face of cell 3 (x = 4 -> 3.75 m from the origin) with prob
    # 1 - exp(-s * 1), otherwise escapes at the grid exit (x = 6 -> 5.75 m)
    p = 1 - np.exp(-s)
    assert r.depth.item() == pytest.approx(p * 3.75 + (1 - p) * 5.75, rel=1e-12)
    assert r.target.item() == pytest.approx(3.75) and bool(r.valid)
    # an opaque cell gives its exit distance; an empty grid the grid exit, and a far return is
    # clipped at the grid exit
    sigma[0, 1, 1, 3] = 1e4
    assert render_depth(sigma, o, e, grid).depth.item() == pytest.approx(3.75)
    far = torch.tensor([[40.0, 1.5, 1.5]], dtype=torch.float64)
    r0 = render_depth(torch.zeros_like(sigma), o, far, grid)
    assert r0.depth.item() == pytest.approx(5.75) and r0.target.item() == pytest.approx(5.75)


def test_cell_size_units_and_volume_choice():
    """Densities are per cell length; depth in metres; each ray reads its own volume."""
    grid = BoxGrid((0.0, 0.0, 0.0), (3.0, 1.0, 1.0), 0.5)
    sigma = torch.zeros((2, *grid.shape_zyx), dtype=torch.float64)
    sigma[1, 0, 0, 2] = 1e4  # cell x in [1.0, 1.5)
    o = torch.tensor([[0.1, 0.25, 0.25]] * 2, dtype=torch.float64)
    e = torch.tensor([[2.5, 0.25, 0.25]] * 2, dtype=torch.float64)
    r = render_depth(sigma, o, e, grid, volume=torch.tensor([0, 1]))
    np.testing.assert_allclose(r.depth.numpy(), [2.9, 1.4], rtol=1e-9)


def test_invalid_rays():
    grid = BoxGrid((0.0, 0.0, 0.0), (2.0, 2.0, 2.0), 1.0)
    sigma = torch.zeros((1, *grid.shape_zyx))
    nan = float("nan")
    o = torch.tensor([[5.0, 5.0, 5.0], [1.0, 1.0, 1.0], [-3.0, 1.0, 1.0], [nan, 1, 1], [1, 1, 1]])
    e = torch.tensor([[6.0, 5.0, 5.0], [1.0, 1.0, 1.0], [-2.0, 1.0, 1.0], [1, 1, 1], [1.5, 1, 1]])
    r = render_depth(sigma, o, e, grid)
    # misses the grid; zero length; return before the grid entry; NaN; a valid ray
    assert r.valid.tolist() == [False, False, False, False, True]
    assert torch.isfinite(r.depth).all() and r.depth[:4].abs().sum() == 0
    with pytest.raises(ValueError, match="sigma must be"):
        render_depth(torch.zeros(1, 2, 2, 3), o, e, grid)


def test_gradcheck_tiny_grid():
    grid = BoxGrid((0.0, 0.0, 0.0), (3.0, 2.0, 2.0), 1.0)
    rng = np.random.default_rng(1)
    o = torch.tensor(rng.uniform(0.1, 1.9, size=(5, 3)))
    e = o + torch.tensor(rng.normal(size=(5, 3)))
    vol = torch.tensor([0, 1, 0, 1, 1])
    sigma = torch.tensor(rng.uniform(0.1, 1.5, size=(2, *grid.shape_zyx)), requires_grad=True)

    def f(s):
        return render_depth(s, o, e, grid, volume=vol).depth

    assert torch.autograd.gradcheck(f, (sigma,), eps=1e-6, atol=1e-6)

    def f_chunked(s):  # the checkpointed path gives the same gradient
        return render_depth(s, o, e, grid, volume=vol, chunk_rays=2).depth

    assert torch.autograd.gradcheck(f_chunked, (sigma,), eps=1e-6, atol=1e-6)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny tensors: one intra-op thread avoids OpenMP spin-waiting on a busy shared CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_half_precision_density_renders_in_float32():
    grid = BoxGrid((0.0, 0.0, 0.0), (40.0, 2.0, 2.0), 0.2)
    sigma = torch.full((1, *grid.shape_zyx), 1e-3)
    o = torch.tensor([[0.1, 1.0, 1.0]])
    e = torch.tensor([[39.0, 1.0, 1.0]])
    ref = render_depth(sigma, o, e, grid)
    half = render_depth(sigma.half(), o, e, grid)
    assert half.depth.dtype == torch.float32
    torch.testing.assert_close(half.depth, ref.depth, rtol=1e-3, atol=1e-3)

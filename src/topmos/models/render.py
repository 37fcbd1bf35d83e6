"""Differentiable depth rendering through a dense density grid (4DOcc, Khurana et al. 2023).

A ray from sensor origin ``o`` towards its return ``e`` is traversed cell by cell through a
:class:`~topmos.geometry.grid.BoxGrid` (exact 3D-DDA: every crossing of a cell face is a segment
boundary). For the k-th cell on the ray, with segment length ``delta_k`` and exit distance ``d_k``
(both in cells), and density ``sigma`` per cell length::

    tau_k = sum_{j<=k} sigma_j delta_j,   T_k = exp(-tau_k),   p_k = T_{k-1} - T_k   (T_{-1} = 1)
    depth = sum_k p_k d_k + T_last d_exit  =  d_entry + sum_k T_{k-1} delta_k

i.e. the ray terminates at the exit face of the cell it stops in, and the mass that escapes the
grid is put at the grid exit ``d_exit`` (as in the authors' CUDA kernel). The target depth is the
true range clipped at the grid exit. Traversal continues through the return to the grid exit.

Everything is plain PyTorch autograd (CPU or GPU, gradcheck-able in float64): the traversal is
geometry only (no gradient) and is computed for a whole batch of rays at once by sorting each
ray's face crossings; rendering gathers ``sigma`` along the segments and takes a cumulative sum.
Memory is bounded by sampling rays (4DOcc: ~1000 per future sweep) and, optionally, by rendering
in chunks of rays under activation checkpointing (only the density gradient is kept whole).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.checkpoint import checkpoint

from topmos.geometry.grid import BoxGrid


@dataclass
class RaySegments:
    """The cells a batch of R rays crosses, padded to L segments per ray.

    cell: (R, L) int64 flat index into a ``(Z, Y, X)`` array (padding: a valid index, length 0);
    length: (R, L) segment length in cells, in order along the ray (0 on padding);
    t_entry, t_exit: (R,) distances from the origin at which the ray enters / leaves the grid,
    in cells (segment k's exit distance is ``t_entry + cumsum(length)[k]``);
    valid: (R,) bool, the ray enters the grid before reaching its return.
    """

    cell: torch.Tensor
    length: torch.Tensor
    t_entry: torch.Tensor
    t_exit: torch.Tensor
    valid: torch.Tensor

    def chunk(self, start: int, stop: int) -> RaySegments:
        return RaySegments(
            self.cell[start:stop],
            self.length[start:stop],
            self.t_entry[start:stop],
            self.t_exit[start:stop],
            self.valid[start:stop],
        )


@torch.no_grad()
def traverse(origin: torch.Tensor, end: torch.Tensor, grid: BoxGrid) -> RaySegments:
    """Cells crossed by the rays ``origin -> end`` (and beyond, up to the grid exit).

    origin, end: (R, 3) in metres, the grid's frame. Rays whose direction is undefined
    (``end == origin``), that miss the grid, or that reach their return before entering the
    grid, are invalid (all their segments have length 0). The per-ray set-up runs in float64; the
    (R, L) arrays in float64 for float64 inputs and float32 otherwise (cells are <= ~1e3 long).
    """
    if origin.shape != end.shape or origin.ndim != 2 or origin.shape[1] != 3:
        raise ValueError(
            f"traverse: origin/end must both be (R, 3), got {origin.shape}, {end.shape}"
        )
    dev = origin.device
    f64 = torch.float64
    work = f64 if origin.dtype == f64 else torch.float32
    lower = torch.tensor(grid.lower, dtype=f64, device=dev)
    n = torch.tensor(grid.shape_xyz, dtype=f64, device=dev)
    o = (origin.to(f64) - lower) / grid.cell  # voxel units, box = [0, n)
    e = (end.to(f64) - lower) / grid.cell
    ray = e - o
    dist = ray.norm(dim=1)
    ok = torch.isfinite(dist) & (dist > 1e-9)
    v = torch.where(ok[:, None], ray / dist.clamp_min(1e-12)[:, None], torch.zeros_like(ray))

    # slab test: parametric interval of the ray inside the box, per axis then intersected
    inf = torch.tensor(float("inf"), dtype=f64, device=dev)
    moving = v != 0
    safe_v = torch.where(moving, v, torch.ones_like(v))
    t0 = (0.0 - o) / safe_v
    t1 = (n - o) / safe_v
    inside_axis = (o >= 0) & (o < n)
    tmin = torch.where(moving, torch.minimum(t0, t1), torch.where(inside_axis, -inf, inf))
    tmax = torch.where(moving, torch.maximum(t0, t1), torch.where(inside_axis, inf, -inf))
    t_in = tmin.amax(dim=1).clamp_min(0.0)
    t_out = tmax.amin(dim=1)
    valid = ok & (t_out > t_in) & (dist > t_in)
    t_in = torch.where(valid, t_in, torch.zeros_like(t_in))
    t_out = torch.where(valid, t_out, torch.zeros_like(t_out))
    # invalid rays (possibly NaN) become zero-length rays at cell 0 so every index stays in range
    o = torch.where(valid[:, None], o, torch.zeros_like(o))
    v = torch.where(valid[:, None], v, torch.zeros_like(v))
    moving = v != 0
    safe_v = torch.where(moving, v, torch.ones_like(v))

    # face crossings: along axis a the planes between the entry and exit coordinates are met at
    # t_first + j / |v_a|; planes past the exit give t > t_out and are clamped to it below, which
    # turns them into zero-length padding segments (no masks needed)
    x_in = o + t_in[:, None] * v
    x_out = o + t_out[:, None] * v
    k_first = torch.where(v > 0, torch.floor(x_in) + 1, torch.ceil(x_in) - 1)
    count = torch.where(
        moving & valid[:, None],
        (torch.ceil(torch.maximum(x_in, x_out)) - torch.floor(torch.minimum(x_in, x_out)) - 1),
        0,
    ).clamp_min(0)
    t_first = torch.where(moving, (k_first - o) / safe_v, inf)
    dt = torch.where(moving, 1.0 / safe_v.abs(), 0.0)
    parts = [t_in[:, None].to(work)]
    for a in range(3):
        # one spare plane per axis: a count rounded down would merge two cells into a segment
        m = int(count[:, a].max().item()) + 1 if len(count) else 0
        if m:
            j = torch.arange(m, device=dev, dtype=work)
            parts.append(
                torch.addcmul(t_first[:, a : a + 1].to(work), j, dt[:, a : a + 1].to(work))
            )
    parts.append(t_out[:, None].to(work))
    bounds = torch.sort(torch.cat(parts, dim=1), dim=1).values  # (R, L + 1)
    bounds = torch.minimum(bounds, t_out[:, None].to(work))
    length = bounds[:, 1:] - bounds[:, :-1]
    mid = (bounds[:, 1:] + bounds[:, :-1]).mul_(0.5)
    nx, ny, _ = grid.shape_xyz
    cell = None
    for a, stride in ((2, nx * ny), (1, nx), (0, 1)):
        idx = torch.addcmul(o[:, a : a + 1].to(work), mid, v[:, a : a + 1].to(work)).floor_()
        idx = idx.clamp_(0, grid.shape_xyz[a] - 1).long()
        cell = idx.mul_(stride) if cell is None else cell.add_(idx.mul_(stride))
    return RaySegments(
        cell=cell, length=length.clamp_min_(0.0), t_entry=t_in, t_exit=t_out, valid=valid
    )


def _depth_from_segments(
    sigma_flat: torch.Tensor, cell: torch.Tensor, length: torch.Tensor, t_entry: torch.Tensor
) -> torch.Tensor:
    """(R,) expected depth in cells; ``cell`` already offset into ``sigma_flat``.

    Uses the telescoped form of ``sum_k p_k d_k + T_last d_exit``: with ``d_k = t_entry +
    sum_{j<=k} delta_j`` it equals ``t_entry + sum_k T_{k-1} delta_k`` (transmittance at the start
    of each segment times its length), which needs no exit distances and no concatenation.
    """
    # at least float32: sums over ~1e3 segments of depths ~1e3 cells are too coarse in half
    dt = torch.promote_types(sigma_flat.dtype, torch.float32)
    length = length.to(dt)
    od = sigma_flat[cell].to(dt) * length  # optical depth of each segment
    tau_before = torch.cumsum(od, dim=1) - od
    return t_entry.to(dt) + (torch.exp(-tau_before) * length).sum(1)


@dataclass
class RenderedDepth:
    """depth: (R,) rendered expected depth (m), differentiable w.r.t. the density;
    target: (R,) true range clipped at the grid exit (m); valid: (R,) bool rays that count."""

    depth: torch.Tensor
    target: torch.Tensor
    valid: torch.Tensor


def render_depth(
    sigma: torch.Tensor,
    origin: torch.Tensor,
    end: torch.Tensor,
    grid: BoxGrid,
    volume: torch.Tensor | None = None,
    chunk_rays: int | None = None,
) -> RenderedDepth:
    """Expected depth of each ray through its density volume, and its clipped target.

    sigma: (V, Z, Y, X) non-negative densities per cell length (V volumes, e.g. batch x future
    steps flattened); origin, end: (R, 3) ray origins and returns in metres; volume: (R,) int64
    which volume each ray goes through (all 0 if None). ``chunk_rays`` renders that many rays at a
    time under activation checkpointing (memory: one chunk's segments instead of all rays', at the
    price of recomputation and one density-sized gradient buffer per chunk).
    """
    if sigma.ndim != 4 or tuple(sigma.shape[1:]) != grid.shape_zyx:
        raise ValueError(
            f"render_depth: sigma must be (V, {', '.join(map(str, grid.shape_zyx))}), "
            f"got {tuple(sigma.shape)}"
        )
    r = len(origin)
    if volume is None:
        volume = torch.zeros(r, dtype=torch.long, device=sigma.device)
    volume = volume.to(sigma.device).long()
    if r and (int(volume.min()) < 0 or int(volume.max()) >= sigma.shape[0]):
        raise ValueError(f"render_depth: volume index out of range 0..{sigma.shape[0] - 1}")
    seg = traverse(origin.to(sigma.device), end.to(sigma.device), grid)
    seg.cell = seg.cell + (volume * grid.n_cells)[:, None]
    sigma_flat = sigma.reshape(-1)
    step = r if not chunk_rays or chunk_rays >= r else int(chunk_rays)
    outs = []
    for s in range(0, r, max(step, 1)):
        c = seg.chunk(s, s + step)
        if step < r and sigma_flat.requires_grad:
            d = checkpoint(
                _depth_from_segments,
                sigma_flat,
                c.cell,
                c.length,
                c.t_entry,
                use_reentrant=False,
            )
        else:
            d = _depth_from_segments(sigma_flat, c.cell, c.length, c.t_entry)
        outs.append(d)
    depth_cells = torch.cat(outs) if outs else sigma_flat.new_zeros(0, dtype=torch.float32)
    true_range = (end.to(torch.float64) - origin.to(torch.float64)).norm(dim=1).to(sigma.device)
    target = torch.minimum(true_range, seg.t_exit * grid.cell).to(depth_cells.dtype)
    valid = seg.valid
    depth = torch.where(valid, depth_cells * grid.cell, torch.zeros_like(depth_cells))
    return RenderedDepth(depth=depth, target=torch.where(valid, target, 0.0), valid=valid)

"""An axis-aligned box cut into cubic cells: the bounded area of the dense baselines (4DOcc, UnO).

Frame: the current sensor frame (after augmentation, when targets are built). Cell ``(ix, iy, iz)``
covers ``lower + [ix, iy, iz] * cell`` to ``lower + [ix + 1, iy + 1, iz + 1] * cell``. Dense arrays
over the grid are laid out ``(Z, Y, X)`` (row = y, column = x), i.e. image order in bird's-eye view.

Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BoxGrid:
    """lower/upper: (3,) box corners in metres; cell: the edge length of a cubic cell (m).

    The box extent along each axis must be a whole number of cells (checked), so that cell edges
    coincide with the box faces.
    """

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    cell: float

    def __post_init__(self) -> None:
        lo, up = np.asarray(self.lower, float), np.asarray(self.upper, float)
        if lo.shape != (3,) or up.shape != (3,):
            raise ValueError(f"BoxGrid: lower/upper must have 3 entries, got {lo}, {up}")
        if not np.all(up > lo):
            raise ValueError(f"BoxGrid: upper {tuple(up)} must exceed lower {tuple(lo)}")
        if self.cell <= 0:
            raise ValueError(f"BoxGrid: cell size must be positive, got {self.cell}")
        n = (up - lo) / self.cell
        if not np.allclose(n, np.round(n), atol=1e-6):
            raise ValueError(
                f"BoxGrid: extent {tuple(up - lo)} m is not a whole number of {self.cell} m cells"
            )

    @staticmethod
    def from_bounds(area: tuple[float, float, float, float, float, float], cell: float) -> BoxGrid:
        """From ``(x_min, y_min, z_min, x_max, y_max, z_max)`` (the papers' ``pc_range``)."""
        if len(area) != 6:
            raise ValueError(f"area must be (x_min, y_min, z_min, x_max, y_max, z_max), got {area}")
        return BoxGrid(tuple(area[:3]), tuple(area[3:]), float(cell))  # type: ignore[arg-type]

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Cells along x, y, z."""
        n = (np.asarray(self.upper) - np.asarray(self.lower)) / self.cell
        return tuple(int(v) for v in np.round(n))  # type: ignore[return-value]

    @property
    def shape_zyx(self) -> tuple[int, int, int]:
        """Shape of a dense array over the grid, ``(Z, Y, X)``."""
        x, y, z = self.shape_xyz
        return z, y, x

    @property
    def n_cells(self) -> int:
        x, y, z = self.shape_xyz
        return x * y * z

    def cell_index(self, xyz: np.ndarray) -> np.ndarray:
        """(K, 3) positions -> (K, 3) int64 cell indices (ix, iy, iz); may lie outside the grid."""
        rel = (np.asarray(xyz, np.float64) - np.asarray(self.lower)) / self.cell
        return np.floor(rel).astype(np.int64)

    def inside(self, xyz: np.ndarray) -> np.ndarray:
        """(K,) bool: position inside the half-open box ``[lower, upper)``."""
        xyz = np.asarray(xyz, np.float64)
        return np.all((xyz >= np.asarray(self.lower)) & (xyz < np.asarray(self.upper)), axis=1)

    def flat_index(self, ijk: np.ndarray) -> np.ndarray:
        """(K, 3) in-grid cell indices -> (K,) index into a flattened ``(Z, Y, X)`` array."""
        x, y, _ = self.shape_xyz
        ijk = np.asarray(ijk, np.int64)
        return (ijk[:, 2] * y + ijk[:, 1]) * x + ijk[:, 0]

    def occupancy(self, xyz: np.ndarray) -> np.ndarray:
        """(Z, Y, X) bool: cells that contain at least one of the points (K, 3)."""
        xyz = np.asarray(xyz, np.float64)
        keep = self.inside(xyz)
        occ = np.zeros(self.n_cells, dtype=bool)
        # clip: a point a rounding error below ``upper`` may floor onto the last index + 1
        ijk = np.minimum(self.cell_index(xyz[keep]), np.asarray(self.shape_xyz) - 1)
        occ[self.flat_index(ijk)] = True
        return occ.reshape(self.shape_zyx)

"""Data augmentation as ONE random transform applied to inputs and pre-training targets alike.

4DMOS / SegContrast style: a rotation about z, random flips of x and/or y, a global scale and a
small per-point jitter of the *input* points. The linear part ``A = s * R_z * F`` (3x3) is applied
to every position (input points, sample positions, sensor origins) and ``R_z * F`` to every
direction (beam directions stay unit vectors; distances along them scale by ``s``). Jitter is only
ever added to input points, never to targets, so a target that sits on a hit point before the
augmentation sits on the same (un-jittered) hit point after it.

Pure numpy, no torch: usable inside data-loader workers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the random transform. ``enabled=False`` gives the identity."""

    enabled: bool = True
    rotation: bool = True  # uniform yaw in [0, 2 pi)
    flip: bool = True  # each of x, y flipped with probability 1/2
    scale: tuple[float, float] = (0.95, 1.05)
    jitter_sigma: float = 0.01  # m, Gaussian per input point
    jitter_clip: float = 0.05  # m


@dataclass(frozen=True)
class Augmentation:
    """One sampled transform. ``rotation`` (3,3) is R_z @ F (orthogonal), ``scale`` a scalar."""

    rotation: np.ndarray
    scale: float
    jitter_sigma: float = 0.0
    jitter_clip: float = 0.0

    @staticmethod
    def identity() -> Augmentation:
        return Augmentation(rotation=np.eye(3), scale=1.0)

    @staticmethod
    def sample(rng: np.random.Generator, cfg: AugmentConfig = AugmentConfig()) -> Augmentation:
        if not cfg.enabled:
            return Augmentation.identity()
        yaw = rng.uniform(0.0, 2.0 * np.pi) if cfg.rotation else 0.0
        c, s = np.cos(yaw), np.sin(yaw)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        flip = np.ones(3)
        if cfg.flip:
            flip[:2] = np.where(rng.random(2) < 0.5, -1.0, 1.0)
        scale = float(rng.uniform(*cfg.scale))
        return Augmentation(
            rotation=rz @ np.diag(flip),
            scale=scale,
            jitter_sigma=cfg.jitter_sigma,
            jitter_clip=cfg.jitter_clip,
        )

    @property
    def linear(self) -> np.ndarray:
        """(3, 3) the full linear map ``scale * rotation``."""
        return self.scale * self.rotation

    def positions(self, xyz: np.ndarray) -> np.ndarray:
        """(K, 3) -> (K, 3): positions (targets, origins) without jitter; keeps the dtype."""
        return (np.asarray(xyz) @ self.linear.T).astype(np.asarray(xyz).dtype, copy=False)

    def directions(self, d: np.ndarray) -> np.ndarray:
        """(K, 3) -> (K, 3): unit directions (rotation and flips only)."""
        return (np.asarray(d) @ self.rotation.T).astype(np.asarray(d).dtype, copy=False)

    def distances(self, s: np.ndarray) -> np.ndarray:
        """Distances along a direction scale by ``scale``."""
        return np.asarray(s) * np.asarray(self.scale, dtype=np.asarray(s).dtype)

    def input_points(self, xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(M, 3) -> (M, 3): input points, transformed and jittered."""
        out = self.positions(xyz)
        if self.jitter_sigma > 0:
            noise = rng.normal(0.0, self.jitter_sigma, size=out.shape)
            out = out + np.clip(noise, -self.jitter_clip, self.jitter_clip).astype(out.dtype)
        return out

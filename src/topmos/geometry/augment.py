"""Data augmentation as ONE random transform applied to inputs and pre-training targets alike.

4DMOS / SegContrast style: a rotation about z, random flips of x and/or y, a global scale and a
small per-point jitter of the *input* points; optionally (the TOP authors' and 4DMOS's code) a
small rotation perturbation about x, y and z (each angle ``N(0, sigma)`` clipped to ``+-clip``)
and a global shift ``U(-shift, shift)`` per axis. The affine map ``x -> A x + t`` with
``A = s * R_z * R_p * F`` (3x3) is applied to every position (input points, sample positions,
sensor origins) and ``R_z * R_p * F`` to every direction (beam directions stay unit vectors;
distances along them scale by ``s``). Jitter is only ever added to input points, never to
targets, so a target that sits on a hit point before the augmentation sits on the same
(un-jittered) hit point after it. With both options off (the default) no random number is drawn
for them, so every earlier seeded run is unchanged.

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
    perturb_sigma: float = 0.0  # rad, Gaussian angle about each of x, y, z (authors: 0.06)
    perturb_clip: float = 0.18  # rad
    shift: float = 0.0  # m, uniform global shift per axis in [-shift, shift] (authors: 0.1)


@dataclass(frozen=True)
class Augmentation:
    """One sampled transform. ``rotation`` (3,3) is R_z @ R_p @ F (orthogonal), ``scale`` a
    scalar, ``translation`` (3,) the global shift (None: none)."""

    rotation: np.ndarray
    scale: float
    jitter_sigma: float = 0.0
    jitter_clip: float = 0.0
    translation: np.ndarray | None = None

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
        rot = rz
        if cfg.perturb_sigma > 0:
            ang = np.clip(
                rng.normal(0.0, cfg.perturb_sigma, 3), -cfg.perturb_clip, cfg.perturb_clip
            )
            rot = rz @ _rotation_zyx(ang)
        shift = None
        if cfg.shift > 0:
            shift = rng.uniform(-cfg.shift, cfg.shift, 3)
        return Augmentation(
            rotation=rot @ np.diag(flip),
            scale=scale,
            jitter_sigma=cfg.jitter_sigma,
            jitter_clip=cfg.jitter_clip,
            translation=shift,
        )

    @property
    def linear(self) -> np.ndarray:
        """(3, 3) the full linear map ``scale * rotation``."""
        return self.scale * self.rotation

    def positions(self, xyz: np.ndarray) -> np.ndarray:
        """(K, 3) -> (K, 3): positions (targets, origins) without jitter; keeps the dtype."""
        out = np.asarray(xyz) @ self.linear.T
        if self.translation is not None:
            out = out + self.translation
        return out.astype(np.asarray(xyz).dtype, copy=False)

    def along(self, directions: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """(K, 3) positions at ``distances`` (K,) along the current sensor's beams with the
        *augmented* unit ``directions`` (K, 3): ``t + d * s * distance`` (the current sensor sits
        at the frame origin before augmentation)."""
        out = np.asarray(directions) * self.distances(distances)[:, None]
        return out if self.translation is None else out + self.translation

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


def _rotation_zyx(angles: np.ndarray) -> np.ndarray:
    """(3, 3) ``R_z(c) @ R_y(b) @ R_x(a)`` of ``angles`` = (a, b, c) rad about x, y, z."""
    a, b, c = angles
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0.0, np.sin(b)], [0.0, 1.0, 0.0], [-np.sin(b), 0.0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0.0], [np.sin(c), np.cos(c), 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx

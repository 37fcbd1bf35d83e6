"""Spinning LiDAR sensor models (elevation table, azimuth resolution, noise, mount, ego body).

A :class:`SensorConfig` describes one spinning LiDAR as the simulator casts it: a column of beams
at fixed elevations rotating about the sensor's z axis, ``azimuth_steps`` columns per revolution,
one revolution (= one sweep / scan) per ``1 / rotation_hz`` seconds.

Frames
------
* **sensor frame**: origin at the optical centre, z up. The sensor's x/y axes are rotated by
  ``mount_yaw_deg`` about z relative to the vehicle: nuScenes ``LIDAR_TOP`` has x right, y forward
  (``mount_yaw_deg = -90``); the KITTI Velodyne has x forward, y left (``0``).
* **vehicle frame**: x forward, y left, z up, origin on the ground (nuScenes: below the rear axle).
  ``mount_xyz`` is the sensor origin in the vehicle frame.

Presets: ``nuscenes`` (Velodyne HDL-32E), ``kitti`` (HDL-64E) and reduced CPU variants
``nuscenes-small`` / ``kitti-small``; see :func:`get_sensor`.
"""

from __future__ import annotations

import numpy as np
from pydantic import field_validator, model_validator

from topmos.config import Config
from topmos.config.window import EGO_BOXES, Box


class SensorConfig(Config):
    """One spinning LiDAR (angles in degrees in the config, radians from the helpers)."""

    name: str
    #: beam elevations (deg), in firing order (any order; the simulator sorts them)
    elevations_deg: tuple[float, ...]
    #: columns per revolution
    azimuth_steps: int
    #: revolutions (sweeps) per second
    rotation_hz: float
    min_range: float
    max_range: float
    #: 1-sigma Gaussian range noise (m)
    range_noise: float = 0.02
    #: probability that a return is randomly dropped
    dropout: float = 0.02
    #: full-angle beam divergence (rad); used by TOP's overlap pre-processing
    beam_divergence: float = 0.003
    #: sensor height above ground (m) = mount_xyz[2]
    mount_height: float = 1.84
    #: sensor origin (x fwd, y left) in the vehicle frame (m); z is ``mount_height``
    mount_xy: tuple[float, float] = (0.94, 0.0)
    #: rotation of the sensor axes about z relative to the vehicle axes (deg)
    mount_yaw_deg: float = 0.0
    #: every k-th sweep is a keyframe (nuScenes: 10 -> 2 Hz keyframes of 20 Hz sweeps)
    keyframe_every: int = 1
    #: intensity scale: 255 for nuScenes (0..255), 1 for KITTI remission in [0, 1]
    intensity_scale: float = 1.0
    #: per-point fields of the dataset's point files (informational; the writers own the layout)
    point_fields: tuple[str, ...] = ("x", "y", "z", "intensity")
    #: rolling shutter: agents are posed at the firing time of each of this many azimuth sectors
    #: (1: every column at the scan timestamp); static structure is motion-compensated exactly
    time_skew_sectors: int = 8
    #: ego body box seen by the sensor, vehicle frame: (centre x, length, width, top height);
    #: its bottom is 0.3 m above ground
    ego_body: tuple[float, float, float, float] = (1.04, 1.9, 1.1, 1.50)

    @field_validator("elevations_deg")
    @classmethod
    def _check_elevations(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) == 0:
            raise ValueError("elevations_deg must list at least one beam")
        if any(not -90.0 < e < 90.0 for e in v):
            raise ValueError("elevations_deg must lie strictly between -90 and 90 degrees")
        if len(set(v)) != len(v):
            raise ValueError("elevations_deg contains duplicate beams")
        return tuple(float(e) for e in v)

    @model_validator(mode="after")
    def _check_values(self) -> SensorConfig:
        if self.azimuth_steps < 8:
            raise ValueError(f"azimuth_steps must be >= 8, got {self.azimuth_steps}")
        if self.rotation_hz <= 0:
            raise ValueError(f"rotation_hz must be > 0, got {self.rotation_hz}")
        if not 0.0 <= self.min_range < self.max_range:
            raise ValueError(
                f"need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.time_skew_sectors < 1:
            raise ValueError(f"time_skew_sectors must be >= 1, got {self.time_skew_sectors}")
        if self.keyframe_every < 1:
            raise ValueError(f"keyframe_every must be >= 1, got {self.keyframe_every}")
        if self.range_noise < 0 or self.beam_divergence < 0:
            raise ValueError("range_noise and beam_divergence must be >= 0")
        return self

    @property
    def n_beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def scan_period(self) -> float:
        """Seconds per sweep."""
        return 1.0 / self.rotation_hz

    def elevations_sorted_rad(self) -> np.ndarray:
        """(B,) float64 beam elevations in radians, ascending (index = ``ring``)."""
        return np.sort(np.deg2rad(np.asarray(self.elevations_deg, dtype=np.float64)))

    def azimuths_rad(self) -> np.ndarray:
        """(W,) float64 column azimuths in the sensor frame, ``2 pi c / W``."""
        return np.arange(self.azimuth_steps, dtype=np.float64) * (2.0 * np.pi / self.azimuth_steps)

    def ray_directions(self) -> np.ndarray:
        """(W * B, 3) float64 unit ray directions in the sensor frame, column-major.

        Ray ``c * B + b`` is column ``c`` (azimuth) and beam ``b`` of :meth:`elevations_sorted_rad`.
        """
        el = self.elevations_sorted_rad()
        az = self.azimuths_rad()
        ce, se = np.cos(el), np.sin(el)
        ca, sa = np.cos(az), np.sin(az)
        d = np.empty((len(az), len(el), 3))
        d[..., 0] = ca[:, None] * ce[None, :]
        d[..., 1] = sa[:, None] * ce[None, :]
        d[..., 2] = se[None, :]
        return d.reshape(-1, 3)

    def sensor_to_vehicle(self) -> np.ndarray:
        """(4, 4) float64 transform sensor -> vehicle (x fwd, y left, z up, origin on ground)."""
        y = np.deg2rad(self.mount_yaw_deg)
        T = np.eye(4)
        T[:2, :2] = [[np.cos(y), -np.sin(y)], [np.sin(y), np.cos(y)]]
        T[:3, 3] = [self.mount_xy[0], self.mount_xy[1], self.mount_height]
        return T


# HDL-32E: uniform 4/3 deg spacing from -30.67 to +10.67 deg, listed in laser (firing) order:
# even id 2k -> -30.67 + 4/3 k, odd id 2k+1 -> -9.33 + 4/3 k.
_HDL32_ELEV = tuple(
    round((-30.67 + 4.0 / 3.0 * (i // 2)) if i % 2 == 0 else (-9.33 + 4.0 / 3.0 * (i // 2)), 2)
    for i in range(32)
)
# HDL-64E: 64 uniform beams +2.0 .. -24.8 deg (KITTI's db.xml is unpublished; a nominal table).
_HDL64_ELEV = tuple(round(2.0 - i * (26.8 / 63.0), 4) for i in range(64))

_PRESETS: dict[str, dict] = {
    "nuscenes": dict(
        name="nuscenes",
        elevations_deg=_HDL32_ELEV,
        azimuth_steps=1085,
        rotation_hz=20.0,
        min_range=1.0,
        max_range=80.0,
        range_noise=0.02,
        dropout=0.03,
        beam_divergence=0.003,
        mount_height=1.84,
        mount_xy=(0.94, 0.0),
        mount_yaw_deg=-90.0,
        keyframe_every=10,
        intensity_scale=255.0,
        point_fields=("x", "y", "z", "intensity", "ring"),
        # the roof around the mount, 0.34 m below the lidar and narrow enough that the lowest
        # beams still reach the ground sideways: most roof returns fall inside min_range,
        # leaving a few hundred ego points per sweep at the roof edges
        ego_body=(1.04, 1.9, 1.1, 1.50),
    ),
    "kitti": dict(
        name="kitti",
        elevations_deg=_HDL64_ELEV,
        azimuth_steps=2048,
        rotation_hz=10.0,
        min_range=2.5,
        max_range=120.0,
        range_noise=0.02,
        dropout=0.02,
        beam_divergence=0.002,
        mount_height=1.73,
        mount_xy=(0.76, 0.0),
        mount_yaw_deg=0.0,
        keyframe_every=1,
        intensity_scale=1.0,
        point_fields=("x", "y", "z", "remission"),
        # the roof around the mount: its returns fall inside the 2.5 m body shadow (min_range),
        # so KITTI-like scans have no ego points
        ego_body=(0.76, 2.0, 1.1, 1.45),
    ),
}
_PRESETS["nuscenes-small"] = dict(_PRESETS["nuscenes"], name="nuscenes-small", azimuth_steps=272)
_PRESETS["kitti-small"] = dict(
    _PRESETS["kitti"], name="kitti-small", azimuth_steps=512, elevations_deg=_HDL64_ELEV[::2]
)

#: names accepted by :func:`get_sensor`
SENSOR_PRESETS: tuple[str, ...] = tuple(_PRESETS)


def get_sensor(name: str) -> SensorConfig:
    """The preset sensor ``name`` (``nuscenes``, ``kitti``, ``nuscenes-small``, ``kitti-small``)."""
    if name not in _PRESETS:
        raise ValueError(
            f"unknown sensor preset {name!r}; choose one of: {', '.join(SENSOR_PRESETS)}"
        )
    return SensorConfig(**_PRESETS[name])


def preset_ego_box(sensor: SensorConfig) -> Box | None:
    """The ego box of the dataset a preset models (``nuscenes``, ``nuscenes-small`` ->
    ``EGO_BOXES["nuscenes"]``, ``kitti*`` -> ``EGO_BOXES["kitti"]``); None for other sensors.
    Both presets' simulated ego body lies inside its dataset's box."""
    return EGO_BOXES.get(sensor.name.split("-")[0])


def resolve_sensor(sensor: SensorConfig | str) -> SensorConfig:
    """A :class:`SensorConfig` from a config or a preset name."""
    if isinstance(sensor, SensorConfig):
        return sensor
    if isinstance(sensor, str):
        return get_sensor(sensor)
    raise TypeError(f"sensor must be a SensorConfig or a preset name, got {type(sensor).__name__}")

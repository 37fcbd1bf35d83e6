import numpy as np
import pytest

from topmos.config import ConfigError
from topmos.data.sensors import SENSOR_PRESETS, SensorConfig, get_sensor, resolve_sensor


def test_nuscenes_preset_is_an_hdl32e_at_20hz():
    s = get_sensor("nuscenes")
    el = np.rad2deg(s.elevations_sorted_rad())
    assert s.n_beams == 32
    assert el[0] == pytest.approx(-30.67, abs=0.01) and el[-1] == pytest.approx(10.67, abs=0.01)
    np.testing.assert_allclose(np.diff(el), 4.0 / 3.0, atol=0.011)
    assert s.rotation_hz == 20.0 and s.keyframe_every == 10
    assert 33_000 <= s.azimuth_steps * s.n_beams <= 36_000  # ~34k points per sweep
    assert s.mount_height == pytest.approx(1.84) and s.beam_divergence == pytest.approx(0.003)
    assert s.intensity_scale == 255.0
    # laser firing order: id 1 is -9.33 deg (the 32db table)
    assert s.elevations_deg[1] == pytest.approx(-9.33)


def test_kitti_preset_is_an_hdl64e_at_10hz():
    s = get_sensor("kitti")
    el = np.rad2deg(s.elevations_sorted_rad())
    assert s.n_beams == 64
    assert el[0] == pytest.approx(-24.8) and el[-1] == pytest.approx(2.0)
    assert s.rotation_hz == 10.0 and s.keyframe_every == 1
    assert 2000 <= s.azimuth_steps <= 2100
    assert s.mount_height == pytest.approx(1.73) and s.beam_divergence == pytest.approx(0.002)


def test_small_variants_reduce_resolution():
    for name, full in (("nuscenes-small", "nuscenes"), ("kitti-small", "kitti")):
        small, big = get_sensor(name), get_sensor(full)
        assert small.azimuth_steps * small.n_beams < big.azimuth_steps * big.n_beams / 3
        assert small.rotation_hz == big.rotation_hz and small.keyframe_every == big.keyframe_every
    assert get_sensor("nuscenes-small").n_beams == 32
    assert set(SENSOR_PRESETS) == {
        "nuscenes",
        "nuscenes-small",
        "kitti",
        "kitti-small",
        "kitti-64-small",
    }


def test_unknown_preset_lists_the_presets():
    with pytest.raises(ValueError, match="nuscenes-small.*kitti-small|kitti-small.*nuscenes"):
        get_sensor("velodyne")
    with pytest.raises(TypeError):
        resolve_sensor(3)


def test_ray_directions_are_unit_and_column_major():
    s = get_sensor("kitti-small")
    d = s.ray_directions()
    el, az = s.elevations_sorted_rad(), s.azimuths_rad()
    assert d.shape == (s.azimuth_steps * s.n_beams, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    c, b = 7, 5
    ray = d[c * s.n_beams + b]
    assert np.arcsin(ray[2]) == pytest.approx(el[b])
    assert np.arctan2(ray[1], ray[0]) == pytest.approx(az[c])


def test_sensor_to_vehicle_mount():
    # nuScenes LIDAR_TOP: sensor y axis points forward (vehicle +x), sensor x to the right
    T = get_sensor("nuscenes").sensor_to_vehicle()
    np.testing.assert_allclose(T[:3, :3] @ [0, 1, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.94, 0.0, 1.84])
    np.testing.assert_allclose(get_sensor("kitti").sensor_to_vehicle()[:3, :3], np.eye(3))


def test_invalid_sensor_configs_are_rejected():
    base = get_sensor("nuscenes-small").model_dump()
    for bad in (
        {"min_range": 5.0, "max_range": 2.0},
        {"dropout": 1.5},
        {"elevations_deg": (1.0, 1.0)},
        {"elevations_deg": ()},
        {"keyframe_every": 0},
    ):
        with pytest.raises(ValueError):
            SensorConfig(**{**base, **bad})


def test_sensor_config_loads_from_yaml_with_overrides(tmp_path):
    path = tmp_path / "sensor.yaml"
    get_sensor("nuscenes-small").to_yaml(path)
    s = SensorConfig.load(path, ["azimuth_steps=100"])
    assert s.azimuth_steps == 100 and s.n_beams == 32
    with pytest.raises(ConfigError, match="azimuth_steps must be >= 8"):
        SensorConfig.load(path, ["azimuth_steps=3"])

"""Simulating sequences: the entry points of the synthetic LiDAR world.

:func:`simulate_sequence` builds a fresh seeded street (:func:`~topmos.data.simulator.caster.
build_world`) and casts its sweeps (:class:`~topmos.data.simulator.caster.Caster`);
:func:`simulate_keyframes` casts only the keyframes. A dataset of several sequences seeds sequence
``i`` with :func:`sequence_seed` (the one rule of ``topmos simulate`` and ``topmos demo``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from topmos.data.scan import InMemorySequence
from topmos.data.sensors import SensorConfig, preset_ego_box, resolve_sensor
from topmos.data.simulator.caster import Caster, build_world
from topmos.data.simulator.world import WorldConfig


def sequence_seed(seed: int, index: int) -> int:
    """Seed of sequence ``index`` of a dataset simulated with seed ``seed``."""
    return seed * 1000 + index


def simulate_sequence(
    sensor: SensorConfig | str,
    n_scans: int,
    seed: int,
    world: WorldConfig | None = None,
    name: str = "",
    keyframes_only: bool = False,
    progress: Callable[[int], None] | None = None,
) -> InMemorySequence:
    """Simulate ``n_scans`` consecutive sweeps (at the sensor rate) of a fresh street.

    sensor: a :class:`SensorConfig` or a preset name (see :func:`topmos.data.sensors.get_sensor`).
    seed: the street, the agents, the ego drive and the noise are a pure function of ``seed``
    (bit-identical scans for the same seed and arguments).
    keyframes_only: ray-cast only sweeps ``0, k, 2k, ...`` (``k = sensor.keyframe_every``); the
    returned sequence then holds only those (``seq.keyframe_every == 1``) and they equal the
    corresponding sweeps of a full simulation.
    progress: called with the number of scans done after each scan.

    The returned :class:`InMemorySequence` carries ``keyframe_every``, ``sensor``,
    ``sensor_to_vehicle`` (4, 4) (vehicle = ego frame: x fwd, y left, z up, on the ground),
    ``sweep_indices`` (index of each scan among the sweeps), ``ego_speed`` (S,) m/s,
    ``beam_divergence`` and ``ego_box`` (:func:`~topmos.data.sensors.preset_ego_box`: the box of
    the dataset the sensor preset models, as its reader gives it).
    """
    sensor = resolve_sensor(sensor)
    cfg = world if world is not None else WorldConfig()
    if not isinstance(n_scans, int | np.integer) or n_scans < 1:
        raise ValueError(f"n_scans must be a positive integer, got {n_scans!r}")
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    w = build_world(sensor, int(n_scans), int(seed), cfg)
    caster = Caster(w)
    kf = sensor.keyframe_every
    indices = list(range(0, n_scans, kf)) if keyframes_only else list(range(n_scans))
    label = name or f"sim-{sensor.name}-{seed}"
    scans = []
    for j, i in enumerate(indices):
        scans.append(caster.scan(i, i * sensor.scan_period, f"{label}/{i:06d}"))
        if progress is not None:
            progress(j + 1)
    seq = InMemorySequence(scans, name=label, beam_divergence=sensor.beam_divergence)
    seq.ego_box = preset_ego_box(sensor)
    seq.keyframe_every = 1 if keyframes_only else kf
    seq.sensor = sensor
    seq.sensor_to_vehicle = caster.T_vs.copy()
    seq.sweep_indices = np.array(indices, dtype=np.int64)
    seq.ego_speed = np.array([w.ego_state(i * sensor.scan_period)[1] for i in indices])
    return seq


def simulate_keyframes(
    sensor: SensorConfig | str,
    n_keyframes: int,
    seed: int,
    world: WorldConfig | None = None,
    name: str = "",
    progress: Callable[[int], None] | None = None,
) -> InMemorySequence:
    """Only the ``n_keyframes`` keyframes of a sequence of ``n_keyframes * keyframe_every``
    sweeps (same scans as the keyframes of :func:`simulate_sequence`)."""
    sensor = resolve_sensor(sensor)
    return simulate_sequence(
        sensor, n_keyframes * sensor.keyframe_every, seed, world, name, True, progress
    )

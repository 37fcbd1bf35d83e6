"""The synthetic LiDAR world: a procedurally generated, seeded street scanned by a spinning LiDAR.

>>> from topmos.data.simulator import simulate_sequence
>>> seq = simulate_sequence("nuscenes-small", n_scans=20, seed=0)   # 20 sweeps at 20 Hz

See :mod:`~topmos.data.simulator.world` (street and static structure),
:mod:`~topmos.data.simulator.agents` (agents and motion) and
:mod:`~topmos.data.simulator.scanner` (ray casting and labels).
"""

from topmos.data.simulator.scanner import (
    SimWorld,
    build_world,
    ego_mos_state,
    simulate_keyframes,
    simulate_sequence,
)
from topmos.data.simulator.world import WorldConfig

__all__ = [
    "SimWorld",
    "WorldConfig",
    "build_world",
    "ego_mos_state",
    "simulate_keyframes",
    "simulate_sequence",
]

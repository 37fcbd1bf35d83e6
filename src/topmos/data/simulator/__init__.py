"""The synthetic LiDAR world: a procedurally generated, seeded street scanned by a spinning LiDAR.

>>> from topmos.data.simulator import simulate_sequence
>>> seq = simulate_sequence("nuscenes-small", n_scans=20, seed=0)   # 20 sweeps at 20 Hz

See :mod:`~topmos.data.simulator.world` (street and static structure),
:mod:`~topmos.data.simulator.agents` (agents and motion),
:mod:`~topmos.data.simulator.caster` (ray casting and labels) and
:mod:`~topmos.data.simulator.simulate` (the entry points below).
"""

from topmos.data.simulator.caster import Caster, SimWorld, build_world, ego_mos_state
from topmos.data.simulator.simulate import sequence_seed, simulate_keyframes, simulate_sequence
from topmos.data.simulator.world import WorldConfig

__all__ = [
    "Caster",
    "SimWorld",
    "WorldConfig",
    "build_world",
    "ego_mos_state",
    "sequence_seed",
    "simulate_keyframes",
    "simulate_sequence",
]

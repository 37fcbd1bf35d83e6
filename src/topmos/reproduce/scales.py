"""The three scales of ``topmos reproduce``: sizes, schedules and the cost model behind the plan.

* ``smoke``: every stage kind on tiny data (CI; minutes on 2 cores). Its numbers mean nothing.
* ``cpu``: the synthetic benchmark sized by measurement for a 2-core machine
  (docs/reproduce.md shows the derivation, its cost and the effect it can see):
  a nuScenes-like source (32 beams) with far more unlabelled pre-training scenes than labelled
  ones, a KITTI-like transfer target with a reduced-column 64-beam sensor
  (``kitti-64-small``), >= 3 fine-tuning seeds per cell.
* ``paper``: the real datasets (``--nuscenes ROOT --kitti ROOT``) with the paper's profiles,
  meant for GPUs; ``--dry-run`` prints the plan and, given benchmarked step times
  (``--step-times FILE``), its GPU hours.

Costs (:class:`UnitCosts`) are seconds of one core of an idle machine (CPU time of a
single-threaded stage process), measured with ``python benchmarks/reproduce_costs.py``; the
estimate of a stage is its unit counts (steps, scans, keyframes) times these, scaled by the
sensor's rays per scan relative to the 32-beam ``nuscenes-small`` preset the units were measured
on. The runner refines its ETA with the times of the stages it has finished.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from topmos.data.sensors import get_sensor
from topmos.pretext.also import also_own_inputs
from topmos.reproduce.stages import StepSchedule

#: the pre-training methods of the paper, and the fine-tuning initialisations (scratch first)
METHODS = ("top", "also", "occ4d", "uno")
INITS = ("scratch", *METHODS)


@dataclass(frozen=True)
class InitSpec:
    """One row of the tables: how its encoder is initialised. ``method``: the pre-training
    method whose export it fine-tunes (None: from scratch); ``pretrain``: settings of that
    pre-training over the method's (``(key, value)`` pairs, e.g. TOP's ablation); ``finetune``:
    settings of its fine-tuning runs over the cell's (e.g. other input features; a scratch row
    with the same features pairs with it)."""

    method: str | None
    pretrain: tuple[tuple[str, Any], ...] = ()
    finetune: tuple[tuple[str, Any], ...] = ()


#: ``model.input_features`` of ALSO's own inputs on the source layout
_ALSO_OWN = also_own_inputs("nuscenes")

#: every initialisation a plan may name (rows of Tables 1-4 and the probe); a new variant is a
#: new entry here, a label below and its name in a scale's ``inits``
INIT_SPECS: dict[str, InitSpec] = {
    "scratch": InitSpec(None),
    "top": InitSpec("top"),
    "also": InitSpec("also"),
    "occ4d": InitSpec("occ4d"),
    "uno": InitSpec("uno"),
    "top_overlap": InitSpec("top", pretrain=(("pretext.use_recon", False),)),
    # ALSO pre-trained on its own inputs for the source's (nuScenes) layout, and the scratch
    # row with the same inputs that it pairs with: an encoder with other inputs can differ from
    # scratch on its own; fine-tuning keeps the pre-training's inputs, on the target too
    "scratch_own": InitSpec(None, finetune=(("model.input_features", _ALSO_OWN),)),
    "also_own": InitSpec(
        "also",
        pretrain=(("model.input_features", _ALSO_OWN),),
        finetune=(("model.input_features", _ALSO_OWN),),
    ),
}
#: the extra rows of these experiments, after a scale's ``inits``
EXTRA_INITS: dict[str, tuple[str, ...]] = {
    "table1": ("scratch_own", "also_own"),
    "table2": ("scratch_own", "also_own"),
}
#: display names, as the paper's tables
LABELS = {
    "scratch": "No",
    "top": "TOP",
    "also": "ALSO",
    "occ4d": "4DOcc",
    "uno": "UnO",
    "top_overlap": "TOP (L_overlap only)",
    "scratch_own": "No (ALSO's inputs)",
    "also_own": "ALSO (own inputs)",
}


@dataclass(frozen=True)
class DataScale:
    """One synthetic dataset: layout, sensor preset, sequences and scans per sequence."""

    format: str  # "nuscenes" (source) or "kitti" (transfer target)
    preset: str
    train: int  # training sequences (the validation set is carved from them)
    test: int  # test sequences (nuScenes "val"; KITTI: sequence 08, always 1)
    scans: int  # keyframes per sequence (KITTI: 10 Hz scans)
    test_scans: int | None = None  # test scans when not test * scans (the real KITTI 08)

    @property
    def num_test_scans(self) -> int:
        return self.test_scans if self.test_scans is not None else self.test * self.scans

    @property
    def rays(self) -> int:
        s = get_sensor(self.preset)
        return s.n_beams * s.azimuth_steps


@dataclass(frozen=True)
class FinetuneScale:
    """How one kind of fine-tuning run is set at a scale (on top of its profile)."""

    profile: str
    schedule: StepSchedule
    batch: int | None = None
    lr: float | None = None
    pos_weight: float | None = None
    val_max_scans: int | None = None
    test_max_scans: int | None = None
    overrides: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class UnitCosts:
    """Seconds per unit on one core of an idle machine (module docstring); ``None``: not
    benchmarked for this device and profile."""

    source: str
    simulate_scan: float | None = None  # per scan of the reference sensor
    preprocess_keyframe: float | None = None
    pretrain_step: dict[str, float] = field(default_factory=dict)  # method -> s per step
    pretrain_overhead: float | None = None
    finetune_step: float | None = None  # MOS, batch 2
    probe_step: float | None = None  # frozen encoder, linear head
    semseg_step: float | None = None
    finetune_overhead: float | None = None
    eval_scan: float | None = None
    eval_overhead: float | None = None
    read_scan: float | None = None  # reading and scoring a scan without a network (cdf)
    report: float | None = None
    reference_rays: int = 32 * 272  # nuscenes-small
    reference_batch: int = 2

    @staticmethod
    def load(path: str | Path) -> UnitCosts:
        """A cost table written by ``benchmarks/reproduce_costs.py --json FILE``."""
        data = json.loads(Path(path).read_text())
        if not isinstance(data, dict) or "source" not in data:
            raise ValueError(f"{path}: not a cost table (expected a JSON object with 'source')")
        known = set(UnitCosts.__dataclass_fields__)
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"{path}: unknown cost entries {sorted(unknown)}")
        return UnitCosts(**data)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


#: CPU costs measured with `python benchmarks/reproduce_costs.py` on the 2-vCPU AMD EPYC VM
#: (CPU time of single-threaded stage processes, tiny plan; the machine was shared, load 5-13:
#: CPU time is robust to that, wall time is not; see docs/reproduce.md)
CPU_COSTS = UnitCosts(
    source="benchmarks/reproduce_costs.py, 2-vCPU AMD EPYC (CPU time, machine shared, "
    "2026-12-22), cpu-small profile",
    simulate_scan=0.035,
    preprocess_keyframe=0.61,
    pretrain_step={"top": 2.82, "also": 0.29, "occ4d": 1.35, "uno": 1.84},
    pretrain_overhead=9.4,
    finetune_step=0.70,
    probe_step=0.68,
    semseg_step=1.15,
    finetune_overhead=4.3,
    eval_scan=0.098,
    eval_overhead=3.7,
    read_scan=0.072,
    report=30.0,
)

#: the paper profile on a GPU: not benchmarked yet (no GPU so far); --step-times FILE fills it
GPU_COSTS = UnitCosts(source="not benchmarked: run benchmarks/reproduce_costs.py on a GPU")


@dataclass(frozen=True)
class Scale:
    """Everything a scale fixes before a run (module docstring)."""

    name: str
    synthetic: bool
    source: DataScale | None
    target: DataScale | None
    pretrain_profile: str
    pretrain_steps: int | None  # None: the profile's epochs
    pretrain_batch: int | None
    pretrain_max_samples: int | None
    mos: FinetuneScale
    transfer: FinetuneScale
    semseg: FinetuneScale
    probe: FinetuneScale
    seeds: tuple[int, ...]
    seeds_secondary: tuple[int, ...]  # table2, table3 and the probe
    fractions: dict[str, tuple[float, ...]]
    bootstrap: int
    costs: UnitCosts
    workers_note: str = ""
    #: the rows of Tables 1-3 and the probe (scratch first, the reference) and of Table 4
    #: (the reference first)
    inits: tuple[str, ...] = INITS
    #: rows added to some experiments' (:data:`EXTRA_INITS`)
    extra_inits: tuple[tuple[str, tuple[str, ...]], ...] = tuple(EXTRA_INITS.items())
    ablation_inits: tuple[str, ...] = ("top_overlap", "top")
    #: distinct pre-training runs per method: cell seed ``s`` fine-tunes the encoder pre-trained
    #: with seed ``s % pretrain_seeds`` (1: one encoder per method for every cell)
    pretrain_seeds: int = 1
    #: WorldConfig settings of the synthetic source and target streets (under ``--world``)
    world: tuple[tuple[str, Any], ...] = ()

    def with_seed_list(self, seeds: tuple[int, ...]) -> Scale:
        """The scale with exactly ``seeds`` in every experiment."""
        return replace(self, seeds=tuple(seeds), seeds_secondary=tuple(seeds))

    def with_seeds(self, n: int | None, base: int = 0) -> Scale:
        """The scale with ``n`` seeds per cell (None: unchanged), ``base``, ``base + 1``, ..."""
        if n is None:
            return self if base == 0 else self._shift(base)
        seeds = tuple(range(base, base + n))
        return replace(self, seeds=seeds, seeds_secondary=seeds)

    def _shift(self, base: int) -> Scale:
        return replace(
            self,
            seeds=tuple(s + base for s in self.seeds),
            seeds_secondary=tuple(s + base for s in self.seeds_secondary),
        )


SMOKE = Scale(
    name="smoke",
    synthetic=True,
    # 4 training scenes (1 validation + 3 pool) of 13 keyframes: one full TOP window each
    source=DataScale("nuscenes", "nuscenes-small", train=4, test=1, scans=13),
    # KITTI layout: sequences 00-07 train, 08 test; 28 scans at 10 Hz = 3 keyframes at stride 5
    target=DataScale("kitti", "kitti-64-small", train=8, test=1, scans=28),
    pretrain_profile="cpu-small",
    pretrain_steps=2,
    pretrain_batch=2,
    pretrain_max_samples=4,
    mos=FinetuneScale(
        "cpu-small",
        StepSchedule(epochs=1, min_steps=2, max_steps=3, validations=1, decay_to=0.5),
        batch=2,
        lr=2e-3,
        pos_weight=10.0,
        val_max_scans=2,
        test_max_scans=3,
    ),
    transfer=FinetuneScale(
        "cpu-small",
        StepSchedule(epochs=1, min_steps=2, max_steps=2, validations=1, decay_to=0.5),
        batch=2,
        lr=2e-3,
        pos_weight=10.0,
        val_max_scans=2,
        test_max_scans=2,
        overrides=(("data.window.stride", 5),),
    ),
    semseg=FinetuneScale(
        "cpu-small",
        StepSchedule(epochs=1, min_steps=2, max_steps=2, validations=1, decay_to=0.5),
        batch=2,
        lr=2e-3,
        val_max_scans=2,
        test_max_scans=2,
    ),
    probe=FinetuneScale(
        "cpu-small",
        StepSchedule(epochs=1, min_steps=2, max_steps=2, validations=1, decay_to=0.5),
        batch=2,
        lr=1e-2,
        pos_weight=10.0,
        val_max_scans=2,
        test_max_scans=2,
    ),
    seeds=(0, 1),
    seeds_secondary=(0,),
    fractions={
        "table1": (0.05, 0.5),
        "table2": (0.5,),
        "table3": (0.5,),
        "table4": (0.05,),
        "iou": (0.05, 0.5),
        "probe": (0.5,),
        "qualitative": (0.05,),
    },
    bootstrap=200,
    costs=CPU_COSTS,
)

CPU = Scale(
    name="cpu",
    synthetic=True,
    # 40 training scenes of 20 keyframes (10 s at 2 Hz): 4 for validation, 2 labelled at 5 %,
    # all 40 unlabelled for pre-training; 4 test scenes
    source=DataScale("nuscenes", "nuscenes-small", train=40, test=4, scans=20),
    # 8 training sequences + 08 of 100 scans at 10 Hz (10 s; 75 keyframes each at stride 5)
    target=DataScale("kitti", "kitti-64-small", train=8, test=1, scans=100),
    pretrain_profile="cpu-small",
    pretrain_steps=250,
    pretrain_batch=2,
    pretrain_max_samples=None,
    mos=FinetuneScale(
        "cpu-small",
        StepSchedule(epochs=2, min_steps=60, max_steps=110, validations=4, decay_to=0.5),
        batch=2,
        lr=2e-3,
        pos_weight=10.0,
        val_max_scans=24,
        test_max_scans=None,
    ),
    transfer=FinetuneScale(
        "cpu-small",
        StepSchedule(epochs=1, min_steps=60, max_steps=90, validations=4, decay_to=0.5),
        batch=2,
        lr=2e-3,
        pos_weight=10.0,
        val_max_scans=24,
        test_max_scans=30,
        overrides=(("data.window.stride", 5),),
    ),
    semseg=FinetuneScale(
        "cpu-small",
        StepSchedule(epochs=2, min_steps=60, max_steps=110, validations=4, decay_to=0.5),
        batch=2,
        lr=2e-3,
        val_max_scans=24,
        test_max_scans=None,
    ),
    probe=FinetuneScale(
        "cpu-small",
        StepSchedule(epochs=2, min_steps=60, max_steps=110, validations=4, decay_to=0.5),
        batch=2,
        lr=1e-2,
        pos_weight=10.0,
        val_max_scans=24,
        test_max_scans=None,
    ),
    # 4 seeds where the headline is (Tables 1, 4), 5 for the rest; 3 pre-training runs per
    # method (cell seed s reads the encoder of pre-training seed s % 3): sized in
    # docs/reproduce.md to table1 <= 2.5 h and all <= 8 h at --jobs 2
    seeds=(0, 1, 2, 3),
    seeds_secondary=(0, 1, 2, 3, 4),
    fractions={
        "table1": (0.05, 0.1, 0.2, 0.5),
        "table2": (0.1, 0.2, 0.5),
        "table3": (0.1,),
        "table4": (0.05,),
        "iou": (0.1, 0.2),
        "probe": (0.1,),
        "qualitative": (0.1,),
    },
    bootstrap=1000,
    costs=CPU_COSTS,
    pretrain_seeds=3,
)

PAPER = Scale(
    name="paper",
    synthetic=False,
    # the real datasets' sizes, for the plan's estimate only (the data are read from --nuscenes /
    # --kitti): nuScenes train 700 scenes of ~40 keyframes (28,130), val 150 (6,019);
    # SemanticKITTI train 00-07, 09, 10 (19,130 scans), val 08 (4,071 scans)
    source=DataScale("nuscenes", "nuscenes", train=700, test=150, scans=40),
    target=DataScale("kitti", "kitti", train=10, test=1, scans=1913, test_scans=4071),
    pretrain_profile="paper",
    pretrain_steps=None,
    pretrain_batch=None,
    pretrain_max_samples=None,
    mos=FinetuneScale("paper", StepSchedule()),
    transfer=FinetuneScale("kitti", StepSchedule(), overrides=(("data.window.stride", 5),)),
    semseg=FinetuneScale("paper", StepSchedule()),
    probe=FinetuneScale("paper", StepSchedule(), overrides=(("train.epochs", 100),)),
    seeds=(0, 1, 2),
    seeds_secondary=(0, 1, 2),
    fractions={
        "table1": (0.05, 0.1, 0.2, 0.5),
        "table2": (0.1, 0.2, 0.5),
        "table3": (0.1,),
        "table4": (0.05,),
        "iou": (0.1, 0.2),
        "probe": (0.1,),
        "qualitative": (0.1,),
    },
    bootstrap=1000,
    costs=GPU_COSTS,
)

SCALES: dict[str, Scale] = {"smoke": SMOKE, "cpu": CPU, "paper": PAPER}


def get_scale(name: str) -> Scale:
    if name not in SCALES:
        raise ValueError(f"unknown scale {name!r}; choose one of: {', '.join(SCALES)}")
    return SCALES[name]

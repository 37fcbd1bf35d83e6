"""The one small interface every pre-training method implements (TOP, ALSO, 4DOcc, UnO).

A method is a :class:`PretextTask`: an ``nn.Module`` holding its decoder, plus the numpy code that
turns a 4D sample into its targets. The encoder and the training loop are common to all methods;
only the encoder weights are exported for fine-tuning.

Data flow for one training sample (``topmos.data.sample.Sample4D``, all in the current sensor
frame) inside a data-loader worker::

    aug = Augmentation.sample(rng)                 # ONE transform per sample
    inputs  = aug.input_points(sample.input_points) # by the training loop
    targets = task.make_targets(sample, aug, rng, cache_entry)   # the same aug, by the method

then in the main process::

    batch   = task.collate([targets, ...], n_current=[N_0, N_1, ...])
    F       = encoder(...)[current rows]             # (sum N_b, d), sample 0's points first
    loss, logs = task.loss(F, batch)

A method whose ``encoder_output`` is ``"voxels"`` (the dense baselines 4DOcc and UnO) gets
instead a :class:`topmos.models.bev.VoxelFeatures`: the encoder's features at its sparse sites of
every input time slice, with their metric centres (augmented frame), time index and sample
(:func:`encoder_features` builds either from one encoder pass).

Targets that refer to a current point (a beam) store its row in ``sample.current.points``;
``collate`` shifts them by the number of current points of the preceding samples
(:func:`concat_with_offsets`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from torch import nn

from topmos.config import Config
from topmos.geometry.augment import Augmentation
from topmos.models.bev import VoxelFeatures


class PretextConfig(Config):
    """Base of every method's settings; subclasses add their own fields."""


class PretextTask(nn.Module, ABC):
    """A self-supervised pre-training objective on top of the shared 4D encoder.

    Class attributes a method sets:
        name: the ``--method`` name (the key in :data:`topmos.pretext.registry.PRETEXT`).
        config_class: its :class:`PretextConfig` subclass.
        needs_overlap_cache: True if ``make_targets`` needs a pre-processed cache entry (TOP).
        encoder_output: what :meth:`loss` takes as ``features``: ``"points"``, the features of
            the batch's current points (sum N_b, d), or ``"voxels"``, a
            :class:`~topmos.models.bev.VoxelFeatures` of every input time slice.
    """

    name: ClassVar[str]
    config_class: ClassVar[type[PretextConfig]] = PretextConfig
    needs_overlap_cache: ClassVar[bool] = False
    encoder_output: ClassVar[Literal["points", "voxels"]] = "points"

    def __init__(self, feature_dim: int, config: PretextConfig | None = None):
        super().__init__()
        self.feature_dim = feature_dim
        self.config = config if config is not None else self.config_class()

    @abstractmethod
    def make_targets(
        self,
        sample: Any,
        aug: Augmentation,
        rng: np.random.Generator,
        cache_entry: Any | None = None,
    ) -> dict[str, np.ndarray]:
        """Targets for one ``Sample4D`` as numpy arrays, transformed by ``aug``.

        Runs in data-loader workers: numpy only, no torch, no access to the module's parameters.
        """

    @abstractmethod
    def collate(self, targets: list[dict[str, np.ndarray]], n_current: list[int]) -> dict[str, Any]:
        """Batch the per-sample targets into tensors (CPU); ``n_current[b]`` = current points of b."""

    @abstractmethod
    def loss(
        self, features: torch.Tensor, batch: dict[str, Any]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Scalar loss and detached metrics to log, from current-point features (sum N_b, d).

        The metrics are 0-d float32 tensors on ``features.device`` with exactly the names of
        :meth:`log_keys`, on every step, empty batches included: DDP reduces logged values by
        name, so ranks that log different names (or CPU tensors under NCCL) crash or hang.
        """

    @abstractmethod
    def log_keys(self) -> tuple[str, ...]:
        """The metric names :meth:`loss` returns (fixed by the method's settings)."""

    def zero_logs(self, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every name of :meth:`log_keys` as a float32 zero on ``like``'s device (empty batches)."""
        return {k: like.new_zeros((), dtype=torch.float32) for k in self.log_keys()}


def encoder_features(
    encoder: Any, inputs: dict[str, Any], output: Literal["points", "voxels"] = "points"
) -> torch.Tensor | VoxelFeatures:
    """One encoder pass over a batched 4D input (:func:`topmos.models.batch.collate_inputs`).

    ``"points"``: (sum N_b, d) features of every sample's current points (``current_index``,
    sample 0's first); ``"voxels"``: the :class:`VoxelFeatures` of all sparse sites.
    """
    vox = encoder.voxelize(
        inputs["points"], inputs["time_index"], inputs["batch_index"], inputs.get("intensity")
    )
    feats = encoder.forward_voxels(vox)
    if output == "voxels":
        return VoxelFeatures.from_voxels(vox, feats, encoder.config.voxel_size)
    rows = vox.point_to_voxel.index_select(0, inputs["current_index"].to(feats.device))
    return feats.index_select(0, rows)


def feature_tensor(features: torch.Tensor | VoxelFeatures) -> torch.Tensor:
    """The feature matrix of either kind of encoder output."""
    return features.features if isinstance(features, VoxelFeatures) else features


def zero_loss(module: nn.Module, *tensors: torch.Tensor) -> torch.Tensor:
    """A float32 zero joined to the graph of ``tensors`` and of every trainable parameter of
    ``module``.

    For a step with nothing to learn from (an empty batch, a skipped non-finite step): every rank
    still back-propagates into the same parameters, and DDP expects a gradient for each of them.
    """
    zero = torch.zeros((), dtype=torch.float32, device=_device_of(module, *tensors))
    for t in tensors:
        zero = zero + t.sum().float() * 0.0
    for p in module.parameters():
        if p.requires_grad:
            zero = zero + p.sum().float() * 0.0
    return zero


def _device_of(module: nn.Module, *tensors: torch.Tensor) -> torch.device:
    if tensors:
        return tensors[0].device
    p = next(module.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


def coordinate_dtype(features: torch.Tensor) -> torch.dtype:
    """The dtype for metric coordinates next to ``features``: at least float32.

    Under autocast the features are float16, whose steps at 32-128 m are 3-6 cm (bfloat16: 25-50
    cm), as coarse as the cells and bands the baselines resolve; coordinates never follow them.
    """
    return torch.promote_types(features.dtype, torch.float32)


def concat_with_offsets(
    targets: list[dict[str, np.ndarray]], key: str, offsets: np.ndarray | None = None
) -> torch.Tensor:
    """Concatenate ``targets[b][key]`` over the batch; add ``offsets[b]`` to sample b's values.

    Use the offsets for index arrays that point into the current points of each sample (so that
    they index the batched feature matrix); those come back as int32 (half the bytes of int64
    through the loader's shared memory; ``index_select`` takes them as they are) unless a value
    needs int64. Returns a CPU tensor.
    """
    parts = []
    for b, t in enumerate(targets):
        v = np.asarray(t[key])
        if offsets is not None:
            v = v.astype(np.int64) + int(offsets[b])
        parts.append(v)
    out = np.concatenate(parts, axis=0)
    if offsets is not None and (out.size == 0 or (out.min() >= 0 and out.max() < 2**31)):
        out = out.astype(np.int32)
    return torch.from_numpy(np.ascontiguousarray(out))


def batch_ids(targets: list[dict[str, np.ndarray]], key: str) -> torch.Tensor:
    """(sum K_b,) int64: which sample each row of ``concat_with_offsets(targets, key)`` came from."""
    sizes = [len(t[key]) for t in targets]
    return torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes, dtype=torch.long))


def current_offsets(n_current: list[int]) -> np.ndarray:
    """(B,) start row of each sample's current points in the batched feature matrix."""
    return np.concatenate([[0], np.cumsum(n_current)[:-1]]).astype(np.int64)

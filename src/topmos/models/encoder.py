"""Sparse 4D UNet encoder (MinkUNet14 layer plan of 4DMOS), on either sparse engine.

Layer plan, with ``stem`` = stem width and ``p0..p7`` the channel plan:

* stem: SubM conv (5, 5, 5, 1), in_channels -> stem, BN, ReLU                        (stride 1)
* 4 down levels l = 1..4: conv k = s = (2, 2, 2, 1), BN, ReLU, then a residual BasicBlock
  (two SubM 3^4 convs + BN, a 1x1 Linear + BN shortcut when the width changes)
  widths: stem -> p0, p0 -> p1, p1 -> p2, p2 -> p3                                    (stride 2..16)
* 4 up levels: transposed conv (2, 2, 2, 1) back to the finer sites, BN, ReLU, concatenation with
  the skip of that level, BasicBlock: (p3 -> p4) ++ p2 -> p4, (p4 -> p5) ++ p1 -> p5,
  (p5 -> p6) ++ p0 -> p6, (p6 -> p7) ++ stem -> p7                                      (stride 8..1)
* final ``nn.Linear(p7, out_dim)`` (the 1x1 conv to d = 128 features), with bias.

Convs have no bias (as MinkowskiEngine's default in 4DMOS); BN follows every conv. The TOP authors'
kernels are options: ``stem_time_kernel: 5`` (a 5^4 stem) and ``updown_time_kernel: 2`` (2^4
down / up convs, still stride (2, 2, 2, 1)).

``state_dict`` conventions: the encoder's own ``state_dict()`` holds only encoder weights; the keys
and shapes are identical for both engines (conv weights are KRSC ``[C_out, k0..k3, C_in]``), so a
checkpoint trained with spconv loads into the torch engine and back. :meth:`SparseUNet4D.export`
gives ``{"format", "version", "config", "state_dict"}`` and :meth:`SparseUNet4D.from_export` rebuilds
the encoder from it.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from topmos.config.model import EncoderConfig
from topmos.models import engine as E
from topmos.models.voxelize import Voxels, point_features, voxelize

LEVELS = 4
EXPORT_FORMAT = "topmos.encoder"
EXPORT_VERSION = 1


class BasicBlock(nn.Module):
    """Residual block: SubM 3^4 -> BN -> ReLU -> SubM 3^4 -> BN, + shortcut, ReLU."""

    def __init__(self, cin: int, cout: int, key: str, engine: str, momentum: float) -> None:
        super().__init__()
        self.conv1 = E.SubMConv4d(cin, cout, 3, indice_key=key, engine=engine)
        self.bn1 = E.SparseBatchNorm(cout, momentum=momentum)
        self.conv2 = E.SubMConv4d(cout, cout, 3, indice_key=key, engine=engine)
        self.bn2 = E.SparseBatchNorm(cout, momentum=momentum)
        self.relu = E.SparseReLU()
        self.downsample: nn.Module | None = None
        if cin != cout:
            self.downsample = nn.Sequential(
                E.Linear1x1(cin, cout, bias=False), E.SparseBatchNorm(cout, momentum=momentum)
            )

    def forward(self, x: Any) -> Any:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        res = x if self.downsample is None else self.downsample(x)
        return self.relu(out.replace_feature(out.features + res.features))


class SparseUNet4D(nn.Module):
    """MinkUNet14-style sparse 4D UNet; see the module docstring for the layer plan.

    ``forward(points (M, 3), time_index (M,), batch_index (M,)) -> (M, out_dim)``: per-point
    features for ALL input points (voxel features sliced back with the point -> voxel map). Use
    :meth:`forward_current` (or ``voxelize.current_scan_features``) for the current scan only.
    """

    def __init__(self, config: EncoderConfig | None = None) -> None:
        super().__init__()
        self.config = config or EncoderConfig()
        cfg = self.config
        self.engine = E.resolve_engine(cfg.engine)
        eng, mom = self.engine, cfg.bn_momentum
        stem, p = cfg.channels()
        self.stem = nn.Sequential(
            E.SubMConv4d(
                cfg.in_channels,
                stem,
                (5, 5, 5, cfg.stem_time_kernel),
                indice_key="stem",
                engine=eng,
            ),
            E.SparseBatchNorm(stem, momentum=mom),
            E.SparseReLU(),
        )
        down_in = [stem, p[0], p[1], p[2]]
        down_out = [p[0], p[1], p[2], p[3]]
        self.down = nn.ModuleList()
        self.down_blocks = nn.ModuleList()
        for lvl in range(LEVELS):
            c = down_in[lvl]
            self.down.append(
                nn.Sequential(
                    E.DownConv4d(
                        c,
                        c,
                        indice_key=f"down{lvl + 1}",
                        engine=eng,
                        time_kernel=cfg.updown_time_kernel,
                    ),
                    E.SparseBatchNorm(c, momentum=mom),
                    E.SparseReLU(),
                )
            )
            self.down_blocks.append(BasicBlock(c, down_out[lvl], f"subm{lvl + 1}", eng, mom))
        skip_ch = [p[2], p[1], p[0], stem]  # skips of levels 3, 2, 1, 0
        up_in = [p[3], p[4], p[5], p[6]]
        up_out = [p[4], p[5], p[6], p[7]]
        self.up = nn.ModuleList()
        self.up_blocks = nn.ModuleList()
        for j in range(LEVELS):
            lvl = LEVELS - j  # transposed conv of down level `lvl`, back to level lvl - 1
            self.up.append(
                nn.Sequential(
                    E.UpConv4d(
                        up_in[j],
                        up_out[j],
                        indice_key=f"down{lvl}",
                        engine=eng,
                        time_kernel=cfg.updown_time_kernel,
                    ),
                    E.SparseBatchNorm(up_out[j], momentum=mom),
                    E.SparseReLU(),
                )
            )
            # same sites and 3^4 kernel as the down block of level lvl - 1: share its kernel map
            key = f"subm{lvl - 1}"
            self.up_blocks.append(BasicBlock(up_out[j] + skip_ch[j], up_out[j], key, eng, mom))
        self.final = nn.Linear(p[7], cfg.out_dim)

    # -- voxel level -------------------------------------------------------------------------
    def voxelize(
        self,
        points: Tensor,
        time_index: Tensor,
        batch_index: Tensor,
        intensity: Tensor | None = None,
    ) -> Voxels:
        """Voxelize with this encoder's voxel size and input features (``config.input_features``;
        ``intensity`` (M,) in [0, 1] where they need it); features in the parameter dtype."""
        return voxelize(
            points,
            time_index,
            batch_index,
            voxel_size=self.config.voxel_size,
            levels=LEVELS,
            dtype=self.final.weight.dtype,
            features=point_features(self.config.input_features, points, intensity),
        )

    def forward_voxels(
        self, voxels: Voxels, rows: Tensor | None = None, final: bool = True
    ) -> Tensor:
        """(V, out_dim) features of the voxels (rows as ``voxels.indices``); with ``rows`` (R,)
        only those voxels' features (R, out_dim): the final Linear then runs on R rows, not V.
        ``final=False``: the last block's (V or R, p7) features, before the final 1x1 layer."""
        x = E.make_sparse_tensor(
            voxels.features.to(self.final.weight.dtype),
            voxels.indices,
            voxels.spatial_shape,
            voxels.batch_size,
            self.engine,
        )
        x = self.stem(x)
        skips = [x]
        for down, block in zip(self.down, self.down_blocks, strict=True):
            x = block(down(x))
            skips.append(x)
        for j, (up, block) in enumerate(zip(self.up, self.up_blocks, strict=True)):
            x = up(x)
            x = block(E.sparse_cat(x, skips[LEVELS - 1 - j]))
        feats = x.features if rows is None else x.features.index_select(0, rows)
        if not final:
            return feats
        # nn.Linear's formula with W^T as a row-major copy (d x p7 floats): autograd then forms
        # the weight gradient as x^T g, (p7 x V)(V x d), instead of g^T x, (d x V)(V x p7), which
        # MKL ran 11-14x slower for p7 = 8 (112-139 against 8 ms at 107k voxels, docs/benchmarks.md)
        return torch.addmm(self.final.bias, feats, self.final.weight.t().contiguous())

    # -- point level -------------------------------------------------------------------------
    def forward(
        self,
        points: Tensor,
        time_index: Tensor,
        batch_index: Tensor,
        intensity: Tensor | None = None,
    ) -> Tensor:
        """(M, out_dim) features of every input point (points of one voxel share features)."""
        vox = self.voxelize(points, time_index, batch_index, intensity)
        return self.forward_voxels(vox).index_select(0, vox.point_to_voxel)

    def forward_rows(
        self,
        points: Tensor,
        time_index: Tensor,
        batch_index: Tensor,
        rows: Tensor,
        final: bool = True,
        intensity: Tensor | None = None,
    ) -> Tensor:
        """(len(rows), out_dim) features of the input points ``rows`` (e.g. the current scans'
        points of a batch, what the point-wise heads classify), in the order given;
        ``final=False``: the last block's (len(rows), p7) features (see :meth:`forward_voxels`)."""
        vox = self.voxelize(points, time_index, batch_index, intensity)
        # the final Linear on the requested points' voxels only (12 % of a cpu-small MOS step)
        return self.forward_voxels(vox, vox.point_to_voxel.index_select(0, rows.long()), final)

    def forward_current(
        self,
        points: Tensor,
        time_index: Tensor,
        batch_index: Tensor,
        current: int = 0,
        intensity: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Features of the current scan's points only: ``(F (N_t0, out_dim), point_ids (N_t0,))``.

        ``point_ids`` index the input points with ``time_index == current`` (input order).
        """
        vox = self.voxelize(points, time_index, batch_index, intensity)
        ids = torch.nonzero(time_index == current, as_tuple=False).squeeze(1)
        return self.forward_voxels(vox, vox.point_to_voxel.index_select(0, ids)), ids

    # -- export ------------------------------------------------------------------------------
    def export(self) -> dict[str, Any]:
        """Encoder weights plus the config needed to rebuild it (engine-independent)."""
        return {
            "format": EXPORT_FORMAT,
            "version": EXPORT_VERSION,
            "config": self.config.model_dump(mode="json"),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }

    @classmethod
    def from_export(cls, obj: dict[str, Any], engine: str | None = None) -> SparseUNet4D:
        """Rebuild from :meth:`export` output; ``engine`` overrides the stored engine choice."""
        if not isinstance(obj, dict) or obj.get("format") != EXPORT_FORMAT:
            raise ValueError(f"not a topmos encoder export (format {obj.get('format')!r})")
        if int(obj.get("version", -1)) > EXPORT_VERSION:
            raise ValueError(
                f"encoder export version {obj['version']} is newer than supported {EXPORT_VERSION}"
            )
        cfg = EncoderConfig.model_validate(obj["config"])
        if engine is not None:
            cfg = cfg.model_copy(update={"engine": engine})
        model = cls(cfg)
        model.load_state_dict(obj["state_dict"])
        return model


def num_parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))

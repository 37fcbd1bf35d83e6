"""CUDA smoke check of topmos: about ten minutes on one GPU, one line per check, then a summary.

Run it from a checkout after the GPU install of the README::

    pip uninstall -y spconv cumm spconv-cu126 cumm-cu126   # both wheels provide `spconv`
    pip install torch -e ".[cu126,dev]"                    # torch: a CUDA build
    python benchmarks/gpu_smoke.py                         # ~10 min on one H100
    python benchmarks/gpu_smoke.py --quick                 # ~3 min, smaller sizes

Each check runs in its own try/except, so one failure does not hide the others; its output
(Lightning's, warnings) goes to ``WORKDIR/logs/<check>.log``. A line reads
``PASS|FAIL|SKIP  <check>  <seconds>  <detail>``.

==============  ==================================================================================
env             torch, CUDA, driver, GPU; the spconv / cumm wheels (a CUDA build, exactly one);
                the GPU's compute capability among the wheel's compiled architectures
layers          spconv vs the torch engine on CUDA in fp32, TF32 off: SubM 3^4, SubM (5, 5, 5, 1),
                down and up (2, 2, 2, 1) convs, forward and gradients (train mode: spconv's
                implicit GEMM for the down/up convs) and the down/up forward in eval mode (Native)
encoder-train   the encoder under fp16 autocast in train mode: forward + backward finite, close
                to fp32
encoder-eval    the encoder under fp16 autocast in eval mode (Lightning's validation under
                ``16-mixed``, spconv issue #563)
encoder-cpu     the same weights on the CPU with the CUDA wheel (``evaluate --device cpu``)
encoder-torch   whole-encoder parity of the two engines on CUDA (fp32, eval)
pretrain-<m>    5 optimiser steps of TOP, ALSO, 4DOcc, UnO at ``16-mixed`` (paper settings, small
                simulated data): finite losses, the metrics logged, peak memory
finetune        one fine-tuning epoch at ``16-mixed`` with validation
evaluate        the fine-tuned network evaluated on GPU and on CPU: >= 99.9 % identical states
memory          peak GPU memory of one TOP step at the paper's settings (paper plan, batch 8,
                all beams, 30 reconstruction samples per beam), chunked decoder (and, without
                --quick, unchunked)
ddp-top         (>= 2 GPUs) ``topmos pretrain --devices 2`` for 5 steps (NCCL), TOP and ALSO
ddp-also
==============  ==================================================================================

Exit status: 0 when no check failed, 1 when one did, 2 without a CUDA device.
``--cpu-dry-run`` runs the same code on the CPU at tiny sizes to check this script's plumbing
on a machine without a GPU; it says nothing about CUDA.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import importlib.metadata
import io
import json
import logging
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

#: fraction of point states that must agree between GPU and CPU evaluation
STATE_AGREEMENT = 0.999
#: relative error of the encoder output under fp16 autocast vs fp32 (overflow shows as inf/NaN
#: or O(1); rounding through ~25 layers of an untrained network is ~1e-2)
FP16_TOLERANCE = 0.1
#: relative error of fp32 parities (engines, devices): summation order only
FP32_TOLERANCE = 1e-4


class Skip(Exception):
    """A check that does not apply here (the reason is printed)."""


class CheckFailed(AssertionError):
    """A check's condition failed (the message is printed)."""


def expect(cond: bool, message: str) -> None:
    if not cond:
        raise CheckFailed(message)


@dataclass
class Result:
    name: str
    status: str  # PASS, FAIL or SKIP
    seconds: float
    detail: str
    data: dict[str, Any] = field(default_factory=dict)


@dataclass
class Context:
    """Settings and the objects that several checks share (built on first use)."""

    args: argparse.Namespace
    workdir: Path
    device: torch.device
    quick: bool
    dry: bool  # --cpu-dry-run
    cache: dict[str, Any] = field(default_factory=dict)

    @property
    def amp(self) -> torch.dtype:
        return torch.float16

    def shared(self, key: str, build: Callable[[], Any]) -> Any:
        """``build()`` once; a failure is remembered and re-raised for every later user."""
        if key not in self.cache:
            try:
                self.cache[key] = ("ok", build())
            except Exception as exc:  # noqa: BLE001 - reported by each check that needs it
                self.cache[key] = ("error", exc)
        kind, value = self.cache[key]
        if kind == "error":
            raise RuntimeError(f"setup {key!r} failed: {type(value).__name__}: {value}") from value
        return value


CHECKS: list[tuple[str, Callable[[Context], tuple[str, dict[str, Any]]]]] = []


def check(name: str):
    def register(fn):
        CHECKS.append((name, fn))
        return fn

    return register


# -- helpers ---------------------------------------------------------------------------------
def _sync(ctx: Context) -> None:
    if ctx.device.type == "cuda":
        torch.cuda.synchronize(ctx.device)


def _peak_reset(ctx: Context) -> None:
    if ctx.device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(ctx.device)


def _peak_gb(ctx: Context) -> float:
    if ctx.device.type != "cuda":
        return float("nan")
    return torch.cuda.max_memory_allocated(ctx.device) / 2**30


def _peak(ctx: Context) -> str:
    """The peak GPU memory since the last reset, for a detail line."""
    return f"peak {_peak_gb(ctx):.1f} GB" if ctx.device.type == "cuda" else "peak n/a (cpu)"


def _fresh(path: Path) -> Path:
    """``path`` with nothing left from an earlier run of the check in the same workdir."""
    if path.exists():
        shutil.rmtree(path)
    return path


def _timed(ctx: Context, run: Callable[[], Any]) -> tuple[Any, float]:
    """``(run(), seconds)``, with the GPU's peak memory counter reset before it."""
    _peak_reset(ctx)
    t = time.perf_counter()
    result = run()
    return result, time.perf_counter() - t


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b|| in float64."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def _dist_versions(prefixes: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for d in importlib.metadata.distributions():
        name = (d.metadata["Name"] or "").lower()
        if any(name == p or name.startswith(p + "-") for p in prefixes):
            out[name] = d.version
    return out


def _arch(a: Any) -> str:
    """A compute capability as "major.minor" from (9, 0), 90, "90", "sm_90" or "9.0"."""
    if isinstance(a, tuple | list) and len(a) >= 2:
        return f"{int(a[0])}.{int(a[1])}"
    text = str(a)
    if "." in text:
        return text
    digits = "".join(ch for ch in text if ch.isdigit())
    return f"{digits[:-1]}.{digits[-1]}" if len(digits) >= 2 else text


def _random_sites(n: int, shape: tuple[int, ...], batch: int, seed: int) -> torch.Tensor:
    """(N', 5) unique random ``[b, x, y, z, t]`` rows, shuffled (N' <= n)."""
    g = torch.Generator().manual_seed(seed)
    cols = [torch.randint(0, batch, (n, 1), generator=g)]
    cols += [torch.randint(0, s, (n, 1), generator=g) for s in shape]
    idx = torch.unique(torch.cat(cols, dim=1), dim=0)
    return idx[torch.randperm(idx.shape[0], generator=g)]


def _site_key(idx: torch.Tensor) -> torch.Tensor:
    return (idx.long().cpu() * torch.tensor([10**10, 10**7, 10**4, 10**2, 1])).sum(1)


@contextlib.contextmanager
def _no_tf32():
    m, c = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = m, c


def _need_spconv() -> None:
    from topmos.models.spconv_compat import SPCONV_AVAILABLE

    if not SPCONV_AVAILABLE:
        raise CheckFailed("spconv is not installed (pip install -e '.[cu126]')")


# -- checks ----------------------------------------------------------------------------------
@check("env")
def check_env(ctx: Context) -> tuple[str, dict[str, Any]]:
    data: dict[str, Any] = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
        "gpus": torch.cuda.device_count() if torch.cuda.is_available() else 0,
    }
    problems: list[str] = []
    notes: list[str] = []
    if ctx.device.type == "cuda":
        props = torch.cuda.get_device_properties(ctx.device)
        cc = torch.cuda.get_device_capability(ctx.device)
        data.update(
            gpu=props.name,
            memory_gb=round(props.total_memory / 2**30, 1),
            capability=f"{cc[0]}.{cc[1]}",
        )
        if shutil.which("nvidia-smi"):
            q = subprocess.run(
                ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                capture_output=True,
                text=True,
                timeout=30,
            )
            data["driver"] = q.stdout.strip().splitlines()[0] if q.returncode == 0 else None
    wheels = _dist_versions(("spconv", "cumm"))
    data["wheels"] = wheels
    spconv_wheels = [w for w in wheels if w.startswith("spconv")]
    if len(spconv_wheels) != 1:
        problems.append(f"expected exactly one spconv wheel, found {spconv_wheels or 'none'}")
    try:
        import spconv
        from spconv.cppconstants import (
            COMPILED_CUDA_ARCHS,
            COMPILED_CUDA_GEMM_ARCHS,
            CPU_ONLY_BUILD,
        )

        data["spconv"] = spconv.__version__
        data["spconv_cpu_only_build"] = bool(CPU_ONLY_BUILD)
        archs = sorted({_arch(a) for a in COMPILED_CUDA_ARCHS})
        data["spconv_archs"] = archs
        data["spconv_gemm_archs"] = sorted({_arch(a) for a in COMPILED_CUDA_GEMM_ARCHS})
        if CPU_ONLY_BUILD and not ctx.dry:
            problems.append(
                "the CPU spconv wheel is installed: pip uninstall -y spconv cumm && "
                "pip install -e '.[cu126]'"
            )
        if ctx.device.type == "cuda" and data.get("capability") not in archs:
            notes.append(
                f"WARNING: GPU capability {data.get('capability')} is not among spconv's compiled "
                f"architectures (PTX JIT at best; the layer checks tell)"
            )
    except ImportError as exc:
        problems.append(f"spconv does not import: {exc}")
    detail = (
        f"torch {data['torch']} (CUDA {data['torch_cuda']}), "
        f"{data.get('gpu', 'no GPU')} sm_{str(data.get('capability', '-')).replace('.', '')} "
        f"x{data['gpus']}, driver {data.get('driver', '?')}, "
        f"wheels {', '.join(f'{k} {v}' for k, v in sorted(wheels.items())) or 'none'}, "
        f"spconv archs {','.join(data.get('spconv_archs', [])) or '-'}"
    )
    detail = "; ".join([detail, *notes])
    expect(not problems, "; ".join(problems) + f" [{detail}]")
    return detail, data


def _layer_pair(name: str, cin: int, cout: int, ctx: Context, **kw):
    from topmos.models import engine as E

    ms = getattr(E, name)(cin, cout, engine="spconv", **kw).to(ctx.device)
    mt = getattr(E, name)(cin, cout, engine="torch", **kw).to(ctx.device)
    mt.load_state_dict(ms.state_dict())
    return ms, mt


def _grad_errors(pairs: list[tuple[torch.Tensor | None, torch.Tensor | None]]) -> float:
    worst = 0.0
    for a, b in pairs:
        expect(a is not None and b is not None, "a gradient is missing")
        worst = max(worst, _rel(a, b))
    return worst


@check("layers")
def check_layers(ctx: Context) -> tuple[str, dict[str, Any]]:
    _need_spconv()
    from spconv.core import ConvAlgo

    from topmos.models import engine as E

    tol = FP32_TOLERANCE
    n = 3000 if ctx.dry else 20_000 if ctx.quick else 150_000
    shape = (32, 32, 16, 6) if ctx.dry else (128, 128, 32, 6)
    idx = _random_sites(n, shape, 2, seed=0).to(ctx.device)
    errs: dict[str, float] = {}
    with _no_tf32():
        for kernel in ((3, 3, 3, 3), (5, 5, 5, 1)):
            torch.manual_seed(1)
            ms, mt = _layer_pair("SubMConv4d", 16, 16, ctx, kernel_size=kernel, indice_key="a")
            f = torch.randn(idx.shape[0], 16, device=ctx.device)
            fs, ft = f.clone().requires_grad_(), f.clone().requires_grad_()
            os_ = ms(E.make_sparse_tensor(fs, idx, shape, 2, "spconv"))
            ot = mt(E.make_sparse_tensor(ft, idx, shape, 2, "torch"))
            expect(torch.equal(os_.indices.long(), idx.long()), f"SubM {kernel}: sites changed")
            g = torch.randn_like(ot.features)
            (os_.features * g).sum().backward()
            (ot.features * g).sum().backward()
            key = "subm" + "x".join(map(str, kernel))
            errs[f"{key}_fwd"] = _rel(os_.features, ot.features)
            errs[f"{key}_grad"] = _grad_errors(
                [(fs.grad, ft.grad), (ms.weight.grad, mt.weight.grad)]
            )

        torch.manual_seed(2)
        ds, dt = _layer_pair("DownConv4d", 16, 32, ctx, indice_key="d")
        us, ut = _layer_pair("UpConv4d", 32, 16, ctx, indice_key="d")
        f = torch.randn(idx.shape[0], 16, device=ctx.device)
        fs, ft = f.clone().requires_grad_(), f.clone().requires_grad_()
        cs = ds(E.make_sparse_tensor(fs, idx, shape, 2, "spconv"))
        ct = dt(E.make_sparse_tensor(ft, idx, shape, 2, "torch"))
        want = ConvAlgo.MaskImplicitGemm if ctx.device.type == "cuda" else ConvAlgo.Native
        expect(ds.algo == want, f"down conv (train) used {ds.algo}, expected {want}")
        ks, kt = _site_key(cs.indices), _site_key(ct.indices)
        order_s, order_t = torch.argsort(ks), torch.argsort(kt)
        expect(torch.equal(ks[order_s], kt[order_t]), "down conv: coarse sites differ")
        errs["down_fwd"] = _rel(
            cs.features[order_s.to(ctx.device)], ct.features[order_t.to(ctx.device)]
        )
        fine_s, fine_t = us(cs), ut(ct)
        expect(us.algo == want, f"up conv (train) used {us.algo}, expected {want}")
        expect(torch.equal(fine_s.indices.long(), idx.long()), "up conv: fine sites/order changed")
        errs["up_fwd"] = _rel(fine_s.features, fine_t.features)
        g = torch.randn_like(fine_t.features)
        (fine_s.features * g).sum().backward()
        (fine_t.features * g).sum().backward()
        errs["downup_grad"] = _grad_errors(
            [(fs.grad, ft.grad), (ds.weight.grad, dt.weight.grad), (us.weight.grad, ut.weight.grad)]
        )
        for m in (ds, us, dt, ut):
            m.eval()
        with torch.no_grad():
            cs = ds(E.make_sparse_tensor(f, idx, shape, 2, "spconv"))
            ct = dt(E.make_sparse_tensor(f, idx, shape, 2, "torch"))
            fine_s, fine_t = us(cs), ut(ct)
        expect(ds.algo == us.algo == ConvAlgo.Native, f"eval mode used {ds.algo}")
        errs["downup_eval_fwd"] = _rel(fine_s.features, fine_t.features)
    worst = max(errs.values())
    detail = f"{idx.shape[0]} sites, worst relative error {worst:.1e} (tol {tol:g}): " + ", ".join(
        f"{k} {v:.1e}" for k, v in errs.items()
    )
    expect(worst <= tol, detail)
    return detail, {"sites": int(idx.shape[0]), "errors": errs}


def _simulated_batch(ctx: Context, preset: str, batch: int) -> dict[str, torch.Tensor]:
    """Encoder input of ``batch`` simulated 6-scan samples (current sensor frame)."""
    from topmos.config import PAPER_CROP
    from topmos.data.sample import SampleBuilder
    from topmos.data.simulator import simulate_keyframes

    seq = simulate_keyframes(preset, 5 + batch, seed=11)
    builder = SampleBuilder(seq, n_input=6, n_past=0, n_future=0, crop=PAPER_CROP)
    pts, tim, bix = [], [], []
    for b in range(batch):
        s = builder[5 + b]
        pts.append(torch.from_numpy(np.asarray(s.input_points, np.float32)))
        tim.append(torch.from_numpy(np.asarray(s.input_time, np.int64)))
        bix.append(torch.full((len(s.input_points),), b, dtype=torch.long))
    return {"points": torch.cat(pts), "time_index": torch.cat(tim), "batch_index": torch.cat(bix)}


def _encoder_setup(ctx: Context) -> dict[str, Any]:
    from topmos.config import EncoderConfig
    from topmos.models.encoder import SparseUNet4D

    _need_spconv()
    plan = "tiny" if ctx.dry else "4dmos" if ctx.quick else "paper"
    preset = "nuscenes-small" if ctx.dry or ctx.quick else "nuscenes"
    torch.manual_seed(0)
    net = SparseUNet4D(EncoderConfig(engine="spconv", plan=plan))
    batch = _simulated_batch(ctx, preset, 1 if ctx.dry else 2)
    return {"net": net, "batch": batch, "plan": plan, "preset": preset}


def _forward(net: Any, batch: dict[str, torch.Tensor], device: torch.device) -> torch.Tensor:
    b = {k: v.to(device) for k, v in batch.items()}
    return net(b["points"], b["time_index"], b["batch_index"])


def _autocast_setup(ctx: Context, training: bool) -> tuple[dict[str, Any], Any]:
    """The shared encoder set-up and a copy of its network on the device in train or eval mode,
    for the fp16 autocast checks (skipped in the dry run: spconv's autocast path needs CUDA)."""
    if ctx.dry:
        raise Skip("fp16 autocast of spconv needs CUDA")
    s = ctx.shared("encoder", lambda: _encoder_setup(ctx))
    return s, copy.deepcopy(s["net"]).to(ctx.device).train(training)


@check("encoder-train")
def check_encoder_train(ctx: Context) -> tuple[str, dict[str, Any]]:
    s, net = _autocast_setup(ctx, training=True)
    ref_net = copy.deepcopy(net)  # same weights and batch-norm state, fp32 reference
    with torch.no_grad(), _no_tf32():
        ref = _forward(ref_net, s["batch"], ctx.device)
    del ref_net
    _peak_reset(ctx)
    with torch.autocast("cuda", dtype=ctx.amp):
        out = _forward(net, s["batch"], ctx.device)
    expect(out.dtype == ctx.amp, f"output dtype {out.dtype}, expected {ctx.amp} under autocast")
    out.float().square().mean().backward()
    _sync(ctx)
    grads = [p.grad for p in net.parameters()]
    expect(all(g is not None for g in grads), "a parameter got no gradient")
    expect(all(bool(torch.isfinite(g).all()) for g in grads), "non-finite gradients")
    err = _rel(out.float(), ref)
    expect(bool(torch.isfinite(out).all()), "non-finite fp16 output")
    detail = (
        f"plan {s['plan']}, {len(s['batch']['points'])} points ({s['preset']}): fp16 vs fp32 "
        f"relative error {err:.1e}, {_peak(ctx)}"
    )
    expect(err < FP16_TOLERANCE, detail)
    return detail, {"rel_error": err, "peak_gb": _peak_gb(ctx)}


@check("encoder-eval")
def check_encoder_eval(ctx: Context) -> tuple[str, dict[str, Any]]:
    s, net = _autocast_setup(ctx, training=False)
    with torch.no_grad(), _no_tf32():
        ref = _forward(net, s["batch"], ctx.device)
        with torch.autocast("cuda", dtype=ctx.amp):
            out = _forward(net, s["batch"], ctx.device)
    expect(bool(torch.isfinite(out).all()), "non-finite fp16 eval output")
    err = _rel(out.float(), ref)
    ctx.cache["encoder_eval_ref"] = ("ok", ref.cpu())
    detail = f"eval under fp16 autocast runs; fp16 vs fp32 relative error {err:.1e}"
    expect(err < FP16_TOLERANCE, detail)
    return detail, {"rel_error": err}


def _eval_reference(ctx: Context, s: dict[str, Any]) -> torch.Tensor:
    net = copy.deepcopy(s["net"]).to(ctx.device).eval()
    with torch.no_grad(), _no_tf32():
        return _forward(net, s["batch"], ctx.device).cpu()


@check("encoder-cpu")
def check_encoder_cpu(ctx: Context) -> tuple[str, dict[str, Any]]:
    s = ctx.shared("encoder", lambda: _encoder_setup(ctx))
    ref = ctx.shared("encoder_eval_ref", lambda: _eval_reference(ctx, s))
    net = copy.deepcopy(s["net"]).cpu().eval()
    with torch.no_grad():
        out = _forward(net, s["batch"], torch.device("cpu"))
        net.train()
        train_out = _forward(net, s["batch"], torch.device("cpu"))  # train-mode forward too
    err = _rel(out, ref)
    expect(bool(torch.isfinite(train_out).all()), "non-finite CPU train-mode output")
    detail = f"CPU eval vs {ctx.device.type} eval (fp32): relative error {err:.1e}; CPU train-mode forward runs"
    expect(err < FP32_TOLERANCE, detail)
    return detail, {"rel_error": err}


@check("encoder-torch")
def check_encoder_torch(ctx: Context) -> tuple[str, dict[str, Any]]:
    from topmos.models.encoder import SparseUNet4D

    s = ctx.shared("encoder", lambda: _encoder_setup(ctx))
    ref = ctx.shared("encoder_eval_ref", lambda: _eval_reference(ctx, s))
    cfg = s["net"].config.model_copy(update={"engine": "torch"})
    net = SparseUNet4D(cfg)
    net.load_state_dict(s["net"].state_dict())
    net = net.to(ctx.device).eval()
    with torch.no_grad(), _no_tf32():
        t = time.perf_counter()
        out = _forward(net, s["batch"], ctx.device)
        _sync(ctx)
        dt = time.perf_counter() - t
    err = _rel(out.cpu(), ref)
    detail = f"torch engine vs spconv on {ctx.device.type} (fp32 eval): relative error {err:.1e}, {dt:.2f} s forward"
    expect(err < FP32_TOLERANCE, detail)
    return detail, {"rel_error": err, "torch_forward_s": dt}


# -- simulated data for the training checks ---------------------------------------------------
def _dataset(ctx: Context) -> dict[str, Any]:
    """A small simulated nuScenes-layout dataset (train / val scenes) and TOP's overlap cache,
    built as the demo builds them (with the ``paper`` profile's sample window)."""
    from rich.console import Console

    from topmos.config import PreprocessConfig, build
    from topmos.data.overlap.preprocess import preprocess
    from topmos.data.registry import open_sequences
    from topmos.pipelines.demo import DemoSettings, simulate_demo_data

    root, cache = _fresh(ctx.workdir / "data"), _fresh(ctx.workdir / "cache")
    scenes, keyframes = (2, 13) if ctx.dry else (3, 16)
    settings = DemoSettings(
        train_scenes=scenes, test_scenes=1, keyframes=keyframes, progress=False, workers=0
    )
    log = io.StringIO()
    train, test = simulate_demo_data(settings, root, Console(file=log))
    d = build("pretrain", "paper", overrides=[("method", "top")]).data
    prep = PreprocessConfig(window=d.window)
    workers = 1 if ctx.dry else max(1, min(8, (os.cpu_count() or 2) - 1))
    rep = preprocess(open_sequences(root, d), cache, prep, workers=workers, progress=False)
    return {"root": root, "cache": cache, "train": train, "test": test, "keyframes": rep.computed}


#: --cpu-dry-run: method settings small enough for a CPU (the GPU runs use the paper's)
DRY_PRETEXT: dict[str, list[str]] = {
    "top": ["pretext.max_recon_beams=256", "pretext.max_overlap_samples=2000"],
    "also": ["pretext.n_queries=128"],
    "occ4d": ["pretext.cell=1.0", "pretext.rays_per_sweep=50", "pretext.head_channels=8"],
    "uno": ["pretext.bev_cell=2.0", "pretext.bev_channels=8", "pretext.rays_per_sweep=50"],
}


def _pretrain_overrides(ctx: Context, method: str, steps: int) -> list[str]:
    """``--set`` overrides of the ``paper`` profile (also passed to ``topmos pretrain``)."""
    common = [
        f"train.max_steps={steps}",
        "train.epochs=20",
        "train.progress_bar=false",
        "train.log_every_n_steps=1",
        f"train.num_workers={0 if ctx.dry else 4}",
        "model.engine=spconv",
    ]
    if ctx.dry:
        return [*common, "model.plan=tiny", "train.batch_size=1", *DRY_PRETEXT[method]]
    if ctx.quick:
        return [*common, "model.plan=4dmos", "train.batch_size=2"]
    return common  # the paper's plan, method settings and per-device batch


def _run_pretrain(ctx: Context, method: str) -> tuple[str, dict[str, Any]]:
    from topmos.config import build
    from topmos.pipelines.pretrain import run_pretrain

    data = ctx.shared("dataset", lambda: _dataset(ctx))
    steps = 2 if ctx.dry else 5
    cfg = build(
        "pretrain",
        "paper",
        overrides=[("method", method), *_pretrain_overrides(ctx, method, steps)],
    )
    out = _fresh(ctx.workdir / f"pretrain_{method}")
    cache = data["cache"] if method == "top" else None
    accelerator = "cpu" if ctx.dry else "gpu"
    res, dt = _timed(
        ctx, lambda: run_pretrain(cfg, data["root"], cache, out, accelerator=accelerator)
    )
    m = res.metrics
    loss = m.get("train/loss_epoch", float("nan"))
    skipped = int(m.get("train/nonfinite_steps", 0.0))
    expect(res.global_step == steps, f"{res.global_step} optimiser steps, expected {steps}")
    expect(math.isfinite(loss), f"epoch loss {loss}")
    expect(skipped < steps, f"{skipped} of {steps} steps had a non-finite loss")
    expect(res.last_checkpoint is not None, "no checkpoint written")
    names = sorted(k for k in m if k.startswith("train/") and k.endswith("_epoch"))
    detail = (
        f"{steps} steps at {'32-true' if ctx.dry else '16-mixed'}, batch {cfg.train.batch_size}, "
        f"plan {cfg.model.plan}: loss {loss:.3f}, {skipped} skipped, {len(names)} epoch metrics, "
        f"{_peak(ctx)}, {dt:.0f} s"
    )
    return detail, {"loss": loss, "skipped": skipped, "peak_gb": _peak_gb(ctx), "seconds": dt}


for _method in ("top", "also", "occ4d", "uno"):
    check(f"pretrain-{_method}")(lambda ctx, _m=_method: _run_pretrain(ctx, _m))


@check("finetune")
def check_finetune(ctx: Context) -> tuple[str, dict[str, Any]]:
    from rich.console import Console

    from topmos.config import build
    from topmos.pipelines.finetune import run_finetune

    data = ctx.shared("dataset", lambda: _dataset(ctx))
    plan = "tiny" if ctx.dry else "4dmos" if ctx.quick else "paper"
    cfg = build(
        "finetune",
        "paper",
        overrides=[
            "train.epochs=1",
            f"train.batch_size={1 if ctx.dry else 2}",
            f"train.num_workers={0 if ctx.dry else 4}",
            "train.progress_bar=false",
            f"data.max_samples={4 if ctx.dry else 16}",
            "fewshot.fraction=1.0",
            "fewshot.val_fraction=0.34",
            f"fewshot.val_max_scans={2 if ctx.dry else 6}",
            f"model.plan={plan}",
            "model.engine=spconv",
        ],
    )
    out = _fresh(ctx.workdir / "finetune")
    console = Console(file=sys.stdout)
    accelerator = "cpu" if ctx.dry else "gpu"
    res, dt = _timed(
        ctx,
        lambda: run_finetune(
            cfg, data["root"], out, test=False, accelerator=accelerator, console=console
        ),
    )
    expect(res.global_step > 0, "no optimiser step")
    expect(len(res.history) >= 1, "no validation ran")
    last = out / "ckpt" / "last.ckpt"
    best = [p for p in res.best.values() if Path(p).is_file()]
    ctx.cache["finetuned"] = ("ok", best[0] if best else last if last.is_file() else None)
    v = res.history[-1]
    detail = (
        f"{res.global_step} steps + validation at {'32-true' if ctx.dry else '16-mixed'} "
        f"(plan {plan}): val IoU_w/o {v.get('iou_wo')}, Recall_obj {v.get('recall_obj')}, "
        f"{_peak(ctx)}, {dt:.0f} s"
    )
    return detail, {"history": res.history, "seconds": dt}


@check("evaluate")
def check_evaluate(ctx: Context) -> tuple[str, dict[str, Any]]:
    from topmos.config import build
    from topmos.data.registry import open_dataset
    from topmos.models.mos_head import MOSNet
    from topmos.mos.checkpoint import load_mos_checkpoint
    from topmos.mos.dataset import sample_keyframes
    from topmos.mos.evaluate import evaluate_model

    data = ctx.shared("dataset", lambda: _dataset(ctx))
    ckpt = ctx.cache.get("finetuned", ("error", None))[1]
    if ckpt is not None:
        net, cfg = load_mos_checkpoint(ckpt)
        source = f"fine-tuned checkpoint {Path(ckpt).name}"
    else:  # the fine-tuning check failed: random weights still test GPU / CPU agreement
        plan = "tiny" if ctx.dry else "4dmos"
        cfg = build("finetune", "paper", overrides=[f"model.plan={plan}", "model.engine=spconv"])
        torch.manual_seed(0)
        net = MOSNet(cfg.model, cfg.head).eval()
        source = "randomly initialised network (no fine-tuned checkpoint)"
    seqs = open_dataset(data["root"]).sequences("val")
    keyframes = sample_keyframes(seqs, 2 if ctx.dry else 4, 0, salt=2)
    keep = {(seqs[s].name, k) for s, k in keyframes}
    states = {}
    for dev in (ctx.device, torch.device("cpu")):
        report, kept, n = evaluate_model(
            net, seqs, cfg.data, device=dev, keyframes=keyframes, keep=keep, progress=False
        )
        states[dev.type] = kept
    a = np.concatenate([states[ctx.device.type][k] for k in sorted(keep)])
    b = np.concatenate([states["cpu"][k] for k in sorted(keep)])
    agree = float((a == b).mean())
    detail = (
        f"{len(keep)} scans, {len(a)} points, {source}: {agree:.5%} identical states "
        f"({ctx.device.type} vs cpu; need {STATE_AGREEMENT:.1%}), {int((a == 1).sum())} predicted moving"
    )
    expect(agree >= STATE_AGREEMENT, detail)
    return detail, {"agreement": agree, "points": int(len(a))}


def _top_paper_batch(ctx: Context, batch: int, overlap_per_sample: int) -> Any:
    """A TOP batch at the paper's settings from simulated full-size nuScenes-like scans.

    Reconstruction targets come from TOP's own code (all beams, 5 + 25 samples per beam); the
    overlap set is a synthetic stand-in of ``overlap_per_sample`` balanced samples per keyframe
    (the real count depends on the scene and the cache settings).
    """
    from topmos.config import PAPER_CROP, build
    from topmos.data.sample import SampleBuilder
    from topmos.data.simulator import simulate_keyframes
    from topmos.geometry.augment import Augmentation
    from topmos.pretext.registry import pretext_settings
    from topmos.pretext.top import TOPTask
    from topmos.training.datamodule import PretrainCollate

    preset = "nuscenes-small" if ctx.dry else "nuscenes"
    cfg = build("pretrain", "paper", overrides=[("method", "top")])
    task = TOPTask(cfg.model.out_dim, pretext_settings(cfg))
    seq = simulate_keyframes(preset, 12 + batch, seed=5)
    builder = SampleBuilder(seq, n_input=6, n_past=6, n_future=6, crop=PAPER_CROP)
    rng = np.random.default_rng(0)
    items = []
    for b in range(batch):
        s = builder[6 + b]
        n = s.n_current
        k = overlap_per_sample
        label = rng.choice(3, size=k, p=[5 / 7, 1 / 7, 1 / 7])  # free, occupied, unknown
        entry = {
            "beam_index": rng.integers(0, n, k),
            "slot": rng.integers(0, len(s.adjacent), k),
            "distance": rng.uniform(1.0, 60.0, k),
            "label": label,
            "confidence": rng.uniform(0.5, 1.0, k).astype(np.float32),
        }
        items.append(
            {
                "points": np.asarray(s.input_points, np.float32),
                "time": np.asarray(s.input_time, np.int64),
                "n_current": int(n),
                "targets": task.make_targets(s, Augmentation.identity(), rng, entry),
                "key": (s.sequence, 6 + b),
            }
        )
    return cfg, PretrainCollate(task)(items)


def _top_step_peak(ctx: Context, cfg: Any, batch: dict[str, Any], chunk: int | None) -> float:
    from topmos.training.module import PretrainModule

    c = cfg.model_copy(
        update={
            "pretext": dict(cfg.pretext, decoder_chunk=chunk),
            "model": cfg.model.model_copy(
                update={"engine": "spconv", "plan": "tiny" if ctx.dry else "paper"}
            ),
        }
    )
    torch.manual_seed(0)
    module = PretrainModule(c).to(ctx.device).train()
    dev_batch = _to_device(batch, ctx.device)
    _peak_reset(ctx)
    with torch.autocast(ctx.device.type, dtype=ctx.amp, enabled=ctx.device.type == "cuda"):
        loss, _ = module(dev_batch)
    loss.backward()
    _sync(ctx)
    peak = _peak_gb(ctx)
    expect(bool(torch.isfinite(loss)), f"non-finite loss {float(loss)}")
    del module, loss
    return peak


def _to_device(x: Any, device: torch.device) -> Any:
    if isinstance(x, torch.Tensor):
        return x.to(device)
    if isinstance(x, dict):
        return {k: _to_device(v, device) for k, v in x.items()}
    return x


@check("memory")
def check_memory(ctx: Context) -> tuple[str, dict[str, Any]]:
    batch_size = 1 if ctx.dry else 2 if ctx.quick else 8
    per_sample = 2000 if ctx.dry else ctx.args.overlap_per_sample
    from topmos.pretext.registry import pretext_settings

    cfg, batch = _top_paper_batch(ctx, batch_size, per_sample)
    t = batch["targets"]
    rows = len(t["overlap_label"]) + len(t["recon_label"])
    chunk = pretext_settings(cfg).decoder_chunk
    peaks: dict[str, float | str] = {"chunked": _top_step_peak(ctx, cfg, batch, chunk)}
    if not ctx.quick and not ctx.dry:
        try:
            peaks["unchunked"] = _top_step_peak(ctx, cfg, batch, None)
        except torch.cuda.OutOfMemoryError:
            peaks["unchunked"] = "out of memory"
            torch.cuda.empty_cache()
    points = len(batch["points"])
    where = (
        f"{ctx.device.type}, fp16 autocast" if ctx.device.type == "cuda" else "cpu: no peak, fp32"
    )
    detail = (
        f"TOP, {'tiny' if ctx.dry else 'paper'} plan, batch {batch_size}, {points} input points, "
        f"{rows} decoder rows ({len(t['recon_label'])} reconstruction + "
        f"{len(t['overlap_label'])} synthetic overlap): "
        + ", ".join(
            f"{k} {v:.1f} GB" if isinstance(v, float) else f"{k} {v}" for k, v in peaks.items()
        )
        + f" peak ({where}, decoder_chunk={chunk})"
    )
    return detail, {"rows": rows, "points": points, "peaks_gb": peaks}


def _run_ddp(ctx: Context, method: str) -> tuple[str, dict[str, Any]]:
    if ctx.dry or torch.cuda.device_count() < 2:
        raise Skip(f"needs 2 GPUs, found {torch.cuda.device_count() if not ctx.dry else 0}")
    exe = shutil.which("topmos")
    if exe is None:
        raise Skip("the `topmos` console script is not on PATH (pip install -e .)")
    data = ctx.shared("dataset", lambda: _dataset(ctx))
    out = _fresh(ctx.workdir / f"ddp_{method}")
    cmd = [sys.executable, exe, "pretrain", str(data["root"]), "--method", method]
    if method == "top":
        cmd += ["--cache", str(data["cache"])]
    cmd += ["--out", str(out), "--profile", "paper", "--devices", "2", "--accelerator", "gpu"]
    for s in _pretrain_overrides(ctx, method, 5):
        cmd += ["--set", s]
    proc, dt = _timed(ctx, lambda: subprocess.run(cmd, capture_output=True, text=True, timeout=480))
    print(proc.stdout[-20000:])
    print(proc.stderr[-20000:], file=sys.stderr)
    expect(proc.returncode == 0, f"exit {proc.returncode}: {proc.stderr.strip()[-300:]}")
    ck = torch.load(out / "ckpt" / "last.ckpt", map_location="cpu", weights_only=False)
    expect(ck["global_step"] == 5, f"{ck['global_step']} steps, expected 5")
    finite = all(bool(torch.isfinite(v.float()).all()) for v in ck["state_dict"].values())
    expect(finite, "non-finite weights")
    detail = f"2 processes (NCCL), 5 steps, global batch {_global_batch(proc.stdout)}, {dt:.0f} s"
    return detail, {"seconds": dt}


def _global_batch(stdout: str) -> int | None:
    """The global batch `topmos pretrain` announces ("... = global batch N")."""
    for line in stdout.splitlines():
        if "global batch" in line:
            with contextlib.suppress(ValueError, IndexError):
                return int(line.rsplit("global batch", 1)[1].split()[0])
    return None


check("ddp-top")(lambda ctx: _run_ddp(ctx, "top"))
check("ddp-also")(lambda ctx: _run_ddp(ctx, "also"))


# -- driver ----------------------------------------------------------------------------------
def run_check(
    ctx: Context, name: str, fn: Callable[[Context], tuple[str, dict[str, Any]]]
) -> Result:
    log_path = ctx.workdir / "logs" / f"{name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    with (
        open(log_path, "w") as log,
        contextlib.redirect_stdout(log),
        contextlib.redirect_stderr(log),
    ):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("default")
                detail, data = fn(ctx)
            status = "PASS"
        except Skip as exc:
            status, detail, data = "SKIP", str(exc), {}
        except Exception as exc:  # noqa: BLE001 - every failure is reported, none stops the run
            traceback.print_exc()
            msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
            status, detail, data = "FAIL", f"{type(exc).__name__}: {msg} (log: {log_path})", {}
        finally:
            if ctx.device.type == "cuda":
                torch.cuda.empty_cache()
    return Result(name, status, time.perf_counter() - t, detail, data)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes (about 3 minutes)")
    p.add_argument("--only", nargs="+", metavar="CHECK", help="run only these checks")
    p.add_argument("--list", action="store_true", help="list the checks and exit")
    p.add_argument("--workdir", type=Path, help="scratch folder (default: a temporary one)")
    p.add_argument("--keep", action="store_true", help="keep the scratch folder")
    p.add_argument("--json", type=Path, help="write the results to this JSON file")
    p.add_argument(
        "--overlap-per-sample",
        type=int,
        default=200_000,
        help="synthetic overlap samples per keyframe in the memory check (default 200000)",
    )
    p.add_argument(
        "--cpu-dry-run",
        action="store_true",
        help="run the checks' code on the CPU at tiny sizes (checks this script, not CUDA)",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    names = [n for n, _ in CHECKS]
    if args.list:
        print("\n".join(names))
        return 0
    unknown = sorted(set(args.only or []) - set(names))
    if unknown:
        print(f"unknown check(s) {unknown}; available: {', '.join(names)}", file=sys.stderr)
        return 2
    if not torch.cuda.is_available() and not args.cpu_dry_run:
        print(
            f"no CUDA device: torch {torch.__version__} (CUDA build: {torch.version.cuda or 'none'}) "
            "sees no GPU, and this script checks topmos on CUDA. Run it on a GPU machine after "
            "the README's GPU install; nothing was checked.",
            file=sys.stderr,
        )
        return 2
    logging.getLogger("torch.fx._symbolic_trace").setLevel(logging.ERROR)  # an import-time note
    # import Lightning before any check redirects the output: its log handler keeps the stream
    # it saw first; info messages (device summaries) are dropped, warnings reach the console
    import lightning.pytorch  # noqa: F401

    for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)
    device = torch.device("cpu") if args.cpu_dry_run else torch.device("cuda", 0)
    tmp = None
    if args.workdir is None:
        tmp = tempfile.mkdtemp(prefix="topmos-gpu-smoke-")
        workdir = Path(tmp)
    else:
        workdir = args.workdir
        workdir.mkdir(parents=True, exist_ok=True)
    ctx = Context(args, workdir, device, quick=args.quick or args.cpu_dry_run, dry=args.cpu_dry_run)
    mode = "cpu dry run" if ctx.dry else "quick" if args.quick else "full"
    print(f"topmos GPU smoke check ({mode}), scratch folder {workdir}", flush=True)
    results = []
    t0 = time.perf_counter()
    for name, fn in CHECKS:
        if args.only and name not in args.only:
            continue
        r = run_check(ctx, name, fn)
        results.append(r)
        print(f"{r.status:4s}  {r.name:15s} {r.seconds:6.1f} s  {r.detail}", flush=True)
    total = time.perf_counter() - t0
    counts = {s: sum(r.status == s for r in results) for s in ("PASS", "FAIL", "SKIP")}
    failed = [r.name for r in results if r.status == "FAIL"]
    print(
        f"summary: {counts['PASS']} passed, {counts['FAIL']} failed, {counts['SKIP']} skipped "
        f"in {total / 60:.1f} min" + (f"; failed: {', '.join(failed)}" if failed else ""),
        flush=True,
    )
    if args.json is not None:
        args.json.write_text(
            json.dumps(
                {
                    "mode": mode,
                    "seconds": total,
                    "results": [r.__dict__ for r in results],
                },
                indent=2,
                default=str,
            )
        )
    if tmp is not None and not args.keep and not failed:
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp is not None:
        print(f"scratch folder kept: {workdir}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""Same seeds, same bytes: fingerprint every artefact of a tiny end-to-end run.

Runs the ``topmos`` command line only (so it works across refactors of the Python API) on a tiny
synthetic world and writes a JSON fingerprint: SHA-256 of every file the data writers and the
pre-processing make (overlap cache entries, manifest, simulated scans), of every tensor in every
checkpoint and exported encoder, of prediction files and the metric values. Two runs of the same
code on the same machine must give the same fingerprint; a refactor that claims to change no
behaviour must too.

    PYTHONPATH=/path/to/old/src python benchmarks/equivalence.py /tmp/eq-old --json old.json
    PYTHONPATH=src python benchmarks/equivalence.py /tmp/eq-new --json new.json --compare old.json

Stages: ``topmos demo --quick`` (nuScenes layout: simulate, preprocess, TOP pre-training, export,
two fine-tunings, evaluation), then a KITTI-layout world pre-processed and pre-trained for 2 steps
with each of TOP, ALSO, 4DOcc and UnO, and ``topmos evaluate --write-predictions`` of a demo
checkpoint. About 3 minutes on 2 CPU cores.

Not compared: wall times, absolute paths, logger files, and the settings echoed in run folders
(config.yaml, the ``config`` of metrics.json): their layout may change; their effect may not.
The cache's ``params.json`` is compared by value, the sample-window fields flattened.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch


def topmos(*args: str) -> None:
    cmd = [sys.executable, "-c", "from topmos.cli import main; main()", *args]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, COLUMNS="120"))
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
        raise SystemExit(f"failed: topmos {' '.join(args)}")
    print(f"  {time.perf_counter() - t:6.1f} s  topmos {' '.join(args)}", flush=True)


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tensors(obj: Any, prefix: str = "") -> dict[str, str]:
    """key path -> sha256 of dtype, shape and bytes, for every tensor nested in ``obj``."""
    out: dict[str, str] = {}
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu()
        h = hashlib.sha256(f"{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).contiguous().view(torch.uint8).numpy().tobytes())
        out[prefix] = h.hexdigest()
    elif isinstance(obj, dict):
        for k, v in obj.items():
            out.update(tensors(v, f"{prefix}/{k}"))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            out.update(tensors(v, f"{prefix}[{i}]"))
    return out


def checkpoint_tensors(path: Path) -> dict[str, str]:
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # a Lightning checkpoint may hold plain objects: it is our own file
        obj = torch.load(path, map_location="cpu", weights_only=False)
    return tensors(obj)


#: run-folder files whose content is not a pure function of the seeds (wall times, absolute
#: paths, logger metadata) or that spell out settings (compared through their effects instead)
SKIPPED = ("metrics.csv", "hparams.yaml", "config.yaml", "fewshot.json", "selection.json")


def fingerprint(root: Path) -> dict[str, Any]:
    fp: dict[str, Any] = {"files": {}, "tensors": {}, "metrics": {}, "params": {}}
    for p in sorted(root.rglob("*")):
        if not p.is_file() or "tensorboard" in p.parts or p.name in SKIPPED:
            continue
        rel = str(p.relative_to(root))
        if p.suffix in (".ckpt", ".pt"):
            fp["tensors"][rel] = checkpoint_tensors(p)
        elif p.name in ("metrics.json", "demo_summary.json", "summary.json"):
            fp["metrics"][rel] = _numbers(json.loads(p.read_text()))
        elif p.name == "params.json":  # the cache's settings, compared with any window nesting
            fp["params"][rel] = _flat_window(json.loads(p.read_text()))
        else:
            fp["files"][rel] = file_hash(p)
    return fp


def _flat_window(params: dict[str, Any]) -> dict[str, Any]:
    """Cache parameters with the sample-window fields at the top of ``settings`` (a settings
    layout may nest them in a ``window`` section; the values are what must agree)."""
    settings = dict(params.get("settings", {}))
    settings.update(settings.pop("window", {}))
    return dict(params, settings=settings)


def _numbers(obj: Any) -> Any:
    """Metric files without wall times, paths and the settings echo (``config``: the settings are
    compared through their effects, like config.yaml)."""
    if isinstance(obj, dict):
        return {
            k: _numbers(v)
            for k, v in obj.items()
            if k
            not in ("seconds", "scans_per_s", "picture", "path", "run_dir", "checkpoint", "config")
            and "time" not in k
        }
    if isinstance(obj, list):
        return [_numbers(v) for v in obj]
    if isinstance(obj, str) and ("/" in obj):
        return Path(obj).name
    return obj


def run(out: Path) -> dict[str, Any]:
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"{out}: not empty")
    out.mkdir(parents=True, exist_ok=True)
    topmos("demo", "--quick", "--out", str(out / "demo"))
    kitti, cache = out / "kitti", out / "kitti-cache"
    topmos(
        "simulate", "--preset", "kitti-small", "--sequences", "2", "--scans", "14", "--seed", "3",
        "--format", "kitti", str(kitti),
    )  # fmt: skip
    topmos("preprocess", str(kitti), "--out", str(cache), "--quiet", "--seed", "5")
    common = ["--profile", "cpu-small", "--set", "train.max_steps=2", "--set", "train.epochs=1"]
    common += ["--set", "train.num_workers=0", "--set", "train.progress_bar=false"]
    common += ["--set", "data.max_samples=4"]
    for method in ("top", "also", "occ4d", "uno"):
        extra = ["--cache", str(cache)] if method == "top" else []
        topmos(
            "pretrain", str(kitti), "--method", method, "--out", str(out / method), *extra, *common
        )
    topmos("export-encoder", str(out / "top" / "ckpt"), str(out / "encoder_top_kitti.pt"))
    ckpt = next((out / "demo" / "finetune_top" / "ckpt").glob("best_iou_wo*.ckpt"))
    topmos(
        "evaluate", str(ckpt), str(out / "demo" / "data"), "--split", "val", "--out",
        str(out / "eval"), "--write-predictions", "--max-scans", "3",
    )  # fmt: skip
    return fingerprint(out)


def compare(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    diffs = []
    for section in ("files", "tensors", "metrics", "params"):
        ka, kb = set(a[section]), set(b[section])
        for k in sorted(ka ^ kb):
            diffs.append(f"{section}: {k} only in {'reference' if k in ka else 'this run'}")
        for k in sorted(ka & kb):
            if section == "tensors":
                ta, tb = a[section][k], b[section][k]
                bad = [n for n in set(ta) | set(tb) if ta.get(n) != tb.get(n)]
                if bad:
                    diffs.append(f"tensors: {k}: {len(bad)} differ, e.g. {sorted(bad)[:3]}")
            elif a[section][k] != b[section][k]:
                diffs.append(f"{section}: {k} differs")
    return diffs


def summary(fp: dict[str, Any]) -> str:
    n_t = sum(len(v) for v in fp["tensors"].values())
    entries = sum("/entries/" in k for k in fp["files"])
    return (
        f"{len(fp['files'])} files ({entries} cache entries), {len(fp['tensors'])} checkpoints "
        f"with {n_t} tensors, {len(fp['metrics'])} metric files"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path, help="empty folder for the run")
    ap.add_argument("--json", type=Path, help="write the fingerprint here")
    ap.add_argument("--compare", type=Path, help="a reference fingerprint to compare with")
    ap.add_argument("--existing", action="store_true", help="only fingerprint OUT (already run)")
    args = ap.parse_args()
    fp = fingerprint(args.out) if args.existing else run(args.out)
    print(summary(fp))
    if args.json:
        args.json.write_text(json.dumps(fp, indent=1, sort_keys=True))
    if args.compare:
        diffs = compare(json.loads(args.compare.read_text()), fp)
        for d in diffs:
            print("DIFF", d)
        print("identical to the reference" if not diffs else f"{len(diffs)} differences")
        raise SystemExit(1 if diffs else 0)


if __name__ == "__main__":
    main()

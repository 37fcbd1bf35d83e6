"""Fine-tuning step time and inference throughput of the MOS network on simulated nuScenes scans.

Data: one simulated scene (``--preset``, default ``nuscenes-small``) of ``--keyframes`` keyframes;
each sample is the 6-scan 4D window of the fine-tuning config (crop +-70 m, 0.1 m voxels).
Protocol: one warm-up step, then the median of ``--iters`` training steps (forward, BCE on the
labelled current points, backward, Adam) at batch ``--batch``, and the median inference time of
one sample (no gradient), for each engine and torch thread count; data loading is excluded.

    python benchmarks/finetune.py                         # tiny plan (cpu-small), CPU
    python benchmarks/finetune.py --plan paper --device cuda
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from topmos.data.simulator import simulate_keyframes
from topmos.training.finetune_config import FinetuneConfig
from topmos.training.mos_data import MOSCollate, MOSDataset
from topmos.training.mos_module import MOSModule


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="nuscenes-small")
    ap.add_argument("--keyframes", type=int, default=8)
    ap.add_argument("--plan", default="tiny")
    ap.add_argument("--engines", default="auto,spconv,torch", help="auto = the default choice")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()

    seq = simulate_keyframes(args.preset, args.keyframes, seed=0, name="bench")
    for engine in args.engines.split(","):
        cfg = FinetuneConfig.build(
            "cpu-small", overrides=[f"model.plan={args.plan}", f"model.engine={engine}"]
        )
        ds = MOSDataset([seq], cfg.data)
        last = len(seq) - 1
        batch = MOSCollate()([ds[last - i] for i in range(args.batch)])
        one = MOSCollate()([ds[last]])
        dev = torch.device(args.device)
        for key in ("points", "time_index", "batch_index", "current_index", "targets"):
            batch[key], one[key] = batch[key].to(dev), one[key].to(dev)
        for threads in (int(t) for t in args.threads.split(",")):
            torch.set_num_threads(threads)
            module = MOSModule(cfg).to(dev)
            opt = torch.optim.Adam(module.parameters(), lr=1e-3)
            steps = []
            for i in range(args.iters + 1):
                t = time.perf_counter()
                loss = module.bce(module(batch), batch["targets"])
                opt.zero_grad()
                loss.backward()
                opt.step()
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                if i:
                    steps.append(time.perf_counter() - t)
            module.eval()
            infer = []
            with torch.inference_mode():
                for i in range(args.iters + 1):
                    t = time.perf_counter()
                    module(one)
                    if dev.type == "cuda":
                        torch.cuda.synchronize()
                    if i:
                        infer.append(time.perf_counter() - t)
            n_pts = int(batch["points"].shape[0])
            name = engine if engine != "auto" else f"auto={module.net.encoder.engine}"
            print(
                f"{args.plan:6s} {name:11s} threads {threads}: train step (batch {args.batch}, "
                f"{n_pts} points) {statistics.median(steps):.2f} s; inference "
                f"{1.0 / statistics.median(infer):.2f} samples/s",
                flush=True,
            )


if __name__ == "__main__":
    main()

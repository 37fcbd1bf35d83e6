# Pre-training in minutes on a laptop CPU: the tiny channel plan, a short schedule and a seeded
# subset of 16 keyframes. The learning rate is 60x the paper's (5e-5 is tuned for ~170k steps of
# a wider network), so that a few dozen steps visibly learn.
model: {plan: tiny}
data: {max_samples: 16, window: {ego_box: auto}}  # ego box as the paper profile
optim: {lr_start: 1.0e-4, lr_max: 3.0e-3, warmup_fraction: 0.05}
train:
  epochs: 5
  batch_size: 2
  num_workers: 1
  log_every_n_steps: 2
  # one torch thread: on a busy 2-core machine the patched spconv CPU path ran a tiny-plan step
  # 25x slower with 2 threads than with 1 (measured here)
  cpu_threads: 1
  # precision stays 32-true; on a CPU with native bf16 (AVX512_BF16 / AMX) --set
  # train.precision=bf16-mixed ran TOP's step 1.75x faster, losses within 0.1 % (docs/benchmarks.md)
methods:
  top:
    pretext: {max_recon_beams: 2048, max_overlap_samples: 20000}
  also:
    data: {window: {n_past: 0, n_future: 0}}
    pretext: {n_queries: 512}
  occ4d:
    # a 1 m grid (140 x 140 x 9 cells) and fewer rays; the neck keeps its context stage (4
    # levels: +-65 cells)
    data: {window: {n_past: 0}}
    pretext: {cell: 1.0, rays_per_sweep: 200, head_channels: 32}
  uno:
    # a 1 m BEV (140 x 140), a narrower neck (context stage of 3 levels: +-33 cells) and fewer
    # rays
    data: {window: {n_past: 0}}
    pretext: {bev_cell: 1.0, bev_channels: 32, rays_per_sweep: 200}

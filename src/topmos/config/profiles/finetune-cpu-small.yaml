# Fine-tuning in minutes on a laptop CPU (and the demo): the tiny channel plan, a few epochs,
# batch 2 and a 10x larger learning rate (1e-3: the paper's 1e-4 is tuned for 400+ epochs, and a
# few hundred steps at 1e-4 barely move the head).
model: {plan: tiny}
data:
  window: {n_past: 0, n_future: 0, full_window: true}
fewshot: {val_max_scans: 16}
optim: {lr: 1.0e-3}
train:
  epochs: 8
  batch_size: 2
  num_workers: 1
  log_every_n_steps: 2
  # one torch thread: a second one gains ~12 % on an idle 2-core machine but made a busy one 45x
  # slower (OpenMP synchronisation); the data-loader worker uses the other core
  cpu_threads: 1
# The tasks share this profile's settings.
tasks:
  mos: {}
  semseg: {}

config:
  augment:
    enabled: true
    flip: true
    jitter_clip: 0.05
    jitter_sigma: 0.01
    perturb_clip: 0.18
    perturb_sigma: 0.0
    rotation: true
    scale:
    - 0.95
    - 1.05
    shift: 0.0
  data:
    kind: null
    max_samples: null
    options: {}
    sequences: null
    split: train
    window:
      crop:
      - - -70.0
        - 70.0
      - - -70.0
        - 70.0
      - - -4.5
        - 4.5
      ego_box: auto
      full_window: true
      min_range: 0.0
      n_future: 0
      n_input: 6
      n_past: 0
      stride: 1
  method: also
  model:
    bn_momentum: 0.1
    engine: auto
    in_channels: 1
    input_features: intensity
    out_dim: 128
    plan: tiny
    planes: null
    stem_channels: null
    stem_time_kernel: 1
    updown_time_kernel: 1
    voxel_size: 0.1
  optim:
    betas:
    - 0.9
    - 0.999
    gradient_clip: null
    lr_max: 0.003
    lr_min: 0.0
    lr_start: 0.0001
    warmup_fraction: 0.05
    weight_decay: 0.0001
  pretext:
    n_queries: 512
  profile: cpu-small
  train:
    accumulate_grad_batches: 1
    batch_size: 2
    cpu_threads: 1
    deterministic: false
    epochs: 10000
    find_unused_parameters: false
    log_every_n_steps: 10
    max_nonfinite_steps: 10
    max_steps: 250
    num_workers: 0
    precision: auto
    progress_bar: false
    seed: 0

# Pre-training, the paper's settings (appendix D). The run-wide defaults are the config's own:
# the paper's encoder (d = 128, 0.1 m voxels), 6 input scans, 6 past + 6 future adjacent scans,
# crop x, y in [-70, 70] m, z in [-4.5, 4.5] m, AdamW with weight decay 1e-4 and a warm-up cosine
# (2 % warm-up). Each method's section holds its authors' schedule and what the method needs.
# As the TOP authors' loaders of all four methods, the points inside the dataset's ego-vehicle box
# are removed from every scan of a sample (ego_box auto; none keeps them).
data:
  window: {ego_box: auto}
methods:
  top:
    optim: {lr_start: 5.0e-6, lr_max: 5.0e-5}
    train: {epochs: 50, batch_size: 8}
  also:
    # ALSO's targets need no adjacent scans (keyframes need only their input window)
    data: {window: {n_past: 0, n_future: 0}}
    optim: {lr_start: 1.0e-4, lr_max: 1.0e-3}
    train: {epochs: 200, batch_size: 4}
  occ4d:
    # targets are the future sweeps only
    data: {window: {n_past: 0}}
    optim: {lr_start: 8.0e-5, lr_max: 8.0e-4}
    train: {epochs: 50, batch_size: 2}
  uno:
    # targets are the current and future sweeps
    data: {window: {n_past: 0}}
    optim: {lr_start: 8.0e-5, lr_max: 8.0e-4}
    train: {epochs: 50, batch_size: 16}

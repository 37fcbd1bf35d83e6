# Few-shot MOS fine-tuning, the paper's settings (appendix D): Adam, lr 1e-4 x 0.99 per epoch
# (see optim.lr_decay_unit), batch 4 (the paper uses 8 for the 50 % subset), 400 epochs, the
# paper's encoder, 6 input scans and no adjacent target scans.
data:
  window: {n_past: 0, n_future: 0, full_window: false}
train: {epochs: 400, batch_size: 4}
# What each fine-tuning task sets on top (appendix D): nuScenes semantic segmentation trains for
# 300 epochs at batch 4 with the same optimiser; MOS as above.
tasks:
  mos: {}
  semseg:
    train: {epochs: 300, batch_size: 4}

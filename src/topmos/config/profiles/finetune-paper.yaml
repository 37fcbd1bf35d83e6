# Few-shot MOS fine-tuning, the paper's nuScenes settings (appendix D): Adam, lr 1e-4 x 0.99 per
# epoch (see optim.lr_decay_unit), batch 4 (the paper uses 8 for the 50 % subset), 400 epochs, the
# paper's encoder, 6 input scans at 2 Hz and no adjacent target scans. Only keyframes with all 6
# input scans are trained and tested (full_window, as the TOP authors); the labelled subset is a
# fraction of the training split's sequences (scenes).
data:
  window: {n_past: 0, n_future: 0, full_window: true}
fewshot: {unit: sequence, fraction_of: train}
train: {epochs: 400, batch_size: 4}
# What each fine-tuning task sets on top (appendix D): nuScenes semantic segmentation trains for
# 300 epochs at batch 4 with the same optimiser; MOS as above.
tasks:
  mos: {}
  semseg:
    train: {epochs: 300, batch_size: 4}

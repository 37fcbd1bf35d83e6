# Few-shot MOS transfer to SemanticKITTI, the paper's settings (Sec. 5.3, appendix D): Adam, lr
# 1e-4 x 0.99 per epoch (see optim.lr_decay_unit), batch 2 for every subset, 300 epochs, the
# paper's encoder, 6 input scans at 2 Hz: KITTI scans at 10 Hz, every 5th (stride 5), as the
# nuScenes keyframes the encoder was pre-trained on. The labelled subset is a random fraction of
# the official training set's scans (SemanticKITTI has only 10 training sequences; the TOP
# authors sample scans); validation still takes whole sequences. Only scans with all 6 input scans
# are trained and tested (full_window, as the authors).
data:
  window: {n_past: 0, n_future: 0, stride: 5, full_window: true}
fewshot: {unit: scan, fraction_of: train}
train: {epochs: 300, batch_size: 2}
# Semantic segmentation is not part of the paper's KITTI protocol (Table 3 is nuScenes only): it
# runs with the settings above.
tasks:
  mos: {}
  semseg: {}

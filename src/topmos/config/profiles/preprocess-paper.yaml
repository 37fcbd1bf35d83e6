# TOP pre-processing, the paper's settings (Sec. 3.2, appendix D) are the config's own defaults:
# lambda_occ 0.9, a 100 m range, minimum confidence 0.1, free <= 10x and unknown <= 5x the
# occupied samples, 6 past + 6 future adjacent scans, the +-70 m x +-70 m x +-4.5 m crop, and
# each sequence's sensor beam divergence. As the TOP authors' loaders, the points inside the
# dataset's ego-vehicle box are removed from every scan (ego_box auto; none keeps them).
# topmos's own addition, not the paper's: a budget of 800,000 stored samples per keyframe, shared
# 1 : 10 : 5 (occupied : free : unknown), so at most 50,000 occupied samples (a seeded uniform
# subset where a keyframe has more; a real 64-beam keyframe has ~0.7 M) and ~3.4 MiB per entry
# (docs/overlap.md, "The sample budget"). max_samples: null stores every occupied sample.
max_samples: 800000
window: {ego_box: auto}

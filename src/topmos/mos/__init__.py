"""The MOS (downstream-task) layer: the fine-tuned network's data, weights and inference, below
training. MOS and, beside it, semantic segmentation:

* :mod:`~topmos.mos.dataset`: labelled 4D samples (:class:`MOSDataset`) and their batching;
* :mod:`~topmos.mos.checkpoint`: encoder exports and checkpoints in, networks out (either task);
* :mod:`~topmos.mos.evaluate`: the evaluation runner (:func:`evaluate_model`) and the mapping of
  predictions back onto full scans;
* :mod:`~topmos.mos.semseg_dataset`, :mod:`~topmos.mos.semseg_evaluate`: the same for semantic
  segmentation (semantic targets, :func:`evaluate_semseg_model`).
"""

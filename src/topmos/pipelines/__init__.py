"""The jobs topmos runs end to end, one module each; the CLI only parses, calls one and prints.

Every pipeline is a function taking typed configs (:mod:`topmos.config`, or a small config of its
own) and paths, and returning a result object:

* :mod:`~topmos.pipelines.simulate`: simulate a synthetic dataset and write it (one seed rule);
* :mod:`~topmos.pipelines.dataset`: statistics of a dataset, a picture of one scan;
* :mod:`~topmos.pipelines.labels`: the refined nuScenes MOS labels, computed once and cached;
* :mod:`~topmos.pipelines.preprocess`: the TOP overlap cache of a dataset, verifying it, a picture;
* :mod:`~topmos.pipelines.pretrain`: one pre-training run (any method);
* :mod:`~topmos.pipelines.finetune`: few-shot MOS fine-tuning and the test of its checkpoints;
* :mod:`~topmos.pipelines.evaluate`: evaluating a checkpoint, predicting masks for own scans;
* :mod:`~topmos.pipelines.poses`: KISS-ICP poses for folders of own scans (``topmos poses``);
* :mod:`~topmos.pipelines.view`: a 3D Rerun recording of a sequence (``topmos view``);
* :mod:`~topmos.pipelines.demo`: all of the above on a small synthetic world.
"""

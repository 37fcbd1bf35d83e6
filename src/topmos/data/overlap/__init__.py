"""The temporal-overlap cache of TOP pre-training (paper Sec. 3.2), one idea per module:

* :mod:`~topmos.data.overlap.format`: entry files, their key, the manifest (on-disk format);
* :mod:`~topmos.data.overlap.compute`: the capped overlap samples of one keyframe;
* :mod:`~topmos.data.overlap.preprocess`: the pipeline that fills a cache folder (workers, shards,
  resume);
* :mod:`~topmos.data.overlap.cache`: :class:`OverlapCache`, reading and verifying a cache.
"""

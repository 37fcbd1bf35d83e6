"""Writers for the real on-disk layouts (SemanticKITTI, nuScenes) used by ``topmos simulate``.

* :func:`topmos.data.writers.kitti.write_kitti_sequence` (sequence, root, seq_id) -> sequence dir
* :func:`topmos.data.writers.nuscenes.write_nuscenes` (sequences, root, version) -> root
"""

"""Writers for the on-disk layouts (SemanticKITTI, nuScenes, a plain folder of scans) used by
``topmos simulate``.

* :func:`topmos.data.writers.kitti.write_kitti_sequence` (sequence, root, seq_id) -> sequence dir
* :func:`topmos.data.writers.nuscenes.write_nuscenes` (sequences, root, version) -> root
* :func:`topmos.data.writers.custom.write_custom_sequence` (sequence, root, poses) -> scan folder
"""

"""Frame, label and dataset I/O (``io``, ``kitti``), frame statistics (``info``) and the LiDAR simulator (``sim``)."""

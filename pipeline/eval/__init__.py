"""Metrics, pure: the KITTI devkit's AP/AOS (:mod:`.kitti_eval`), the paper's top-view hit
rate and 3D errors (:mod:`.top_view`), and the label/result folders at their I/O edge
(:mod:`.kitti_files`)."""

"""Pure geometry: the paper's Eq. 1 targets, front/top boxes, angles and flips
(:mod:`.targets`), and box overlaps with the KITTI devkit's semantics (:mod:`.iou`)."""

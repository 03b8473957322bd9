"""Pure geometry: the paper's Eq. 1 targets, front/top boxes, angles and flips
(:mod:`.targets`), a 3D box's corners and projection (:mod:`.boxes`), the translation that
fits a 2D box (:mod:`.fit`), and box overlaps with the KITTI devkit's semantics (:mod:`.iou`)."""

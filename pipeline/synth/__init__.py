"""Synthetic, geometry-exact scenes in the native KITTI and SAV layouts: sampling and label
geometry (:mod:`.scenes`), rasterising (:mod:`.render`), and the writers (:mod:`.writers`)."""

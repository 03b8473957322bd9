"""Crop windows (``schemas/README.md``, Crops) and the crop itself: integer windows, then a bilinear 224x224 resize."""

from __future__ import annotations

import math

import cv2
import numpy as np

CROP_SIZE = 224


def kitti_window(box_px, width: int, height: int) -> tuple[int, int, int, int]:
    """KITTI: ``[floor(x1), floor(y1), ceil(x2), ceil(y2))`` clipped to the image."""
    x1, y1, x2, y2 = box_px
    return (
        min(max(math.floor(x1), 0), width),
        min(max(math.floor(y1), 0), height),
        min(max(math.ceil(x2), 0), width),
        min(max(math.ceil(y2), 0), height),
    )


def sav_window(box_rel, width: int, height: int) -> tuple[int, int, int, int]:
    """SAV: the SDPN reference window, ``int(rel * size)`` for each corner."""
    x1, y1, x2, y2 = box_rel
    return int(x1 * width), int(y1 * height), int(x2 * width), int(y2 * height)


def window_error(window) -> str | None:
    """Why a window cannot be cropped (empty or degenerate), or None."""
    x1, y1, x2, y2 = window
    if x2 <= x1 or y2 <= y1:
        return f"crop window {tuple(window)} is empty after clipping to the image"
    return None


def crop(img: np.ndarray, window, size: int = CROP_SIZE) -> np.ndarray:
    """(H, W, 3) image, valid window -> (size, size, 3) bilinear resize of ``img[y1:y2, x1:x2]``."""
    x1, y1, x2, y2 = window
    if why := window_error(window):
        raise ValueError(why)
    return cv2.resize(img[y1:y2, x1:x2], (size, size), interpolation=cv2.INTER_LINEAR)

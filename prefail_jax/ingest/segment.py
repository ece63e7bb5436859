"""Masks by colour, for the paper's set-up: a coloured object on a carrier of a contrasting colour.

``segment(images, SegmentConfig())`` labels each pixel whose HSV colour (OpenCV's ranges: hue 0-179,
saturation and value 0-255) lies in the object's range as 2, in the carrier's as 1, else 0; a
morphological opening of ``open_px`` removes speckle. Ranges are lists of (low, high) HSV triples, so a
red that wraps around hue 0 is two ranges. Defaults: a red object (hue 0-10 and 170-179) on a blue
carrier (hue 100-130), saturation >= 90 and value >= 40. For other set-ups bring your own masks
(e.g. from a segmentation model): no model weights come with this package.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from prefail_jax.configkit import ConfigError, check_scalar

HSV = tuple[tuple[int, int, int], tuple[int, int, int]]


@dataclasses.dataclass(frozen=True)
class SegmentConfig:
    object_hsv: tuple[HSV, ...] = (((0, 90, 40), (10, 255, 255)), ((170, 90, 40), (179, 255, 255)))
    carrier_hsv: tuple[HSV, ...] = (((100, 90, 40), (130, 255, 255)),)
    open_px: int = 1  # radius of the opening (0: none)

    def __post_init__(self):
        for name in ("object_hsv", "carrier_hsv"):
            ranges = getattr(self, name)
            if not ranges or any(len(r) != 2 or len(r[0]) != 3 or len(r[1]) != 3 for r in ranges):
                raise ConfigError(f"{name}: expected ((h, s, v), (h, s, v)) ranges, got {ranges!r}")
            for lo, hi in ranges:
                if not (0 <= lo[0] <= hi[0] <= 179 and all(0 <= lo[k] <= hi[k] <= 255 for k in (1, 2))):
                    raise ConfigError(f"{name}: range {lo}..{hi} outside hue 0-179, saturation and value 0-255")
        check_scalar("segment.open_px", self.open_px, 0, 10, integer=True)


def _in_ranges(hsv: np.ndarray, ranges) -> np.ndarray:
    out = np.zeros(hsv.shape[:2], bool)
    for lo, hi in ranges:
        out |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8)) > 0
    return out


def segment(images: np.ndarray, cfg: SegmentConfig = SegmentConfig()) -> np.ndarray:
    """(T, H, W) uint8 labels (0 background, 1 carrier, 2 object) of RGB images (T, H, W, 3) uint8."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images: expected (T, H, W, 3) uint8 RGB, got {images.dtype}{images.shape}")
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.open_px + 1,) * 2) if cfg.open_px else None
    out = np.zeros(images.shape[:3], np.uint8)
    for t, rgb in enumerate(images):
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        for label, ranges in ((1, cfg.carrier_hsv), (2, cfg.object_hsv)):
            mask = _in_ranges(hsv, ranges).astype(np.uint8)
            if kernel is not None:
                mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
            out[t][mask > 0] = label
    return out

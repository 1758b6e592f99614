"""Training augmentations of a pair: what they are (:class:`Augmentation`), random crops, zoom crops and photometric
jitter."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Augmentation:
    """Training augmentations (all probabilities per image).

    Attributes:
        crop_prob: chance of a random crop; the crop keeps the aspect ratio, its side is a
            uniform fraction in ``[min_crop, 1]`` of the image's, and it contains the box centre.
        min_crop: smallest crop side fraction.
        min_overlap: a crop leaving less overlap than this (either image) is undone.
        zoom_prob: chance per pair of a zoom crop instead (:func:`zoom_crop`): one image cut to a window
            ``zoom`` times smaller than itself inside its overlap box, ``zoom`` log-uniform in ``zoom_range``, so
            that it lies inside the other image at a large scale change, from real pixels; the boxes of both
            images are recomputed from the depth as for any crop.
        zoom_range: the smallest and largest zoom of a zoom crop.
        zoom_min_overlap: a zoom crop whose window is less covisible than this is undone (it is meant to lie
            inside the other image).
        photometric_prob: chance of brightness/contrast/saturation/hue jitter, noise and blur.
        flip_prob: chance of mirroring both images left-right (per pair: a mirrored world is
            still a consistent scene, with ``K`` and ``T_0to1`` changed to match).
        swap_prob: chance of swapping the two images of the pair (both queries see both roles).
        brightness, contrast, saturation: maximum relative change; hue: maximum shift in degrees.
    """

    crop_prob: float = 0.5
    min_crop: float = 0.5
    min_overlap: float = 0.05
    zoom_prob: float = 0.0
    zoom_range: tuple[float, float] = (2.0, 8.0)
    zoom_min_overlap: float = 0.5
    photometric_prob: float = 0.8
    flip_prob: float = 0.0
    swap_prob: float = 0.5
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    hue: float = 8.0


def random_crop(size, box, rng: random.Random, min_crop: float) -> list[int]:
    """An aspect-preserving crop of an image of ``size`` that contains the box centre."""
    w, h = size
    f = rng.uniform(min_crop, 1.0)
    cw, ch = max(8, round(w * f)), max(8, round(h * f))
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    x0 = rng.uniform(max(0, cx - cw), min(w - cw, cx)) if cw < w else 0
    y0 = rng.uniform(max(0, cy - ch), min(h - ch, cy)) if ch < h else 0
    x0, y0 = round(min(max(x0, 0), w - cw)), round(min(max(y0, 0), h - ch))
    return [x0, y0, x0 + cw, y0 + ch]


def zoom_crop(size, box, rng: random.Random, zoom_range: tuple[float, float]) -> list[int]:
    """An aspect-preserving window of an image of ``size`` ``(W, H)``, ``zoom`` times smaller than it on each side
    (``zoom`` log-uniform in ``zoom_range``, at least 8 px), centred at a uniform point of ``box`` and shifted to
    lie inside the image; xyxy integer pixels."""
    w, h = size
    zoom = math.exp(rng.uniform(math.log(zoom_range[0]), math.log(zoom_range[1])))
    cw, ch = max(8, min(w, round(w / zoom))), max(8, min(h, round(h / zoom)))
    cx, cy = rng.uniform(box[0], box[2]), rng.uniform(box[1], box[3])
    x0 = round(min(max(cx - cw / 2, 0), w - cw))
    y0 = round(min(max(cy - ch / 2, 0), h - ch))
    return [x0, y0, x0 + cw, y0 + ch]


def photometric(rgb: np.ndarray, aug: Augmentation, rng: random.Random) -> np.ndarray:
    """Brightness, contrast, saturation and hue jitter, Gaussian noise and sometimes blur."""
    image = rgb.astype(np.float32)
    image = image * (1 + rng.uniform(-aug.brightness, aug.brightness))
    mean = image.mean()
    image = (image - mean) * (1 + rng.uniform(-aug.contrast, aug.contrast)) + mean
    hsv = cv2.cvtColor(np.clip(image, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-aug.hue, aug.hue) / 2) % 180  # OpenCV hue is degrees / 2
    hsv[..., 1] *= 1 + rng.uniform(-aug.saturation, aug.saturation)
    image = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    image += np.random.default_rng(rng.getrandbits(32)).normal(0, rng.uniform(0, 4), image.shape)
    if rng.random() < 0.2:
        image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, 1.2))
    return np.clip(image, 0, 255).astype(np.uint8)

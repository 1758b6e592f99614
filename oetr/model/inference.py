"""Inference plumbing: turning numpy images into network inputs.

Images: ``predict`` takes ``uint8`` arrays, ``(H, W, 3)`` RGB or BGR as its ``color`` says. Grey
``(H, W)`` or ``(H, W, 1)`` images are replicated to three channels; a fourth (alpha) channel is
dropped, not composited. Images are resized so that their long side is ``long_side`` (aspect ratio
kept; each side rounded to whole pixels, so the two axes may scale by slightly different factors; area
averaging when shrinking, large factors by halvings first, see :func:`resize_long_side`), in their own
channels and converted after, normalised with the ImageNet mean and standard deviation on RGB, and
zero-padded at the bottom and right to a multiple of the network stride. Pixel coordinates follow COLMAP:
``(0, 0)`` is the top-left corner of the top-left pixel, so resizing maps a coordinate ``x`` to
``x * scale`` (per axis; of the pixels kept, where a halving drops an odd last row or column).
The checkpoint files the network is loaded from are :mod:`oetr.model.checkpoint`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class PreparedImage:
    """A network input made from one image.

    Attributes:
        tensor: ``[3, H', W']`` float32 normalised RGB, padded to a multiple of the stride.
        mask: ``[H', W']`` bool, True on image pixels, or ``None`` when nothing was padded.
        scale: ``(sx, sy)`` resized / original pixels per axis.
        size: ``(W, H)`` of the original image.
    """

    tensor: torch.Tensor
    mask: torch.Tensor | None
    scale: tuple[float, float]
    size: tuple[int, int]

    def to_original(self, boxes: np.ndarray) -> np.ndarray:
        """``(..., 4)`` xyxy boxes in network-input pixels -> original pixels, clipped to the image."""
        sx, sy = self.scale
        w, h = self.size
        boxes = np.asarray(boxes, dtype=np.float64) / np.array([sx, sy, sx, sy])
        return np.clip(boxes, 0.0, np.array([w, h, w, h], dtype=np.float64))


@contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Run the block with ``threads`` intra-op threads (``None``: leave torch's setting as it is).

    Small networks between matching calls are fastest with one thread when the cores are busy: with
    two on a busy 2-core machine, OpenMP threads wait for each other and a 20 ms forward can take
    seconds (``bench/guided.py`` measures it).
    """
    if threads is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def to_rgb(image: np.ndarray, color: str = "rgb") -> np.ndarray:
    """Check an image and return it as ``(H, W, 3)`` uint8 RGB (see the module docstring).

    Raises:
        TypeError: not a numpy array, or not ``uint8``.
        ValueError: an unknown ``color``, or a shape that is not an image.
    """
    return _as_rgb(_checked(image, color), color)


def resized_rgb(image: np.ndarray, long_side: int, color: str = "rgb") -> tuple[np.ndarray, tuple[float, float]]:
    """:func:`to_rgb` of the image resized by :func:`resize_long_side`, and its scale. The image is resized in
    its own channels and only the resized one converted: from a 12-megapixel BGR photo, a copy of a small
    image instead of one of the photo (the two orders give the same pixels).

    Raises:
        TypeError, ValueError: as :func:`to_rgb`.
    """
    small, scale = resize_long_side(_checked(image, color), long_side)
    return _as_rgb(small.reshape(*small.shape[:2], -1), color), scale  # OpenCV drops a single channel


def _checked(image: np.ndarray, color: str) -> np.ndarray:
    """The image as ``(H, W, C)``, ``C`` 1, 3 or 4, once checked (errors of :func:`to_rgb`)."""
    if color not in ("rgb", "bgr"):
        raise ValueError(f"color must be 'rgb' or 'bgr', got {color!r}")
    if not isinstance(image, np.ndarray):
        raise TypeError(f"an image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise TypeError(f"an image must be uint8 (0..255), got {image.dtype}; convert it first")
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise ValueError(f"an image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got shape {image.shape}")
    return image


def _as_rgb(image: np.ndarray, color: str) -> np.ndarray:
    """A checked ``(H, W, C)`` image as contiguous ``(H, W, 3)`` RGB: grey replicated, alpha dropped."""
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    image = image[..., :3]
    return np.ascontiguousarray(image[..., ::-1] if color == "bgr" else image)


def resized_size(size: tuple[int, int], long_side: int) -> tuple[int, int]:
    """``(W', H')`` px of a ``(W, H)`` px image resized by :func:`resize_long_side` to ``long_side`` px."""
    w, h = size
    s = long_side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def resize_long_side(rgb: np.ndarray, long_side: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Resize so that the long side is ``long_side`` px, keeping the aspect ratio.

    Returns the image and ``(sx, sy)``, resized / original pixels per axis. Area averaging when shrinking
    (no aliasing), bilinear when enlarging. OpenCV's area resize is exact and fast for whole factors only:
    its general path takes 40 ms on a 12-megapixel photo, its 2x one 8 ms for all the halvings. So other
    factors of two or more first halve the image (means of 2x2 pixels) while it stays at least twice the
    size asked and its sides are even: a slightly wider averaging window, as free of aliasing. An odd side
    of the full image first loses its last pixel; the scale is then that of the pixels kept, so that a
    coordinate ``x`` maps to ``x * scale`` in every case.
    """
    h, w = rgb.shape[:2]
    s = long_side / max(h, w)
    new_w, new_h = resized_size((w, h), long_side)
    if (new_w, new_h) == (w, h):
        return rgb, (1.0, 1.0)
    if s > 1:
        return cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LINEAR), (new_w / w, new_h / h)
    if (w % new_w or h % new_h) and w >= 2 * new_w and h >= 2 * new_h:  # not a whole factor on both axes
        rgb = rgb[: h // 2 * 2, : w // 2 * 2]
        h, w = rgb.shape[:2]
        half_h, half_w = h // 2, w // 2
        while half_w >= new_w and half_h >= new_h:
            rgb = cv2.resize(rgb, (half_w, half_h), interpolation=cv2.INTER_AREA)
            if half_h % 2 or half_w % 2:
                break
            half_h, half_w = half_h // 2, half_w // 2
    if rgb.shape[:2] != (new_h, new_w):
        rgb = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_AREA)
    return rgb, (new_w / w, new_h / h)


def normalize_image(rgb: np.ndarray) -> torch.Tensor:
    """``(H, W, 3)`` uint8 RGB -> ``[3, H, W]`` float32, ImageNet mean/std normalised."""
    x = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float().div_(255)  # contiguous: fast
    mean, std = torch.tensor(IMAGENET_MEAN)[:, None, None], torch.tensor(IMAGENET_STD)[:, None, None]
    return x.sub_(mean).div_(std)


def pad_batch(images: list[torch.Tensor], multiple: int = 32) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Stack ``[C, H_i, W_i]`` tensors into ``[B, C, H, W]``, zero-padded at the bottom and right.

    ``H, W`` are the largest sizes rounded up to ``multiple``. Returns the batch and its
    ``[B, H, W]`` mask (True on image pixels), or ``None`` for the mask when nothing is padded.
    """
    h = -(-max(x.shape[-2] for x in images) // multiple) * multiple
    w = -(-max(x.shape[-1] for x in images) // multiple) * multiple
    batch = images[0].new_zeros(len(images), images[0].shape[0], h, w)
    mask = torch.zeros(len(images), h, w, dtype=torch.bool, device=images[0].device)
    for i, x in enumerate(images):
        batch[i, :, : x.shape[-2], : x.shape[-1]] = x
        mask[i, : x.shape[-2], : x.shape[-1]] = True
    return batch, None if bool(mask.all()) else mask


def prepare_image(
    image: np.ndarray, long_side: int, multiple: int, color: str = "rgb", pad: bool = True
) -> PreparedImage:
    """Check, convert, resize, normalise and pad one image for the network: :func:`network_rgb`, then
    :func:`prepare_rgb`.

    ``pad=False`` leaves the image at its resized size (``mask`` None): the network takes any size of at
    least ``multiple`` pixels a side, and a padded image gives exactly the boxes of the unpadded one, so
    padding only matters for batching images of other sizes.

    Raises:
        TypeError, ValueError: see :func:`network_rgb`.
    """
    return prepare_rgb(*network_rgb(image, long_side, multiple, color), multiple, pad)


def network_rgb(
    image: np.ndarray, long_side: int, multiple: int, color: str = "rgb"
) -> tuple[np.ndarray, tuple[float, float], tuple[int, int]]:
    """Check, convert and resize one image for the network: its ``(h, w, 3)`` uint8 RGB at the network's
    size, the scale ``(sx, sy)`` and the original size ``(W, H)``. Numpy and OpenCV only (no torch), so it
    may run in another thread.

    Raises:
        TypeError, ValueError: see :func:`to_rgb`; ValueError also for an image whose short side is
        under ``multiple`` px, before or after resizing (too small or too elongated to see).
    """
    h, w = _checked(image, color).shape[:2]
    check_network_size((w, h), long_side, multiple)
    rgb, scale = resized_rgb(image, long_side, color)
    return rgb, scale, (w, h)


def check_network_size(size: tuple[int, int], long_side: int, multiple: int) -> None:
    """Raise ValueError for a ``(W, H)`` px image that :func:`network_rgb` refuses: a short side under
    ``multiple`` px, before or after resizing to ``long_side`` px. From the size alone, so that a reader may
    check an image file's header before decoding it."""
    w, h = size
    if min(w, h) < multiple:
        raise ValueError(f"image is {w}x{h}: both sides must be at least the network stride ({multiple} px)")
    if min(resized_size(size, long_side)) < multiple:
        raise ValueError(
            f"image is {w}x{h}: resized to a long side of {long_side} px its short side falls under "
            f"{multiple} px; use a larger long side"
        )


def prepare_rgb(
    rgb: np.ndarray, scale: tuple[float, float], size: tuple[int, int], multiple: int, pad: bool = True
) -> PreparedImage:
    """Normalise (and with ``pad``, pad) what :func:`network_rgb` returns into a :class:`PreparedImage`."""
    if not pad:
        return PreparedImage(normalize_image(rgb), None, scale, size)
    tensor, mask = pad_batch([normalize_image(rgb)], multiple)
    return PreparedImage(tensor[0], None if mask is None else mask[0], scale, size)

"""Overlap-guided matching (paper, Inference): crop both images to their overlap boxes, resize the
crops so that the two overlaps have the same scale, match, and map the keypoints back.

The resize rule. Plain matching resizes each image so that its long side is ``long_side`` (the
"origin image resize ratio" ``s_i``; ``long_side=None`` keeps the native resolution, ``s_i = 1``).
Guided matching keeps ``s_i`` for the image whose overlap is the larger one after that resize and
multiplies the other image's ratio by the overlap scale ratio, so that both overlaps get the same
size: the paper's "resized ratio is the product of the origin image resize ratio and overlap scale
ratio". The overlap scale is measured as ``sqrt(box area)``: for boxes of equal aspect ratio it is
the ratio of Eq. 5 (:func:`oetr.geometry.boxes.scale_ratio`), and otherwise it is the one uniform factor that
makes Eq. 5 of the two resized boxes smallest (both axes then disagree by the same factor). With a
``long_side``, neither crop may end up longer than it: if one would, both shrink by the same factor.
So no crop is longer than a plain input, and a guided pair usually holds fewer pixels than the plain
pair (the larger overlap keeps the plain resolution and is only part of its image).

The crop of box ``[x0, y0, x1, y1]`` is the window of whole pixels covering it, ``floor(x0) ..
ceil(x1)``; a window of ``w x h`` pixels resized to ``w' x h'`` pixels has per-axis factors ``w' / w``
and ``h' / h``. In COLMAP's pixel convention (which OpenCV's resize follows: pixel centres map to
pixel centres) a crop point ``p`` lies at ``p / (w' / w, h' / h) + (x0, y0)`` in the original image,
exactly (see :class:`Window`; tested by resampling an image of its own pixel coordinates).

Margin: an *estimated* box (a network's, a first matching pass's) is never exact, and a box that cuts
off part of the overlap costs the matches there, while one a little too large costs almost nothing.
``box_margin`` widens each box by that fraction of its width and height on every side (clipped to the
image) before cropping; a box that then covers its whole image is matched whole, as it should be.
Ground-truth boxes need none.

Fallback: boxes that are missing, not finite, outside the image or thinner than ``min_box_side``
pixels give the plain result instead; so does a guided match with fewer than ``min_matches``
matches, when plain matching finds more. :attr:`PairMatches.path` records which happened. These
rules only catch guidance that finds (almost) nothing; :func:`oetr.guidance.check.checked_match`
decides per pair whether guidance verifiably beats plain matching, which is what the commands use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import ArrayLike

from oetr.geometry.boxes import box_area, clip_boxes
from oetr.matchers import Matcher, Matches

PLAIN = "plain"
GUIDED = "guided"
FALLBACK_DEGENERATE = "fallback-degenerate-box"
FALLBACK_FEW_MATCHES = "fallback-few-matches"


@dataclass(frozen=True)
class Window:
    """The pixels ``[x0, x0 + width) x [y0, y0 + height)`` of an image, resized to ``out_width x out_height``."""

    x0: int
    y0: int
    width: int
    height: int
    out_width: int
    out_height: int

    @classmethod
    def whole(cls, width: int, height: int, long_side: int | None = None) -> Window:
        """The whole image, resized to ``long_side`` on its long side (kept as is when ``None``)."""
        return cls(0, 0, width, height, width, height).rescaled(resize_ratio(width, height, long_side))

    def rescaled(self, ratio: float) -> Window:
        """The same pixels, resized by ``ratio`` (rounded to whole output pixels, at least one)."""
        out_w, out_h = max(1, round(self.width * ratio)), max(1, round(self.height * ratio))
        return Window(self.x0, self.y0, self.width, self.height, out_w, out_h)

    @property
    def scale(self) -> np.ndarray:
        """``(2,)`` per-axis resize factors ``(out_width / width, out_height / height)``."""
        return np.array([self.out_width / self.width, self.out_height / self.height])

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The window's pixels of ``image`` ``(H, W, ...)``, resized (area averaging when shrinking)."""
        crop = image[self.y0 : self.y0 + self.height, self.x0 : self.x0 + self.width]
        if (self.out_width, self.out_height) == (self.width, self.height):
            return np.ascontiguousarray(crop)
        shrink = self.out_width < self.width or self.out_height < self.height
        interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        return cv2.resize(crop, (self.out_width, self.out_height), interpolation=interpolation)

    def holds(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: which of ``(N, 2)`` original image pixels lie in the window's pixels."""
        x, y = xy[:, 0], xy[:, 1]
        return (x >= self.x0) & (x < self.x0 + self.width) & (y >= self.y0) & (y < self.y0 + self.height)

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """``(N, 2)`` window (resized) pixels -> original image pixels, both in COLMAP's convention."""
        return xy / self.scale + (self.x0, self.y0)

    def from_image(self, xy: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_image`."""
        return (xy - (self.x0, self.y0)) * self.scale


@dataclass
class PairMatches:
    """The result of :func:`match_pair`.

    Attributes:
        matches: keypoints and matches, keypoints in the original images' pixels.
        path: ``"plain"`` (no boxes), ``"guided"``, ``"fallback-degenerate-box"`` or ``"fallback-few-matches"``;
            with a guidance check also those of :data:`oetr.guidance.check.CHECKED_PATHS`.
        windows: what the matcher saw of each image (its crop and resize).
        reason: why that path was taken, in words (with the counts it was decided on).
        verified: with a guidance check, what it found in each result it computed (``"plain"``, and
            ``"guided"`` when the crops were matched): ``{"inliers": n, "cells": n}``
            (:class:`oetr.guidance.check.Verified`); ``None`` without a check.
    """

    matches: Matches
    path: str
    windows: tuple[Window, Window]
    reason: str = ""
    verified: dict[str, dict[str, int]] | None = None


def resize_ratio(width: int, height: int, long_side: int | None) -> float:
    """The plain resize ratio: ``long_side / max(width, height)``, 1 when ``long_side`` is ``None``."""
    return 1.0 if long_side is None else long_side / max(width, height)


def box_window(box: ArrayLike | None, width: int, height: int, min_side: float = 8.0) -> Window | None:
    """The window of whole pixels covering ``box`` (xyxy) clipped to the image, not resized; ``None``
    when the box is missing, not finite, or thinner than ``min_side`` pixels inside the image."""
    if box is None:
        return None
    box = np.asarray(box, np.float64)
    if box.shape != (4,) or not np.isfinite(box).all():
        return None
    x0, y0, x1, y1 = clip_boxes(box, width, height)
    if x1 - x0 < min_side or y1 - y0 < min_side:
        return None
    left, top = math.floor(x0), math.floor(y0)
    right, bottom = math.ceil(x1), math.ceil(y1)
    return Window(left, top, right - left, bottom - top, right - left, bottom - top)


def widen_box(box: ArrayLike | None, margin: float, width: int, height: int) -> np.ndarray | None:
    """``(4,)`` xyxy box widened by ``margin`` times its width and height on every side, clipped to the
    ``width x height`` image; ``None``, non-finite boxes and ``margin = 0`` pass through unchanged."""
    if box is None or margin == 0:
        return box
    box = np.asarray(box, np.float64)
    if box.shape != (4,) or not np.isfinite(box).all():
        return box
    w, h = box[2] - box[0], box[3] - box[1]
    return clip_boxes(box + margin * np.array([-w, -h, w, h]), width, height)


def image_size(image: np.ndarray) -> tuple[int, int]:
    """``(W, H)`` of an ``(H, W, ...)`` image."""
    return image.shape[1], image.shape[0]


def whole_windows(image0: np.ndarray, image1: np.ndarray, long_side: int | None) -> tuple[Window, Window]:
    """Plain matching's windows: both whole images, each resized to ``long_side`` (``None``: native)."""
    return Window.whole(*image_size(image0), long_side), Window.whole(*image_size(image1), long_side)


def plan_windows(
    size0: tuple[int, int],
    size1: tuple[int, int],
    box0: ArrayLike | None,
    box1: ArrayLike | None,
    long_side: int | None = None,
    min_box_side: float = 8.0,
    margin: float = 0.0,
) -> tuple[Window, Window] | None:
    """Crops and resizes of guided matching (the rule in the module docstring), or ``None`` for a
    degenerate box.

    Args:
        size0, size1: ``(W, H)`` of the images; box0, box1: ``(4,)`` xyxy overlap boxes in their pixels.
        long_side: plain matching's long side (``None``: native resolution), also the crops' limit.
        min_box_side: boxes thinner than this (pixels) are degenerate.
        margin: the boxes are widened by this fraction of their size first (:func:`widen_box`).
    """
    box0, box1 = widen_box(box0, margin, *size0), widen_box(box1, margin, *size1)
    windows = box_window(box0, *size0, min_box_side), box_window(box1, *size1, min_box_side)
    if windows[0] is None or windows[1] is None:
        return None
    # Overlap linear sizes after the plain resize.
    s0, s1 = resize_ratio(*size0, long_side), resize_ratio(*size1, long_side)
    a0 = s0 * math.sqrt(box_area(clip_boxes(np.asarray(box0, np.float64), *size0)))
    a1 = s1 * math.sqrt(box_area(clip_boxes(np.asarray(box1, np.float64), *size1)))
    r0, r1 = (s0, s1 * a0 / a1) if a0 >= a1 else (s0 * a1 / a0, s1)
    if long_side is not None:
        longest = max(r0 * max(windows[0].width, windows[0].height), r1 * max(windows[1].width, windows[1].height))
        shrink = min(1.0, long_side / longest)
        r0, r1 = r0 * shrink, r1 * shrink
    return windows[0].rescaled(r0), windows[1].rescaled(r1)


@runtime_checkable
class WindowMatcher(Protocol):
    """A matcher that matches windows of two images itself, without cropping them (e.g. on keypoints
    detected once per image, :class:`oetr.guidance.shared_keypoints.PairOfImages`)."""

    def match_windows(self, image0: np.ndarray, image1: np.ndarray, windows: tuple[Window, Window]) -> Matches:
        """Matches of the windows' content, keypoints in the original images' pixels."""
        ...


def match_windows(
    matcher: Matcher | WindowMatcher, image0: np.ndarray, image1: np.ndarray, windows: tuple[Window, Window]
) -> Matches:
    """Match the two windows and return keypoints in the original images' pixels: a
    :class:`WindowMatcher` matches them itself, any other matcher the cropped and resized windows
    (descriptors and detection scores, when it gives them, are then those of the crops)."""
    if isinstance(matcher, WindowMatcher):
        return matcher.match_windows(image0, image1, windows)
    m = matcher.match(windows[0].apply(image0), windows[1].apply(image1))
    return replace(m, kpts0=windows[0].to_image(m.kpts0), kpts1=windows[1].to_image(m.kpts1))


def match_pair(
    matcher: Matcher | WindowMatcher,
    image0: np.ndarray,
    image1: np.ndarray,
    box0: ArrayLike | None = None,
    box1: ArrayLike | None = None,
    *,
    long_side: int | None = None,
    min_matches: int = 20,
    min_box_side: float = 8.0,
    box_margin: float = 0.0,
) -> PairMatches:
    """Match two RGB uint8 images ``(H, W, 3)``, guided by their overlap boxes when given.

    Args:
        matcher: any :class:`~oetr.matchers.Matcher` (it sees the crops), or a :class:`WindowMatcher`.
        box0, box1: ``(4,)`` xyxy overlap boxes in the images' pixels, or ``None`` for plain matching.
        long_side: plain matching resizes each image to this long side (``None``: native size);
            guided crops are limited to it.
        min_matches: a guided result with fewer matches falls back to plain matching (kept if
            plain matching does not find more).
        min_box_side: boxes thinner than this (pixels) are degenerate and fall back to plain matching.
        box_margin: widen the boxes by this fraction of their size on every side first (for estimated
            boxes; see the module docstring).
    """
    plain = whole_windows(image0, image1, long_side)
    if box0 is None and box1 is None:
        return PairMatches(match_windows(matcher, image0, image1, plain), PLAIN, plain, "no boxes")
    guided = plan_windows(image_size(image0), image_size(image1), box0, box1, long_side, min_box_side, box_margin)
    if guided is None:
        plain_matches = match_windows(matcher, image0, image1, plain)
        return PairMatches(plain_matches, FALLBACK_DEGENERATE, plain, "missing or degenerate box")
    matches = match_windows(matcher, image0, image1, guided)
    if len(matches) < min_matches:
        plain_matches = match_windows(matcher, image0, image1, plain)
        if len(plain_matches) > len(matches):
            reason = f"guided {len(matches)} matches (< {min_matches}), plain {len(plain_matches)}"
            return PairMatches(plain_matches, FALLBACK_FEW_MATCHES, plain, reason)
    return PairMatches(matches, GUIDED, guided, "boxes given")

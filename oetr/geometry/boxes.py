"""Axis-aligned boxes: conversions, IoU/GIoU, and the overlap scale ratio of the paper (Eq. 5).

Boxes are ``[x0, y0, x1, y1]`` (xyxy) in pixels with COLMAP's convention: ``(0, 0)`` is the top-left
corner of the top-left pixel, so a box covering pixels ``u0..u1`` (inclusive) is
``[u0, v0, u1 + 1, v1 + 1]`` and its width is a pixel count. Every function takes numpy arrays or
torch tensors of shape ``(..., 4)`` and works elementwise over the leading dimensions (pairs of
boxes, not all-vs-all), returning the same kind of array.
"""

from __future__ import annotations

import math

import numpy as np

# Strata of the overlap scale ratio used in the paper's Table 2.
SCALE_STRATA = ((1.0, 2.0), (2.0, 3.0), (3.0, 4.0), (4.0, math.inf))


def _is_numpy(x) -> bool:
    return isinstance(x, np.ndarray | np.generic | float | int)


def _maximum(a, b):
    return np.maximum(a, b) if _is_numpy(a) else a.maximum(b)


def _minimum(a, b):
    return np.minimum(a, b) if _is_numpy(a) else a.minimum(b)


def _clamp_min(a, v: float):
    return np.maximum(a, v) if _is_numpy(a) else a.clamp_min(v)


def _clamp(a, lo: float, hi: float):
    return np.clip(a, lo, hi) if _is_numpy(a) else a.clamp(lo, hi)


def _stack(items):
    if _is_numpy(items[0]):
        return np.stack(items, axis=-1)
    import torch

    return torch.stack(items, dim=-1)


def box_size(boxes):
    """``(..., 2)`` width and height, clamped at 0."""
    return _stack([_clamp_min(boxes[..., 2] - boxes[..., 0], 0.0), _clamp_min(boxes[..., 3] - boxes[..., 1], 0.0)])


def box_area(boxes):
    """``(...)`` area in square pixels (0 for empty or inverted boxes)."""
    size = box_size(boxes)
    return size[..., 0] * size[..., 1]


def box_center(boxes):
    """``(..., 2)`` centre ``(x, y)``."""
    return _stack([(boxes[..., 0] + boxes[..., 2]) / 2, (boxes[..., 1] + boxes[..., 3]) / 2])


def xyxy_to_cxcywh(boxes):
    """``[x0, y0, x1, y1]`` -> ``[cx, cy, w, h]``."""
    return _stack(
        [
            (boxes[..., 0] + boxes[..., 2]) / 2,
            (boxes[..., 1] + boxes[..., 3]) / 2,
            boxes[..., 2] - boxes[..., 0],
            boxes[..., 3] - boxes[..., 1],
        ]
    )


def cxcywh_to_xyxy(boxes):
    """``[cx, cy, w, h]`` -> ``[x0, y0, x1, y1]``."""
    cx, cy, w, h = boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 3]
    return _stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def intersection(a, b):
    """``(..., 4)`` intersection box (inverted, i.e. empty, when ``a`` and ``b`` are disjoint)."""
    return _stack(
        [
            _maximum(a[..., 0], b[..., 0]),
            _maximum(a[..., 1], b[..., 1]),
            _minimum(a[..., 2], b[..., 2]),
            _minimum(a[..., 3], b[..., 3]),
        ]
    )


def box_iou(a, b, eps: float = 1e-12):
    """``(...)`` intersection over union of corresponding boxes; 0 when both are empty."""
    inter = box_area(intersection(a, b))
    union = box_area(a) + box_area(b) - inter
    return inter / _clamp_min(union, eps)


def generalized_box_iou(a, b, eps: float = 1e-12):
    """``(...)`` GIoU (Rezatofighi et al. 2019): IoU minus the share of the enclosing box not in the union.

    In ``[-1, 1]``; equal boxes give 1, far-apart small boxes tend to -1.
    """
    inter = box_area(intersection(a, b))
    union = box_area(a) + box_area(b) - inter
    iou = inter / _clamp_min(union, eps)
    enclosing = _stack(
        [
            _minimum(a[..., 0], b[..., 0]),
            _minimum(a[..., 1], b[..., 1]),
            _maximum(a[..., 2], b[..., 2]),
            _maximum(a[..., 3], b[..., 3]),
        ]
    )
    hull = box_area(enclosing)
    return iou - (hull - union) / _clamp_min(hull, eps)


def scale_ratio(box0, box1):
    """Overlap scale ratio of paper Eq. 5: ``max(w0/w1, w1/w0, h0/h1, h1/h0)`` (>= 1).

    ``inf`` when a box has zero width or height (numpy), or a very large value (torch, eps-guarded).
    """
    s0, s1 = box_size(box0), box_size(box1)
    if _is_numpy(s0):
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.stack(
                [s0[..., 0] / s1[..., 0], s1[..., 0] / s0[..., 0], s0[..., 1] / s1[..., 1], s1[..., 1] / s0[..., 1]]
            )
        r = np.where(np.isnan(r), np.inf, r)
        degenerate = (s0 <= 0).any(-1) | (s1 <= 0).any(-1)
        return np.where(degenerate, np.inf, r.max(0))
    s0, s1 = s0.clamp_min(1e-9), s1.clamp_min(1e-9)
    return _stack(
        [s0[..., 0] / s1[..., 0], s1[..., 0] / s0[..., 0], s0[..., 1] / s1[..., 1], s1[..., 1] / s0[..., 1]]
    ).amax(-1)


def scale_stratum(ratio: float) -> str:
    """The Table-2 stratum label of a scale ratio: ``"[1,2)"``, ``"[2,3)"``, ``"[3,4)"`` or ``"[4,inf)"``."""
    for lo, hi in SCALE_STRATA:
        if lo <= ratio < hi:
            return f"[{lo:g},{'inf' if math.isinf(hi) else f'{hi:g}'})"
    if ratio < 1:
        raise ValueError(f"a scale ratio is >= 1 by definition, got {ratio}")
    return "[4,inf)"  # ratio == inf (degenerate box)


SCALE_STRATUM_NAMES = tuple(scale_stratum(lo) for lo, _ in SCALE_STRATA)  # "[1,2)", ..., "[4,inf)"


def normalize_boxes(boxes, width, height):
    """Pixels -> fractions of the image size (``[0, 1]`` inside the image)."""
    return _stack([boxes[..., 0] / width, boxes[..., 1] / height, boxes[..., 2] / width, boxes[..., 3] / height])


def clip_boxes(boxes, width, height):
    """Clip to the image rectangle ``[0, W] x [0, H]``."""
    return _stack(
        [
            _clamp(boxes[..., 0], 0.0, width),
            _clamp(boxes[..., 1], 0.0, height),
            _clamp(boxes[..., 2], 0.0, width),
            _clamp(boxes[..., 3], 0.0, height),
        ]
    )


RECALL_THRESHOLDS = (0.5, 0.75, 0.9)


def box_metrics(pred: np.ndarray, gt: np.ndarray, thresholds=RECALL_THRESHOLDS) -> dict[str, float]:
    """How well ``(N, 4)`` predicted boxes match ``(N, 4)`` ground-truth boxes (numpy).

    Returns ``iou`` (mean IoU), ``recall@t`` (share of boxes with IoU >= t) and ``oiou`` (overall
    IoU: total intersection area / total union area, so that large boxes weigh more); NaN for
    ``N = 0``.
    """
    pred, gt = np.asarray(pred, np.float64).reshape(-1, 4), np.asarray(gt, np.float64).reshape(-1, 4)
    if not len(gt):
        return {"iou": math.nan, **{f"recall@{t}": math.nan for t in thresholds}, "oiou": math.nan}
    iou = box_iou(pred, gt)
    inter = box_area(intersection(pred, gt))
    union = box_area(pred) + box_area(gt) - inter
    return {
        "iou": float(iou.mean()),
        **{f"recall@{t}": float((iou >= t).mean()) for t in thresholds},
        "oiou": float(inter.sum() / max(union.sum(), 1e-12)),
    }

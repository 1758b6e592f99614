"""Box utilities against hand-computed values, in numpy and torch alike."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from oetr.geometry.boxes import (
    box_area,
    box_center,
    box_iou,
    clip_boxes,
    cxcywh_to_xyxy,
    generalized_box_iou,
    normalize_boxes,
    scale_ratio,
    scale_stratum,
    xyxy_to_cxcywh,
)

A = [0.0, 0.0, 4.0, 2.0]  # area 8
B = [2.0, 1.0, 6.0, 5.0]  # area 16; intersection [2, 1, 4, 2] = 2; union 22; hull [0, 0, 6, 5] = 30


@pytest.fixture(params=["numpy", "torch"])
def arr(request):
    return np.array if request.param == "numpy" else (lambda x: torch.tensor(x, dtype=torch.float64))


def _f(x):
    return np.asarray(x.detach() if isinstance(x, torch.Tensor) else x, dtype=float)


def test_area_center_and_conversions(arr):
    boxes = arr([A, B])
    np.testing.assert_allclose(_f(box_area(boxes)), [8, 16])
    np.testing.assert_allclose(_f(box_center(boxes)), [[2, 1], [4, 3]])
    np.testing.assert_allclose(_f(xyxy_to_cxcywh(boxes)), [[2, 1, 4, 2], [4, 3, 4, 4]])
    np.testing.assert_allclose(_f(cxcywh_to_xyxy(xyxy_to_cxcywh(boxes))), [A, B])
    assert _f(box_area(arr([3.0, 3.0, 1.0, 5.0]))) == 0  # inverted box: empty


def test_iou_and_giou_by_hand(arr):
    a, b = arr(A), arr(B)
    assert _f(box_iou(a, b)) == pytest.approx(2 / 22)
    assert _f(generalized_box_iou(a, b)) == pytest.approx(2 / 22 - (30 - 22) / 30)
    assert _f(box_iou(a, a)) == pytest.approx(1) and _f(generalized_box_iou(a, a)) == pytest.approx(1)
    far = arr([100.0, 100.0, 101.0, 101.0])
    # Disjoint: IoU 0; GIoU = -(hull - union) / hull with hull 101*101, union 9.
    assert _f(box_iou(a, far)) == 0
    assert _f(generalized_box_iou(a, far)) == pytest.approx(-(101 * 101 - 9) / (101 * 101))


def test_scale_ratio_eq5(arr):
    # w 4 vs 4, h 2 vs 4 -> max(1, 1, 2, 0.5) = 2
    assert _f(scale_ratio(arr(A), arr(B))) == pytest.approx(2)
    assert _f(scale_ratio(arr(B), arr(A))) == pytest.approx(2)  # symmetric
    small = arr([0.0, 0.0, 1.0, 1.5])
    assert _f(scale_ratio(arr(B), small)) == pytest.approx(4)  # w 4 / 1


def test_scale_ratio_of_degenerate_boxes_is_infinite():
    assert scale_ratio(np.array(A), np.array([1.0, 1.0, 1.0, 3.0])) == math.inf
    assert float(scale_ratio(torch.tensor(A), torch.tensor([1.0, 1.0, 1.0, 3.0]))) > 1e6


def test_scale_strata():
    assert [scale_stratum(r) for r in (1.0, 1.99, 2.0, 3.5, 4.0, 17.0, math.inf)] == [
        "[1,2)",
        "[1,2)",
        "[2,3)",
        "[3,4)",
        "[4,inf)",
        "[4,inf)",
        "[4,inf)",
    ]
    with pytest.raises(ValueError):
        scale_stratum(0.5)


def test_normalize_and_clip(arr):
    np.testing.assert_allclose(_f(normalize_boxes(arr(B), 8, 10)), [0.25, 0.1, 0.75, 0.5])
    np.testing.assert_allclose(_f(clip_boxes(arr([-3.0, 2.0, 9.0, 12.0]), 8, 10)), [0, 2, 8, 10])


def test_giou_gradient_flows():
    a = torch.tensor([[0.0, 0.0, 4.0, 2.0]], requires_grad=True)
    (1 - generalized_box_iou(a, torch.tensor([B]))).sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0

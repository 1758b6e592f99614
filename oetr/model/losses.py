"""The OETR training loss (paper Eq. 4).

For each image ``i`` of a pair, with boxes normalised by that image's size (so every term is in
units of the image, whatever its resolution), summed over the two images and averaged over the
pairs with valid ground truth:

    L = w_con |c_i - c~_i|_1 + w_loc |c_i - c^_i|_1 + w_iou (1 - GIoU(b_i, b^_i)) + w_l1 |b_i - b^_i|_1

``c`` is a box's geometric centre (not the WS-centerness centre), ``b`` a box as
``(cx, cy, w, h)``; ``^`` marks the prediction and ``~`` the box made from the centre found with the
other image's query (and this image's sides): the symmetric centre-consistency term. ``|.|_1`` sums
over the coordinates. Default weights: consistency 1, centre 1, GIoU 0.5, L1 0.5 (paper).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from oetr.geometry.boxes import box_center, generalized_box_iou, normalize_boxes, xyxy_to_cxcywh
from oetr.model.heads import sides_to_xyxy


@dataclass(frozen=True)
class LossWeights:
    consistency: float = 1.0
    center: float = 1.0
    giou: float = 0.5
    l1: float = 0.5


def valid_boxes(boxes: torch.Tensor) -> torch.Tensor:
    """``[B]`` True where a ``[B, 4]`` xyxy box is finite with positive width and height."""
    return torch.isfinite(boxes).all(-1) & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])


class OETRLoss(torch.nn.Module):
    """Eq. 4 on the output of :class:`oetr.model.OETR`.

    ``forward(pred, box0, box1, valid=None) -> dict``:

    Args:
        pred: the network's output dict (uses ``center*``, ``center*_swapped``, ``sides*``, ``size*``).
        box0, box1: ``[B, 4]`` ground-truth xyxy boxes in network-input pixels.
        valid: ``[B]`` bool, pairs whose ground truth may be used (default: all). Pairs with a
            non-finite or empty box in either image are left out as well.
    Returns:
        ``total`` (scalar to minimise), the unweighted terms ``consistency``, ``center``, ``giou``
        and ``l1`` (each summed over both images, averaged over the valid pairs), and ``num_valid``.
        With no valid pair every value is 0 and ``total`` still carries a (zero) gradient.
    """

    def __init__(self, weights: LossWeights | None = None):
        super().__init__()
        self.weights = weights or LossWeights()

    def forward(self, pred: dict, box0: torch.Tensor, box1: torch.Tensor, valid: torch.Tensor | None = None):
        keep = valid_boxes(box0) & valid_boxes(box1)
        if valid is not None:
            keep &= valid.to(keep.device, torch.bool)
        terms = [self._image_terms(pred, i, gt, keep) for i, gt in enumerate((box0, box1))]
        weight = keep.float()
        count = weight.sum()
        losses = {name: sum((t[name] * weight).sum() for t in terms) / count.clamp_min(1) for name in terms[0]}
        w = self.weights
        losses["total"] = (
            w.consistency * losses["consistency"]
            + w.center * losses["center"]
            + w.giou * losses["giou"]
            + w.l1 * losses["l1"]
        )
        losses["num_valid"] = count.detach()
        return losses

    @staticmethod
    def _image_terms(pred: dict, i: int, gt: torch.Tensor, keep: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-pair ``[B]`` terms for image ``i``, all in normalised image units."""
        size, sides = pred[f"size{i}"], pred[f"sides{i}"]
        w, h = size[:, 0], size[:, 1]
        # Invalid ground truth is swapped for the whole image, so it cannot put NaNs into the graph.
        gt = torch.where(keep[:, None], gt.to(size), torch.cat([torch.zeros_like(size), size], dim=1))
        gt = normalize_boxes(gt, w, h)
        box = normalize_boxes(sides_to_xyxy(pred[f"center{i}"], sides, size), w, h)
        swapped = normalize_boxes(sides_to_xyxy(pred[f"center{i}_swapped"], sides, size), w, h)
        center = box_center(gt)
        return {
            "consistency": (box_center(swapped) - center).abs().sum(-1),
            "center": (box_center(box) - center).abs().sum(-1),
            "giou": 1 - generalized_box_iou(box, gt),
            "l1": (xyxy_to_cxcywh(box) - xyxy_to_cxcywh(gt)).abs().sum(-1),
        }

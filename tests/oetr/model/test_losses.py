"""The OETR loss (paper Eq. 4) against hand-computed values, masking and the no-valid-pair case."""

from __future__ import annotations

import math

import pytest
import torch

from oetr.model.losses import LossWeights, OETRLoss

# Image 0 is 200 x 100 px, image 1 is 100 x 100 px (non-square on purpose: boxes are normalised per axis).
SIZE0, SIZE1 = (200.0, 100.0), (100.0, 100.0)


def prediction(center0, sides0, swapped0, center1, sides1, swapped1, batch: int = 1) -> dict:
    """A network output dict with the given values (leaves that require grad), repeated ``batch`` times."""

    def leaf(values):
        return torch.tensor([values] * batch, dtype=torch.float32, requires_grad=True)

    return {
        "center0": leaf(center0),
        "sides0": leaf(sides0),
        "center0_swapped": leaf(swapped0),
        "size0": torch.tensor([SIZE0] * batch),
        "center1": leaf(center1),
        "sides1": leaf(sides1),
        "center1_swapped": leaf(swapped1),
        "size1": torch.tensor([SIZE1] * batch),
    }


# Ground truth: image 0 [0, 0, 100, 50] = [0, 0, .5, .5] normalised; image 1 [20, 30, 60, 90].
GT0, GT1 = [0.0, 0.0, 100.0, 50.0], [20.0, 30.0, 60.0, 90.0]
# Sides (t, l, b, r) reproducing those boxes around their centres: image 0 centre (50, 25) with
# t = b = 25 / 100, l = r = 50 / 200; image 1 centre (40, 60) with t = b = .3, l = r = .2.
EXACT0, EXACT1 = ((50.0, 25.0), (0.25, 0.25, 0.25, 0.25)), ((40.0, 60.0), (0.3, 0.2, 0.3, 0.2))


def test_a_perfect_prediction_costs_nothing():
    pred = prediction(EXACT0[0], EXACT0[1], EXACT0[0], EXACT1[0], EXACT1[1], EXACT1[0])
    losses = OETRLoss()(pred, torch.tensor([GT0]), torch.tensor([GT1]))
    for name in ("total", "consistency", "center", "giou", "l1"):
        assert losses[name].item() == pytest.approx(0.0, abs=1e-6), name
    assert losses["num_valid"] == 1


def test_consistency_is_zero_when_the_swapped_query_centres_give_the_truth():
    """Main centres off, swapped-query centres on the truth: only the consistency term vanishes."""
    pred = prediction((70.0, 35.0), EXACT0[1], EXACT0[0], (50.0, 50.0), EXACT1[1], EXACT1[0])
    losses = OETRLoss()(pred, torch.tensor([GT0]), torch.tensor([GT1]))
    assert losses["consistency"].item() == pytest.approx(0.0, abs=1e-6)
    assert losses["center"] > 0 and losses["giou"] > 0 and losses["l1"] > 0


def test_values_by_hand():
    # Image 0: predicted box [20, 0, 120, 50] -> [.1, 0, .6, .5]; truth [0, 0, .5, .5].
    #   centre term |(.35, .25) - (.25, .25)|_1 = .1;  L1 on (cx, cy, w, h) = .1
    #   IoU = .2 / .3 = 2/3, the hull [0, 0, .6, .5] is the union, so GIoU = 2/3 and the term 1/3.
    #   Swapped-query centre (90, 35) -> box [.2, .1, .7, .6], centre (.45, .35): consistency .3.
    # Image 1 exact: no cost. Both terms sum over the two images.
    pred = prediction((70.0, 25.0), EXACT0[1], (90.0, 35.0), EXACT1[0], EXACT1[1], EXACT1[0])
    losses = OETRLoss()(pred, torch.tensor([GT0]), torch.tensor([GT1]))
    assert losses["center"].item() == pytest.approx(0.1, abs=1e-6)
    assert losses["l1"].item() == pytest.approx(0.1, abs=1e-6)
    assert losses["giou"].item() == pytest.approx(1 / 3, abs=1e-6)
    assert losses["consistency"].item() == pytest.approx(0.3, abs=1e-6)
    assert losses["total"].item() == pytest.approx(1 * 0.3 + 1 * 0.1 + 0.5 / 3 + 0.5 * 0.1, abs=1e-6)

    weights = LossWeights(consistency=0.0, center=2.0, giou=0.0, l1=0.0)
    assert OETRLoss(weights)(pred, torch.tensor([GT0]), torch.tensor([GT1]))["total"].item() == pytest.approx(0.2)


def test_giou_of_disjoint_boxes_by_hand():
    # Image 1 predicted [60, 0, 100, 20] -> [.6, 0, 1, .2] against [.2, .3, .6, .9]: no intersection,
    # union .08 + .24 = .32, hull [.2, 0, 1, .9] = .72: GIoU = -(.72 - .32) / .72 = -5/9, term 14/9.
    pred = prediction(EXACT0[0], EXACT0[1], EXACT0[0], (80.0, 10.0), (0.1, 0.2, 0.1, 0.2), (80.0, 10.0))
    losses = OETRLoss()(pred, torch.tensor([GT0]), torch.tensor([GT1]))
    assert losses["giou"].item() == pytest.approx(14 / 9, abs=1e-6)


def test_pairs_without_valid_ground_truth_are_left_out():
    pred = prediction((70.0, 25.0), EXACT0[1], (90.0, 35.0), EXACT1[0], EXACT1[1], EXACT1[0], batch=4)
    single = OETRLoss()(
        prediction((70.0, 25.0), EXACT0[1], (90.0, 35.0), EXACT1[0], EXACT1[1], EXACT1[0]),
        torch.tensor([GT0]),
        torch.tensor([GT1]),
    )
    nan, empty = [math.nan] * 4, [10.0, 10.0, 10.0, 40.0]
    box0 = torch.tensor([GT0, nan, GT0, GT0])
    box1 = torch.tensor([GT1, GT1, empty, GT1])
    valid = torch.tensor([True, True, True, False])  # pair 1 has NaN, pair 2 an empty box, pair 3 is flagged
    losses = OETRLoss()(pred, box0, box1, valid)
    assert losses["num_valid"] == 1
    for name in ("total", "consistency", "center", "giou", "l1"):
        assert losses[name].item() == pytest.approx(single[name].item(), abs=1e-6), name
    losses["total"].backward()
    assert all(torch.isfinite(pred[k].grad).all() for k in ("center0", "sides0", "center0_swapped"))
    assert pred["center0"].grad[1:].abs().sum() == 0  # left-out pairs get no gradient


def test_a_batch_without_valid_ground_truth_gives_zero_loss_with_a_gradient():
    pred = prediction((70.0, 25.0), EXACT0[1], (90.0, 35.0), EXACT1[0], EXACT1[1], EXACT1[0], batch=2)
    box = torch.full((2, 4), math.nan)
    losses = OETRLoss()(pred, box, box)
    assert losses["num_valid"] == 0
    assert losses["total"].item() == 0.0 and losses["total"].requires_grad
    losses["total"].backward()
    for key in ("center0", "sides0", "center0_swapped", "center1", "sides1", "center1_swapped"):
        assert torch.equal(pred[key].grad, torch.zeros_like(pred[key])), key
    none_flagged = OETRLoss()(pred, torch.tensor([GT0] * 2), torch.tensor([GT1] * 2), torch.zeros(2, dtype=torch.bool))
    assert none_flagged["total"].item() == 0.0 and none_flagged["total"].requires_grad

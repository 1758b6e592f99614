"""bench/official_oetr.py: the official network's size and outputs, which bench/model.py's ratios rest on."""

from __future__ import annotations

import pytest
import torch
from official_checkpoint import bench_module


@pytest.fixture(scope="module")
def official():
    module = bench_module("official_oetr")
    torch.manual_seed(0)
    return module.OfficialOETR().eval()


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts_are_the_official_networks(official):
    assert count(official) == 44_453_933  # 44.45 M
    assert count(official.encoder) + count(official.decoder) == 6_309_888
    assert count(official.backbone.layer4) + count(official.backbone.fc) == 17_013_736  # never run
    assert official.pe.shape == (1, 256, 100, 100)  # the 10 MiB buffer, not a parameter
    assert "pe" not in official.state_dict()


def test_forward_gives_one_box_per_image_inside_it(official):
    image0, image1 = torch.rand(2, 64, 96, 3), torch.rand(2, 96, 128, 3)  # NHWC in [0, 1], stride-32 sizes
    with torch.no_grad():
        box0, box1 = official(image0, image1)
    assert box0.shape == box1.shape == (2, 4)
    for box, (height, width) in ((box0, (64, 96)), (box1, (96, 128))):
        assert torch.isfinite(box).all()
        assert (box >= 0).all() and (box[:, 0::2] <= width).all() and (box[:, 1::2] <= height).all()
        assert (box[:, 2:] >= box[:, :2]).all()

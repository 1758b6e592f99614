"""bench/official_oetr.py holds what the official forward holds: the memory ratios of bench/model.py rest on it."""

from __future__ import annotations

import pytest
import torch
from official_checkpoint import bench_module


@pytest.fixture(scope="module")
def official_oetr():
    module = bench_module("official_oetr")
    return module


def test_expected_peak_is_the_second_backbone_with_the_stage_inputs_held(official_oetr):
    # At 1216x912 the stride-2 stem output (64 x 456 x 608) and layer1's output and shortcut (256 x 228 x 304) are
    # the same size; the official code holds the stem output and the max-pool's through layer1, and the first
    # image's layer3 map (1024 x 57 x 76) through the second image's backbone.
    peak, alive = official_oetr.expected_peak(1216, 912)
    assert peak == 4 * (1024 * 57 * 76 + 4 * 64 * 456 * 608 + 64 * 228 * 304)
    assert set(alive) == {
        "image0 layer3.5",
        "image1 bn1 (layer0)",
        "image1 maxpool",
        "image1 layer1.0",
        "image1 layer1.0.downsample.0",
        "image1 layer1.0.downsample.1",
    }


@pytest.mark.slow
def test_rendition_allocates_at_least_what_the_official_code_holds(official_oetr):
    # A rendition that frees a stage input early, or finishes one image before the other's backbone, peaks below
    # the official code's tensors (the previous one: 66.7 MiB against 84.4 at 640x480). Above them only by op
    # scratch: at the peak a convolution's output in oneDNN's blocked layout, one stride-4 map.
    torch.manual_seed(0)
    model = official_oetr.OfficialOETR().eval()
    expected, _ = official_oetr.expected_peak(640, 480)
    forward, after_features = official_oetr.profiled_peaks(model, 640, 480)
    assert expected <= forward <= expected + 4 * 256 * 120 * 160
    assert after_features < expected / 4  # the transformer and the head: token maps at stride 32

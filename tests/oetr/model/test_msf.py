"""oetr/model/msf.py: the MSF's CPU weight layouts, and that the layout never changes what it computes."""

from __future__ import annotations

import torch

from oetr.model.msf import MultiScaleFeatures


def paper_msf() -> MultiScaleFeatures:
    torch.manual_seed(0)
    return MultiScaleFeatures(32, 32, kernels=(4, 8, 16), channels=(16, 8, 8)).eval()


def test_cpu_layouts_keep_only_the_large_kernels_in_the_default_layout():
    msf = paper_msf()
    msf.use_cpu_layouts()
    channels_last = [b.weight.is_contiguous(memory_format=torch.channels_last) for b in msf.branches]
    contiguous = [b.weight.is_contiguous() for b in msf.branches]
    assert channels_last == [True, True, False]
    assert contiguous == [False, False, True]


def test_every_layout_gives_the_same_features():
    msf = paper_msf()
    x = torch.randn(2, 32, 12, 10)
    extent = torch.tensor([[12, 10], [9, 7]])
    with torch.no_grad():
        expected, expected_extent = msf(x, extent)
        for layout in ("cpu", torch.channels_last, torch.contiguous_format):
            if layout == "cpu":
                msf.use_cpu_layouts()
            else:
                msf.to(memory_format=layout)
            y, e = msf(x, extent)
            torch.testing.assert_close(y, expected, rtol=1e-5, atol=1e-5)
            assert torch.equal(e, expected_extent)

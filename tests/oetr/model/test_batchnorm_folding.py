"""The inference copies of the ResNet trunk and XFeat with BatchNorm folded into their convolutions
(:mod:`oetr.model.folding`)."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from oetr.model import OETR
from oetr.model.backbone import ResNetTrunk
from oetr.model.folding import FoldsBatchNorms
from oetr.model.trunks import XFeatTrunk, unnormalize, unnormalized_grey


def trunk_with_statistics(seed: int = 0, **kwargs) -> ResNetTrunk:
    """A small trunk whose BatchNorms are not the identity (random statistics and affine parameters)."""
    torch.manual_seed(seed)
    return with_random_statistics(ResNetTrunk(width=16, blocks=(2, 1, 1), **kwargs))


def with_random_statistics(module: nn.Module) -> nn.Module:
    """``module`` with BatchNorms that are not the identity (random statistics and affine parameters, if any)."""
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.25, 4)
            if m.affine:
                nn.init.uniform_(m.weight, 0.5, 1.5)
                nn.init.uniform_(m.bias, -0.5, 0.5)
    return module.eval()


def test_the_folded_trunk_computes_the_same_features():
    trunk = trunk_with_statistics()
    x, extent = torch.randn(2, 3, 96, 128), torch.tensor([[96, 128], [70, 90]])
    with torch.no_grad():
        plain, plain_extent = trunk(x, extent)
    assert trunk._folded is None  # outside inference mode the trunk runs its own modules
    with torch.inference_mode():
        folded, folded_extent = trunk(x, extent)
    assert trunk._folded is not None
    assert torch.equal(folded_extent, plain_extent)
    torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-5 * plain.abs().max().item())
    copy = trunk.folded()
    assert not any(isinstance(m, nn.BatchNorm2d) for m in copy.modules())
    assert all(m.bias is not None for m in copy.modules() if isinstance(m, nn.Conv2d))


def test_the_folded_copy_is_kept_until_the_weights_change():
    trunk = trunk_with_statistics()
    first = trunk.folded()
    assert trunk.folded() is first
    trunk.load_state_dict(trunk_with_statistics(seed=1).state_dict())
    second = trunk.folded()
    assert second is not first
    torch.testing.assert_close(second.conv1.weight, trunk_with_statistics(seed=1).folded().conv1.weight)
    with torch.no_grad():
        trunk.layer2[0].bn3.running_var.mul_(2)  # a statistic alone changes
    assert trunk.folded() is not second
    trunk.to(memory_format=torch.channels_last)  # new storage
    third = trunk.folded()
    assert third.layer1[0].conv2.weight.is_contiguous(memory_format=torch.channels_last)
    optimiser = torch.optim.SGD(trunk.parameters(), lr=0.1)
    trunk.train()
    trunk(torch.randn(2, 3, 64, 64))[0].sum().backward()
    optimiser.step()
    assert trunk.eval().folded() is not third


def test_no_folding_while_batchnorm_trains():
    trunk = trunk_with_statistics().train()  # batch statistics: there is nothing fixed to fold
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        trunk(x)
    assert trunk._folded is None
    frozen = trunk_with_statistics(frozen_bn=True).train()  # running statistics even in train mode
    with torch.inference_mode():
        frozen(x)
    assert frozen._folded is not None


def test_the_folded_copy_is_not_part_of_the_model():
    model = OETR("small").eval()
    keys, count = set(model.state_dict()), sum(p.numel() for p in model.parameters())
    with torch.inference_mode():
        model(torch.randn(1, 3, 64, 96), torch.randn(1, 3, 64, 96))
    assert model.backbone._folded is not None
    assert set(model.state_dict()) == keys and sum(p.numel() for p in model.parameters()) == count


def test_weights_made_under_inference_mode_run_unfolded():
    with torch.inference_mode():
        trunk = trunk_with_statistics()  # inference tensors keep no version counter
        out, _ = trunk(torch.randn(1, 3, 64, 64))
    assert trunk._folded is None and out.shape == (1, 256, 4, 4)


def test_folded_xfeat_computes_the_same_descriptors():
    torch.manual_seed(0)
    trunk = with_random_statistics(XFeatTrunk())
    x, extent = torch.randn(2, 3, 96, 128), torch.tensor([[96, 128], [70, 90]])
    with torch.no_grad():
        plain, plain_extent = trunk(x, extent)
    assert trunk.net._folded is None
    with torch.inference_mode():
        folded, folded_extent = trunk(x, extent)
    assert trunk.net._folded is not None
    assert torch.equal(folded_extent, plain_extent)
    torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-5)
    copy = trunk.net.folded()
    assert not any(isinstance(m, nn.BatchNorm2d) for m in copy.modules())
    assert len(trunk.net.conv_batchnorm_pairs()) == 18  # XFeat's every 3x3 (and 1x1 BasicLayer) conv


def test_a_module_whose_batchnorms_were_fused_already_runs_as_it_is():
    torch.manual_seed(0)
    trunk = with_random_statistics(XFeatTrunk())
    x = torch.randn(1, 3, 64, 96)
    with torch.inference_mode():
        expected, _ = trunk(x)
    for parent, conv, bn in trunk.net.conv_batchnorm_pairs()[:3]:  # as torch.ao.quantization.fuse_modules does
        setattr(parent, conv, fuse_conv_bn_eval(getattr(parent, conv), getattr(parent, bn)))
        setattr(parent, bn, nn.Identity())
    with torch.inference_mode():
        torch.testing.assert_close(trunk(x)[0], expected, rtol=1e-5, atol=1e-5)


def test_grey_from_normalised_rgb_is_the_mean_of_the_unnormalised_channels():
    x = torch.randn(2, 3, 5, 7)
    torch.testing.assert_close(unnormalized_grey(x), unnormalize(x).mean(dim=1, keepdim=True))
    x = torch.tensor([0.485 / 0.229, 0.456 / 0.224, 0.406 / 0.225]).reshape(1, 3, 1, 1) * -1  # black: 0
    torch.testing.assert_close(unnormalized_grey(x), torch.zeros(1, 1, 1, 1), atol=1e-6, rtol=0)
    fast = unnormalized_grey(torch.randn(1, 3, 8, 8).contiguous(memory_format=torch.channels_last))
    assert fast.shape == (1, 1, 8, 8)


@pytest.mark.parametrize("preset", ["small", "paper", "lite"])
def test_predict_gives_the_boxes_of_the_unfolded_network(preset):
    torch.manual_seed(0)
    model = OETR(preset).eval()
    folding = model.backbone if isinstance(model.backbone, FoldsBatchNorms) else model.backbone.net
    with_random_statistics(folding)
    rng = torch.Generator().manual_seed(0)
    images = [torch.randint(0, 256, (96, 128, 3), generator=rng, dtype=torch.uint8).numpy() for _ in range(2)]
    folded = model.predict(*images)
    assert folding._folded is not None
    folding._foldable_key = lambda: None  # the trunk's own modules, as in training
    plain = model.predict(*images)
    for k in ("box0", "box1"):
        assert abs(folded[k] - plain[k]).max() < 1e-3


@pytest.mark.parametrize("size", [(1024, 1024), (1030, 1025), (1100, 1000)])
def test_large_inputs_run_in_bands_with_the_same_features(size):
    """Without gradients, an input of BANDED_PIXELS or more runs its stride-4 stages in bands
    (:meth:`ResNetTrunk.banded`): the same features (float rounding apart), any height, with or without folding."""
    from oetr.model.backbone import BANDED_PIXELS

    trunk = trunk_with_statistics()
    x = torch.randn(1, 3, *size)
    assert size[0] * size[1] >= BANDED_PIXELS
    blocks = [*trunk.layer1, *trunk.layer2, *trunk.layer3]
    with torch.no_grad():
        whole, _ = trunk._through(x, None, blocks)
        banded, extent = trunk(x)
    assert extent is None
    torch.testing.assert_close(banded, whole, rtol=1e-5, atol=1e-5)
    calls = []
    original = trunk.banded
    trunk.banded = lambda *args: calls.append(1) or original(*args)
    with torch.enable_grad():
        trunk(x)  # with gradients (training): never banded
    with torch.no_grad():
        trunk(x)
    assert calls == [1]

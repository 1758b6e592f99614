"""Pretrained weights from wheels really work: EfficientNet-Lite0 classifies photos, XFeat matches."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from matching_pairs import texture

from oetr.model.efficientnet import EfficientNetLite0, load_efficientnet_weights
from oetr.model.trunks import EfficientNetTrunk, XFeatTrunk
from oetr.model.xfeat import XFeatBackbone, load_xfeat_weights
from oetr.utils.wheels import wheel_weights

# BSDS500 photos of known content and an ImageNet class each must be among the top 5 of.
KNOWN_PHOTOS = {
    "12003.jpg": (327, "starfish"),
    "108004.jpg": (292, "tiger"),
    "100075.jpg": (294, "brown bear"),
    "106025.jpg": (145, "king penguin"),
    "3096.jpg": (404, "airliner"),
}


@pytest.fixture(scope="module")
def classifier() -> EfficientNetLite0:
    model = EfficientNetLite0()
    load_efficientnet_weights(model)
    return model.eval()


def _probabilities(model: EfficientNetLite0, rgb: np.ndarray) -> torch.Tensor:
    x = cv2.resize(rgb, (224, 224), interpolation=cv2.INTER_AREA)
    with torch.no_grad():
        logits = model(EfficientNetLite0.normalize(torch.from_numpy(x).permute(2, 0, 1).float()[None]))
    return logits.softmax(-1)[0]


def test_efficientnet_weights_load_strictly_key_for_key():
    state = torch.load(wheel_weights("efficientnet-lite0"), map_location="cpu", weights_only=True)
    model = EfficientNetLite0()
    assert set(model.state_dict()) == set(state)  # every tensor of the file has its place, and back
    assert sum(p.numel() for p in model.parameters()) == pytest.approx(4.65e6, rel=0.01)
    trunk = EfficientNetLite0(last_stage=5)
    load_efficientnet_weights(trunk)
    for name, tensor in trunk.state_dict().items():
        assert torch.equal(tensor, state[name])


@pytest.mark.shared_data
def test_efficientnet_recognises_photos_of_known_content(classifier, shared_data):
    folder = shared_data / "photos_bsds500"
    for name, (index, label) in KNOWN_PHOTOS.items():
        rgb = np.ascontiguousarray(cv2.imread(str(folder / name))[..., ::-1])
        top5 = _probabilities(classifier, rgb).topk(5).indices.tolist()
        assert index in top5, f"{name}: {label} ({index}) not in the top 5 {top5}"


def test_efficientnet_is_unsure_on_noise(classifier):
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
    assert _probabilities(classifier, noise).max() < 0.3


def _matched_share(net: XFeatBackbone, image: np.ndarray, angle: float, zoom: float) -> float:
    """Share of the 32 x 32 cells of ``image`` whose mutual nearest neighbour in the image turned by
    ``angle`` degrees and zoomed by ``zoom`` lies within one cell of where the cell went."""
    A = cv2.getRotationMatrix2D((127.5, 127.5), angle, zoom)  # centre convention, fine for whole cells
    warped = cv2.warpAffine(image, A, (256, 256), flags=cv2.INTER_LINEAR)
    with torch.no_grad():
        f0, f1 = (net(torch.from_numpy(x).permute(2, 0, 1).float()[None] / 255)[0] for x in (image, warped))
    d0 = torch.nn.functional.normalize(f0.flatten(1), dim=0).T
    d1 = torch.nn.functional.normalize(f1.flatten(1), dim=0).T
    sim = d0 @ d1.T
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    mutual = torch.nonzero(nn10[nn01] == torch.arange(len(nn01))).flatten().numpy()
    cells = np.stack(np.meshgrid(np.arange(32), np.arange(32)), -1).reshape(-1, 2) * 8 + 3.5
    truth = cells[mutual] @ A[:, :2].T + A[:, 2]
    return float((np.linalg.norm(cells[nn01.numpy()[mutual]] - truth, axis=1) < 8).sum() / len(cells))


def test_xfeat_weights_load_and_descriptors_match_across_zoom_and_rotation():
    """Random weights match few cells; XFeat's find the true cell of many (observed: 0.08 vs 0.46 at
    12 degrees and 1.3x, 0.01 vs 0.17 at 25 degrees and 1.5x)."""
    image = texture(np.random.default_rng(3), 256)
    torch.manual_seed(0)
    random_net = XFeatBackbone().eval()
    pretrained = XFeatBackbone()
    load_xfeat_weights(pretrained)
    pretrained.eval()
    assert _matched_share(random_net, image, 12, 1.3) < 0.15 and _matched_share(pretrained, image, 12, 1.3) > 0.35
    assert _matched_share(random_net, image, 25, 1.5) < 0.05 and _matched_share(pretrained, image, 25, 1.5) > 0.1


@pytest.mark.parametrize("trunk_class", [XFeatTrunk, EfficientNetTrunk])
def test_trunks_are_frozen_and_ignore_padding(trunk_class):
    trunk = trunk_class()
    trunk.load_pretrained()
    trunk.train()
    assert not any(p.requires_grad for p in trunk.parameters()) and not trunk.training
    image = torch.randn(1, 3, 100, 140)
    padded = torch.full((1, 3, 128, 160), 5.0)
    padded[..., :100, :140] = image
    alone, _ = trunk(image)
    inside, extent = trunk(padded, torch.tensor([[100, 140]]))
    assert extent.tolist() == [[13, 18]] and alone.shape[-2:] == (13, 18)
    assert torch.equal(inside[..., :13, :18], alone) and (inside[..., 13:, :] == 0).all()

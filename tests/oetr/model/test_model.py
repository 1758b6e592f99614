"""The OETR network: shapes, padding invariance, gradients, bf16/channels-last, backbone weights, overfitting."""

from __future__ import annotations

import dataclasses
import sys
import types

import numpy as np
import pytest
import torch
from overlap_pairs import overlap_pair, texture
from torch import nn

from oetr.geometry.boxes import box_iou
from oetr.model import OETR, PRESETS, OETRConfig, load_imagenet_weights
from oetr.model.backbone import ResNetTrunk
from oetr.model.inference import normalize_image, pad_batch
from oetr.model.losses import OETRLoss


def small_model(seed: int = 0) -> OETR:
    torch.manual_seed(seed)
    return OETR("small")


def test_output_shapes_and_ranges():
    model = small_model().eval()
    image0, image1 = torch.randn(2, 3, 160, 224), torch.randn(2, 3, 256, 96)
    with torch.no_grad():
        out = model(image0, image1)
    for i, (h, w) in enumerate(((160, 224), (256, 96))):
        assert out[f"box{i}"].shape == (2, 4) and out[f"center{i}"].shape == (2, 2)
        assert out[f"center{i}_swapped"].shape == (2, 2) and out[f"sides{i}"].shape == (2, 4)
        assert out[f"heatmap{i}"].shape == (2, h // 32, w // 32)
        assert torch.allclose(out[f"heatmap{i}"].sum((1, 2)), torch.ones(2))
        assert torch.equal(out[f"size{i}"], torch.tensor([[w, h]] * 2, dtype=torch.float32))
        sides = out[f"sides{i}"]
        assert ((sides > 0) & (sides < 1)).all()
        box = out[f"box{i}"]
        assert (box[:, :2] >= 0).all() and (box[:, 2] <= w).all() and (box[:, 3] <= h).all()
        assert (box[:, 2:] >= box[:, :2]).all()
        center = out[f"center{i}"]  # an expectation over cell centres stays inside them
        assert (center >= 16).all() and (center[:, 0] <= w - 16).all() and (center[:, 1] <= h - 16).all()
    assert all(v.dtype == torch.float32 for v in out.values())


@pytest.mark.parametrize("mode", [torch.no_grad, torch.inference_mode])  # inference mode: BatchNorm folded
@pytest.mark.parametrize("preset", ["small", "paper"])
def test_padded_images_give_the_unpadded_boxes(preset, mode):
    """Two images of other sizes padded into one batch (garbage in the padding) = each image alone."""
    torch.manual_seed(0)
    model = OETR(preset).eval()
    sizes0, sizes1 = [(200, 150), (96, 224)], [(130, 224), (224, 160)]  # (H, W); both batches 224 x 224
    images0 = [torch.randn(3, h, w) for h, w in sizes0]
    images1 = [torch.randn(3, h, w) for h, w in sizes1]
    batch0, mask0 = pad_batch(images0)
    batch1, mask1 = pad_batch(images1)
    batch0[~mask0[:, None].expand_as(batch0)] = 7.0  # padding content must not matter
    with mode():
        padded = model(batch0, batch1, mask0, mask1)
        for b in range(2):
            alone = model(images0[b][None], images1[b][None])
            for i, sizes in enumerate((sizes0, sizes1)):
                h, w = sizes[b]
                torch.testing.assert_close(padded[f"box{i}"][b], alone[f"box{i}"][0], atol=1e-3, rtol=0)
                torch.testing.assert_close(padded[f"size{i}"][b], torch.tensor([w, h], dtype=torch.float32))
                heat = padded[f"heatmap{i}"][b]
                gh, gw = alone[f"heatmap{i}"].shape[1:]
                torch.testing.assert_close(heat[:gh, :gw], alone[f"heatmap{i}"][0], atol=1e-5, rtol=0)
                assert heat[gh:].sum() == 0 and heat[:, gw:].sum() == 0
                box = padded[f"box{i}"][b]
                assert box[2] <= w and box[3] <= h


def test_a_padded_image_beside_an_unpadded_one_of_the_same_shape():
    model = small_model().eval()
    image0, image1 = torch.randn(1, 3, 128, 160), torch.randn(1, 3, 128, 160)
    mask0 = torch.zeros(1, 128, 160, dtype=torch.bool)
    mask0[:, :100, :130] = True
    with torch.no_grad():
        padded = model(image0, image1, mask0)
        alone = model(image0[..., :100, :130], image1)
    for key in ("box0", "box1", "center0_swapped", "center1_swapped"):
        torch.testing.assert_close(padded[key], alone[key], atol=1e-3, rtol=0)


def test_without_evidence_each_image_reaches_its_msf_before_the_next_backbone():
    # Peak memory: the second backbone's full-size maps should not start above the first image's.
    model = small_model().eval()
    calls = []
    for name in ("backbone", "msf"):
        getattr(model, name).register_forward_hook(lambda *_, name=name: calls.append(name))
    with torch.no_grad():
        model(torch.randn(1, 3, 96, 128), torch.randn(1, 3, 96, 128))
    assert calls == ["backbone", "msf", "backbone", "msf"]


def test_gradients_reach_every_parameter():
    model = small_model().train()
    image0, mask0 = pad_batch([torch.randn(3, 128, 160), torch.randn(3, 160, 128)])
    image1 = torch.randn(2, 3, 128, 128)
    out = model(image0, image1, mask0)
    gt = torch.tensor([[10.0, 20.0, 100.0, 110.0], [30.0, 5.0, 90.0, 120.0]])
    OETRLoss()(out, gt, gt)["total"].backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name


def test_bf16_autocast_and_channels_last():
    model = small_model().eval()
    image0, image1 = torch.randn(2, 3, 128, 192), torch.randn(2, 3, 160, 128)
    mask0 = torch.ones(2, 128, 192, dtype=torch.bool)
    mask0[0, 100:] = False
    with torch.no_grad():
        reference = model(image0, image1, mask0)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(image0, image1, mask0)
    for key, value in low.items():
        assert value.dtype == torch.float32 and torch.isfinite(value).all(), key
    # bf16 keeps ~3 significant digits: boxes within a few pixels of fp32 on a 192 px image.
    assert (low["box0"] - reference["box0"]).abs().max() < 6 and (low["box1"] - reference["box1"]).abs().max() < 6

    model = model.to(memory_format=torch.channels_last)
    with torch.no_grad():
        fast = model(image0, image1, mask0)
    torch.testing.assert_close(fast["box0"], reference["box0"], atol=1e-3, rtol=0)
    torch.testing.assert_close(fast["box1"], reference["box1"], atol=1e-3, rtol=0)

    model.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = OETRLoss()(model(image0, image1, mask0), reference["box0"], reference["box1"])["total"]
    loss.backward()
    assert torch.isfinite(model.query0.grad).all()


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"image0": torch.randn(3, 64, 64)}, ValueError, r"image0 must be a \[B, 3, H, W\]"),
        ({"image1": torch.randn(1, 1, 64, 64)}, ValueError, r"image1 must be a \[B, 3, H, W\]"),
        ({"image0": torch.zeros(1, 3, 64, 64, dtype=torch.uint8)}, TypeError, "floating-point"),
        ({"image0": torch.randn(1, 3, 20, 64)}, ValueError, "at least 32 px"),
        ({"image1": torch.randn(2, 3, 64, 64)}, ValueError, "batch sizes"),
        ({"mask0": torch.ones(1, 64, 64)}, ValueError, "bool tensor"),
        ({"mask0": torch.ones(1, 32, 64, dtype=torch.bool)}, ValueError, "bool tensor"),
        ({"mask0": torch.ones(1, 64, 64, dtype=torch.bool).triu()}, ValueError, "top-left rectangle"),
        (
            {"mask1": torch.ones(1, 64, 64, dtype=torch.bool).index_fill(1, torch.tensor([0]), False)},
            ValueError,
            "top-left",
        ),
    ],
)
def test_bad_network_inputs_give_clear_errors(kwargs, error, match):
    model = small_model().eval()
    args = {"image0": torch.randn(1, 3, 64, 64), "image1": torch.randn(1, 3, 64, 64)} | kwargs
    with pytest.raises(error, match=match):
        model(**args)


def test_mask_smaller_than_the_stride_is_an_error():
    mask = torch.zeros(1, 64, 64, dtype=torch.bool)
    mask[:, :20, :] = True
    with pytest.raises(ValueError, match="at least 32 px"):
        small_model()(torch.randn(1, 3, 64, 64), torch.randn(1, 3, 64, 64), mask0=mask)


def test_overfits_a_handful_of_synthetic_pairs():
    """A fresh small model fits six pairs (sizes differ, portrait and landscape) to mean IoU > 0.9."""
    rng = np.random.default_rng(0)
    base = texture(512, rng)
    sizes = [(160, 128), (128, 160), (192, 128), (128, 192), (160, 160), (150, 110)]  # (W, H)
    pairs = [overlap_pair(base, sizes[k], sizes[(k + 2) % 6], rng) for k in range(6)]
    image0, mask0 = pad_batch([normalize_image(p.image0) for p in pairs])
    image1, mask1 = pad_batch([normalize_image(p.image1) for p in pairs])
    box0 = torch.from_numpy(np.stack([p.box0 for p in pairs]))
    box1 = torch.from_numpy(np.stack([p.box1 for p in pairs]))

    model, loss_fn = small_model(), OETRLoss()
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-3)
    best = 0.0
    for step in range(1, 151):
        model.train()
        loss = loss_fn(model(image0, image1, mask0, mask1), box0, box1)["total"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % 10 == 0:
            model.eval()
            with torch.no_grad():
                out = model(image0, image1, mask0, mask1)
            best = max(best, float(torch.cat([box_iou(out["box0"], box0), box_iou(out["box1"], box1)]).mean()))
            if best > 0.9:
                break
    assert best > 0.9, f"mean IoU {best:.3f} after {step} steps"


def torchvision_resnet50_state_dict(with_batches_tracked: bool = True) -> dict[str, torch.Tensor]:
    """Random tensors under torchvision's ResNet-50 keys and shapes (layer4 and fc included)."""
    state: dict[str, torch.Tensor] = {}

    def bn(prefix: str, c: int):
        state.update({f"{prefix}.weight": torch.rand(c), f"{prefix}.bias": torch.randn(c)})
        state.update({f"{prefix}.running_mean": torch.randn(c), f"{prefix}.running_var": torch.rand(c) + 0.5})
        if with_batches_tracked:
            state[f"{prefix}.num_batches_tracked"] = torch.tensor(100)

    state["conv1.weight"] = torch.randn(64, 3, 7, 7)
    bn("bn1", 64)
    inplanes = 64
    for layer, (blocks, planes) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512), strict=True), start=1):
        for b in range(blocks):
            p = f"layer{layer}.{b}"
            state[f"{p}.conv1.weight"] = torch.randn(planes, inplanes, 1, 1)
            state[f"{p}.conv2.weight"] = torch.randn(planes, planes, 3, 3)
            state[f"{p}.conv3.weight"] = torch.randn(4 * planes, planes, 1, 1)
            for i, c in ((1, planes), (2, planes), (3, 4 * planes)):
                bn(f"{p}.bn{i}", c)
            if b == 0:
                state[f"{p}.downsample.0.weight"] = torch.randn(4 * planes, inplanes, 1, 1)
                bn(f"{p}.downsample.1", 4 * planes)
            inplanes = 4 * planes
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 2048), torch.randn(1000)
    return state


@pytest.mark.parametrize("with_batches_tracked", [True, False])
def test_backbone_loads_torchvision_keyed_weights(tmp_path, with_batches_tracked):
    state = torchvision_resnet50_state_dict(with_batches_tracked)
    path = tmp_path / "resnet50-0676ba61.pth"
    torch.save(state, path)
    model = OETR("paper")
    trunk_keys = set(model.backbone.state_dict())
    assert trunk_keys == {k for k in torchvision_resnet50_state_dict() if not k.startswith(("layer4.", "fc."))}
    assert model.load_backbone_weights(path) == path
    loaded = model.backbone.state_dict()
    for key in ("conv1.weight", "layer3.5.bn3.running_var", "layer2.0.downsample.0.weight"):
        assert torch.equal(loaded[key], state[key]), key


def test_backbone_weights_come_from_the_hub_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    trunk = ResNetTrunk()
    with pytest.raises(FileNotFoundError, match="--backbone-weights"):
        load_imagenet_weights(trunk)
    cached = tmp_path / "hub" / "checkpoints" / "resnet50-11ad3fa6.pth"
    cached.parent.mkdir(parents=True)
    torch.save(torchvision_resnet50_state_dict(), cached)
    assert load_imagenet_weights(trunk) == cached


def test_backbone_weight_errors(tmp_path):
    trunk = ResNetTrunk()
    with pytest.raises(FileNotFoundError, match=r"nowhere\.pth"):
        load_imagenet_weights(trunk, tmp_path / "nowhere.pth")
    (tmp_path / "text.pth").write_text("not weights")
    with pytest.raises(ValueError, match=r"text\.pth: not a PyTorch state dict"):
        load_imagenet_weights(trunk, tmp_path / "text.pth")
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, tmp_path / "partial.pth")
    with pytest.raises(ValueError, match="not a torchvision ResNet-50 state dict"):
        load_imagenet_weights(trunk, tmp_path / "partial.pth")
    state = torchvision_resnet50_state_dict()
    state["layer1.0.conv2.weight"] = torch.zeros(64, 64, 1, 1)
    torch.save(state, tmp_path / "odd.pth")
    with pytest.raises(ValueError, match="shapes are not ResNet-50's"):
        load_imagenet_weights(trunk, tmp_path / "odd.pth")
    with pytest.raises(ValueError, match="'paper' preset"):
        load_imagenet_weights(OETR("small").backbone, tmp_path / "odd.pth")


def test_torchvision_resnet_is_used_when_it_imports(monkeypatch):
    parts = ResNetTrunk()  # built before torchvision "imports"

    class FakeResNet50(nn.Module):
        def __init__(self):
            super().__init__()
            for name in ("conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3"):
                setattr(self, name, getattr(parts, name))
            self.layer4, self.fc = nn.Identity(), nn.Linear(2048, 1000)

    made = []

    def resnet50(weights=None):
        assert weights is None  # never a download
        made.append(FakeResNet50())
        return made[-1]

    models = types.ModuleType("torchvision.models")
    models.resnet50 = resnet50
    torchvision = types.ModuleType("torchvision")
    torchvision.models = models
    monkeypatch.setitem(sys.modules, "torchvision", torchvision)
    monkeypatch.setitem(sys.modules, "torchvision.models", models)
    trunk = ResNetTrunk()
    assert trunk.layer2 is made[0].layer2
    assert not any(k.startswith(("layer4", "fc")) for k in trunk.state_dict())
    ResNetTrunk(width=16, blocks=(1, 1, 1))  # other widths are ours
    assert len(made) == 1


def weight_shapes(model: nn.Module) -> dict[str, torch.Size]:
    return {k: v.shape for k, v in model.state_dict().items()}


def test_config_presets_and_round_trip():
    """A preset by name, as its config or as its dict (a checkpoint's) builds the same network; the presets differ."""
    networks = {}
    with torch.device("meta"):  # shapes without storage
        for name, conf in PRESETS.items():
            assert OETRConfig.from_dict(conf.to_dict()) == conf, name
            networks[name] = weight_shapes(OETR(name))
            assert weight_shapes(OETR(conf)) == weight_shapes(OETR(conf.to_dict())) == networks[name], name
    assert all(networks[a] != networks[b] for a in networks for b in networks if a < b)
    assert OETRConfig.from_dict({"dim": 128}) == dataclasses.replace(PRESETS["paper"], dim=128)
    with pytest.raises(ValueError, match="unknown OETR config fields"):
        OETRConfig.from_dict({"dimension": 128})
    with pytest.raises(ValueError, match="unknown OETR preset"):
        OETR("large")


def test_paper_preset_is_the_papers_network():
    """The hyper-parameters the paper states (shared/paper/oetr-aaai22.tex) and, where it does not, the
    official code's (width 256, 8 heads, 2 decoder layers)."""
    paper = PRESETS["paper"]
    model = OETR()  # the default: the paper's preset
    with torch.device("meta"):
        assert weight_shapes(model) == weight_shapes(OETR("paper"))
    # "three kernel operators in parallel on layer3 from ResNet50, with stride of 2 ... 4x4, 8x8, 16x16"
    assert (paper.backbone, paper.backbone_width, paper.backbone_blocks) == ("resnet50", 64, (3, 4, 6))
    assert model.backbone.out_channels == 1024 and paper.msf_kernels == (4, 8, 16)
    assert model.stride == 32  # layer3 (stride 16) then the stride-2 MSF: "1216 (can be divided by 32)"
    assert paper.long_side == 1200  # "resized to have their longer side being 1200"
    assert len(model.encoder.self_layers) == len(model.encoder.cross_layers) == 4  # "interleaved by 4 times"
    assert (paper.dim, paper.heads, paper.decoder_layers, sum(paper.msf_channels)) == (256, 8, 2, 512)


def test_checkpoint_config_without_a_field_takes_the_paper_value(tmp_path):
    """A checkpoint written before a config field existed loads with that field's ``paper`` value."""
    torch.manual_seed(0)
    small = OETR("small")
    config = small.conf.to_dict()
    del config["mlp_ratio"], config["downsample"]  # the paper's values (2, False) are small's too
    torch.save({"oetr_config": config, "state_dict": small.state_dict()}, tmp_path / "old.ckpt")
    assert OETR.from_checkpoint(tmp_path / "old.ckpt").conf == PRESETS["small"]
    del config["long_side"]  # small's is 320: the paper's takes its place, every other field stays small's
    torch.save({"oetr_config": config, "state_dict": small.state_dict()}, tmp_path / "older.ckpt")
    older = OETR.from_checkpoint(tmp_path / "older.ckpt").conf
    assert older == dataclasses.replace(PRESETS["small"], long_side=PRESETS["paper"].long_side) != PRESETS["small"]


def test_frozen_batchnorm_stays_in_eval_mode():
    model = OETR("paper").train()
    assert all(not m.training for m in model.backbone.modules() if isinstance(m, nn.BatchNorm2d))
    assert model.encoder.training
    small = OETR("small").train()
    assert all(m.training for m in small.backbone.modules() if isinstance(m, nn.BatchNorm2d))

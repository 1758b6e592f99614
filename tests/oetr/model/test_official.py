"""The official network (oetr.model.official): a state dict in the official layout loads wherever a checkpoint is
taken, gives the boxes of the official forward (bench/official_oetr.py, written from the official source on its
own), and a file that is not one is refused in one line."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from official_checkpoint import official_reference, write_official_checkpoint

from oetr.model import OETR
from oetr.model.checkpoint import CheckpointError
from oetr.model.official import OfficialOETR, official_input, official_positional_encoding


@pytest.fixture(scope="module")
def reference():
    """The official forward (bench/official_oetr.py) with random weights and BatchNorm statistics."""
    return official_reference()


@pytest.fixture(scope="module")
def official_file(reference, tmp_path_factory):
    """``oetr.pth`` as the official code saves it: its flat state dict, with the aliases."""
    model = reference
    path = write_official_checkpoint(tmp_path_factory.mktemp("official") / "oetr.pth", model)
    assert len(torch.load(path, weights_only=True)) == 749  # 491 tensors, 258 of them saved twice
    return path


def test_the_official_position_encoding_is_the_official_buffer_sliced(reference):
    model = reference
    for h, w in ((20, 20), (15, 20), (7, 33)):
        ours = official_positional_encoding(h, w, 256)
        theirs = model.pe[:, :, :h, :w].flatten(2).transpose(1, 2)
        torch.testing.assert_close(ours, theirs, rtol=0, atol=0)


@pytest.mark.parametrize("prefix", ["", "module."])
def test_an_official_state_dict_loads_and_gives_the_official_boxes(reference, official_file, tmp_path, prefix):
    model = reference
    path = official_file
    if prefix:
        path = write_official_checkpoint(tmp_path / "ddp.pth", model, prefix)
    loaded = OETR.from_checkpoint(path)
    assert isinstance(loaded, OfficialOETR) and loaded.conf.architecture == "official"
    assert "backbone.layer4.0.conv1.weight" not in loaded.state_dict()  # dropped on load, not kept
    generator = torch.Generator().manual_seed(1)
    sizes = (((640, 640), (640, 640)), ((480, 640), (448, 640)), ((500, 700), (333, 517)))
    # float64: the two forwards' arithmetic to 1e-4 px; float32: what they give as users run them (rounding apart)
    for dtype, tolerance in ((torch.float64, 1e-4), (torch.float32, 1e-3)):
        for (h0, w0), (h1, w1) in sizes:
            image0 = torch.rand(1, h0, w0, 3, generator=generator, dtype=dtype)
            image1 = torch.rand(1, h1, w1, 3, generator=generator, dtype=dtype)
            with torch.inference_mode():
                box0, box1 = model.to(dtype)(image0, image1)
                x0, x1 = ((x.permute(0, 3, 1, 2) - 0.45) / 0.225 for x in (image0, image1))
                out = loaded.to(dtype)(x0, x1, swapped=False)
            torch.testing.assert_close(out["box0"].to(dtype), box0, rtol=0, atol=tolerance)
            torch.testing.assert_close(out["box1"].to(dtype), box1, rtol=0, atol=tolerance)
    model.float()


def test_predict_is_the_official_evaluations_preprocessing_and_forward(reference, official_file):
    """640 x 640 square, float32 bilinear, / 255, boxes scaled back: the official evaluation's boxes."""
    model = reference
    loaded = OETR.from_checkpoint(official_file)
    rng = np.random.default_rng(2)
    image0, image1 = (rng.integers(0, 256, shape, dtype=np.uint8) for shape in ((480, 720, 3), (600, 400, 3)))
    boxes = loaded.predict(image0, image1)
    with torch.inference_mode():
        inputs = [official_input(x, 640, "rgb", "official", "rgb") for x in (image0, image1)]
        nhwc = [(p.tensor * 0.225 + 0.45).permute(1, 2, 0)[None] for p in inputs]
        expected = model(*nhwc)
    for box, want, (h, w) in zip((boxes["box0"], boxes["box1"]), expected, ((480, 720), (600, 400)), strict=True):
        scaled = want[0].numpy() * np.array([w / 640, h / 640, w / 640, h / 640])
        np.testing.assert_allclose(box, scaled, atol=1e-3)
    other = loaded.predict(image0, image1, resize="long-side", network_color="bgr")
    assert all(np.isfinite(other[k]).all() for k in other)


def _refused(path) -> str:
    with pytest.raises(CheckpointError) as caught:
        OETR.from_checkpoint(path)
    return str(caught.value)


def test_wrong_keys_shapes_and_dtypes_are_refused_in_one_line(reference, official_file, tmp_path):
    state = torch.load(official_file, weights_only=True)
    cases = {
        "unknown": ({**state, "transformer.extra.weight": torch.zeros(3)}, "transformer.extra.weight: not a key"),
        "shape": (
            {**state, "input_proj.weight": torch.zeros(256, 512, 1, 1)},
            "input_proj.weight is [256, 512, 1, 1], the network's is [256, 1024, 1, 1]",
        ),
        "dtype": ({**state, "tlbr_reg.2.bias": torch.zeros(4, dtype=torch.int64)}, "tlbr_reg"),
        "missing": ({k: v for k, v in state.items() if not k.startswith("heatmap_conv.1")}, "missing"),
        "alias": (
            {**state, "backbone.layer2.0.conv1.weight": torch.zeros_like(state["backbone.layer2.0.conv1.weight"])},
            "backbone.layer2.0.conv1.weight: an alias of backbone.encoder.layer2.0.conv1.weight, but not the same",
        ),
        "nan": ({**state, "query_embed1.weight": torch.full((1, 256), float("nan"))}, "NaN"),
    }
    for name, (broken, message) in cases.items():
        path = tmp_path / f"{name}.pth"
        torch.save(broken, path)
        text = _refused(path)
        assert text.startswith(f"{path}: ") and message in text and "\n" not in text, (name, text)


def test_the_official_preset_builds_the_official_network():
    model = OETR("official")
    assert isinstance(model, OfficialOETR) and model.input_mean == (0.45,) * 3
    assert sum(p.numel() for p in model.parameters()) == 26_915_909  # 44.45 M less layer4, fc, unused projections
    assert type(OETR("small")) is OETR


def test_every_command_takes_the_official_file(official_file, tmp_path, capsys):
    """``oetr predict`` and ``oetr convert`` (the converted file gives the same boxes); ``oetr match`` and
    ``oetr evaluate`` load checkpoints through the same reader (tests/oetr/cli)."""
    from oetr.cli.main import main

    rng = np.random.default_rng(3)
    images = [tmp_path / f"{i}.png" for i in range(2)]
    for path, shape in zip(images, ((300, 400, 3), (320, 240, 3)), strict=True):
        cv2.imwrite(str(path), rng.integers(0, 256, shape, dtype=np.uint8))
    assert main(["predict", "--checkpoint", str(official_file), *map(str, images)]) == 0
    boxes = json.loads(capsys.readouterr().out)
    converted = tmp_path / "official.pt"
    assert main(["convert", str(official_file), str(converted)]) == 0
    assert capsys.readouterr().out == f"wrote {converted}: the 'official' network, 26,915,909 parameters\n"
    assert main(["predict", "--checkpoint", str(converted), *map(str, images)]) == 0
    assert json.loads(capsys.readouterr().out) == boxes
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    assert main(["convert", str(tmp_path / "other.pt"), str(tmp_path / "x.pt")]) == 2
    assert capsys.readouterr().err.startswith(f"error: {tmp_path / 'other.pt'}: not an OETR checkpoint")
    assert not (tmp_path / "x.pt").exists()


def test_match_and_evaluate_take_the_official_file(official_file, tmp_path, capsys):
    """``oetr match --overlap model`` and ``oetr evaluate --overlap model`` with ``--checkpoint oetr.pth``."""
    from matching_pairs import texture

    from oetr.cli.main import main

    tex = texture(np.random.default_rng(4), 700)
    names = ["a.png", "b.png"]
    cv2.imwrite(str(tmp_path / names[0]), tex[:480, :640])
    cv2.imwrite(str(tmp_path / names[1]), tex[100:580, 60:700])
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    args = ["match", "-q", "--images", str(tmp_path), "--pairs", str(tmp_path / "pairs.txt"), "--overlap", "model"]
    assert main([*args, "--checkpoint", str(official_file), "--out", str(tmp_path / "m"), "--guidance", "always"]) == 0
    summary = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert summary["settings"]["checkpoint"] == str(official_file)
    k = np.eye(3)
    k[:2] = [[500, 0, 320], [0, 500, 240]]
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0, 0]
    line = " ".join(map(str, ["a.png", "b.png", 0, 0, *k.ravel(), *k.ravel(), *pose.ravel()]))
    (tmp_path / "gt.txt").write_text(line + "\n")
    args = ["evaluate", "-q", "--pairs", str(tmp_path / "gt.txt"), "--images", str(tmp_path), "--overlap", "model"]
    assert main([*args, "--checkpoint", str(official_file), "--out", str(tmp_path / "e"), "--match-pictures", "0"]) == 0
    report = json.loads((tmp_path / "e" / "report.json").read_text())
    assert report["pairs"] == 1

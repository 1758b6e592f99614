"""Inference: ``OETR.predict`` on numpy images, checkpoints, and the ``oetr predict`` command."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
from overlap_pairs import overlap_pair, texture

from oetr.cli.main import main
from oetr.model import OETR, inference
from oetr.model.checkpoint import CheckpointError


@pytest.fixture
def model() -> OETR:
    torch.manual_seed(0)
    return OETR("small").eval()


@pytest.fixture
def pair():
    rng = np.random.default_rng(3)
    return overlap_pair(texture(512, rng), (300, 200), (150, 260), rng)


@pytest.fixture
def checkpoint(tmp_path, model):
    path = tmp_path / "small.ckpt"
    model.save_checkpoint(path)
    return path


@pytest.mark.parametrize(
    ("size", "long_side"),
    [((300, 200), 320), ((150, 260), 320), ((333, 101), 320), ((97, 64), 320), ((640, 480), 97)],
)
def test_predict_maps_network_boxes_to_original_pixels(model, monkeypatch, size, long_side):
    """A network that answers fixed fractions of the input it is given: ``predict`` must return the
    same fractions of the original image, whatever the resizing (down, up, with each side rounded to
    whole pixels, so sx != sy), and clip what lies outside the image to its border."""
    fractions = {"box0": [0.125, 0.25, 0.75, 0.875], "box1": [-0.5, 0.1, 0.6, 1.5]}

    def estimate(image0, image1, mask0, mask1, evidence, swapped):
        out = {}
        for key, image in (("box0", image0), ("box1", image1)):
            h, w = image.shape[-2:]
            out[key] = torch.tensor([fractions[key]], dtype=torch.float64) * torch.tensor([w, h, w, h])
        return out

    monkeypatch.setattr(model, "_estimate", estimate)
    w, h = size
    image = np.zeros((h, w, 3), np.uint8)
    boxes = model.predict(image, image, long_side=long_side)
    scale = np.array([w, h, w, h], np.float64)
    np.testing.assert_allclose(boxes["box0"], np.array(fractions["box0"]) * scale, rtol=1e-12)
    np.testing.assert_allclose(boxes["box1"], [0.0, 0.1 * h, 0.6 * w, h], rtol=1e-12)  # clipped at 0 and H
    assert boxes["box0"].dtype == boxes["box1"].dtype == np.float64


def test_padded_input_maps_boxes_back_from_its_image_pixels():
    """Padding (bottom and right) moves no pixel: fractions of the unpadded extent, not of the padded
    tensor, are fractions of the original image."""
    prepared = inference.prepare_image(np.zeros((101, 333, 3), np.uint8), 320, 32, pad=True)
    assert prepared.tensor.shape == (3, 128, 320) and prepared.mask is not None
    rows, cols = prepared.mask.any(1).sum().item(), prepared.mask.any(0).sum().item()
    assert (cols, rows) == (320, 97)
    box = np.array([0.25 * cols, 0.5 * rows, 0.75 * cols, 1.0 * rows])
    np.testing.assert_allclose(prepared.to_original(box), [0.25 * 333, 0.5 * 101, 0.75 * 333, 101], rtol=1e-12)


def test_predict_resizes_and_maps_boxes_back(model, monkeypatch):
    """300x200 at long side 320 -> 320x213; 150x260 -> 185x320. Not padded: a single image needs no
    padding, and a padded one gives the same boxes (test_model)."""
    seen = {}

    def estimate(image0, image1, mask0, mask1, evidence, swapped):
        seen.update(image0=image0, image1=image1, mask0=mask0, mask1=mask1, swapped=swapped)
        return {"box0": torch.tensor([[32.0, 16.0, 160.0, 106.5]]), "box1": torch.tensor([[0.0, 0.0, 185.0, 320.0]])}

    monkeypatch.setattr(model, "_estimate", estimate)
    image0, image1 = np.zeros((200, 300, 3), np.uint8), np.zeros((260, 150, 3), np.uint8)
    boxes = model.predict(image0, image1, long_side=320)
    assert seen["image0"].shape == (1, 3, 213, 320) and seen["image1"].shape == (1, 3, 320, 185)
    assert seen["mask0"] is None and seen["mask1"] is None and not seen["swapped"]  # only boxes wanted
    np.testing.assert_allclose(boxes["box0"], [30.0, 16 * 200 / 213, 150.0, 106.5 * 200 / 213])
    np.testing.assert_allclose(boxes["box1"], [0.0, 0.0, 150.0, 260.0])
    assert seen["image0"][0, 0, 0, 0] == pytest.approx(-0.485 / 0.229)  # zero pixels normalised


def test_colour_orders_grey_and_alpha(model, pair):
    rgb = model.predict(pair.image0, pair.image1)
    bgr = model.predict(pair.image0[..., ::-1], pair.image1[..., ::-1], color="bgr")
    np.testing.assert_array_equal(rgb["box0"], bgr["box0"])
    np.testing.assert_array_equal(rgb["box1"], bgr["box1"])
    swapped = model.predict(pair.image0[..., ::-1], pair.image1[..., ::-1])  # BGR read as RGB: other colours
    assert not np.array_equal(rgb["box0"], swapped["box0"])

    alpha = np.full((*pair.image0.shape[:2], 1), 7, np.uint8)
    rgba = model.predict(np.concatenate([pair.image0, alpha], 2), pair.image1)
    np.testing.assert_array_equal(rgba["box0"], rgb["box0"])  # alpha is dropped

    grey = cv2.cvtColor(pair.image0, cv2.COLOR_RGB2GRAY)
    as_rgb = model.predict(np.repeat(grey[..., None], 3, 2), pair.image1)
    np.testing.assert_array_equal(model.predict(grey, pair.image1)["box0"], as_rgb["box0"])
    np.testing.assert_array_equal(model.predict(grey[..., None], pair.image1)["box0"], as_rgb["box0"])


@pytest.mark.parametrize(
    ("image", "kwargs", "error", "match"),
    [
        (np.zeros((64, 64, 3), np.float32), {}, TypeError, "must be uint8"),
        (np.zeros((64, 64, 3), np.uint16), {}, TypeError, "must be uint8"),
        ([[0, 1], [2, 3]], {}, TypeError, "numpy array"),
        (np.zeros((64, 64, 2), np.uint8), {}, ValueError, "got shape"),
        (np.zeros((2, 64, 64, 3), np.uint8), {}, ValueError, "got shape"),
        (np.zeros((20, 64, 3), np.uint8), {}, ValueError, "at least the network stride"),
        (np.zeros((40, 2000, 3), np.uint8), {}, ValueError, "larger long side"),
        (np.zeros((64, 64, 3), np.uint8), {"color": "hsv"}, ValueError, "'rgb' or 'bgr'"),
    ],
)
def test_bad_images_give_clear_errors(model, image, kwargs, error, match):
    with pytest.raises(error, match=match):
        model.predict(image, np.zeros((64, 64, 3), np.uint8), **kwargs)


def test_checkpoint_round_trip(model, checkpoint, pair):
    loaded = OETR.from_checkpoint(checkpoint)
    assert loaded.conf == model.conf and not loaded.training
    image0, image1 = torch.randn(1, 3, 96, 128), torch.randn(1, 3, 128, 96)
    with torch.no_grad():
        a, b = model(image0, image1), loaded(image0, image1)
    for key in a:
        assert torch.equal(a[key], b[key]), key
    np.testing.assert_array_equal(
        model.predict(pair.image0, pair.image1)["box0"], loaded.predict(pair.image0, pair.image1)["box0"]
    )
    saved = torch.load(checkpoint, weights_only=True)
    assert json.loads(json.dumps(saved["oetr_config"])) == saved["oetr_config"]


def test_lightning_style_checkpoint_loads(tmp_path, model):
    """Keys prefixed ``model.`` beside other module state, plus Lightning's own entries."""
    state = {f"model.{k}": v for k, v in model.state_dict().items()} | {"loss.weight": torch.ones(1)}
    ckpt = {"epoch": 3, "global_step": 100, "state_dict": state, "oetr_config": model.conf.to_dict()}
    torch.save(ckpt, tmp_path / "last.ckpt")
    loaded = OETR.from_checkpoint(tmp_path / "last.ckpt")
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


class Arbitrary:  # a pickled object that weights_only loading refuses
    pass


def test_checkpoint_errors(tmp_path, model):
    cases = {
        "missing.ckpt": None,
        "text.ckpt": b"hello",
        "tensor.ckpt": torch.zeros(3),
        "plain.ckpt": {"state_dict": model.state_dict()},
        "config.ckpt": {"oetr_config": {"dimension": 3}, "state_dict": model.state_dict()},
        "other.ckpt": {"oetr_config": OETR("paper").conf.to_dict(), "state_dict": model.state_dict()},
        "partial.ckpt": {"oetr_config": model.conf.to_dict(), "state_dict": {"query0": model.query0}},
    }
    for name, content in cases.items():
        path = tmp_path / name
        if isinstance(content, bytes):
            path.write_bytes(content)
        elif content is not None:
            torch.save(content, path)
        with pytest.raises(CheckpointError, match=name.replace(".", r"\.")):
            OETR.from_checkpoint(path)
    with open(tmp_path / "code.ckpt", "wb") as f:
        pickle.dump({"oetr_config": {}, "state_dict": Arbitrary()}, f, protocol=2)
    with pytest.raises(CheckpointError, match="not a PyTorch checkpoint"):
        OETR.from_checkpoint(tmp_path / "code.ckpt")


def write_pair(tmp_path, pair) -> tuple[str, str]:
    paths = str(tmp_path / "a.png"), str(tmp_path / "b.jpg")
    for path, image in zip(paths, (pair.image0, pair.image1), strict=True):
        assert cv2.imwrite(path, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return paths


def test_cli_predict_end_to_end(tmp_path, checkpoint, pair, capsys):
    image0, image1 = write_pair(tmp_path, pair)
    vis = tmp_path / "vis.png"
    assert (
        main(["predict", "--checkpoint", str(checkpoint), image0, image1, "--out", str(vis), "--color", "255,0,0"]) == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["size0"] == [300, 200] and result["size1"] == [150, 260]
    assert len(result["box0"]) == 4 and len(result["box1"]) == 4
    assert 0 <= result["box0"][0] <= result["box0"][2] <= 300
    drawing = cv2.imread(str(vis))
    assert drawing is not None and drawing.shape[0] == 480
    assert ((drawing[..., 2] == 255) & (drawing[..., 1] == 0) & (drawing[..., 0] == 0)).any()  # red boxes (BGR)


def test_cli_errors_are_one_line(tmp_path, checkpoint, pair, capsys):
    image0, image1 = write_pair(tmp_path, pair)
    (tmp_path / "notes.txt").write_text("not an image")
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((16, 16, 3), np.uint8))
    runs = {
        "not a decodable image": [str(checkpoint), str(tmp_path / "notes.txt"), image1],
        "nowhere.png: no such image file": [str(checkpoint), str(tmp_path / "nowhere.png"), image1],
        "no such checkpoint": [str(tmp_path / "none.ckpt"), image0, image1],
        "not a PyTorch checkpoint": [str(tmp_path / "notes.txt"), image0, image1],
        "network stride": [str(checkpoint), str(tiny), image1],
    }
    for message, (ckpt, a, b) in runs.items():
        assert main(["predict", "--checkpoint", ckpt, a, b]) == 2, message
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert main(["predict", "--checkpoint", str(checkpoint), image0, image1, "--device", "gpu0"]) == 2
    assert "not a torch device" in capsys.readouterr().err
    assert main(["predict", "--checkpoint", str(checkpoint), image0, image1, "--out", str(tmp_path / "v.xyz")]) == 2
    assert "cannot write the drawing" in capsys.readouterr().err


def test_python_m_oetr_cli(tmp_path, checkpoint, pair):
    image0, image1 = write_pair(tmp_path, pair)
    done = subprocess.run(
        [sys.executable, "-m", "oetr.cli.main", "predict", "--checkpoint", str(checkpoint), image0, image1],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert done.returncode == 0, done.stderr
    assert set(json.loads(done.stdout)) == {"image0", "image1", "size0", "size1", "box0", "box1"}

"""Bounded loading: checkpoints and images are checked before anything they describe is allocated."""

from __future__ import annotations

import json
import struct
import zipfile
import zlib

import cv2
import numpy as np
import pytest
import torch

from oetr.cli import predict as cli_predict
from oetr.cli.main import main
from oetr.data.images import MAX_PIXELS, decode_image, header_size
from oetr.eval.inputs import Skipped, open_pairs_file
from oetr.model import OETR, PRESETS, OETRConfig
from oetr.model.checkpoint import MAX_PARAMETERS, CheckpointError
from oetr.model.config import INT_LIMITS, TUPLE_FIELDS


@pytest.fixture(scope="module")
def small() -> OETR:
    torch.manual_seed(0)
    return OETR("small").eval()


def constant_png(width: int, height: int) -> bytes:
    """A valid grey 8-bit PNG of one colour, made row by row: a few hundred KB for 100+ megapixels."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    packer, rows = zlib.compressobj(9), bytes(width + 1) * 1000  # each row: filter byte 0, then the pixels
    body = b"".join(packer.compress(rows) for _ in range(height // 1000))
    body += packer.compress(bytes(width + 1) * (height % 1000)) + packer.flush()
    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


def write_checkpoint(path, config: dict, state: dict) -> str:
    torch.save({"oetr_config": config, "state_dict": state}, path)
    return str(path)


def write_pairs(path, name0: str, name1: str) -> None:
    """A one-line pairs file in SuperGlue's format (names, rotations, K0, K1, T_0to1)."""
    k, identity = "100 0 64 0 100 48 0 0 1", " ".join(map(str, np.eye(4).ravel()))
    path.write_text(f"{name0} {name1} 0 0 {k} {k} {identity}\n")


def run(argv, capsys) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"dim": 1e7}, "dim must be an integer in 8..2048, got 10000000"),
        ({"dim": 10_000_000}, "dim must be an integer in 8..2048"),
        ({"encoder_layers": 1e6}, "encoder_layers must be an integer in 1..32"),
        ({"dim": -64}, "dim must be an integer in 8..2048, got -64"),
        ({"dim": 64.5}, "dim must be an integer"),
        ({"dim": "64"}, "dim must be an integer"),
        ({"heads": True}, "heads must be an integer"),
        ({"heads": 3}, "dim must be divisible by heads"),
        ({"long_side": 100_000}, "long_side must be an integer in 32..8192"),
        ({"backbone_blocks": 2}, "backbone_blocks must be a list of integers"),
        ({"backbone_blocks": [1, 1]}, "backbone_blocks must be 3 numbers"),
        ({"msf_kernels": [3, 8, 16]}, "msf_kernels must be even"),
        ({"msf_channels": [64] * 1000}, "msf_kernels and msf_channels must be 1..8 numbers each"),
        ({"backbone": "vgg16"}, "unknown backbone 'vgg16'"),
        ({"evidence": 1}, "evidence must be true or false"),
    ],
)
def test_config_out_of_bounds_is_refused_before_building(tmp_path, small, change, message):
    """A few-KB checkpoint asking for tens of GB (``dim: 1e7``, ``encoder_layers: 1e6``), a negative
    width (a RuntimeError deep in torch), wrong types: one CheckpointError naming the file and the field."""
    path = write_checkpoint(tmp_path / "bad.ckpt", small.conf.to_dict() | change, small.state_dict())
    with pytest.raises(CheckpointError, match=r"bad\.ckpt: bad 'oetr_config': ") as error:
        OETR.from_checkpoint(path)
    assert message in str(error.value)


@pytest.mark.parametrize("field", sorted(INT_LIMITS))
def test_bounds_are_inclusive_and_refuse_one_past_either_end(field):
    """Each bounded field read from a checkpoint's dict: both ends load, one past either end is refused by name."""
    low, high = INT_LIMITS[field]
    base = OETRConfig(heads=1, head_groups=1)  # 1 divides every dim in bounds

    def config(value):
        return base.to_dict() | {field: [value] * len(getattr(base, field)) if field in TUPLE_FIELDS else value}

    for value in (low, high):
        assert OETRConfig.from_dict(config(value)).to_dict() == config(value)
    for value in (low - 1, high + 1):
        with pytest.raises(
            ValueError, match=rf"^{field} must be an? (integer|list of integers) in {low}\.\.{high}, got"
        ):
            OETRConfig.from_dict(config(value))


def test_presets_are_within_the_bounds():
    """Every preset counts fewer parameters than a checkpoint may hold (their fields, checked when a config is
    made, are within :data:`INT_LIMITS` or this module would not import)."""
    for name, conf in PRESETS.items():
        with torch.device("meta"):  # shapes without storage
            count = sum(t.numel() for t in OETR(conf).state_dict().values())
        assert count <= MAX_PARAMETERS, (name, count)
    assert OETRConfig.from_dict({"dim": 128.0}).dim == 128 and isinstance(OETRConfig.from_dict({"dim": 128.0}).dim, int)


def test_a_network_of_too_many_parameters_is_refused(tmp_path, small):
    """Every field in bounds, the product not: 2048 wide, 32 (self, cross) pairs, MLPs 8x wide."""
    huge = {"dim": 2048, "heads": 8, "encoder_layers": 32, "mlp_ratio": 8}
    path = write_checkpoint(tmp_path / "huge.ckpt", small.conf.to_dict() | huge, small.state_dict())
    with pytest.raises(CheckpointError, match=r"huge\.ckpt: .*parameters, above the limit of 200,000,000"):
        OETR.from_checkpoint(path)


def test_shapes_are_checked_before_loading(tmp_path, small):
    state = small.state_dict() | {"query0": torch.zeros(1).expand(1, 100_000, 100_000)}  # 4 bytes stored
    path = write_checkpoint(tmp_path / "shape.ckpt", small.conf.to_dict(), state)
    with pytest.raises(CheckpointError, match=r"shape\.ckpt: weights do not fit the config: query0 is \[1, 100000"):
        OETR.from_checkpoint(path)
    state = small.state_dict() | {"query0": small.query0.detach().to(torch.int64)}
    path = write_checkpoint(tmp_path / "dtype.ckpt", small.conf.to_dict(), state)
    with pytest.raises(CheckpointError, match=r"dtype\.ckpt: weights do not fit the config: query0 is a .*int64"):
        OETR.from_checkpoint(path)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_weights_are_refused(tmp_path, small, value):
    state = dict(small.state_dict())
    key = next(k for k, v in state.items() if v.dtype.is_floating_point and v.numel() > 1)
    state[key] = state[key].clone()
    state[key].view(-1)[1] = value
    path = write_checkpoint(tmp_path / "nan.ckpt", small.conf.to_dict(), state)
    with pytest.raises(CheckpointError, match=rf"nan\.ckpt: weights hold NaN or infinite values \({key}\)"):
        OETR.from_checkpoint(path)


def test_checkpoint_errors_are_one_cli_line(tmp_path, small, capsys):
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8))
    state = dict(small.state_dict())
    state["query0"] = torch.full_like(state["query0"], float("nan"))
    cases = {
        "dim must be an integer": small.conf.to_dict() | {"dim": -64},
        "weights hold NaN": small.conf.to_dict(),
    }
    write_pairs(tmp_path / "p.txt", "a.png", "a.png")
    for message, config in cases.items():
        ckpt = write_checkpoint(tmp_path / "c.ckpt", config, state)
        evaluate = ["evaluate", "--pairs", str(tmp_path / "p.txt"), "--images", str(tmp_path), "--out", str(tmp_path)]
        for argv in (
            ["predict", "--checkpoint", ckpt, str(image), str(image)],
            [*evaluate, "--overlap", "model", "--checkpoint", ckpt, "-q"],
        ):
            code, out, err = run(argv, capsys)
            assert code == 2 and out == "", argv
            assert err.startswith(f"error: {ckpt}: ") and message in err and err.count("\n") == 1, err


def archive_copy(source, target, compression=zipfile.ZIP_STORED):
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w", compression=compression) as new:
        for info in old.infolist():
            new.writestr(info.filename, old.read(info.filename))


def test_archives_torch_save_does_not_write_are_refused(tmp_path, small):
    """``torch.load`` allocates what a checkpoint's entries declare: a deflated one unpacks far beyond
    its file's size, so only what ``torch.save`` writes (uncompressed, sizes within the file) is read."""
    small.save_checkpoint(tmp_path / "ok.ckpt")
    archive_copy(tmp_path / "ok.ckpt", tmp_path / "stored.ckpt")
    assert OETR.from_checkpoint(tmp_path / "stored.ckpt").conf == small.conf  # a plain zip of the same entries
    archive_copy(tmp_path / "ok.ckpt", tmp_path / "deflated.ckpt", zipfile.ZIP_DEFLATED)
    with pytest.raises(CheckpointError, match=r"deflated\.ckpt: not a PyTorch checkpoint \(compressed entries"):
        OETR.from_checkpoint(tmp_path / "deflated.ckpt")
    # A central directory that declares 1 GB for the first entry (the local header still says the truth).
    data = bytearray((tmp_path / "ok.ckpt").read_bytes())
    entry = data.index(b"PK\x01\x02")
    data[entry + 20 : entry + 28] = struct.pack("<II", 1 << 30, 1 << 30)
    (tmp_path / "liar.ckpt").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"liar\.ckpt: not a PyTorch checkpoint \(its entries declare more"):
        OETR.from_checkpoint(tmp_path / "liar.ckpt")


def test_predict_never_prints_non_finite_boxes(tmp_path, small, monkeypatch, capsys):
    """Finite weights can still overflow; the boxes are then refused, never printed as (invalid) JSON."""
    image = tmp_path / "a.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8))

    def predict(*args, **kwargs):
        return {"box0": np.array([0.0, 0.0, np.nan, 1.0]), "box1": np.array([0.0, 0.0, 1.0, np.inf])}

    monkeypatch.setattr(small, "predict", predict)
    monkeypatch.setattr(cli_predict, "load_model", lambda checkpoint, device: small)
    code, out, err = run(["predict", str(image), str(image)], capsys)
    assert code == 2 and out == "" and "non-finite boxes" in err and err.count("\n") == 1, err


def test_header_size_reads_large_images_without_decoding():
    """Pillow's own decompression-bomb check raises on images over 179 megapixels instead of giving
    their size; the header is read past it."""
    assert header_size(constant_png(20000, 10000)) == (20000, 10000)
    assert header_size(b"not an image at all") is None
    assert header_size(b"\x89PNG") is None


def test_images_above_the_pixel_limit_are_refused_before_decoding(tmp_path, capsys):
    """A 120-megapixel PNG of a few hundred KB; ``--max-pixels`` sets the limit either way."""
    big = tmp_path / "big.png"
    big.write_bytes(constant_png(12000, 10000))
    assert big.stat().st_size < 1_000_000 and MAX_PIXELS < 12000 * 10000
    small_image = tmp_path / "small.png"
    cv2.imwrite(str(small_image), np.random.default_rng(0).integers(0, 255, (100, 200, 3), dtype=np.uint8))
    code, out, err = run(["predict", str(big), str(small_image)], capsys)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert (
        err.startswith(f"error: {big}: 12000x10000 image: 120,000,000 pixels, above the limit of 100,000,000")
        and "--max-pixels" in err
    )
    code, out, err = run(["predict", str(small_image), str(small_image), "--max-pixels", "19999"], capsys)
    assert code == 2 and "200x100 image: 20,000 pixels, above the limit of 19,999" in err
    code, out, err = run(["predict", str(small_image), str(small_image), "--max-pixels", "20000"], capsys)
    assert code == 0 and json.loads(out)["size0"] == [200, 100]
    code, out, err = run(["predict", str(small_image), str(small_image), "--max-pixels", "0"], capsys)
    assert code == 2 and "--max-pixels must be in 1..1,073,741,824" in err


def test_decode_image_is_bounded_too(tmp_path):
    """What shard and pairs-file readers decode: an image over the limit is an undecodable image (None)."""
    assert decode_image(constant_png(12000, 10000)) is None
    _, encoded = cv2.imencode(".jpg", np.zeros((100, 200, 3), np.uint8))
    assert decode_image(encoded.tobytes()).shape == (100, 200, 3)  # the old call, unchanged
    assert decode_image(encoded, max_pixels=19_999) is None
    assert decode_image(encoded, max_pixels=20_000).shape == (100, 200, 3)
    assert decode_image(b"") is None and decode_image(None) is None and decode_image(b"garbage") is None


def test_pairs_file_readers_skip_images_above_the_limit(tmp_path):
    """The evaluation's pairs-file reader skips a pair with an oversized image, saying so (not "undecodable")."""
    (tmp_path / "big.png").write_bytes(constant_png(12000, 10000))
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((100, 200, 3), np.uint8))
    write_pairs(tmp_path / "pairs.txt", "big.png", "small.png")
    (skipped,) = open_pairs_file(tmp_path / "pairs.txt", tmp_path).pairs
    expected = "big.png: 12000x10000 image: 120,000,000 pixels, above the limit of 100,000,000 (--max-pixels raises it)"
    assert isinstance(skipped, Skipped) and skipped.message == f"{tmp_path / expected}"


def test_evaluate_max_pixels_raises_the_limit_of_its_readers(tmp_path):
    """``oetr evaluate --max-pixels``: the same pair skipped under a low limit is read under the default."""
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((100, 200, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "b.png"), np.zeros((100, 200, 3), np.uint8))
    write_pairs(tmp_path / "pairs.txt", "a.png", "b.png")
    (low,) = open_pairs_file(tmp_path / "pairs.txt", tmp_path, max_pixels=19_999).pairs
    (default,) = open_pairs_file(tmp_path / "pairs.txt", tmp_path).pairs
    assert isinstance(low, Skipped) and not isinstance(default, Skipped)

"""``oetr predict``: the overlap boxes of one image pair, printed as JSON and optionally drawn."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from oetr.cli.common import CHECKPOINT_HELP, MIN_LONG_SIDE, CommandError, check_max_pixels, load_model
from oetr.data.images import (
    DECODER_MAX_PIXELS,
    MAX_LONG_SIDE,
    MAX_PIXELS,
    ImageFileError,
    checked_size,
    decode_image_file,
    image_file_bytes,
)
from oetr.model.inference import check_network_size
from oetr.utils.device import torch_device
from oetr.utils.drawing import draw_box, fit_height
from oetr.utils.files import replace_atomically

VIS_HEIGHT = 480  # px, height of each image in the drawing


def draw_boxes(image0: np.ndarray, image1: np.ndarray, box0, box1, color_bgr, height: int = VIS_HEIGHT) -> np.ndarray:
    """Both BGR images side by side at a common height, each with its box drawn."""
    panels = []
    for image, box in ((image0, box0), (image1, box1)):
        panel, s = fit_height(image, height)
        draw_box(panel, box, color_bgr, s)
        panels.append(panel)
    gap = np.full((height, 8, 3), 255, np.uint8)
    return np.concatenate([panels[0], gap, panels[1]], axis=1)


def _rgb_color(text: str) -> tuple[int, int, int]:
    parts = text.split(",")
    if len(parts) != 3 or not all(p.strip().isdigit() and int(p) <= 255 for p in parts):
        raise argparse.ArgumentTypeError(f"expected R,G,B with values 0..255, got {text!r}")
    r, g, b = (int(p) for p in parts)
    return r, g, b


def add_predict(subparsers) -> None:
    p = subparsers.add_parser("predict", help="estimate the overlap boxes of an image pair")
    p.add_argument("--checkpoint", type=Path, help=f"{CHECKPOINT_HELP}; default: the shipped lite model")
    p.add_argument("image0", type=Path)
    p.add_argument("image1", type=Path)
    p.add_argument("--out", type=Path, help="draw the boxes into this image (PNG or JPEG)")
    p.add_argument("--color", type=_rgb_color, default=(0, 255, 0), help="box colour R,G,B (default 0,255,0)")
    p.add_argument(
        "--long-side",
        type=int,
        metavar="PX",
        help=f"resize images to this long side, {MIN_LONG_SIDE}..{MAX_LONG_SIDE} px (default: the model's)",
    )
    p.add_argument(
        "--max-pixels",
        type=int,
        default=MAX_PIXELS,
        metavar="N",
        help=f"refuse images of more pixels, read from their header before decoding (default {MAX_PIXELS:,}; "
        f"at most {DECODER_MAX_PIXELS:,}, the most OpenCV decodes)",
    )
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.set_defaults(run=run_predict)


def check_sizes(args) -> None:
    """Refuse a ``--long-side`` outside ``MIN_LONG_SIDE..MAX_LONG_SIDE`` px and a ``--max-pixels`` outside
    ``1..DECODER_MAX_PIXELS``, before anything is read."""
    if args.long_side is not None and not MIN_LONG_SIDE <= args.long_side <= MAX_LONG_SIDE:
        raise CommandError(f"--long-side must be in {MIN_LONG_SIDE}..{MAX_LONG_SIDE} px, got {args.long_side}")
    check_max_pixels(args)


def image_files(args) -> list[tuple[Path, np.ndarray, tuple[int, int]]]:
    """Path, encoded bytes and header ``(W, H)`` px of both image files, their pixels checked (nothing decoded)."""
    files = []
    for path in (args.image0, args.image1):
        data = image_file_bytes(path)
        files.append((path, data, checked_size(path, data, args.max_pixels)))
    return files


def decode_for_network(
    path: Path, data: np.ndarray, size: tuple[int, int], long_side: int, stride: int, max_pixels: int
) -> np.ndarray:
    """The ``(H, W, 3)`` BGR image of file ``path`` (bytes ``data`` of header size ``size``), once its size is known
    to suit a network of ``stride`` px at ``long_side`` px: an image the network refuses is named, not decoded."""
    try:
        check_network_size(size, long_side, stride)
    except ValueError as e:
        raise ImageFileError(path, str(e)) from e
    return decode_image_file(path, data, max_pixels, color="bgr")


def run_predict(args) -> int:
    """Print ``{"image0", "image1", "size0", "size1", "box0", "box1"}`` as JSON (boxes xyxy, original pixels)."""
    device = torch_device(args.device)
    check_sizes(args)
    files = image_files(args)  # before the model loads: a bad file is refused at once
    model = load_model(args.checkpoint, device)
    long_side = args.long_side or model.conf.long_side
    image0, image1 = (decode_for_network(*file, long_side, model.stride, args.max_pixels) for file in files)
    boxes = model.predict(image0, image1, color="bgr", long_side=long_side)
    if not all(np.isfinite(boxes[k]).all() for k in ("box0", "box1")):
        # Finite weights can still overflow (a checkpoint trained to divergence): no box is an answer.
        checkpoint = args.checkpoint or "the shipped model"
        raise CommandError(f"{checkpoint}: the network gave non-finite boxes for these images")
    result = {
        "image0": str(args.image0),
        "image1": str(args.image1),
        "size0": [image0.shape[1], image0.shape[0]],
        "size1": [image1.shape[1], image1.shape[0]],
        "box0": [round(float(v), 2) for v in boxes["box0"]],
        "box1": [round(float(v), 2) for v in boxes["box1"]],
    }
    print(json.dumps(result, allow_nan=False))
    if args.out is not None:
        vis = draw_boxes(image0, image1, boxes["box0"], boxes["box1"], args.color[::-1])
        try:
            encoded, data = cv2.imencode(args.out.suffix, vis)
        except cv2.error:  # no encoder for the suffix
            encoded = False
        if not encoded:
            raise CommandError(f"{args.out}: cannot write the drawing (no image format for {args.out.suffix!r})")
        replace_atomically(args.out, lambda file: file.write(data.tobytes()))  # never half a picture
    return 0

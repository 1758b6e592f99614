"""``oetr predict``: the overlap boxes of one image pair, printed as JSON and optionally drawn."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from oetr.cli.common import MIN_LONG_SIDE, CommandError, load_model
from oetr.data.images import MAX_PIXELS, read_image_file
from oetr.utils.device import torch_device
from oetr.utils.drawing import draw_box, fit_height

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
    p.add_argument("--checkpoint", type=Path, help="an OETR checkpoint (.ckpt / .pt); default: the shipped lite model")
    p.add_argument("image0", type=Path)
    p.add_argument("image1", type=Path)
    p.add_argument("--out", type=Path, help="draw the boxes into this image (PNG or JPEG)")
    p.add_argument("--color", type=_rgb_color, default=(0, 255, 0), help="box colour R,G,B (default 0,255,0)")
    p.add_argument("--long-side", type=int, help="resize images to this long side (default: the model's)")
    p.add_argument(
        "--max-pixels",
        type=int,
        default=MAX_PIXELS,
        metavar="N",
        help=f"refuse images of more pixels, read from their header before decoding (default {MAX_PIXELS:,})",
    )
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.set_defaults(run=run_predict)


def run_predict(args) -> int:
    """Print ``{"image0", "image1", "size0", "size1", "box0", "box1"}`` as JSON (boxes xyxy, original pixels)."""
    device = torch_device(args.device)
    if args.long_side is not None and args.long_side < MIN_LONG_SIDE:
        raise CommandError(f"--long-side must be at least {MIN_LONG_SIDE}")
    if args.max_pixels < 1:
        raise CommandError("--max-pixels must be at least 1")
    image0, image1 = (read_image_file(path, args.max_pixels, color="bgr") for path in (args.image0, args.image1))
    model = load_model(args.checkpoint, device)
    boxes = model.predict(image0, image1, color="bgr", long_side=args.long_side)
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
            written = cv2.imwrite(str(args.out), vis)
        except cv2.error:  # no encoder for the suffix
            written = False
        if not written:
            raise CommandError(f"{args.out}: cannot write the drawing (unknown image suffix or unwritable folder)")
    return 0

"""The ``oetr`` command line.

    oetr predict [--checkpoint C] IMG0 IMG1 [--out vis.png] [--color R,G,B] [--long-side N] [--device D]
    oetr evaluate (--shards SPEC [--split val] | --pairs FILE --images DIR) --out DIR
        [--overlap none,gt,model,matches] [--checkpoint C] [--matcher sift] [--max-keypoints N] [--long-side N|native]
        [--matches-matcher sift] [--matches-long-side PX] [--box-margin F] [--model-threads N]
        [--ransac ransac|magsac] [--ransac-threshold PX] [--min-matches N] [--max-pairs N]
        [--match-pictures N] [--device D] [-q]

Each subcommand is an ``add_<name>(subparsers)`` function that registers its arguments and its
``run(args) -> int``. A problem with the inputs ends in one line ``error: ...`` on stderr and exit
status 2.
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
from pathlib import Path

# cv2 before anything that may import pycolmap: the other order aborts in cv2.imwrite(".png").
import cv2
import numpy as np
import torch

from .drawing import draw_box, fit_height
from .eval_inputs import open_pairs_file, open_shards
from .eval_report import markdown_report
from .evaluate import MATCHES, MODEL, NONE, OVERLAP_MODES, RANSAC_METHODS, EvaluationSettings, run_evaluation
from .inference import CheckpointError
from .matchers import MATCHERS, Matcher, make_matcher
from .matches_overlap import MatchesOverlap
from .metrics import RANSAC_THRESHOLD
from .model import OETR

VIS_HEIGHT = 480  # px, height of each image in the drawing
MIN_LONG_SIDE = 32  # px: the coarsest network stride


class CommandError(Exception):
    """A user-facing problem, printed as one ``error:`` line."""


def read_image(path: str | Path) -> np.ndarray:
    """Decode an image file to ``(H, W, 3)`` uint8 BGR (grey is replicated, alpha dropped, EXIF
    orientation ignored: boxes refer to the stored pixel grid, as in SfM)."""
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise CommandError(f"{path}: cannot read image ({e.strerror or e})") from e
    image = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    if image is None:
        raise CommandError(f"{path}: not a decodable image")
    return image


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
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.set_defaults(run=run_predict)


def run_predict(args) -> int:
    """Print ``{"image0", "image1", "size0", "size1", "box0", "box1"}`` as JSON (boxes xyxy, original pixels)."""
    try:
        device = torch.device(args.device)
    except RuntimeError as e:
        raise CommandError(f"--device {args.device}: not a torch device") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CommandError(f"--device {args.device}: CUDA is not available")
    if args.long_side is not None and args.long_side < MIN_LONG_SIDE:
        raise CommandError(f"--long-side must be at least {MIN_LONG_SIDE}")
    image0, image1 = read_image(args.image0), read_image(args.image1)
    model = load_model(args.checkpoint, device)
    boxes = model.predict(image0, image1, color="bgr", long_side=args.long_side)
    result = {
        "image0": str(args.image0),
        "image1": str(args.image1),
        "size0": [image0.shape[1], image0.shape[0]],
        "size1": [image1.shape[1], image1.shape[0]],
        "box0": [round(float(v), 2) for v in boxes["box0"]],
        "box1": [round(float(v), 2) for v in boxes["box1"]],
    }
    print(json.dumps(result))
    if args.out is not None:
        vis = draw_boxes(image0, image1, boxes["box0"], boxes["box1"], args.color[::-1])
        try:
            written = cv2.imwrite(str(args.out), vis)
        except cv2.error:  # no encoder for the suffix
            written = False
        if not written:
            raise CommandError(f"{args.out}: cannot write the drawing (unknown image suffix or unwritable folder)")
    return 0


def load_model(checkpoint: Path | None, device: torch.device) -> OETR:
    """The network of ``checkpoint``, or the shipped lite model (:meth:`OETR.pretrained`) when ``None``."""
    if checkpoint is None:
        return OETR.pretrained(map_location=device)
    return OETR.from_checkpoint(checkpoint, map_location=device)


def _overlap_modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in modes if m not in OVERLAP_MODES]
    if unknown or not modes:
        raise argparse.ArgumentTypeError(f"expected {', '.join(OVERLAP_MODES)} (comma-separated), got {text!r}")
    return modes


def _long_side(text: str) -> int | None:
    if text == "native":
        return None
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a number of pixels or 'native', got {text!r}")
    return int(text)


def add_evaluate(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="match image pairs with and without overlap guidance and measure the relative poses",
        description="Match every pair with each --overlap mode side by side (none: whole images; gt: "
        "guided by ground-truth boxes; model: guided by an OETR network's boxes; matches: guided by the tight "
        "boxes of the RANSAC inliers of a low-resolution first matching pass, the baseline to beat) and write "
        "report.json, report.md, pairs.jsonl, pose_error.png and matches/*.png into --out.",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--shards", metavar="SPEC", help="a datagen build folder, a shard .tar, or a glob / {000..009} pattern"
    )
    source.add_argument(
        "--pairs",
        type=Path,
        metavar="FILE",
        help="a pairs file: SuperGlue (name0 name1 rot0 rot1 K0 K1 T_0to1) or OETR assets "
        "(name0 name1 K0 K1 T_0to1 box0 box1), told apart by the number of fields",
    )
    p.add_argument(
        "--images", type=Path, metavar="DIR", help="with --pairs: the folder its image names are relative to"
    )
    p.add_argument("--split", help="with --shards on a build folder: the split to read (default val)")
    p.add_argument(
        "--overlap",
        action="append",
        type=_overlap_modes,
        metavar="MODES",
        help="none, gt, model, matches: repeat or comma-separate to compare them on the same pairs (default none)",
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help="the OETR checkpoint of --overlap model (default: the shipped lite model)",
    )
    p.add_argument(
        "--matches-matcher",
        choices=list(MATCHERS),
        default="sift",
        help="--overlap matches: matcher of the first pass (default sift)",
    )
    p.add_argument(
        "--matches-long-side",
        type=int,
        default=MatchesOverlap.long_side,
        metavar="PX",
        help=f"--overlap matches: long side of the first pass (default {MatchesOverlap.long_side})",
    )
    p.add_argument("--matcher", choices=list(MATCHERS), default="sift", help="local features (default sift)")
    p.add_argument("--max-keypoints", type=int, metavar="N", help="keypoints per image (default: the matcher's)")
    p.add_argument(
        "--long-side",
        type=_long_side,
        default=640,
        metavar="PX",
        help="plain matching resizes images to this long side, guided crops are capped at it; 'native' "
        "keeps the images' size (default 640)",
    )
    p.add_argument("--ransac", choices=list(RANSAC_METHODS), default="ransac", help="pose estimator (default ransac)")
    p.add_argument(
        "--ransac-threshold",
        type=float,
        default=RANSAC_THRESHOLD,
        metavar="PX",
        help=f"RANSAC threshold in pixels at the --long-side resolution (default {RANSAC_THRESHOLD:g})",
    )
    p.add_argument(
        "--min-matches", type=int, default=20, metavar="N", help="guided results with fewer fall back (default 20)"
    )
    p.add_argument(
        "--box-margin",
        type=float,
        default=EvaluationSettings.box_margin,
        metavar="F",
        help="widen estimated boxes (model, matches) by this fraction of their size on every side before "
        f"guiding (default {EvaluationSettings.box_margin:g}; ground-truth boxes never)",
    )
    p.add_argument(
        "--model-threads",
        type=int,
        default=1,
        metavar="N",
        help="torch threads of --overlap model's predictions (default 1: fastest between matching calls)",
    )
    p.add_argument("--max-pairs", type=int, metavar="N", help="evaluate the first N pairs of the input only")
    p.add_argument(
        "--match-pictures", type=int, default=3, metavar="N", help="draw the matches of the first N pairs (default 3)"
    )
    p.add_argument("--device", help="torch device of the model and learned matchers (default: cuda if available)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run_evaluate)


def _torch_device(text: str | None) -> torch.device:
    if text is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(text)
    except RuntimeError as e:
        raise CommandError(f"--device {text}: not a torch device") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CommandError(f"--device {text}: CUDA is not available")
    return device


def _matcher(name: str, max_keypoints: int | None, device: torch.device) -> Matcher:
    accepted = inspect.signature(MATCHERS[name]).parameters
    options = {"max_keypoints": max_keypoints} if max_keypoints is not None else {}
    if "device" in accepted:
        options["device"] = str(device)
    try:
        return make_matcher(name, **options)
    except FileNotFoundError as e:  # learned matchers without their weights
        raise CommandError(str(e)) from e


def _check_evaluate_args(args, modes: list[str]) -> None:
    if args.pairs is not None and args.images is None:
        raise CommandError("--pairs needs --images DIR, the folder its image names are relative to")
    if args.shards is not None and args.images is not None:
        raise CommandError("--images goes with --pairs; shards hold their images")
    if args.split is not None and not (args.shards is not None and Path(args.shards).is_dir()):
        raise CommandError("--split goes with --shards on a build folder (it picks one of its splits)")
    if args.checkpoint is not None and MODEL not in modes:
        raise CommandError("--checkpoint is only used by --overlap model; add it to --overlap")
    if args.matches_long_side < MIN_LONG_SIDE:
        raise CommandError(f"--matches-long-side must be at least {MIN_LONG_SIDE}")
    for name in ("max_pairs", "max_keypoints"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise CommandError(f"--{name.replace('_', '-')} must be at least 1")
    for name in ("match_pictures", "min_matches"):
        if getattr(args, name) < 0:
            raise CommandError(f"--{name.replace('_', '-')} must not be negative")


def run_evaluate(args) -> int:
    """Evaluate, write the outputs into ``--out`` and print the markdown summary."""
    modes = list(dict.fromkeys(m for group in args.overlap or [[NONE]] for m in group))
    _check_evaluate_args(args, modes)
    settings = EvaluationSettings(
        long_side=args.long_side,
        ransac=args.ransac,
        ransac_threshold=args.ransac_threshold,
        min_matches=args.min_matches,
        box_margin=args.box_margin,
        model_threads=args.model_threads,
    )
    if args.shards is not None:
        pair_input = open_shards(args.shards, args.split or "val")
    else:
        pair_input = open_pairs_file(args.pairs, args.images)
    device = _torch_device(args.device)
    model = load_model(args.checkpoint, device) if MODEL in modes else None
    matcher = _matcher(args.matcher, args.max_keypoints, device)
    first_pass = None
    if MATCHES in modes:
        try:
            first_pass = MatchesOverlap(args.matches_matcher, args.matches_long_side).load()
        except FileNotFoundError as e:  # a learned first pass without its weights
            raise CommandError(str(e)) from e
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CommandError(f"{args.out}: cannot create the output folder ({e.strerror or e})") from e
    checkpoint = args.checkpoint if args.checkpoint is not None or MODEL not in modes else "shipped lite"
    info = {"matcher": args.matcher, "max_keypoints": args.max_keypoints, "checkpoint": checkpoint}
    report = run_evaluation(
        pair_input,
        matcher,
        modes,
        args.out,
        settings,
        model=model,
        max_pairs=args.max_pairs,
        match_pictures=args.match_pictures,
        progress=not args.quiet,
        info={k: str(v) if isinstance(v, Path) else v for k, v in info.items()},
        first_pass=first_pass,
    )
    print(markdown_report(report))
    print(f"wrote report.json, report.md, pairs.jsonl, pose_error.png and matches/ into {args.out}")
    if report["pairs"] == 0:
        raise CommandError(f"no pair could be evaluated ({report['skipped']['count']} skipped, see report.json)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="oetr", description="Overlap estimation (OETR) to guide feature matching.")
    subparsers = parser.add_subparsers(dest="command", required=True)
    add_predict(subparsers)
    add_evaluate(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (CommandError, CheckpointError, ValueError) as e:  # ValueError: inputs a command cannot use
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""Box accuracy on real pairs with exact or depth-derived ground truth, every estimator side by side.

    python bench/boxes.py [--checkpoints A.ckpt B.ckpt] [--no-shipped] [--heldout-shards DIR] [--out DIR]

Estimators: the whole image, the ``matches`` baseline (:mod:`oetr.guidance.first_pass`), the shipped
``lite`` model and any checkpoint given. Pair sets (each printed with its number of pairs; those of
``../shared/data`` are skipped when it is absent):

* ``graf``: the Oxford graffiti pair, exact homography;
* ``megadepth``: the MegaDepth sample pair, boxes from its depth maps (``datagen.training_pairs.overlap``);
* ``7scenes``: every pair of the 12 Kinect frames with an overlap of at least 0.05, boxes from the depth
  maps registered to the colour camera (the depth camera sees only the central ~90 % of the colour
  image, so boxes never reach its outer ~30 px);
* ``homography``: pairs warped from the held-out BSDS500 photos (:mod:`datagen.synth.photos`, never
  used for training) with zooms up to 3 (the photos' resolution allows no more without blur),
  rotations up to 30 degrees and perspective, exact homographies;
* ``extreme``: pairs of the same held-out photos where one view lies wholly inside the other (zoom 3-10,
  strong perspective, roll up to 45 degrees), the zoomed view seen in turn unchanged, at night, as a
  thermal-like single-channel image or with low texture (:mod:`datagen.synth.appearance`, strengths drawn
  per pair; the failure cases of the issue on guidance). The ``photos-hard`` training pipeline renders the
  same kinds of change from the training photos: this set is held out by its photos, not by its kind;
* ``heldout-synthetic``: the val pairs of a build of the ``photos-heldout`` pipeline, when given.

Boxes are compared by IoU (``oetr.geometry.boxes``), both images of every pair. One script for every set and
estimator, so that they are always printed side by side; each set is one function that makes its pairs. Over
300 lines because of that: split up, the sets would be printed by different scripts and no longer side by side.
``report.json`` and ``report.md`` go to ``--out``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import torch

from datagen.synth.appearance import APPEARANCES, changed_appearance
from datagen.synth.photos import photo_files
from oetr.geometry.boxes import box_metrics
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.geometry.homography import from_centre_convention, homography_boxes, to_centre_convention
from oetr.geometry.visibility import depth_overlap
from oetr.guidance.first_pass import MatchesOverlap
from oetr.model import OETR

SHARED_DATA = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
SEVEN_SCENES_RGB_K = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
SEVEN_SCENES_DEPTH_K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])


def read_rgb(path: Path) -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1])


def graf_pairs(root: Path) -> list[dict]:
    if not (root / "H1to2p").is_file():
        return []
    image0, image1 = read_rgb(root / "img1.ppm"), read_rgb(root / "img2.ppm")
    H = from_centre_convention(np.loadtxt(root / "H1to2p"))
    box0, box1 = homography_boxes(H, image0.shape[1::-1], image1.shape[1::-1])
    return [{"key": "graf", "image0": image0, "image1": image1, "gt0": box0, "gt1": box1}]


def megadepth_pairs(root: Path) -> list[dict]:
    if not (root / "sample.npz").is_file():
        return []
    from datagen.sources import open_source
    from datagen.training_pairs.overlap import PairScorer

    scene = open_source("megadepth", root, scene_info=root / "sample.npz", trust_pickle=True).load_scene("sample")
    names = [v.name for v in scene.views]
    i, j = names.index("5122787062_7ef463a806_o.jpg"), names.index("8583256543_96562c14f2_o.jpg")
    overlap = PairScorer(scene.views).score(i, j)
    v0, v1 = scene.views[i], scene.views[j]
    return [{"key": "megadepth", "image0": v0.load_image(), "image1": v1.load_image(),
             "gt0": overlap.box0, "gt1": overlap.box1}]  # fmt: skip


def registered_depth(depth_mm: np.ndarray) -> np.ndarray:
    """7-Scenes depth (uint16 mm, 65535 invalid, depth camera) -> metres in the colour camera's pixels
    (same centre, focal 525 instead of 585: a z-buffered forward projection)."""
    depth = depth_mm.astype(np.float64) / 1000.0
    depth[depth_mm == 65535] = 0
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    rays = np.linalg.inv(SEVEN_SCENES_DEPTH_K) @ np.stack([u + 0.5, v + 0.5, np.ones_like(z)])
    uv = (SEVEN_SCENES_RGB_K @ rays)[:2]
    cols, rows = np.floor(uv).astype(int)
    out = np.full(depth.shape, np.inf)
    inside = (cols >= 0) & (cols < depth.shape[1]) & (rows >= 0) & (rows < depth.shape[0])
    np.minimum.at(out, (rows[inside], cols[inside]), z[inside])
    out[np.isinf(out)] = 0
    return out.astype(np.float32)


def seven_scenes_geometry(depth0: np.ndarray, T0: np.ndarray, depth1: np.ndarray, T1: np.ndarray) -> PairGeometry:
    """Two 7-Scenes frames: their registered depth (:func:`registered_depth`) and world-to-camera poses
    ``(4, 4)`` -> the pair's geometry, the colour camera at the size of each map."""
    camera0, camera1 = (Camera(SEVEN_SCENES_RGB_K, d.shape[1], d.shape[0]) for d in (depth0, depth1))
    return PairGeometry.from_views(camera0, Pose(T0), camera1, Pose(T1))


def seven_scenes_pairs(root: Path, min_overlap: float = 0.05) -> list[dict]:
    frames = []
    for pose in sorted(root.glob("seq-*/frame-*.pose.txt")):
        stem = pose.name.replace(".pose.txt", "")
        depth = registered_depth(cv2.imread(str(pose.with_name(f"{stem}.depth.png")), cv2.IMREAD_UNCHANGED))
        image = read_rgb(pose.with_name(f"{stem}.color.jpg"))
        frames.append((f"{pose.parent.name}/{stem}", image, depth, np.linalg.inv(np.loadtxt(pose))))
    pairs = []
    for (n0, im0, d0, T0), (n1, im1, d1, T1) in itertools.combinations(frames, 2):
        o0, o1, box0, box1 = depth_overlap(d0, d1, seven_scenes_geometry(d0, T0, d1, T1), 0.05, 2)
        if min(o0, o1) >= min_overlap and box0 is not None and box1 is not None:
            pairs.append({"key": f"{n0}-{n1}", "image0": im0, "image1": im1, "gt0": box0, "gt1": box1})
    return pairs


def view_homography(photo_size, view_size, zoom: float, centre, roll: float, tilt) -> np.ndarray:
    """Homography from view pixels to photo pixels (corner convention): a view of ``view_size`` showing
    ``1 / zoom`` of the photo around ``centre``, rolled by ``roll`` radians, with perspective ``tilt``."""
    (pw, ph), (vw, vh) = photo_size, view_size
    s = min(pw / vw, ph / vh) / zoom
    c, sn = np.cos(roll), np.sin(roll)
    to_centre = np.array([[1.0, 0, -vw / 2], [0, 1, -vh / 2], [0, 0, 1]])
    perspective = np.array([[1.0, 0, 0], [0, 1, 0], [tilt[0] / vw, tilt[1] / vh, 1]])
    rotate_scale = np.array([[c * s, -sn * s, 0], [sn * s, c * s, 0], [0, 0, 1]])
    return np.array([[1.0, 0, centre[0]], [0, 1, centre[1]], [0, 0, 1]]) @ rotate_scale @ perspective @ to_centre


def inside_photo(H: np.ndarray, view_size, photo_size) -> bool:
    (vw, vh), (pw, ph) = view_size, photo_size
    corners = H @ np.array([[0, vw, vw, 0], [0, 0, vh, vh], [1, 1, 1, 1]], float)
    xy = corners[:2] / corners[2]
    return bool((corners[2] > 0).all() and (xy >= 0).all() and (xy[0] <= pw).all() and (xy[1] <= ph).all())


def warp_view(photo: np.ndarray, H: np.ndarray, size) -> np.ndarray:
    """Render the view of homography ``H`` (view -> photo, corner convention) with OpenCV's centre convention."""
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    return cv2.warpPerspective(photo, to_centre_convention(H), size, flags=flags)


def heldout_photos(folder: Path, rng: np.random.Generator) -> Iterator[Path]:
    """Photos of ``folder``'s held-out split (never used for training), drawn with replacement, endlessly."""
    photos = photo_files(folder, "heldout")
    while True:
        yield photos[int(rng.integers(len(photos)))]


def homography_pairs(folder: Path, count: int, seed: int = 0, max_zoom: float = 3.0) -> list[dict]:
    """``count`` pairs of views of held-out photos (see the module docstring)."""
    if not folder.is_dir():
        return []
    rng = np.random.default_rng(seed)
    photos, pairs = heldout_photos(folder, rng), []
    while len(pairs) < count:
        path = next(photos)
        photo = read_rgb(path)
        photo_size = photo.shape[1::-1]
        views = []
        for zoom in (float(rng.uniform(1.05, 1.3)), None):
            for _ in range(200):
                size = (320, 240) if rng.random() < 0.5 else (240, 320)
                if zoom is None:  # the second view: zoomed in on a point of the first
                    z = views[0][2] * float(np.exp(rng.uniform(0, np.log(max_zoom))))
                    p = views[0][0] @ np.array(
                        [rng.uniform(0.2, 0.8) * views[0][1][0], rng.uniform(0.2, 0.8) * views[0][1][1], 1]
                    )
                    centre = p[:2] / p[2]
                else:
                    z, centre = zoom, np.array(photo_size) / 2 + rng.uniform(-0.1, 0.1, 2) * photo_size
                H = view_homography(
                    photo_size, size, z, centre, np.radians(rng.uniform(-30, 30)), rng.uniform(-0.25, 0.25, 2)
                )
                if inside_photo(H, size, photo_size):
                    views.append((H, size, z))
                    break
            else:
                break
        if len(views) < 2:
            continue
        (Ha, sa, _), (Hb, sb, _) = views if rng.random() < 0.5 else views[::-1]
        H_ab = np.linalg.inv(Hb) @ Ha
        box0, box1 = homography_boxes(H_ab, sa, sb)
        if box0 is None or box1 is None:
            continue
        pairs.append({"key": f"{path.stem}-{len(pairs)}", "image0": warp_view(photo, Ha, sa),
                      "image1": warp_view(photo, Hb, sb), "gt0": box0, "gt1": box1})  # fmt: skip
    return pairs


def extreme_pairs(folder: Path, count: int, seed: int = 1) -> list[dict]:
    """``count`` pairs of views of held-out photos (enlarged 3x) where one view lies wholly inside the
    other: zoom 3-10, perspective up to 0.9 on either axis, roll up to 45 degrees, and the zoomed view's
    appearance changed in turn by each of :data:`APPEARANCES` (keys end with it). Its true box is the
    whole image; the other's covers 1-11 % of it."""
    if not folder.is_dir():
        return []
    rng = np.random.default_rng(seed)
    photos, pairs = heldout_photos(folder, rng), []
    while len(pairs) < count:
        path = next(photos)
        photo = cv2.resize(read_rgb(path), None, fx=3, fy=3, interpolation=cv2.INTER_CUBIC)
        photo_size = photo.shape[1::-1]
        size = (320, 240) if rng.random() < 0.5 else (240, 320)
        wide = view_homography(photo_size, size, 1.05, np.array(photo_size) / 2, 0.0, (0, 0))
        zoom = 1.05 * float(np.exp(rng.uniform(np.log(3), np.log(10))))
        p = wide @ np.array([rng.uniform(0.25, 0.75) * size[0], rng.uniform(0.25, 0.75) * size[1], 1])
        tilt = rng.choice([-1, 1], 2) * rng.uniform(0.3, 0.9, 2) * (rng.random(2) < 0.6)
        close = view_homography(photo_size, size, zoom, p[:2] / p[2], np.radians(rng.uniform(-45, 45)), tilt)
        if not (inside_photo(wide, size, photo_size) and inside_photo(close, size, photo_size)):
            continue
        kind = APPEARANCES[len(pairs) % len(APPEARANCES)]
        views = [
            (wide, warp_view(photo, wide, size)),
            (close, changed_appearance(warp_view(photo, close, size), kind, rng)),
        ]
        (Ha, image0), (Hb, image1) = views if rng.random() < 0.5 else views[::-1]
        box0, box1 = homography_boxes(np.linalg.inv(Hb) @ Ha, size, size)
        if box0 is None or box1 is None:
            continue
        pairs.append({"key": f"{path.stem}-{len(pairs)}-{kind}", "image0": image0, "image1": image1,
                      "gt0": box0, "gt1": box1})  # fmt: skip
    return pairs


def shard_pairs(build: Path, count: int) -> list[dict]:
    if not (build / "manifest.json").is_file():
        return []
    import webdataset as wds

    from oetr.data.shard_samples import BadSampleError, decode_sample
    from oetr.data.shard_specs import resolve_shards

    urls = resolve_shards(str(build), "val").urls
    samples = list(wds.WebDataset(urls, shardshuffle=False, empty_check=False))
    picks = np.unique(np.linspace(0, len(samples) - 1, min(count, len(samples))).round().astype(int))
    pairs = []
    for i in picks:
        try:
            decoded = decode_sample(samples[i], depth=False)
        except BadSampleError:
            continue
        record = decoded.record
        pairs.append({"key": record.key, "image0": decoded.images[0], "image1": decoded.images[1],
                      "gt0": np.array(record.box0), "gt1": np.array(record.box1)})  # fmt: skip
    return pairs


def whole(image0, image1):
    return np.array([0.0, 0, image0.shape[1], image0.shape[0]]), np.array([0.0, 0, image1.shape[1], image1.shape[0]])


def model_estimator(model: OETR, long_side: int | None = None):
    def estimate(image0, image1):
        boxes = model.predict(image0, image1, color="rgb", long_side=long_side)
        return boxes["box0"], boxes["box1"]

    return estimate


def evaluate(pairs: list[dict], estimators: dict) -> tuple[dict, dict]:
    """Per estimator: box metrics over both images of every pair, and seconds per pair."""
    metrics, seconds = {}, {}
    for name, estimate in estimators.items():
        pred, gt, start = [], [], time.perf_counter()
        for p in pairs:
            boxes = estimate(p["image0"], p["image1"])
            pred += [boxes[0], boxes[1]]
            gt += [p["gt0"], p["gt1"]]
        seconds[name] = (time.perf_counter() - start) / max(1, len(pairs))
        metrics[name] = box_metrics(np.array(pred), np.array(gt))
    return metrics, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoints", nargs="*", default=[], type=Path, help="OETR checkpoints to compare")
    parser.add_argument("--no-shipped", action="store_true", help="leave out the shipped lite model")
    parser.add_argument("--heldout-shards", type=Path, default=Path("data/shards/photos-heldout"))
    parser.add_argument("--synthetic-pairs", type=int, default=150, help="held-out synthetic pairs (spread)")
    parser.add_argument("--homography-pairs", type=int, default=60)
    parser.add_argument("--extreme-pairs", type=int, default=60, help="one view inside the other (zoom 3-10)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--long-side", type=int, help="the networks' inference long side (default: their own)")
    parser.add_argument("--out", type=Path, default=Path("bench_out/boxes"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.getLogger("datagen").setLevel(logging.ERROR)  # the sample's scene_info lists 1763 absent images

    estimators = {"whole image": whole, "matches": MatchesOverlap()}
    if not args.no_shipped:
        estimators["shipped lite"] = model_estimator(OETR.pretrained(), args.long_side)
    for path in args.checkpoints:
        name = path.stem if path.stem != "last" else str(path)
        estimators[name] = model_estimator(OETR.from_checkpoint(path), args.long_side)
    sets = {
        "graf": graf_pairs(SHARED_DATA / "graf_homography"),
        "megadepth": megadepth_pairs(SHARED_DATA / "megadepth_sample"),
        "7scenes": seven_scenes_pairs(SHARED_DATA / "7scenes_stairs"),
        "homography": homography_pairs(SHARED_DATA / "photos_bsds500", args.homography_pairs),
        "extreme": extreme_pairs(SHARED_DATA / "photos_bsds500", args.extreme_pairs),
        "heldout-synthetic": shard_pairs(args.heldout_shards, args.synthetic_pairs),
    }
    report = {"estimators": list(estimators), "sets": {}}
    names = list(estimators)
    print(f"{'set':18s} {'pairs':>5s}  " + "  ".join(f"{n[:16]:>16s}" for n in names) + "   (mean IoU; recall@0.5)")
    for set_name, pairs in sets.items():
        if not pairs:
            print(f"{set_name:18s} {'-':>5s}  (absent)")
            continue
        metrics, seconds = evaluate(pairs, estimators)
        report["sets"][set_name] = {"pairs": len(pairs), "metrics": metrics, "seconds_per_pair": seconds}
        cells = "  ".join(f"{metrics[n]['iou']:7.3f}; {metrics[n]['recall@0.5']:6.3f}" for n in names)
        print(f"{set_name:18s} {len(pairs):5d}  {cells}", flush=True)
    present = list(report["sets"].values())
    if present:
        means = {n: float(np.mean([s["metrics"][n]["iou"] for s in present])) for n in names}
        report["mean_of_sets"] = means
        print(f"{'mean of sets':18s} {'':5s}  " + "  ".join(f"{means[n]:7.3f}{'':8s}" for n in names))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"report in {args.out / 'report.json'}")


if __name__ == "__main__":
    main()

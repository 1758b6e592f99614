"""Ground truth of SfM scenes without dense depth, against dense truth, per set: sparse boxes vs boxes from depth
interpolated from the SfM points.

    python bench/sparse_gt.py [--sets rendered,7scenes,megadepth] [--tolerances 0.02,0.05,0.1] [--out DIR]

Each set has images with dense truth (exact or sensor depth, true poses). Its SfM points are made as SfM makes
them, where features match, with the true geometry in place of a reconstruction (so that the comparison is of
the ground truth, not of SfM's pose error, and a set SfM cannot reconstruct, such as the 7-Scenes stairs, is
measured too): SIFT keypoints (COLMAP's, ``colmap-sift``) of every view, matched in every pair (mutual nearest
neighbours, ratio 0.8), a match kept when the keypoint of view i, lifted with i's true depth, lands within 4 px of
its match in view j (and the other way round), the kept matches chained into tracks (a 3D point each, seen in at
least two views). Then, for every pair with a dense-truth overlap of at least 0.05:

* **truth**: the dense boxes (:mod:`oetr.geometry.visibility`, reprojection both ways) from the true depth and poses;
* **sparse**: the tight boxes of the pair's covisible points (:func:`datagen.training_pairs.overlap.sparse_overlap`);
* **points @ tol**: the dense definition on depth interpolated from each view's points (:mod:`datagen.point_depth`,
  the colmap source's ``depth="points"``), at relative depth tolerance ``tol``.

Printed per set: pairs, then the mean box IoU against truth (both images of every pair; a pair a method gives no
box counts 0), and the same over the pairs every method gives boxes (a build keeps only pairs that share points,
so these are the comparable ones). The sets:

* ``rendered``: 4 synthetic worlds of 10 views (``datagen synth``: held-out BSDS photo textures, half of them planar
  mosaic walls, 512 px), exact depth and poses;
* ``7scenes``: the 12 Kinect frames of ``../shared/data/7scenes_stairs`` (640 x 480), depth registered to the
  colour camera (``bench/boxes.py``), ground-truth poses;
* ``megadepth``: the MegaDepth pair of ``../shared/data/megadepth_sample`` with its MVS depth.

Skipped (with a message) when ../shared/data is absent.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from datagen.point_depth import POINTS
from datagen.scene import View
from datagen.sources import open_source
from datagen.training_pairs.overlap import PairScorer, sparse_overlap
from oetr.geometry.boxes import box_iou
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.geometry.visibility import depth_overlap
from oetr.matchers import make_matcher

SHARED = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
MIN_OVERLAP = 0.05
MATCH_PX = 4.0  # a match is kept when the true geometry puts its keypoints this close (SfM's filter, 4 px)


@dataclass
class Frame:
    """One view with dense truth: its RGB image, camera, world-to-camera pose and z-depth (0 invalid)."""

    name: str
    image: np.ndarray
    camera: Camera
    cam_from_world: Pose
    depth: np.ndarray


def bench_module(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rendered_frames(out: Path) -> list[list[Frame]]:
    from datagen.synth.generate import SynthSettings, write_synthetic

    root = out / "rendered-worlds"
    config = SynthSettings(scenes=4, views=10, seed=7, long_side=512, textures=str(SHARED / "photos_bsds500"),
                         photo_split="heldout", planar_share=0.5, photometric=0.2)  # fmt: skip
    if not (root / "done").is_file():
        write_synthetic(root, config)
        (root / "done").touch()
    source = open_source("synthetic", root)
    scenes = []
    for scene_id in source.scene_ids():
        views = source.load_scene(scene_id).views
        scenes.append([Frame(v.name, v.load_image(), v.camera, v.cam_from_world, v.load_depth()) for v in views])
    return scenes


def seven_scenes_frames(out: Path) -> list[list[Frame]]:
    boxes = bench_module("boxes")
    frames = []
    for pose in sorted((SHARED / "7scenes_stairs").glob("seq-*/frame-*.pose.txt")):
        stem = pose.name.replace(".pose.txt", "")
        depth = boxes.registered_depth(cv2.imread(str(pose.with_name(f"{stem}.depth.png")), cv2.IMREAD_UNCHANGED))
        image = boxes.read_rgb(pose.with_name(f"{stem}.color.jpg"))
        camera = Camera(boxes.SEVEN_SCENES_RGB_K, depth.shape[1], depth.shape[0])
        frames.append(Frame(f"{pose.parent.name}/{stem}", image, camera, Pose(np.linalg.inv(np.loadtxt(pose))), depth))
    return [frames]


def megadepth_frames(out: Path) -> list[list[Frame]]:
    root = SHARED / "megadepth_sample"
    scene = open_source("megadepth", root, scene_info=root / "sample.npz", trust_pickle=True).load_scene("sample")
    views = [scene.view(n) for n in ("5122787062_7ef463a806_o.jpg", "8583256543_96562c14f2_o.jpg")]
    return [[Frame(v.name, v.load_image(), v.camera, v.cam_from_world, v.load_depth()) for v in views]]


SETS = {"rendered": rendered_frames, "7scenes": seven_scenes_frames, "megadepth": megadepth_frames}


def lift(frame: Frame, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points of pixels ``xy`` ``(N, 2)`` by the frame's depth (nearest pixel), and which had depth."""
    cols = np.clip(xy[:, 0].astype(int), 0, frame.depth.shape[1] - 1)
    rows = np.clip(xy[:, 1].astype(int), 0, frame.depth.shape[0] - 1)
    z = frame.depth[rows, cols].astype(np.float64)
    return frame.cam_from_world.inv().transform(frame.camera.unproject(xy, z)), z > 0


def sfm_points(frames: list[Frame]) -> list[View]:
    """Views carrying SfM-like points (module docstring): keypoints that match and agree with the true geometry,
    chained into tracks."""
    matcher = make_matcher("colmap-sift", device="cpu")
    features = [matcher.extractor(f.image) for f in frames]
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def root(node):
        while parent.setdefault(node, node) != node:
            node = parent[node]
        return node

    for i, j in itertools.combinations(range(len(frames)), 2):
        matches, _ = matcher.matcher(features[i], features[j], frames[i].camera.size, frames[j].camera.size)
        if not len(matches):
            continue
        kept = np.ones(len(matches), bool)
        for a, b, column in ((i, j, 0), (j, i, 1)):
            xy_a = features[a].keypoints[matches[:, column]]
            world, has_depth = lift(frames[a], xy_a)
            uv, z = frames[b].camera.project(frames[b].cam_from_world.transform(world))
            error = np.linalg.norm(uv - features[b].keypoints[matches[:, 1 - column]], axis=1)
            kept &= has_depth & (z > 0) & (error < MATCH_PX)
        for m0, m1 in matches[kept]:
            parent[root((i, int(m0)))] = root((j, int(m1)))
    tracks: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for node in list(parent):
        tracks.setdefault(root(node), []).append(node)
    observations: list[list[tuple[int, int]]] = [[] for _ in frames]  # view -> (keypoint, point id)
    for point_id, members in enumerate(t for t in tracks.values() if len({v for v, _ in t}) >= 2):
        seen = set()
        for view, keypoint in members:
            if view not in seen:  # one observation per view, as COLMAP's tracks after deduplication
                seen.add(view)
                observations[view].append((keypoint, point_id))
    views = []
    for k, frame in enumerate(frames):
        idx = np.array([kp for kp, _ in observations[k]], np.int64)
        xy = features[k].keypoints[idx].reshape(-1, 2)
        world, _ = lift(frame, xy)
        views.append(View(frame.name, Path(frame.name), frame.camera, frame.cam_from_world, depth_format=POINTS,
                          keypoints=xy, point3D_ids=np.array([p for _, p in observations[k]], np.int64),
                          point_depths=frame.cam_from_world.transform(world)[:, 2]))  # fmt: skip
    return views


def ious(truth: dict, boxes: dict) -> float:
    values = []
    for pair, true in truth.items():
        got = boxes.get(pair)
        for k in (0, 1):
            values.append(0.0 if got is None else float(box_iou(np.asarray(got[k]), np.asarray(true[k]))))
    return float(np.mean(values)) if values else float("nan")


def measure(scenes: list[list[Frame]], tolerances: list[float]) -> dict:
    truth, methods = {}, {"sparse": {}, **{f"points@{t:g}": {} for t in tolerances}}
    points_per_view = []
    for s, frames in enumerate(scenes):
        views = sfm_points(frames)
        points_per_view += [len(v.keypoints) for v in views]
        scorers = {t: PairScorer(views, stride=2, rel_tol=t) for t in tolerances}
        for i, j in itertools.combinations(range(len(frames)), 2):
            f0, f1 = frames[i], frames[j]
            geometry = PairGeometry.from_views(f0.camera, f0.cam_from_world, f1.camera, f1.cam_from_world)
            o0, o1, box0, box1 = depth_overlap(f0.depth, f1.depth, geometry, 0.02, 2)
            if min(o0, o1) < MIN_OVERLAP or box0 is None or box1 is None:
                continue
            truth[(s, i, j)] = (box0, box1)
            o = sparse_overlap(views[i], views[j])
            if o.box0 is not None:
                methods["sparse"][(s, i, j)] = (o.box0, o.box1)
            for t, scorer in scorers.items():
                o = scorer.score(i, j)
                if o.box0 is not None and o.box1 is not None:
                    methods[f"points@{t:g}"][(s, i, j)] = (o.box0, o.box1)
    common = {pair: truth[pair] for pair in truth if all(pair in b for b in methods.values())}
    return {
        "pairs": len(truth),
        "points_per_view": float(np.mean(points_per_view)),
        "iou": {m: ious(truth, b) for m, b in methods.items()},
        "with_box": {m: len(b) for m, b in methods.items()},
        "common_pairs": len(common),
        "iou_common": {m: ious(common, b) for m, b in methods.items()},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", default=",".join(SETS))
    parser.add_argument("--tolerances", default="0.02,0.05,0.1")
    parser.add_argument("--out", type=Path, default=Path("bench_out/sparse_gt"))
    args = parser.parse_args()
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent")
        return 0
    tolerances = [float(t) for t in args.tolerances.split(",")]
    results = {}
    for name in args.sets.split(","):
        row = results[name] = measure(SETS[name](args.out), tolerances)
        print(
            f"{name}: {row['pairs']} pairs, {row['points_per_view']:.0f} points per view; box IoU against dense "
            "truth: " + ", ".join(f"{m} {v:.3f} ({row['with_box'][m]} with boxes)" for m, v in row["iou"].items())
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

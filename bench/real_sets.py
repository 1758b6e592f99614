"""Plain vs overlap-guided matching on every real set of ../shared/data, each set on its own, as users run it.

    python bench/real_sets.py [--sets all|a,b] [--matcher sift|disk+lightglue] [--modes none,model,matches]
        [--long-side 640] [--checkpoint CKPT] [--out bench_out/real_sets] [--prepare-only]

Two stages. ``prepare`` makes each set an evaluation input under ``OUT/<set>/`` (``input.json`` names it;
a re-run reuses what is there): an OETR-assets pairs file (``oetr.eval.ground_truth_files``; ground-truth boxes in
image pixels) where boxes can be had, a SuperGlue pairs file otherwise, or datagen shards. Images are read
from ../shared/data where they are (never copied); what is written goes under ``OUT``. The sets:

* ``strecha``: fountain-P11 and Herz-Jesus-P8, consecutive views (:func:`oetr.eval.strecha.write_pairs_file`); no boxes.
* ``scannet``: the 15 pairs of ``scannet_sample/pairs_with_gt.txt`` (SuperGlue format); no boxes.
* ``7scenes``: every pair of the 12 Kinect frames with an overlap of at least 0.05; poses from the
  camera-to-world ``.pose.txt`` files, RGB intrinsics fx = fy = 525, cx = 320, cy = 240; boxes from the
  depth registered to the colour camera (``bench/boxes.py``).
* ``megadepth``: the one MegaDepth pair, T_0to1 = poses[1462] @ inv(poses[1474]), boxes from its depth
  (``bench/guided.py``, :class:`datagen.training_pairs.overlap.PairScorer`).
* ``maupertuis``: its COLMAP model turned into shards by ``datagen build --depth points`` (depth interpolated from
  the model's SfM points, ``gt = "points"``), the scene in the ``val`` split, images stored at a long side of 1024.
* ``sceaux``, ``monstree`` and ``photos-<scene>`` (each of the ``photo_collections`` scenes the ``real-photos``
  pipeline holds back from training, pipelines.yaml): reconstructed from their photos alone by the toolkit's own SfM
  path, then built the same way::

      datagen -q reconstruct --photos PHOTOS --scenes S --out OUT/S/sfm
      datagen -q build --source colmap --root OUT/S/sfm/workspaces/S --depth points --out OUT/S/shards \\
          --min-overlap 0.1 --max-overlap 0.95 --pairs-per-scene 60 --max-size 1024 --val-scenes S

* ``graf``: the Oxford graffiti pair; no intrinsics, so no pose: box IoU only (exact homography).

The script is long because each set needs its own preparation; its one job is the per-set table, and the
stages share one output layout (``OUT/<set>/``), which is why they stay in one file.

``evaluate`` runs :func:`oetr.eval.runner.run_evaluation` (the engine of ``oetr evaluate``) on each set with
the overlap modes asked for, the matches cached per set in ``OUT/<set>/cache`` (a re-run matches nothing
again), each run's own report in ``OUT/<set>/<matcher>-<long side>/``. Printed: the pose AUC@5/10/20 (%,
OpenCV RANSAC at 1 px, the field's protocol) per set and mode with the mean over sets, then the mean box
IoU (both images of every pair, :func:`oetr.geometry.boxes.box_metrics`) of the whole image, the ``matches`` first
pass and the network, per set with ground-truth boxes. ``OUT/report.json`` and ``OUT/report.md`` hold the
tables of every matcher and long side run so far. Skipped when ../shared/data is absent.

Over 300 lines because it is one script, as every ``bench/`` script: each real set is a small reader of its own
layout, and all of them run and print side by side in one process.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import itertools
import json
import logging
import math
import os
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

# cv2 before anything that may import pycolmap (see oetr.cli.main).
import cv2
import numpy as np

from datagen.build.pipelines import load_pipeline
from oetr.cli.common import CHECKED, GUIDANCE_POLICIES
from oetr.data.record_checks import file_stem
from oetr.eval.cache import MatchCache
from oetr.eval.inputs import PairInput, open_pairs_file, open_shards
from oetr.eval.pair_stream import Pair
from oetr.eval.runner import run_evaluation
from oetr.eval.settings import EvaluationSettings
from oetr.eval.strecha import write_pairs_file
from oetr.geometry.boxes import box_metrics
from oetr.geometry.estimators import ESTIMATORS
from oetr.geometry.visibility import depth_overlap
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.first_pass import MatchesOverlap
from oetr.matchers import MATCHERS, make_matcher
from oetr.model import OETR

SHARED_DATA = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
BIN = Path(sys.executable).parent  # the environment's `oetr` and `datagen`
INPUT = "input.json"
MODES = ("none", "model", "matches")
BOX_ESTIMATORS = ("whole image", "matches", "model")
AUC_THRESHOLDS = (5, 10, 20)  # degrees
SEVEN_SCENES_MIN_OVERLAP = 0.05
# The photo_collections scenes held back from training (the real-photos pipeline's validation split): one set each.
HELD_BACK = load_pipeline("real-photos", Path(__file__).resolve().parents[1] / "pipelines.yaml")["build"]["val_scenes"]
EARLIER_SFM: list[Path] = []  # --sfm: earlier `datagen reconstruct` outputs to take scenes from
SHARD_BUILD = ["--min-overlap", "0.1", "--max-overlap", "0.95", "--pairs-per-scene", "60", "--max-size", "1024"]


@functools.cache
def bench_module(name: str):
    """A sibling benchmark script (``bench/<name>.py``) as a module: ``bench`` is not a package."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def numbers(*arrays) -> str:
    """Every value of ``arrays``, row-major, as pairs-file text."""
    return " ".join(f"{v:.12g}" for a in arrays for v in np.ravel(a))


def write_assets(lines: list[tuple], path: Path) -> Path:
    """An OETR-assets pairs file of ``(name0, name1, K0 (3, 3), K1 (3, 3), T_0to1 (4, 4), box0 (4,), box1 (4,))``
    tuples (boxes xyxy in image pixels)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{n0} {n1} {numbers(*rest)}\n" for n0, n1, *rest in lines))
    return path


def run_command(args: list, log: list[str]) -> None:
    """Run one of the project's commands (``oetr ...``, ``datagen ...``), recording its line in ``log``.

    Raises:
        subprocess.CalledProcessError: it failed (its output has been shown).
    """
    line = shlex.join(str(a) for a in args)
    log.append(line)
    print(f"  $ {line}", flush=True)
    subprocess.run([str(BIN / str(args[0])), *map(str, args[1:])], check=True)


# Stage 1: one evaluation input per set, described by OUT/<set>/input.json.


def prepare_strecha(root: Path, folder: Path) -> dict:
    """A SuperGlue pairs file of consecutive views of both scenes (no boxes)."""
    return {"pairs": str(write_pairs_file(root, folder / "pairs.txt")), "images": str(root)}


def prepare_scannet(root: Path, folder: Path) -> dict:
    """The sample's own SuperGlue pairs file (no boxes)."""
    return {"pairs": str(root / "pairs_with_gt.txt"), "images": str(root / "images")}


def prepare_7scenes(root: Path, folder: Path) -> dict:
    """Every pair of frames with an overlap of at least :data:`SEVEN_SCENES_MIN_OVERLAP` (registered depth)."""
    boxes = bench_module("boxes")
    K = boxes.SEVEN_SCENES_RGB_K
    frames = []
    for pose in sorted(root.glob("seq-*/frame-*.pose.txt")):
        stem = pose.name.removesuffix(".pose.txt")
        depth = boxes.registered_depth(cv2.imread(str(pose.with_name(f"{stem}.depth.png")), cv2.IMREAD_UNCHANGED))
        world_to_camera = np.linalg.inv(np.loadtxt(pose))  # the file holds camera-to-world
        frames.append((f"{pose.parent.name}/{stem}.color.jpg", depth, world_to_camera))
    lines = []
    for (n0, d0, T0), (n1, d1, T1) in itertools.combinations(frames, 2):
        geometry = boxes.seven_scenes_geometry(d0, T0, d1, T1)
        o0, o1, box0, box1 = depth_overlap(d0, d1, geometry, 0.05, 2)
        if min(o0, o1) >= SEVEN_SCENES_MIN_OVERLAP and box0 is not None and box1 is not None:
            lines.append((n0, n1, K, K, geometry.T_0to1.matrix, box0, box1))
    return {"pairs": str(write_assets(lines, folder / "pairs.txt")), "images": str(root)}


def prepare_megadepth(root: Path, folder: Path) -> dict:
    """The pair of the sample (image 0: scene_info index 1474, image 1: 1462), boxes from its depth maps."""
    pair = bench_module("guided").megadepth_pair(root)
    if pair is None:
        raise RuntimeError(f"{root}: the MegaDepth pair has no usable ground-truth boxes")
    K0, K1, T_0to1 = pair.geometry.camera0.K, pair.geometry.camera1.K, pair.geometry.T_0to1.matrix
    line = (pair.name0, pair.name1, K0, K1, T_0to1, pair.box0, pair.box1)
    return {"pairs": str(write_assets([line], folder / "pairs.txt")), "images": str(root)}


def build_shards(workspace: Path, scene: str, folder: Path, log: list[str], extra: tuple = ()) -> dict:
    """``datagen build`` of one COLMAP workspace into ``folder/shards``, the scene in the ``val`` split."""
    shards = folder / "shards"
    if not (shards / "manifest.json").is_file():
        run_command(["datagen", "-q", "build", "--source", "colmap", "--root", workspace, *extra, "--out", shards,
                     *SHARD_BUILD, "--val-scenes", scene], log)  # fmt: skip
    return {"shards": str(shards), "split": "val", "commands": log}


def prepare_maupertuis(root: Path, folder: Path) -> dict:
    """Shards of the shipped COLMAP text model (scene ``maupertuis_colmap``), depth interpolated from its points."""
    return build_shards(root, root.name, folder, [], ("--depth", "points"))


def reconstruct_and_build(photos: Path, folder: Path, scene: str) -> dict:
    """Reconstruct one photo collection with the toolkit's SfM path (``datagen reconstruct``: exhaustive pairs,
    COLMAP's SIFT, one self-calibrated camera per device, the quality gate), then :func:`build_shards` of its
    undistorted workspace with depth interpolated from its SfM points; each step is skipped when its output is
    there. ``--sfm DIR ...`` (:data:`EARLIER_SFM`): a ``datagen reconstruct`` output that holds the scene already (the
    ``real-photos`` pipeline's) is used as it is."""
    sfm, log = folder / "sfm", []
    sfm = next((d for d in EARLIER_SFM if (d / "workspaces" / scene / "sparse").is_dir()), sfm)
    workspace = sfm / "workspaces" / scene
    if not (workspace / "sparse").is_dir():
        try:
            run_command(["datagen", "-q", "reconstruct", "--photos", photos, "--scenes", scene, "--out", sfm], log)
        except subprocess.CalledProcessError as e:
            raise RuntimeError(f"{scene} did not pass the reconstruction's quality gate ({sfm / 'report.md'})") from e
    stats = json.loads((sfm / "scenes" / f"{scene}.json").read_text())
    keys = ("images", "registered", "points", "track_length", "reprojection_error")
    return {
        **build_shards(workspace, scene, folder, log, ("--depth", "points")),
        "reconstruction": {k: stats[k] for k in keys},
    }


def prepare_sceaux(root: Path, folder: Path) -> dict:
    """The 11 photos reconstructed by the toolkit (its ``K.txt`` is not used: self-calibrated, as a user's)."""
    return reconstruct_and_build(root, folder, root.name)


def prepare_monstree(root: Path, folder: Path) -> dict:
    """The 23 photos (19 portrait, 4 landscape: two cameras of one device) reconstructed by the toolkit."""
    return reconstruct_and_build(root, folder, root.name)


def photo_scene(scene: str):
    """The preparation of a held-back scene of ``photo_collections`` (never trained on: pipelines.yaml)."""
    return lambda root, folder: reconstruct_and_build(root, folder, scene)


def prepare_graf(root: Path, folder: Path) -> dict:
    """No poses: the box stage reads the pair and its homography from ``root`` itself."""
    return {"homography": str(root)}


# name: (folder of ../shared/data, prepare(root, out folder) -> input description)
SETS = {
    "strecha": ("strecha", prepare_strecha),
    "scannet": ("scannet_sample", prepare_scannet),
    "7scenes": ("7scenes_stairs", prepare_7scenes),
    "megadepth": ("megadepth_sample", prepare_megadepth),
    "maupertuis": ("maupertuis_colmap", prepare_maupertuis),
    "sceaux": ("sceaux_castle", prepare_sceaux),
    "monstree": ("monstree", prepare_monstree),
    "graf": ("graf_homography", prepare_graf),
    **{f"photos-{scene}": ("photo_collections", photo_scene(scene)) for scene in HELD_BACK},
}


def prepare_sets(names: list[str], out: Path) -> dict[str, dict]:
    """Prepare (or reuse) every set of ``names`` under ``out``: ``{set: input description}``, with the
    seconds it took; a set whose data is absent or whose preparation fails is left out (and said so)."""
    prepared = {}
    for name in names:
        shared, prepare = SETS[name]
        root, folder = SHARED_DATA / shared, out / name
        described = folder / INPUT
        if described.is_file():
            prepared[name] = json.loads(described.read_text())
            continue
        if not root.is_dir():
            print(f"{name}: {root} is absent, skipped")
            continue
        print(f"{name}: preparing from {root}", flush=True)
        start = time.perf_counter()
        folder.mkdir(parents=True, exist_ok=True)
        try:
            spec = prepare(root, folder)
        except (subprocess.CalledProcessError, RuntimeError, OSError) as e:
            print(f"{name}: preparation failed ({e}), skipped")
            continue
        spec["prepare_seconds"] = round(time.perf_counter() - start, 1)
        described.write_text(json.dumps(spec, indent=2) + "\n")
        print(f"{name}: prepared in {spec['prepare_seconds']:.0f} s", flush=True)
        prepared[name] = spec
    return prepared


# Stage 2: evaluation.


def open_input(spec: dict) -> PairInput | None:
    """The pairs of a prepared set (``None`` for a set without poses)."""
    if "pairs" in spec:
        return open_pairs_file(spec["pairs"], spec["images"])
    if "shards" in spec:
        return open_shards(spec["shards"], spec["split"])
    return None


def run_tag(
    matcher_name: str, settings: EvaluationSettings, checkpoint: Path | None = None, max_pairs: int | None = None
) -> str:
    """The name of a matcher, long side, guidance, network and pair count's runs and report entries, e.g.
    ``sift-640-checked100`` (the shipped network, every pair) or ``disk-lightglue-640-checked100-last-first20``
    (``last.ckpt``, at most 20 pairs of each set)."""
    guidance = "always" if settings.check is None else f"checked{settings.check.plain_enough}"
    network = f"-{checkpoint.stem}" if checkpoint else ""
    first = f"-first{max_pairs}" if max_pairs else ""
    return file_stem(f"{matcher_name}-{settings.long_side or 'native'}-{guidance}{network}{first}")


def evaluate_sets(
    set_names: list[str],
    matcher_name: str = "sift",
    modes=MODES,
    settings: EvaluationSettings | None = None,
    out: Path = Path("bench_out/real_sets"),
    model: OETR | None = None,
    checkpoint: Path | None = None,
    max_pairs: int | None = None,
) -> dict[str, dict]:
    """:func:`run_evaluation` of every prepared set with poses (``out/<set>/input.json``) in ``modes``,
    with the shipped network for ``model`` unless one is given (loaded from ``checkpoint``, which names
    the runs), on at most ``max_pairs`` pairs of each set (all by default; every k-th pair, so that the
    subset spans the set's images and overlaps as the whole does: a set lists its pairs image by image);
    ``{set: report}`` (``report.json``'s content, plus ``run``, its folder, and ``seconds``, its wall time)."""
    settings = settings or EvaluationSettings(long_side=640)
    if "model" in modes and model is None:
        model = OETR.pretrained()
    matcher = make_matcher(matcher_name)
    reports = {}
    for name in set_names:
        pair_input = open_input(json.loads((out / name / INPUT).read_text()))
        if pair_input is None:
            continue
        if max_pairs and pair_input.total and pair_input.total > max_pairs:
            step = math.ceil(pair_input.total / max_pairs)
            pairs = itertools.islice(pair_input.pairs, 0, None, step)
            pair_input = replace(pair_input, pairs=pairs, total=len(range(0, pair_input.total, step)))
        print(f"{name}: evaluating {pair_input.total} pairs, {matcher_name}, modes {', '.join(modes)}", flush=True)
        start = time.perf_counter()
        run = out / name / run_tag(matcher_name, settings, checkpoint, max_pairs)
        cache = MatchCache(out / name / "cache")
        report = run_evaluation(pair_input, matcher, modes, run, settings, model=model, match_pictures=2,
                                progress=False, info={"matcher": matcher_name}, cache=cache)  # fmt: skip
        reports[name] = {**report, "run": str(run), "seconds": round(time.perf_counter() - start, 1)}
    return reports


def box_pairs(spec: dict) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """``(image0, image1, gt box0, gt box1)`` of a prepared set's pairs with ground-truth boxes
    (``(H, W, 3)`` uint8 RGB images, xyxy boxes in their pixels); empty for a set without boxes."""
    if "homography" in spec:
        return [
            (p["image0"], p["image1"], p["gt0"], p["gt1"])
            for p in bench_module("boxes").graf_pairs(Path(spec["homography"]))
        ]
    pair_input = open_input(spec)
    if not pair_input.has_boxes:
        return []
    return [(p.image0, p.image1, p.box0, p.box1) for p in pair_input.pairs if isinstance(p, Pair)]


def whole_image(image0: np.ndarray, image1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The boxes of the whole images (xyxy pixels)."""
    return tuple(np.array([0.0, 0, im.shape[1], im.shape[0]]) for im in (image0, image1))


def box_estimators(model: OETR, threads: int | None) -> dict:
    """``{name: estimate(image0, image1) -> (box0, box1)}`` of :data:`BOX_ESTIMATORS`: the whole image, the
    ``matches`` first pass (its defaults, as ``oetr evaluate`` runs it) and the network at ``threads`` threads."""

    def predict(image0: np.ndarray, image1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        boxes = model.predict(image0, image1, color="rgb", threads=threads)
        return boxes["box0"], boxes["box1"]

    return dict(zip(BOX_ESTIMATORS, (whole_image, MatchesOverlap(), predict), strict=True))


def evaluate_boxes(set_names: list[str], model: OETR, out: Path, threads: int | None = 1) -> dict[str, dict]:
    """Per prepared set with ground-truth boxes: its pair count, seconds per pair of each estimator of
    :func:`box_estimators` and, per estimator, :func:`box_metrics` over both images of every pair."""
    estimators = box_estimators(model, threads)
    results = {}
    for name in set_names:
        pairs = box_pairs(json.loads((out / name / INPUT).read_text()))
        if not pairs:
            continue
        gt = np.array([box for p in pairs for box in p[2:]])
        results[name] = {"pairs": len(pairs), "seconds_per_pair": {}}
        for estimator, estimate in estimators.items():
            start = time.perf_counter()
            predicted = np.array([box for im0, im1, *_ in pairs for box in estimate(im0, im1)])
            results[name]["seconds_per_pair"][estimator] = round((time.perf_counter() - start) / len(pairs), 4)
            results[name][estimator] = box_metrics(predicted, gt)
    return results


# Tables and reports.


def pose_table(sets: dict[str, dict], modes, estimator: str) -> str:
    """Markdown: a row per set of :func:`summary`'s ``sets`` (pairs, ``estimator``'s AUC@5/10/20 in % per mode,
    seconds per pair of each mode, boxes and matching, as measured when matched) and the mean over sets."""
    keys = [(m, f"auc@{t}") for m in modes for t in AUC_THRESHOLDS]
    rows = [
        "| set | pairs | " + " | ".join(f"{m} {k}" for m, k in keys) + " | s/pair " + " / ".join(modes) + " |",
        "|---" * (len(keys) + 3) + "|",
    ]
    for name, s in sets.items():
        cells = " | ".join(f"{100 * s['poses'][estimator][m][k]:.1f}" for m, k in keys)
        timing = " / ".join(f"{s['seconds_per_pair'][m]:.2f}" for m in modes)
        rows.append(f"| {name} | {s['pairs']} | {cells} | {timing} |")
    if sets:
        mean = {(m, k): np.mean([s["poses"][estimator][m][k] for s in sets.values()]) for m, k in keys}
        cells = " | ".join(f"{100 * mean[key]:.1f}" for key in keys)
        rows.append(f"| mean of sets | {sum(s['pairs'] for s in sets.values())} | {cells} | |")
    return "\n".join(rows)


def paths_table(sets: dict[str, dict], modes) -> str:
    """Markdown: the matching paths each guided mode took, per set (which pairs were matched in their boxes)."""
    guided = [m for m in modes if m != "none"]
    rows = ["| set | " + " | ".join(guided) + " |", "|---" * (len(guided) + 1) + "|"]
    for name, s in sets.items():
        cells = [", ".join(f"{path} {n}" for path, n in sorted(s["paths"][m].items())) for m in guided]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def box_table(boxes: dict[str, dict]) -> str:
    """Markdown: a row per set of :func:`evaluate_boxes`'s result (pairs, mean box IoU per estimator) and the
    mean over sets."""
    rows = ["| set | pairs | " + " | ".join(BOX_ESTIMATORS) + " |", "|---" * (len(BOX_ESTIMATORS) + 2) + "|"]
    for name, result in boxes.items():
        cells = " | ".join(f"{result[e]['iou']:.3f}" for e in BOX_ESTIMATORS)
        rows.append(f"| {name} | {result['pairs']} | {cells} |")
    if boxes:
        means = " | ".join(f"{np.mean([r[e]['iou'] for r in boxes.values()]):.3f}" for e in BOX_ESTIMATORS)
        rows.append(f"| mean of sets | {sum(r['pairs'] for r in boxes.values())} | {means} |")
    return "\n".join(rows)


def summary(reports: dict[str, dict], boxes: dict[str, dict], matcher_name: str, modes, settings) -> dict:
    """One run's entry of ``report.json``: the settings; per set its pairs, skips, AUC and precision per mode,
    seconds per pair, the cache's hits and misses, the run's folder and wall seconds; the box metrics."""
    sets = {
        name: {
            "pairs": r["pairs"],
            "skipped": r["skipped"]["count"],
            "poses": {
                e: {m: {f"auc@{t}": r["poses"][m][e][f"auc@{t}"] for t in AUC_THRESHOLDS} for m in modes}
                for e in settings.estimators
            },
            "paths": {m: r["modes"][m]["paths"] for m in modes},
            "precision": {m: r["modes"][m]["precision"] for m in modes},
            "seconds_per_pair": {m: r["modes"][m]["seconds_per_pair"] for m in modes},
            "cache": r.get("cache"),
            "run": r["run"],
            "seconds": r["seconds"],
        }
        for name, r in reports.items()
    }
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    return {
        "matcher": matcher_name,
        "modes": list(modes),
        "settings": asdict(settings),
        "commit": commit,
        "sets": sets,
        "boxes": boxes,
    }


def markdown(entry: dict) -> str:
    """The markdown section of one run's entry (:func:`summary`)."""
    settings = entry["settings"]
    guidance = (
        "always" if settings["check"] is None else f"checked, plain enough at {settings['check']['plain_enough']}"
    )
    text = (
        f"## {entry['matcher']}, long side {settings['long_side']}, model guidance {guidance} ({entry['commit']})\n\n"
    )
    for estimator in settings["estimators"]:
        text += f"Pose AUC (%), {estimator} at {settings['ransac_threshold']:g} px:\n\n"
        text += f"{pose_table(entry['sets'], entry['modes'], estimator)}\n\n"
    text += f"Matching paths:\n\n{paths_table(entry['sets'], entry['modes'])}\n\n"
    if entry["boxes"]:
        text += "Mean box IoU (both images of every pair; seconds per pair in report.json):\n\n"
        text += f"{box_table(entry['boxes'])}\n"
    return text


def write_reports(out: Path, tag: str, entry: dict) -> None:
    """Add (or replace) ``tag``'s entry in ``out/report.json`` and write ``out/report.md`` from every entry."""
    path = out / "report.json"
    everything = json.loads(path.read_text()) if path.is_file() else {}
    everything[tag] = json.loads(json.dumps(entry))  # JSON keys, as read back
    path.write_text(json.dumps(everything, indent=2) + "\n")
    sections = [markdown(e) for e in everything.values()]
    (out / "report.md").write_text("# Plain vs guided matching on the real sets\n\n" + "\n".join(sections))


def _names(choices):
    def parse(text: str) -> list[str]:
        names = list(choices) if text == "all" else [n.strip() for n in text.split(",") if n.strip()]
        unknown = [n for n in names if n not in choices]
        if unknown or not names:
            raise argparse.ArgumentTypeError(f"expected 'all' or some of {', '.join(choices)}, got {text!r}")
        return names

    return parse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", type=_names(SETS), default=list(SETS), help="all (default) or a,b,...")
    parser.add_argument("--matcher", choices=list(MATCHERS), default="sift", help="local features (default sift)")
    parser.add_argument("--modes", type=_names(MODES), default=list(MODES), help="overlap modes (default all three)")
    parser.add_argument("--long-side", type=int, default=640, help="plain matching's long side (default 640)")
    parser.add_argument("--checkpoint", type=Path, help="the network of the model mode (default: the shipped one)")
    parser.add_argument("--out", type=Path, default=Path("bench_out/real_sets"), help="default bench_out/real_sets")
    parser.add_argument(
        "--guidance", choices=GUIDANCE_POLICIES, default=CHECKED, help="the model mode's (default checked)"
    )
    parser.add_argument("--plain-enough", type=int, default=GuidanceCheck.plain_enough, help="of --guidance checked")
    parser.add_argument(
        "--estimators", type=_names(ESTIMATORS), default=["ransac", "poselib"], help="default ransac,poselib"
    )
    parser.add_argument(
        "--max-pairs",
        type=int,
        help="match at most N pairs of each set, every k-th (DISK takes seconds a pair on CPUs)",
    )
    parser.add_argument("--no-boxes", action="store_true", help="leave out the box IoU stage")
    parser.add_argument(
        "--sfm",
        type=Path,
        nargs="+",
        default=[],
        help="datagen reconstruct outputs whose scenes are used instead of reconstructing them",
    )
    parser.add_argument("--prepare-only", action="store_true", help="materialise the sets, evaluate nothing")
    args = parser.parse_args()
    global EARLIER_SFM
    EARLIER_SFM = args.sfm
    if not SHARED_DATA.is_dir():
        print(f"{SHARED_DATA} is absent: nothing to evaluate")
        return
    logging.getLogger("datagen").setLevel(logging.ERROR)  # the MegaDepth scene_info lists 1763 absent images
    names = list(prepare_sets(args.sets, args.out))
    if args.prepare_only or not names:
        return
    check = GuidanceCheck(plain_enough=args.plain_enough) if args.guidance == CHECKED else None
    settings = EvaluationSettings(long_side=args.long_side, estimators=tuple(args.estimators), check=check)
    model = OETR.from_checkpoint(args.checkpoint) if args.checkpoint else OETR.pretrained()
    if args.max_pairs is not None and args.max_pairs < 1:
        parser.error("--max-pairs must be at least 1")
    reports = evaluate_sets(names, args.matcher, args.modes, settings, args.out, model, args.checkpoint, args.max_pairs)
    start = time.perf_counter()
    boxes = {} if args.no_boxes else evaluate_boxes(names, model, args.out, settings.model_threads)
    print(f"boxes: {time.perf_counter() - start:.0f} s")
    entry = summary(reports, boxes, args.matcher, args.modes, settings)
    write_reports(args.out, run_tag(args.matcher, settings, args.checkpoint, args.max_pairs), entry)
    print(markdown(json.loads(json.dumps(entry))))
    print(f"reports in {args.out / 'report.json'} and {args.out / 'report.md'}")


if __name__ == "__main__":
    main()

"""Overlap-guided matching for reconstruction: ``oetr pairs``, ``oetr match`` and ``oetr reconstruct`` on
image sets, with ``--overlap none``, ``model`` and ``matches``, per matcher and per way of detecting keypoints
(``--keypoints per-image``, detected once per image, or ``per-pair``, in each pair's crops).

The sets: the Strecha scenes (ground-truth cameras), ``sceaux_castle`` and ``monstree`` of ``../shared/data``
(no ground truth: registered images, points, tracks and reprojection error only), and the rendered scene of
``tests/oetr/cli/test_guided_reconstruction.py`` at 480 and 960 px (``rendered-480``, ``rendered-960``: ground truth
from the renderer, whose intrinsics ``oetr reconstruct --cameras`` is given, as in the test: without them the
self-calibration of this weakly textured scene decides what registers). For each set, matcher, keypoint mode
and overlap mode, every pair of the set's images is matched (the three commands as users run them, through
``oetr.cli.main.main``), reconstructed with pycolmap (cameras from the image reader, EXIF or a guess, refined,
unless known; one mapping thread, so that a run is repeatable), and the model
is aligned to the ground-truth cameras (similarity of the camera centres) to give rotation and position
errors (:mod:`oetr.sfm.report` defines every column). One ``report.md``/``report.json`` per set, matcher and
keypoint mode under ``--out``, and one table of all of them printed (every set on its own row).

    python bench/reconstruct.py [--data ../shared/data] [--sets fountain-P11,Herz-Jesus-P8,sceaux_castle,...]
        [--matchers sift,disk+lightglue] [--overlap none,model,matches] [--keypoints per-image,per-pair]
        [--long-side 1024] [--out bench_out/reconstruct]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: the other order breaks cv2's PNG writing)

from datagen.sources import open_source
from datagen.synth.generate import SynthSettings, write_synthetic
from oetr.cli.main import main as oetr
from oetr.eval.strecha import SCENES, read_camera
from oetr.sfm import Run, pose_accuracy, write_report
from oetr.sfm.reconstruct import ReconstructionResult
from oetr.sfm.stats import ModelStats, registered_poses

REAL = ("sceaux_castle", "monstree")  # real collections without ground truth
RENDERED = {"rendered-480": 480, "rendered-960": 960}  # the guided-reconstruction test's scene, at two sizes


def ground_truth(scene: Path) -> dict:
    """``{image name: (Camera, cam_from_world)}`` of a Strecha scene."""
    files = sorted((scene / "gt_dense_cameras").glob("*.camera"))
    return {p.name.removesuffix(".camera"): read_camera(p) for p in files}


def load_result(folder: Path) -> ReconstructionResult:
    """What ``oetr reconstruct`` wrote into ``folder``, with the registered poses of its largest model."""
    import pycolmap

    saved = json.loads((folder / "reconstruction.json").read_text())
    model = Path(saved["model_dir"]) if saved["model_dir"] else None
    poses = registered_poses(pycolmap.Reconstruction(str(model))) if model else {}
    stats = saved["stats"]
    return ReconstructionResult(
        out_dir=folder,
        database=Path(saved["database"]),
        model_dir=model,
        num_models=saved["num_models"],
        num_pairs=saved["num_pairs"],
        num_verified_pairs=saved["num_verified_pairs"],
        num_inlier_matches=saved["num_inlier_matches"],
        stats=ModelStats(**stats),
        poses=poses,
        timings=saved["timings"],
    )


def rendered(long_side: int, out: Path) -> tuple[Path, dict, Path]:
    """The scene of ``tests/oetr/cli/test_guided_reconstruction.py`` rendered at ``long_side`` under ``out``: its
    image folder, ``{name: (Camera, cam_from_world)}`` and a cameras file of its intrinsics."""
    config = SynthSettings(
        scenes=1, views=8, long_side=long_side, seed=2, distance=(8.0, 12.0), supersample=1, photometric=0.0
    )
    if not (out / "synth000").is_dir():
        write_synthetic(out, config, progress=False)
    scene = open_source("synthetic", out).load_scene("synth000")
    images = scene.views[0].image_path.parent
    truth = {v.image_path.relative_to(images).as_posix(): (v.camera, v.cam_from_world) for v in scene.views}
    cameras = out / "cameras.txt"
    lines = [f"{n} PINHOLE {c.width} {c.height} {' '.join(map(str, c.pinhole_params))}" for n, (c, _) in truth.items()]
    cameras.write_text("\n".join(lines) + "\n")
    return images, truth, cameras


def image_set(name: str, data: Path, out: Path) -> tuple[Path, dict | None, Path | None]:
    """The image folder of set ``name``, its ground truth (``None`` without) and known intrinsics (``None``)."""
    if name in RENDERED:
        return rendered(RENDERED[name], out / name / "render")
    if name in REAL:
        return data / name / "images", None, None
    scene = data / "strecha" / name
    return scene / "images", ground_truth(scene), None


def run_one(
    images: Path, pairs: Path, out: Path, flags: list[str], label: str, truth: dict | None, cameras: Path | None
) -> Run:
    match_dir, sfm_dir = out / "match", out / "sfm"
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    assert oetr(["match", "--images", str(images), "--pairs", str(pairs), "--out", str(match_dir), *flags, "-q"]) == 0
    match_s = time.perf_counter() - start
    reconstruct = ["reconstruct", "--images", str(images), "--matches", str(match_dir), "--out", str(sfm_dir)]
    known = [] if cameras is None else ["--cameras", str(cameras)]
    code = oetr([*reconstruct, "--threads", "1", *known])
    assert code in (0, 2)  # 2: no model, reported as 0 registered
    result = load_result(sfm_dir)
    accuracy = pose_accuracy(result.poses, truth) if truth else None
    return Run(label, result, accuracy, match_time=match_s)


def _value(value: float | None, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def row(set_name: str, matcher: str, keypoints: str, run: Run) -> str:
    s, a = run.result.stats, run.accuracy
    cells = [set_name, matcher, keypoints, run.label, f"{s.num_registered}/{s.num_images}", str(s.num_points3D)]
    cells += [_value(s.mean_track_length, 2), _value(s.mean_reprojection_error, 3), f"{run.match_time:.1f}"]
    if a is None:
        cells += ["–"] * 7
    else:
        cells += [_value(a.median_rotation_error, 3), _value(a.median_position_error, 4)]
        cells += [f"{100 * v:.0f}" for v in [*a.rotation_shares.values(), *a.position_shares.values()]]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/data"))
    parser.add_argument("--sets", default=",".join([*SCENES, *REAL, *RENDERED]))
    parser.add_argument("--matchers", default="sift,disk+lightglue")
    parser.add_argument("--overlap", default="none,model,matches")
    parser.add_argument("--keypoints", default="per-image,per-pair")
    parser.add_argument("--long-side", type=int, default=1024)
    parser.add_argument("--out", type=Path, default=Path("bench_out/reconstruct"))
    args = parser.parse_args()
    header = (
        "| set | matcher | keypoints | overlap | registered | points | track | reproj px | match s | "
        "rot° | pos | ≤1° | ≤5° | ≤10° | ≤1% | ≤5% |"
    )
    rows = []
    for set_name in args.sets.split(","):
        images, truth, cameras = image_set(set_name, args.data, args.out)
        if not images.is_dir():
            print(f"{set_name}: {images} not found, skipped")
            continue
        pairs = args.out / set_name / "pairs.txt"
        pairs.parent.mkdir(parents=True, exist_ok=True)
        assert oetr(["pairs", "--images", str(images), "--out", str(pairs), "--exhaustive"]) == 0
        for matcher in args.matchers.split(","):
            for keypoints in args.keypoints.split(","):
                runs = []
                for mode in args.overlap.split(","):
                    out = args.out / set_name / matcher / keypoints / mode
                    flags = ["--matcher", matcher, "--overlap", mode, "--keypoints", keypoints]
                    flags += ["--long-side", str(args.long_side)]
                    runs.append(run_one(images, pairs, out, flags, mode, truth, cameras))
                    rows.append(row(set_name, matcher, keypoints, runs[-1]))
                    print(rows[-1], flush=True)
                write_report(runs, args.out / set_name / matcher / keypoints)
    print("\n" + header + "\n|" + "---|" * header.count(" | ") + "---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()

"""Overlap-guided matching for reconstruction: ``oetr pairs``, ``oetr match`` and ``oetr reconstruct`` on the
Strecha scenes (ground-truth cameras), with ``--overlap none``, ``model`` and ``matches``, per matcher.

For each scene and matcher, every pair of the scene's images is matched in each overlap mode (the three
commands as users run them, through ``oetr.cli.main``), reconstructed with pycolmap (cameras from the image
reader: EXIF or a guess, refined), and the model is aligned to the ground-truth cameras (similarity of the
camera centres) to give rotation and position errors (:mod:`oetr.sfm.report` defines every column). One
``report.md``/``report.json`` per scene and matcher under ``--out``, and one table of all of them printed.

    python bench/reconstruct.py [--data ../shared/data/strecha] [--matchers sift,disk+lightglue]
        [--overlap none,model,matches] [--long-side 1024] [--out bench_out/reconstruct]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: the other order breaks cv2's PNG writing)

from oetr.cli import main as oetr
from oetr.sfm import Run, pose_accuracy, write_report
from oetr.sfm.reconstruct import ReconstructionResult
from oetr.sfm.stats import ModelStats, registered_poses
from oetr.strecha import SCENES, read_camera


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


def run_one(images: Path, pairs: Path, out: Path, matcher: str, mode: str, long_side: int, truth: dict) -> Run:
    match_dir, sfm_dir = out / "match", out / "sfm"
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    flags = ["--matcher", matcher, "--overlap", mode, "--long-side", str(long_side), "-q"]
    assert oetr(["match", "--images", str(images), "--pairs", str(pairs), "--out", str(match_dir), *flags]) == 0
    match_s = time.perf_counter() - start
    code = oetr(["reconstruct", "--images", str(images), "--matches", str(match_dir), "--out", str(sfm_dir)])
    assert code in (0, 2)  # 2: no model, reported as 0 registered
    result = load_result(sfm_dir)
    return Run(mode, result, pose_accuracy(result.poses, truth), match_time=match_s)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/data/strecha"))
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--matchers", default="sift,disk+lightglue")
    parser.add_argument("--overlap", default="none,model,matches")
    parser.add_argument("--long-side", type=int, default=1024)
    parser.add_argument("--out", type=Path, default=Path("bench_out/reconstruct"))
    args = parser.parse_args()
    rows = []
    for scene_name in args.scenes.split(","):
        scene = args.data / scene_name
        images, truth = scene / "images", ground_truth(scene)
        pairs = args.out / scene_name / "pairs.txt"
        pairs.parent.mkdir(parents=True, exist_ok=True)
        assert oetr(["pairs", "--images", str(images), "--out", str(pairs), "--exhaustive"]) == 0
        for matcher in args.matchers.split(","):
            runs = []
            for mode in args.overlap.split(","):
                out = args.out / scene_name / matcher / mode
                runs.append(run_one(images, pairs, out, matcher, mode, args.long_side, truth))
                s, a = runs[-1].result.stats, runs[-1].accuracy
                rows.append(
                    f"| {scene_name} | {matcher} | {mode} | {s.num_registered}/{s.num_images} | {s.num_points3D} | "
                    f"{s.mean_track_length or 0:.2f} | {s.mean_reprojection_error or 0:.3f} | "
                    f"{runs[-1].match_time:.0f} | {runs[-1].result.timings['mapping']:.1f} | "
                    f"{a.median_rotation_error if a.median_rotation_error is not None else float('nan'):.3f} | "
                    f"{a.median_position_error if a.median_position_error is not None else float('nan'):.4f} | "
                    + " | ".join(f"{100 * v:.0f}" for v in [*a.rotation_shares.values(), *a.position_shares.values()])
                    + " |"
                )
                print(rows[-1], flush=True)
            write_report(runs, args.out / scene_name / matcher)
    print("\n| scene | matcher | overlap | registered | points | track | reproj px | match s | mapping s | "
          "rot° | pos | ≤1° | ≤5° | ≤10° | ≤1% | ≤5% |")  # fmt: skip
    print("|" + "---|" * 16)
    print("\n".join(rows))


if __name__ == "__main__":
    main()

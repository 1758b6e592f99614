"""The toolkit's SfM path against pycolmap's own pipeline on real photo collections, scene by scene.

    python bench/photo_sfm.py [--photos DIR ...] [--scenes a,b] [--ours DIR] [--out bench_out/photo_sfm]

For each collection of each ``--photos`` folder (default: ``../shared/data/photo_collections``, ``sceaux_castle``
and ``monstree``):

* **pycolmap**, as its documentation runs it: ``extract_features`` (one camera for the scene, ``CameraMode.SINGLE``;
  a scene of several image sizes keeps the images of the first size, as pycolmap does), ``match_exhaustive``,
  ``incremental_mapping``; the largest model;
* **ours**: ``datagen reconstruct`` with its defaults (``--ours DIR ...``: earlier runs' outputs, one per ``--photos``
  folder, resumed: read as they are when made with the same settings).

Printed per scene, both side by side: registered images, 3D points, mean track length, and the same two counted
over *distinct places*: pycolmap keeps the two orientations COLMAP's SIFT gives a place as two keypoints, which
triangulate as two points (or observe one point twice), so its raw counts include the same place twice; ours
pools an image's keypoints at one place into one (:mod:`oetr.hloc.keypoint_pool`). A place is an image's keypoint
position (to 0.01 px); points observed at one place of one image are one distinct point (union-find), and a
distinct point's track is its distinct (image, place) observations. Then the mean reprojection error and the
seconds of each. ``OUT/report.json`` and ``OUT/report.md`` hold the table; each pipeline's output is reused when
there. Skipped (with a message) when ../shared/data is absent.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import pycolmap

from datagen.photos.collections import find_collections
from datagen.photos.config import SfMSettings
from datagen.photos.run import run_reconstruct

SHARED = Path(os.environ.get("OETR_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
DEFAULT_PHOTOS = ("photo_collections", "sceaux_castle", "monstree")


def model_counts(model_dir: Path | None, images: int) -> dict:
    """Registered images, points, mean track length (raw and over distinct places), mean reprojection error."""
    if model_dir is None or not (model_dir / "images.bin").is_file():
        return {"images": images, "registered": 0, "points": 0, "track": None, "places": 0, "place_track": None,
                "error": None}  # fmt: skip
    rec = pycolmap.Reconstruction(model_dir)
    parent: dict[int, int] = {}

    def root(p: int) -> int:
        while parent.setdefault(p, p) != p:
            p = parent[p]
        return p

    at_place: dict[tuple, list[int]] = defaultdict(list)
    observations = 0
    for point_id, point in rec.points3D.items():
        for element in point.track.elements:
            xy = rec.images[element.image_id].points2D[element.point2D_idx].xy
            at_place[(element.image_id, round(float(xy[0]), 2), round(float(xy[1]), 2))].append(point_id)
            observations += 1
    for points in at_place.values():
        for other in points[1:]:
            parent[root(other)] = root(points[0])
    places = len({root(p) for p in rec.points3D})
    points = rec.num_points3D()
    return {
        "images": images,
        "registered": rec.num_reg_images(),
        "points": points,
        "track": observations / points if points else None,
        "places": places,
        "place_track": len(at_place) / places if places else None,
        "error": rec.compute_mean_reprojection_error() if points else None,
    }


def pycolmap_pipeline(images: Path, out: Path) -> tuple[Path | None, float]:
    """pycolmap's own pipeline (module docstring) into ``out``; the largest model's folder and the seconds."""
    done = out / "seconds.txt"
    if not done.is_file():
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        start = time.perf_counter()
        database = out / "database.db"
        pycolmap.logging.minloglevel = 2
        pycolmap.extract_features(database, images, camera_mode=pycolmap.CameraMode.SINGLE)
        pycolmap.match_exhaustive(database)
        models = pycolmap.incremental_mapping(database, images, out / "sparse")
        best = max(models, key=lambda k: models[k].num_reg_images(), default=None)
        (out / "largest.txt").write_text("" if best is None else str(best))
        done.write_text(f"{time.perf_counter() - start:.1f}")
    best = (out / "largest.txt").read_text()
    return (out / "sparse" / best if best else None), float(done.read_text())


def ours(photos: Path, scenes: list[str], out: Path) -> dict[str, dict]:
    report = run_reconstruct(SfMSettings(photos=str(photos), scenes=scenes), out, progress=False)
    return {r["scene"]: r for r in report["results"]}


def _cell(value, digits: int = 0) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table(rows: list[dict]) -> str:
    head = ("| scene | images | registered: pycolmap / ours | points | track | distinct points | distinct track | "
            "error px | seconds |")  # fmt: skip
    lines = [head, "|" + "---|" * 9]
    for row in rows:
        p, o = row["pycolmap"], row["ours"]
        lines.append(
            f"| {row['scene']} | {p['images']} | {p['registered']} / {o['registered']} | "
            f"{p['points']} / {o['points']} | "
            f"{_cell(p['track'], 2)} / {_cell(o['track'], 2)} | {p['places']} / {o['places']} | "
            f"{_cell(p['place_track'], 2)} / {_cell(o['place_track'], 2)} | {_cell(p['error'], 2)} / "
            f"{_cell(o['error'], 2)} | {row['seconds']['pycolmap']:.0f} / {row['seconds']['ours']:.0f} |"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=Path, nargs="+", default=[SHARED / name for name in DEFAULT_PHOTOS])
    parser.add_argument("--scenes", help="only these scenes (a,b,...)")
    parser.add_argument(
        "--ours", type=Path, nargs="+", help="earlier datagen reconstruct outputs, one per --photos (default: run it)"
    )
    parser.add_argument("--out", type=Path, default=Path("bench_out/photo_sfm"))
    args = parser.parse_args()
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} is absent")
        return 0
    rows = []
    if args.ours and len(args.ours) != len(args.photos):
        parser.error("--ours needs one output folder per --photos folder")
    for k, photos in enumerate(args.photos):
        collections = find_collections(photos)
        wanted = [s for s in collections if not args.scenes or s in args.scenes.split(",")]
        if not wanted:
            continue
        ours_out = args.ours[k] if args.ours else args.out / "ours" / photos.name
        results = ours(photos, wanted, ours_out)
        for scene in wanted:
            names = [p for p in collections[scene].rglob("*") if p.is_file()]
            model, seconds = pycolmap_pipeline(collections[scene], args.out / "pycolmap" / scene)
            result = results[scene]
            sfm = ours_out / "sfm" / scene / "sparse" / "0"
            rows.append({
                "scene": scene,
                "pycolmap": model_counts(model, len(names)),
                "ours": model_counts(sfm if result["registered"] else None, result["images"]),
                "seconds": {"pycolmap": seconds, "ours": sum(result["seconds"].values())},
                "ours_passed_gate": result["passed"],
            })  # fmt: skip
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(rows, indent=1) + "\n")
    (args.out / "report.md").write_text(table(rows) + "\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

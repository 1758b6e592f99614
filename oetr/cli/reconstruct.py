"""``oetr reconstruct``: a COLMAP model from the files of ``oetr match`` (or hloc's), with pycolmap alone
(:func:`oetr.sfm.reconstruct`)."""

from __future__ import annotations

from pathlib import Path

from oetr.cli.common import CommandError, add_max_pixels, check_max_pixels
from oetr.data.images import MAX_PIXELS, image_file_size
from oetr.hloc.io import list_images, list_pairs, read_colmap_keypoints, read_matches
from oetr.hloc.match_outputs import FEATURES, MATCHES_FILE, check_outputs
from oetr.hloc.pair_lists import check_name, read_pairs
from oetr.sfm import ReconstructionSettings, reconstruct
from oetr.sfm.camera_file import read_cameras
from oetr.sfm.database import CAMERA_MODES
from oetr.sfm.reconstruct import RESULT


def add_reconstruct(subparsers) -> None:
    p = subparsers.add_parser(
        "reconstruct",
        help="reconstruct a COLMAP model from oetr match's features.h5 and matches.h5 (pycolmap)",
        description="Import the keypoints and matches of --matches (features.h5, matches.h5: oetr match's or "
        "hloc's) into a COLMAP database, verify every matched pair geometrically and map incrementally, all "
        "with pycolmap; writes database.db, the models largest first in sparse/0, sparse/1, ... and "
        f"{RESULT} (registered images, points, track length, reprojection error, times) into --out. Symbolic links "
        "inside --images are followed, files and folders alike; names are paths under --images, without '..' parts.",
    )
    p.add_argument("--images", type=Path, required=True, metavar="DIR", help="the folder the image names are in")
    p.add_argument(
        "--matches", type=Path, required=True, metavar="DIR", help=f"folder of {FEATURES} and {MATCHES_FILE}"
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--pairs", type=Path, metavar="FILE", help="only these pairs (default: every pair in matches.h5)")
    p.add_argument(
        "--camera-mode",
        choices=CAMERA_MODES,
        default=ReconstructionSettings.camera_mode,
        help="auto (default): one camera for the images of a folder with the same size and EXIF camera (or no EXIF "
        "focal length: one device, its focal length found by bundle adjustment); per_image: a camera each (only "
        "where every image has an EXIF focal length); per_folder; single: one for all",
    )
    p.add_argument(
        "--camera-model",
        default=ReconstructionSettings.camera_model,
        help="COLMAP camera model, focal length from EXIF or 1.2 x the long side (default SIMPLE_RADIAL)",
    )
    p.add_argument(
        "--cameras",
        type=Path,
        metavar="FILE",
        help="known intrinsics, kept fixed: a line 'name SIMPLE_PINHOLE|PINHOLE W H params...' per image "
        "(hloc's format), or one 3x3 matrix for images of one size (a K.txt); default: EXIF or a guess, refined",
    )
    p.add_argument(
        "--min-model-size", type=int, metavar="N", help="keep models of at least N images (default: COLMAP's)"
    )
    p.add_argument(
        "--mapping-trials",
        type=int,
        default=ReconstructionSettings.mapping_trials,
        metavar="N",
        help="incremental mappings tried with seeds SEED, SEED+1, ... until one registers every image with a "
        "verified pair; the one registering most images is kept (default "
        f"{ReconstructionSettings.mapping_trials}: the mapper's initial pair decides much, and varies with the seed)",
    )
    add_max_pixels(p)
    p.add_argument("--threads", type=int, default=-1, help="CPU threads of verification and mapping (default: all)")
    p.add_argument("--seed", type=int, default=0, help="random seed of RANSAC and mapping (default 0)")
    p.add_argument("-v", "--verbose", action="store_true", help="pycolmap's own log")
    p.set_defaults(run=run_reconstruct)


def read_match_files(folder: Path, pairs_file: Path | None = None):
    """``({name: (N, 2) COLMAP keypoints}, {(name0, name1): (M, 2) indices})`` of ``folder``'s files, for
    the pairs of ``pairs_file`` or every stored pair. The files are untrusted (:mod:`oetr.hloc.h5_checks`):
    image names must be relative paths inside the images folder, as in a pairs file.

    Raises:
        CommandError, ValueError: naming the file and the problem.
    """
    features, matches_file = folder / FEATURES, folder / MATCHES_FILE
    for path in (features, matches_file):
        if not path.is_file():
            raise CommandError(f"{path}: not found (run oetr match --out {folder} first)")
    check_outputs(folder)
    try:
        names = list_images(features)
        for name in names:
            if why := check_name(name):
                raise CommandError(f"{features}: image {name}: {why}")
        if pairs_file is None:
            pairs = list_pairs(matches_file, names)
        else:
            pairs = [(p.name0, p.name1) for p in read_pairs(pairs_file).pairs]
            if missing := next((n for pair in pairs for n in pair if n not in names), None):
                raise CommandError(f"{features}: no features of image {missing}, named in {pairs_file}")
        keypoints = {name: read_colmap_keypoints(features, name) for name in names}
        matches = {
            (a, b): read_matches(matches_file, a, b, (len(keypoints[a]), len(keypoints[b])))[0] for a, b in pairs
        }
    except OSError as e:  # h5py: not an HDF5 file, truncated
        raise CommandError(f"{features.parent}: cannot read the match files ({e})") from e
    if not matches:
        raise CommandError(f"{matches_file}: no pair to reconstruct from")
    return keypoints, matches


def check_camera_model(name: str) -> None:
    """Refuse a camera model pycolmap does not know, naming the ones it does (before anything is read)."""
    from oetr.utils.colmap import pycolmap

    known = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
    if name not in known:
        raise CommandError(f"--camera-model {name}: not a COLMAP camera model; one of {', '.join(known)}")


def image_sizes(folder: Path, names, max_pixels: int = MAX_PIXELS) -> dict[str, tuple[int, int]]:
    """``{name: (W, H)}`` from the images' headers (nothing decoded); raises
    :class:`oetr.data.images.ImageFileError` naming a missing or undecodable image, or one of more than
    ``max_pixels`` pixels."""
    return {name: image_file_size(folder / name, max_pixels) for name in names}


def run_reconstruct(args) -> int:
    check_camera_model(args.camera_model)
    check_max_pixels(args)
    if args.mapping_trials < 1:
        raise CommandError("--mapping-trials must be at least 1")
    if args.min_model_size is not None and args.min_model_size < 0:
        raise CommandError("--min-model-size must not be negative")
    keypoints, matches = read_match_files(args.matches, args.pairs)
    mapping = {} if args.min_model_size is None else {"min_model_size": args.min_model_size}
    options = ReconstructionSettings(
        camera_mode=args.camera_mode,
        camera_model=args.camera_model,
        num_threads=args.threads,
        seed=args.seed,
        mapping_trials=args.mapping_trials,
        mapping=mapping,
        verbose=args.verbose,
    )
    used = {name for pair in matches for name in pair}
    keypoints = {name: kp for name, kp in keypoints.items() if name in used}
    sizes = image_sizes(args.images, keypoints, args.max_pixels)
    cameras = None
    if args.cameras is not None:
        try:
            cameras = read_cameras(args.cameras, sizes)
        except ValueError as e:
            raise CommandError(str(e)) from e
    result = reconstruct(args.images, keypoints, matches, args.out, options, cameras)
    s, t = result.stats, result.timings
    line = f"registered {s.num_registered} of {s.num_images} images in {result.num_models} model(s)"
    if s.num_points3D:
        line += (
            f"; {s.num_points3D} points, mean track length {s.mean_track_length:.2f}, "
            f"mean reprojection error {s.mean_reprojection_error:.3f} px"
        )
    print(line)
    print(
        f"{result.num_verified_pairs} of {result.num_pairs} pairs verified, "
        f"{result.num_inlier_matches} inlier matches; "
        f"import {t['import']:.1f} s, verification {t['verification']:.1f} s, mapping {t['mapping']:.1f} s"
    )
    print(f"wrote {args.out / 'database.db'}, {result.model_dir or 'no model'} and {args.out / RESULT}")
    return 0 if result.model_dir is not None else 2

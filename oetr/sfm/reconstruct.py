"""Reconstruction from keypoints and matches: a COLMAP database, pycolmap's geometric verification and
its incremental mapping, no COLMAP binary.

``reconstruct`` writes into ``out_dir`` (replacing what an earlier run wrote there):

* ``database.db``: images, cameras, keypoints, matches and the verified two-view geometries;
* ``sparse/0``: the largest model (most registered images) in COLMAP's binary format, ``sparse/1`` ... the
  other models, largest first (COLMAP starts a new model where the incremental mapping cannot go on);
* ``reconstruction.json``: :meth:`ReconstructionResult.to_dict`.

The three are one commit (:mod:`oetr.utils.output_set`): built in ``out_dir/.staging`` and moved into place
together once the mapping is done, under a lock on ``out_dir``. A run that fails (bad input, a full disk, a
read-only folder, pycolmap refusing an option, an interrupt) leaves the earlier run's outputs as they were; a
run that makes no model removes the earlier ``sparse/``, which would not belong to the new database.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oetr.geometry.cameras import Camera, Pose
from oetr.sfm.database import AUTO, check_inputs, write_database
from oetr.sfm.stats import ModelStats, model_stats, registered_poses
from oetr.utils.files import write_text_atomically
from oetr.utils.output_set import OutputSet, UnchangedOutputError

FULL_DISK = 1 << 20  # bytes free below which a failed SQLite write is taken for a full disk
DATABASE, SPARSE, RESULT = "database.db", "sparse", "reconstruction.json"


@dataclass
class ReconstructionSettings:
    """How to reconstruct.

    Attributes:
        camera_mode: ``"auto"`` (one camera per folder, image size and EXIF camera: :mod:`oetr.sfm.database`),
            ``"per_image"`` (a camera each), ``"per_folder"`` (one per folder of images) or ``"single"``.
        camera_model: COLMAP camera model of the cameras the image reader makes (EXIF focal length, or a guess
            of ``1.2 * max(W, H)``); known cameras are always PINHOLE.
        refine_intrinsics: whether bundle adjustment refines focal lengths and distortion; ``None``: refine the
            image reader's cameras, keep known ones fixed.
        num_threads: CPU threads of verification and mapping; ``-1``: all.
        seed: random seed of the verification's RANSAC and of the first mapping trial (trial k: ``seed + k``).
        mapping_trials: incremental mappings tried, each with its own seed, until one registers every image
            with a verified pair (see :func:`_map`); the best is kept.
        verification: overrides of ``pycolmap.TwoViewGeometryOptions`` (e.g. ``{"min_num_inliers": 30,
            "ransac": {"max_error": 2.0}}``), applied last.
        mapping: overrides of ``pycolmap.IncrementalPipelineOptions`` (e.g. ``{"min_model_size": 3}``), applied last.
        verbose: pycolmap's INFO log on stderr (warnings and errors are always shown).
    """

    camera_mode: str = AUTO
    camera_model: str = "SIMPLE_RADIAL"
    refine_intrinsics: bool | None = None
    num_threads: int = -1
    seed: int = 0
    mapping_trials: int = 3
    verification: dict = field(default_factory=dict)
    mapping: dict = field(default_factory=dict)
    verbose: bool = False


@dataclass(frozen=True, eq=False)
class ReconstructionResult:
    """What :func:`reconstruct` made.

    Attributes:
        out_dir: the output folder.
        database: ``out_dir/database.db``.
        model_dir: ``out_dir/sparse/0``, ``None`` when the mapping made no model.
        num_models: models the mapping made.
        num_pairs: image pairs with matches given.
        num_verified_pairs: of those, the pairs whose two-view geometry verification kept inlier matches.
        num_inlier_matches: inlier matches over all pairs.
        stats: statistics of the largest model (:meth:`ModelStats.empty` without one).
        poses: ``{image name: cam_from_world}`` (world-to-camera) of its registered images, in its frame and units.
        timings: seconds of ``"import"`` (database: images, cameras, keypoints, matches), ``"verification"``
            and ``"mapping"`` (wall-clock).
    """

    out_dir: Path
    database: Path
    model_dir: Path | None
    num_models: int
    num_pairs: int
    num_verified_pairs: int
    num_inlier_matches: int
    stats: ModelStats
    poses: dict[str, Pose]
    timings: dict[str, float]

    def to_dict(self) -> dict:
        return {
            "out_dir": str(self.out_dir),
            "database": str(self.database),
            "model_dir": None if self.model_dir is None else str(self.model_dir),
            "num_models": self.num_models,
            "num_pairs": self.num_pairs,
            "num_verified_pairs": self.num_verified_pairs,
            "num_inlier_matches": self.num_inlier_matches,
            "stats": self.stats.to_dict(),
            "timings": self.timings,
        }


@contextlib.contextmanager
def _colmap_log(verbose: bool):
    """pycolmap's log at INFO level (``verbose``) or from WARNING up, restored afterwards."""
    from oetr.utils.colmap import pycolmap

    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def _verify(database: Path, options: ReconstructionSettings) -> None:
    """pycolmap's geometric verification of every matched pair of the database: an essential matrix for
    pairs of cameras with a prior focal length (EXIF or known), a fundamental matrix otherwise, a homography
    to tell planar and rotation-only pairs; the inliers of the best model become the pair's verified matches."""
    from oetr.utils.colmap import pycolmap

    two_view = pycolmap.TwoViewGeometryOptions()
    two_view.ransac.random_seed = options.seed
    two_view.mergedict(options.verification)
    pycolmap.geometric_verification(
        database,
        verifier_options=pycolmap.GeometricVerifierOptions(num_threads=options.num_threads),
        pairing_options=pycolmap.ExistingMatchedPairingOptions(),  # the pairs that have matches, no pairs file
        two_view_geometry_options=two_view,
    )


def _verified_counts(database: Path) -> tuple[int, int]:
    """Pairs with verified (inlier) matches and the number of those matches."""
    from oetr.utils.colmap import pycolmap

    with pycolmap.Database.open(database) as db:
        _, geometries = db.read_two_view_geometries()
    inliers = [len(g.inlier_matches) for g in geometries]
    return sum(n > 0 for n in inliers), int(sum(inliers))


def _map(database: Path, images_dir: Path, sparse: Path, refine: bool, options: ReconstructionSettings) -> list:
    """pycolmap's incremental mapping, tried with up to :attr:`ReconstructionSettings.mapping_trials` seeds until
    a model registers every image that has verified pairs; the trial whose largest model registers most images
    (then most points) wins, and its models, largest first, are moved into ``sparse/<rank>`` (made only when there
    is a model).

    Why trials: the mapper starts from one initial pair, and where no pair meets its strict conditions (100
    inliers, 16 degrees of triangulation angle) it relaxes them and may start from a pair that grows no further
    (a real 29-image scene gave 2, 21 or 24 registered images over seeds 1-3, from the same matches).
    """
    from oetr.utils.colmap import pycolmap

    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.num_threads = options.num_threads
    # The mapper's absolute-pose refinement follows these (IncrementalPipelineOptions.get_mapper).
    pipeline.ba_refine_focal_length = refine
    pipeline.ba_refine_extra_params = refine
    pipeline.mergedict(options.mapping)
    if pipeline.min_model_size < 0:  # pycolmap's own check would abort the process
        raise ValueError(f"min_model_size must not be negative, got {pipeline.min_model_size}")
    connected = _connected_images(database)
    # pycolmap writes model k into <output>/k; scratch folders beside sparse/ let them be renamed by size.
    with tempfile.TemporaryDirectory(dir=sparse.parent, prefix=".mapping-") as scratch:
        best = None
        for trial in range(max(1, options.mapping_trials)):
            pipeline.random_seed = options.seed + trial
            folder = Path(scratch) / str(trial)
            models = pycolmap.incremental_mapping(database, images_dir, folder, pipeline)
            ranked = sorted(models.items(), key=lambda item: (-item[1].num_reg_images(), item[0]))
            size = (ranked[0][1].num_reg_images(), ranked[0][1].num_points3D()) if ranked else (0, 0)
            if best is None or size > best[0]:
                best = (size, folder, ranked)
            if size[0] >= connected:
                break
        _, folder, ranked = best
        if ranked:
            sparse.mkdir()
        for rank, (key, _) in enumerate(ranked):
            (folder / str(key)).rename(sparse / str(rank))
    return [rec for _, rec in ranked]


def _connected_images(database: Path) -> int:
    """Images of the database with at least one verified pair: the most a model can register."""
    from oetr.utils.colmap import pycolmap

    with pycolmap.Database.open(database) as db:
        pair_ids, geometries = db.read_two_view_geometries()
    images = set()
    for pair_id, geometry in zip(pair_ids, geometries, strict=True):
        if len(geometry.inlier_matches):
            images.update(pycolmap.pair_id_to_image_pair(pair_id))
    return len(images)


def _write_error(database: Path, error: RuntimeError) -> Exception:
    """What a pycolmap ``RuntimeError`` most likely was (SQLite's "No registered database factory succeeded"
    hides it): a read-only folder or a full disk as an ``OSError`` naming the database (and saying that nothing
    of its folder was changed), otherwise the error."""
    folder = database.parent
    if not os.access(folder, os.W_OK):
        code = errno.EROFS if os.statvfs(folder).f_flag & os.ST_RDONLY else errno.EACCES
    elif shutil.disk_usage(folder).free < FULL_DISK:
        code = errno.ENOSPC
    else:
        return error
    return UnchangedOutputError(OSError(code, os.strerror(code)), database, folder)


def reconstruct(
    images_dir: str | Path,
    keypoints: Mapping[str, np.ndarray],
    matches: Mapping[tuple[str, str], np.ndarray],
    out_dir: str | Path,
    options: ReconstructionSettings | None = None,
    cameras: Mapping[str, Camera] | None = None,
) -> ReconstructionResult:
    """Reconstruct the images of ``keypoints`` from their matches.

    Args:
        images_dir: the folder the image names are relative to (the images are read for their size and EXIF).
        keypoints: ``{image name: (N, 2) float array}``, COLMAP pixels: ``(0, 0)`` is the top-left corner of the
            image, pixel centres at ``+0.5``. Only these images are reconstructed.
        matches: ``{(name0, name1): (M, 2) int array}``, indices into ``keypoints[name0]`` and ``keypoints[name1]``.
        out_dir: where the database and the models go (see the module docstring).
        options: :class:`ReconstructionSettings` (default: its defaults).
        cameras: known intrinsics, ``{image name: Camera}`` for every image; ``None``: the image reader's.
    Returns:
        The :class:`ReconstructionResult`; a mapping that makes no model gives 0 registered images, no error.
    Raises:
        ValueError: a bad input, naming it (a missing image, a keypoint index out of range, ...).
        OSError: the database or a model could not be written (full disk, read-only folder), naming the file.
    """
    options = options or ReconstructionSettings()
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    keypoints, matches = check_inputs(images_dir, keypoints, matches)
    refine = cameras is None if options.refine_intrinsics is None else options.refine_intrinsics
    with OutputSet(out_dir) as outputs:
        database = outputs.staged(DATABASE)
        try:
            with _colmap_log(options.verbose):
                start = time.perf_counter()
                write_database(
                    database, images_dir, keypoints, matches, cameras, options.camera_mode, options.camera_model
                )
                imported = time.perf_counter()
                _verify(database, options)
                verified = time.perf_counter()
                num_verified_pairs, num_inlier_matches = _verified_counts(database)
                mapping_start = time.perf_counter()
                models = _map(database, images_dir, outputs.staged(SPARSE), refine, options)
                mapped = time.perf_counter()
        except RuntimeError as e:  # pycolmap's C++ errors name neither the file nor the cause
            raise _write_error(out_dir / DATABASE, e) from e
        timings = {"import": imported - start, "verification": verified - imported, "mapping": mapped - mapping_start}
        result = _result(out_dir, models, matches, len(keypoints), (num_verified_pairs, num_inlier_matches), timings)
        text = json.dumps(result.to_dict(), indent=1) + "\n"
        outputs.write(RESULT, lambda path: write_text_atomically(path, text))
        outputs.commit([DATABASE, SPARSE, RESULT] if models else [DATABASE, RESULT], remove=[SPARSE])
    return result


def _result(out_dir: Path, models: list, matches, num_images: int, verified: tuple[int, int], timings: dict):
    """The :class:`ReconstructionResult` of the ranked ``models`` (largest first), with its final paths."""
    largest = models[0] if models else None
    return ReconstructionResult(
        out_dir=out_dir,
        database=out_dir / DATABASE,
        model_dir=out_dir / SPARSE / "0" if largest is not None else None,
        num_models=len(models),
        num_pairs=len(matches),
        num_verified_pairs=verified[0],
        num_inlier_matches=verified[1],
        stats=model_stats(largest, num_images) if largest is not None else ModelStats.empty(num_images),
        poses=registered_poses(largest) if largest is not None else {},
        timings=timings,
    )

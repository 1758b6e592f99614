"""One photo collection reconstructed: pairs, matches, pycolmap's mapping, the quality gate, the workspace.

``reconstruct_scene`` runs the steps a user runs by hand with ``oetr pairs``, ``oetr match --overlap none`` and
``oetr reconstruct``, in the scene's work folder ``OUT/sfm/<scene>/``:

1. **pairs** (``pairs.txt``): every pair, or each image with its most similar by retrieval (:class:`SfMSettings`);
2. **match** (``match/``: hloc's ``features.h5``, ``matches.h5``, ``summary.json``): plain matching, no overlap
   guidance (the boxes a model is trained on must not come from a model);
3. **map** (``database.db``, ``sparse/0`` the largest model, ``reconstruction.json``): pycolmap's verification
   and incremental mapping, one camera per device (``auto``), self-calibrated;
4. **gate** (:func:`gate`): the largest model must register enough of the images, with a small reprojection error,
   long enough tracks and enough points per image;
5. **layout**: a passing model and its images are undistorted (pycolmap's image undistorter: PINHOLE cameras,
   as MegaDepth's ``Undistorted_SfM``) into the COLMAP workspace ``OUT/workspaces/<scene>/`` (``images/``,
   ``sparse/``), which ``datagen build --source colmap --root OUT/workspaces`` reads.

A step whose output is complete is not run again (a resumed scene re-matches nothing): ``pairs.txt`` is written
atomically, and ``match/summary.json`` last, with the settings it was made with. The workspace appears under its
final name only once complete (it is made beside it and renamed). Pixels are COLMAP's (``(0, 0)`` the top-left
corner of the image), poses world-to-camera, as everywhere in the toolkit.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from datagen.errors import BadInputError
from datagen.photos.config import SfMSettings
from oetr.data.images import decode_image
from oetr.hloc.io import list_images, list_pairs, read_colmap_keypoints, read_matches
from oetr.hloc.match import MATCHES_FILE, SUMMARY, MatchSettings, match_pairs
from oetr.hloc.pair_lists import exhaustive_pairs, folder_images, read_pairs, top_pairs, write_pairs
from oetr.matchers import make_matcher
from oetr.sfm import ReconstructionSettings, reconstruct

Report = Callable[[str, str], None]  # (scene, step)
STEPS = ("pairs", "match", "map", "layout")


@dataclass
class SceneResult:
    """What one scene's reconstruction gave (its done file, ``OUT/scenes/<scene>.json``, holds it).

    Attributes:
        scene: the scene id.
        images: images in the collection.
        pairs: pairs matched; ``verified_pairs``: of those, pairs pycolmap's verification kept.
        registered, points, track_length, reprojection_error: of the largest model (``None`` without one):
            registered images, 3D points, mean observations per point, mean reprojection error in pixels.
        points_per_image: points / registered images.
        models: models the mapping made.
        passed: whether the largest model passed the quality gate; ``failures``: the gate's reasons otherwise.
        workspace: the laid-out workspace (relative to the output folder), ``None`` when the gate failed.
        seconds: per step (``pairs``, ``match``, ``map``, ``layout``), wall-clock; steps reused from an earlier
            run report the seconds they took then.
        settings: :meth:`SfMSettings.scene_settings` it was made with.
    """

    scene: str
    images: int
    pairs: int = 0
    verified_pairs: int = 0
    registered: int = 0
    points: int = 0
    track_length: float | None = None
    reprojection_error: float | None = None
    points_per_image: float | None = None
    models: int = 0
    passed: bool = False
    failures: list[str] = field(default_factory=list)
    workspace: str | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    settings: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)


def gate(result: SceneResult, config: SfMSettings) -> list[str]:
    """Why the scene's largest model fails the quality gate (empty: it passes). Thresholds (:class:`SfMSettings`):
    registered share of the images ``>= min_registered``, mean reprojection error ``<= max_reprojection_error``
    px, mean track length ``>= min_track_length``, 3D points per registered image ``>= min_points_per_image``."""
    if not result.registered:
        return ["no model"]
    if not result.points:
        return [f"registered {result.registered} of {result.images} images, no 3D point"]
    failures = []
    share = result.registered / result.images
    if share < config.min_registered:
        failures.append(f"registered {result.registered} of {result.images} ({share:.2f} < {config.min_registered:g})")
    if result.reprojection_error > config.max_reprojection_error:
        failures.append(f"reprojection error {result.reprojection_error:.2f} px > {config.max_reprojection_error:g}")
    if result.track_length < config.min_track_length:
        failures.append(f"track length {result.track_length:.2f} < {config.min_track_length:g}")
    if result.points_per_image < config.min_points_per_image:
        failures.append(f"{result.points_per_image:.0f} points per image < {config.min_points_per_image:g}")
    return failures


def scene_pairs(config: SfMSettings, images_dir: Path, names: list[str]) -> list[tuple[str, str]]:
    """The pairs to match: exhaustive, or each image with its :attr:`SfMSettings.retrieval` most similar."""
    exhaustive = config.pairs == "exhaustive" or (config.pairs == "auto" and len(names) <= config.exhaustive_up_to)
    if exhaustive or len(names) <= config.retrieval + 1:
        return exhaustive_pairs(names)
    from oetr.pair_selection.retrieval import global_descriptors, similarity

    def read_bgr(name: str) -> np.ndarray:
        image = decode_image(np.fromfile(images_dir / name, np.uint8))
        if image is None:
            raise BadInputError(images_dir / name, "not a decodable image", "bad-image")
        return np.ascontiguousarray(image[..., ::-1])

    return top_pairs(names, similarity(global_descriptors(read_bgr, names)), config.retrieval)


def _matched_before(match_dir: Path, settings: dict) -> float | None:
    """The seconds an earlier, complete match of the same pairs and settings took (``None``: match again)."""
    try:
        summary = json.loads((match_dir / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    made_with = summary.get("settings", {}).get("photos")
    return float(summary["seconds"]["total"]) if made_with == settings else None


def _read_matches(match_dir: Path) -> tuple[dict, dict]:
    features, matches_file = match_dir / "features.h5", match_dir / MATCHES_FILE
    names = list_images(features)
    keypoints = {name: read_colmap_keypoints(features, name) for name in names}
    pairs = list_pairs(matches_file, names)
    matches = {(a, b): read_matches(matches_file, a, b, (len(keypoints[a]), len(keypoints[b])))[0] for a, b in pairs}
    return keypoints, {pair: m for pair, m in matches.items() if len(m)}


def _layout(model_dir: Path, images_dir: Path, workspace: Path) -> None:
    """Undistort the model and its registered images into ``workspace`` (made beside it, then renamed)."""
    from oetr.utils.colmap import pycolmap

    partial = workspace.with_name(f".{workspace.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.rmtree(workspace, ignore_errors=True)
    partial.mkdir(parents=True)
    before, pycolmap.logging.minloglevel = pycolmap.logging.minloglevel, 1  # warnings only, not its INFO lines
    try:
        pycolmap.undistort_images(partial, model_dir, images_dir)
    finally:
        pycolmap.logging.minloglevel = before
    for extra in ("run-colmap-geometric.sh", "run-colmap-photometric.sh"):  # scripts for the COLMAP binary
        (partial / extra).unlink(missing_ok=True)
    partial.rename(workspace)


def reconstruct_scene(
    config: SfMSettings,
    scene: str,
    images_dir: Path,
    out: Path,
    threads: int = -1,
    report: Report | None = None,
    progress: bool = False,
) -> dict:
    """Reconstruct one collection into ``out`` (see the module docstring); returns :class:`SceneResult` as a dict.

    Args:
        threads: CPU threads of verification and mapping (``-1``: all).
        report: hears ``(scene, step)`` as each step starts.
        progress: a progress bar over the pairs while matching.
    Raises:
        BadInputError: an image that cannot be read, too few images.
        OSError: a file that cannot be written, naming it.
    """
    report = report or (lambda *_: None)
    work = out / "sfm" / scene
    work.mkdir(parents=True, exist_ok=True)
    try:
        names = folder_images(images_dir)
    except ValueError as e:
        raise BadInputError(images_dir, str(e), "bad-images") from e
    result = SceneResult(scene, len(names), settings=config.scene_settings())
    if len(names) < 2:
        result.failures = [f"{len(names)} image(s), a reconstruction needs 2"]
        return result.to_json()

    report(scene, "pairs")
    start = time.perf_counter()
    pairs_file = work / "pairs.txt"
    if not pairs_file.is_file():
        write_pairs(pairs_file, scene_pairs(config, images_dir, names))
    result.pairs = len(read_pairs(pairs_file).pairs)
    result.seconds["pairs"] = time.perf_counter() - start

    report(scene, "match")
    result.seconds["match"] = _match(config, images_dir, pairs_file, work / "match", progress)

    report(scene, "map")
    start = time.perf_counter()
    _map(config, images_dir, work, threads, result)
    result.seconds["map"] = time.perf_counter() - start

    result.failures = gate(result, config)
    result.passed = not result.failures
    workspace = out / "workspaces" / scene
    report(scene, "layout")
    start = time.perf_counter()
    if result.passed:
        _layout(work / "sparse" / "0", images_dir, workspace)
        result.workspace = str(workspace.relative_to(out))
    else:
        shutil.rmtree(workspace, ignore_errors=True)  # a scene that passed with other settings before
    result.seconds["layout"] = time.perf_counter() - start
    result.seconds = {k: round(v, 2) for k, v in result.seconds.items()}
    return result.to_json()


def _match(config: SfMSettings, images_dir: Path, pairs_file: Path, match_dir: Path, progress: bool) -> float:
    """Plain matching of the pairs into ``match_dir`` (unless done before with the same settings); its seconds."""
    matcher = make_matcher(config.matcher, max_keypoints=config.max_keypoints, device="cpu")
    # What the matches are made with: the matcher's own settings (extractor, matching) and the long side.
    settings = {"matcher": matcher.settings, "long_side": config.long_side}
    seconds = _matched_before(match_dir, settings)
    if seconds is not None:
        return seconds
    try:
        summary = match_pairs(
            images_dir,
            read_pairs(pairs_file),
            match_dir,
            matcher,
            MatchSettings(overlap="none", long_side=config.long_side),
            progress=progress,
            info={"photos": settings},
        )
    except ValueError as e:  # an image that does not decode, naming it
        raise BadInputError(images_dir, str(e), "bad-image") from e
    return summary["seconds"]["total"]


def _map(config: SfMSettings, images_dir: Path, work: Path, threads: int, result: SceneResult) -> None:
    """Verification and mapping of ``work/match``'s matches into ``work`` (pycolmap), its figures into ``result``."""
    keypoints, matches = _read_matches(work / "match")
    if not matches:
        return
    options = ReconstructionSettings(
        camera_mode=config.camera_mode,
        camera_model=config.camera_model,
        num_threads=threads,
        seed=config.seed,
        mapping_trials=config.mapping_trials,
        mapping={"min_model_size": config.min_model_size},
    )
    mapped = reconstruct(images_dir, keypoints, matches, work, options)
    stats = mapped.stats
    result.verified_pairs, result.models = mapped.num_verified_pairs, mapped.num_models
    result.registered, result.points = stats.num_registered, stats.num_points3D
    result.track_length, result.reprojection_error = stats.mean_track_length, stats.mean_reprojection_error
    if stats.num_registered:
        result.points_per_image = stats.num_points3D / stats.num_registered


def scene_job(config: dict, scene: str, images_dir: str, out: str, threads: int, report=None) -> dict:
    """:func:`reconstruct_scene` as a job of a worker process (plain arguments that pickle)."""
    return reconstruct_scene(
        SfMSettings(**config), scene, Path(images_dir), Path(out), threads, report=lambda *args: report(*args)
    )

"""What ``datagen synth`` writes: synthetic scenes rendered with open3d, in the MegaDepth layout.

``write_synthetic(out, config)`` writes, for every scene ``synthNNN``:

* ``Undistorted_SfM/<scene>/images/<view>.jpg`` (RGB renders),
* ``Undistorted_SfM/<scene>/sparse/`` (a binary COLMAP model written with pycolmap: PINHOLE
  cameras, exact poses, sparse points seen in two or more views with exact observations),
* ``phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/<view>.h5`` (z-depth, 0 = sky),
* ``Undistorted_SfM/<scene>/world.json`` (the primitives, so that exact geometry can be rebuilt),

and ``synthetic.json`` at the root last, as the mark of a complete dataset. The same config and
seed give the same files. :class:`datagen.sources.synthetic.SyntheticSource` reads them back as MegaDepth.

A scene is a *street* world (ground, facades and objects: parallax and occlusion) or, for a share
``planar_share`` of the scenes, a *planar* world: one plane covered by a mosaic of photos, seen with
zooms up to 8, strong perspective and in-plane rotation (views related by homographies).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from datagen import __version__
from datagen.colmap_model import write_model
from datagen.errors import BadInputError
from datagen.io import write_depth_h5, write_image
from datagen.megadepth_layout import DEPTH_ROOT, SFM_DIR
from datagen.synth.appearance import CHANGED, changed_appearance
from datagen.synth.cameras import planar_cameras, random_cameras
from datagen.synth.photos import PHOTO_SPLITS, photo_files
from datagen.synth.render import Renderer
from datagen.synth.textures import TextureBank
from datagen.synth.world import PLANE_SIDE, World, planar_world, random_world
from datagen.workers.pool import WorkerPool
from oetr.geometry.cameras import Camera, Pose

MARKER = "synthetic.json"
SCENE_STAMP = "synth_config.json"  # in each finished scene folder: the configuration that rendered it
# The MegaDepth folders written (:mod:`datagen.sources.megadepth` reads them; synth may not import sources)

# Bounds of every setting, checked when the settings are made (a pipelines file may set them), before anything is
# rendered: beyond them a view or a scene would not fit in memory, or the cameras would never see the world.
# px: long_side x supersample, the side of the rays cast for a view's colour: 16.7 M rays, 4 GB at the peak of
# rendering (about 230 bytes a ray).
MAX_RENDER_SIDE = 4096
# views x long_side^2: the pixels of a scene's float32 depth maps, held together until its sparse points are made
# (4 GiB).
MAX_SCENE_PIXELS = 1 << 30
INT_LIMITS: dict[str, tuple[int, int]] = {  # inclusive
    "scenes": (1, 1000),  # scene folders synth000..synth999
    "views": (2, 1000),  # a scene; its depth maps are held together (MAX_SCENE_PIXELS)
    "seed": (0, 2**63 - 1),  # numpy seeds are non-negative
    "long_side": (32, MAX_RENDER_SIDE),  # px
    "supersample": (1, 8),
    "points_per_view": (1, 10_000),
}
NUMBER_LIMITS: dict[str, tuple[float, float]] = {  # inclusive
    "planar_share": (0.0, 1.0),
    "appearance_share": (0.0, 1.0),
    "photometric": (0.0, 0.9),  # exposure gains 1 -/+ it: 0.1 is already a near-black view
    "max_tilt": (0.0, 80.0),  # degrees
}
DISTANCE_LIMITS: dict[str, tuple[float, float]] = {  # world units: the nearest near and the farthest far
    "distance": (0.5, 40.0),  # street worlds: farther than half the ground's 80 units, a camera looks from off it
    "planar_distance": (0.1, PLANE_SIDE),  # farther than the plane's side, no view sees the plane alone
}


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)  # True is an int to Python, not here


def _check_int(name: str, value, low: int, high: int) -> None:
    if not (isinstance(value, int) and _is_number(value) and low <= value <= high):
        raise ValueError(f"{name} must be an integer in {low}..{high}, got {value!r}")


def _check_number(name: str, value, low: float, high: float) -> None:
    if not (_is_number(value) and low <= value <= high):  # NaN and infinities fail the comparisons
        raise ValueError(f"{name} must be a number in [{low}, {high}], got {value!r}")


def _checked_range(name: str, value, low: float, high: float) -> tuple[float, float]:
    """``value`` as a ``(near, far)`` pair of floats with ``low <= near < far <= high`` (world units)."""
    pair = tuple(value) if isinstance(value, list | tuple) else ()
    if not (len(pair) == 2 and all(map(_is_number, pair)) and low <= pair[0] < pair[1] <= high):
        raise ValueError(f"{name} must be (near, far) with {low} <= near < far <= {high} world units, got {value!r}")
    return float(pair[0]), float(pair[1])


@dataclass
class SynthSettings:
    """What to render.

    Attributes:
        scenes, views: number of scenes and of views per scene.
        seed: master seed; scene ``i`` uses ``(seed, i)``.
        long_side: long image side in pixels (aspect ratios and orientations vary per view).
        textures: folder of photos to texture surfaces with; procedural textures when ``None``.
        photo_split: which of those photos to use: ``train``, ``heldout`` or ``all`` (see
            :mod:`datagen.synth.photos`).
        supersample: colour rays per pixel side.
        points_per_view: sparse points seeded from each view (kept if seen by two views or more).
        distance: camera distance range to the scene focus (world units; log-uniform; street worlds).
        planar_share: chance of a scene being a planar world instead of a street world.
        photometric: per-view exposure change: gain in ``[1 - p, 1 + p]`` and a colour cast of a third of that.
        planar_distance: camera distance range to a planar world (log-uniform; its ratio is the
            largest zoom between two views).
        max_tilt: largest angle (degrees) between a planar-world camera's axis and the plane's normal.
        appearance_share: chance of a view being seen at night, by a thermal-like sensor or with low
            texture (:mod:`datagen.synth.appearance`, one of the three at random).
    """

    scenes: int = 3
    views: int = 8
    seed: int = 0
    long_side: int = 640
    textures: str | None = None
    supersample: int = 2
    points_per_view: int = 400
    distance: tuple[float, float] = (3.0, 24.0)
    photo_split: str = "all"
    planar_share: float = 0.0
    photometric: float = 0.15
    planar_distance: tuple[float, float] = (0.7, 5.6)
    max_tilt: float = 50.0
    appearance_share: float = 0.0

    def __post_init__(self):
        """Check every setting against its bounds (:data:`INT_LIMITS`, :data:`NUMBER_LIMITS`,
        :data:`DISTANCE_LIMITS`, :data:`MAX_RENDER_SIDE`, :data:`MAX_SCENE_PIXELS`); ValueError names the setting."""
        if self.photo_split not in PHOTO_SPLITS:
            raise ValueError(f"photo_split must be one of {', '.join(PHOTO_SPLITS)}, got {self.photo_split!r}")
        if not (self.textures is None or isinstance(self.textures, str)):
            raise ValueError(f"textures must be a folder, got {self.textures!r}")
        for name, (low, high) in INT_LIMITS.items():
            _check_int(name, getattr(self, name), low, high)
        for name, (low, high) in NUMBER_LIMITS.items():
            _check_number(name, getattr(self, name), low, high)
        for name, (low, high) in DISTANCE_LIMITS.items():
            setattr(self, name, _checked_range(name, getattr(self, name), low, high))
        if self.long_side * self.supersample > MAX_RENDER_SIDE:
            raise ValueError(
                f"long_side x supersample must be at most {MAX_RENDER_SIDE} px (the rays of a view), "
                f"got {self.long_side} x {self.supersample}"
            )
        if self.views * self.long_side**2 > MAX_SCENE_PIXELS:
            raise ValueError(
                f"views x long_side^2 must be at most {MAX_SCENE_PIXELS:,} (the depth pixels a scene holds), "
                f"got {self.views} x {self.long_side}^2"
            )

    def to_json(self) -> dict:
        return {**asdict(self), "distance": list(self.distance), "planar_distance": list(self.planar_distance)}

    def same_as(self, stored: dict) -> bool:
        """Whether a stored configuration (``to_json`` of a dataset, maybe written before a setting
        existed: a missing setting had its default value) is this one."""
        defaults = SynthSettings().to_json()
        return {**defaults, **stored} == self.to_json()


def scene_name(index: int) -> str:
    return f"synth{index:03d}"


def write_synthetic(out: str | Path, config: SynthSettings, progress: bool = True, workers: int = 1) -> list[str]:
    """Render and write ``config.scenes`` scenes under ``out``; returns their ids.

    A folder that already holds the same dataset is left as is; one holding a different
    configuration is refused (``BadInputError``), so nothing written is silently replaced. Scenes
    are independent (scene ``i`` draws from ``(seed, i)``), so ``workers`` processes render them in
    parallel into the same files as one process would, and an interrupted run keeps the scenes it
    finished.
    """
    out = Path(out)
    marker = out / MARKER
    if marker.is_file():
        existing = json.loads(marker.read_text())
        if not config.same_as(existing["config"]):
            raise BadInputError(
                marker,
                f"holds a synthetic dataset with another configuration ({existing['config']}); choose another folder",
                "config-mismatch",
            )
        return existing["scenes"]
    if config.textures is not None:
        photo_files(config.textures, config.photo_split)  # an empty folder fails here, not in every worker
    ids = [scene_name(i) for i in range(config.scenes)]
    todo = [i for i, scene_id in enumerate(ids) if not _scene_done(out, scene_id, config)]
    bar = tqdm(total=len(ids), initial=len(ids) - len(todo), desc="render scenes", unit="scene", disable=not progress)
    try:
        if workers > 1 and len(todo) > 1:
            _render_in_parallel(out, [(ids[i], i) for i in todo], config, workers, bar)
        else:
            for i in todo:
                _render_scene(out, ids[i], i, config)
                bar.update()
    finally:
        bar.close()
    marker.write_text(json.dumps({"config": config.to_json(), "scenes": ids, "version": __version__}, indent=2))
    return ids


def _render_in_parallel(out: Path, scenes: list[tuple[str, int]], config: SynthSettings, workers: int, bar) -> None:
    """Render ``(scene_id, index)`` scenes in ``workers`` processes that die with this one
    (:class:`datagen.workers.pool.WorkerPool`); the first that fails stops the others and is raised (its folders
    are not in place, the finished scenes are kept)."""
    with WorkerPool(min(workers, len(scenes)), "datagen.synth.generate:render_task") as pool:
        for _ in pool.run([(out, scene_id, i, config) for scene_id, i in scenes], on_progress=lambda *_: None):
            bar.update()


def render_task(out: Path, scene_id: str, index: int, config: SynthSettings, report) -> None:
    """One scene, in a pool worker (``report``: the pool's progress callback, unused: a scene is one step)."""
    _render_scene(out, scene_id, index, config)


def _scene_done(out: Path, scene_id: str, config: SynthSettings) -> bool:
    """A scene of an interrupted run that is complete (its folders are renamed into place last)
    and was rendered with the same configuration."""
    stamp = out / SFM_DIR / scene_id / SCENE_STAMP
    return stamp.is_file() and config.same_as(json.loads(stamp.read_text()))


def _render_scene(out: Path, scene_id: str, index: int, config: SynthSettings) -> None:
    _write_scene(out, scene_id, np.random.default_rng([config.seed, index]), config)


MOSAIC_TILE = 320  # texels of one photo of a planar world's mosaic (BSDS500 photos are 481 x 321)


def _write_scene(out: Path, scene_id: str, rng: np.random.Generator, config: SynthSettings) -> None:
    planar = config.planar_share > 0 and rng.random() < config.planar_share
    if planar:
        grid = int(rng.integers(3, 6))
        if config.textures is not None:
            textures = TextureBank.mosaic(config.textures, grid, rng, MOSAIC_TILE, config.photo_split)
        else:
            textures = TextureBank.procedural(1, rng, grid * MOSAIC_TILE)
        world = planar_world(grid * MOSAIC_TILE)
    else:
        if config.textures is not None:
            textures = TextureBank.from_photos(config.textures, 24, rng, split=config.photo_split)
        else:
            textures = TextureBank.procedural(12, rng)
        world = random_world(rng, len(textures))
    renderer = Renderer(world, textures)
    cameras = _usable_cameras(rng, world, renderer, config, planar)
    # Write into temporary folders and rename: an interrupted run leaves no half scene behind.
    scene_tmp = out / SFM_DIR / f".{scene_id}.tmp"
    depth_tmp = out / DEPTH_ROOT / f".{scene_id}.tmp"
    for tmp in (scene_tmp, depth_tmp):
        shutil.rmtree(tmp, ignore_errors=True)
    (scene_tmp / "images").mkdir(parents=True)
    (depth_tmp / "dense0" / "depths").mkdir(parents=True)
    names, depths = [], []
    for k, (camera, cam_from_world) in enumerate(cameras):
        name = f"{scene_id}_{k:04d}.jpg"
        rgb, depth = renderer.render(camera, cam_from_world, config.supersample, rng, config.photometric)
        if config.appearance_share > 0 and rng.random() < config.appearance_share:
            rgb = changed_appearance(rgb, CHANGED[int(rng.integers(len(CHANGED)))], rng)
        write_image(scene_tmp / "images" / name, rgb)
        write_depth_h5(depth_tmp / "dense0" / "depths" / f"{Path(name).stem}.h5", depth)
        names.append(name)
        depths.append(depth)
    keypoints, points = _sparse_points(rng, cameras, depths, config.points_per_view)
    write_model(
        scene_tmp / "sparse",
        [camera for camera, _ in cameras],
        [(n, pose, kp) for n, (_, pose), kp in zip(names, cameras, keypoints, strict=True)],
        points,
    )
    (scene_tmp / "world.json").write_text(json.dumps(world.to_json()))
    (scene_tmp / SCENE_STAMP).write_text(json.dumps(config.to_json()))
    for tmp in (depth_tmp, scene_tmp):
        final = tmp.with_name(scene_id)
        shutil.rmtree(final, ignore_errors=True)
        tmp.rename(final)


def _usable_cameras(
    rng, world: World, renderer: Renderer, config: SynthSettings, planar: bool
) -> list[tuple[Camera, Pose]]:
    """Cameras that see mostly scene (not sky; on a planar world, nothing but the plane) and are
    not inside a solid."""
    boxes = [] if planar else [p.mesh().get_axis_aligned_bounding_box() for p in world.primitives[1:]]
    min_coverage = 0.98 if planar else 0.6
    cameras: list[tuple[Camera, Pose]] = []
    while len(cameras) < config.views:
        if planar:
            (view,) = planar_cameras(rng, world, 1, config.long_side, config.planar_distance, config.max_tilt)
        else:
            (view,) = random_cameras(rng, world, 1, config.long_side, config.distance)
        camera, cam_from_world = view
        eye = cam_from_world.center
        if any(np.all(eye > b.get_min_bound() - 0.3) and np.all(eye < b.get_max_bound() + 0.3) for b in boxes):
            continue
        small = camera.scaled(0.1, 0.1, camera.width // 10, camera.height // 10)
        coverage = (renderer.depth(small, cam_from_world) > 0).mean()
        if coverage >= min_coverage:
            cameras.append(view)
    return cameras


def _sparse_points(
    rng, cameras: list[tuple[Camera, Pose]], depths: list[np.ndarray], per_view: int, rel_tol: float = 0.005
):
    """Sparse points with exact observations, as an SfM model would hold them.

    Points are seeded at random valid pixels of every view and observed in every view where they
    project inside the image, in front, and agree with that view's depth within ``rel_tol``.
    Returns per-view keypoint lists and ``[(xyz, [(view, keypoint index), ...]), ...]`` for points
    seen at least twice.
    """
    seeds = []
    for (camera, cam_from_world), depth in zip(cameras, depths, strict=True):
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(v.size, size=min(per_view, v.size), replace=False)
        pix = np.stack([u[pick] + 0.5, v[pick] + 0.5, np.ones(pick.size)], axis=1)
        cam_pts = (pix @ np.linalg.inv(camera.K).T) * depth[v[pick], u[pick], None]
        seeds.append((cam_pts - cam_from_world.t) @ cam_from_world.R)  # world = R^T (x_cam - t)
    xyz = np.concatenate(seeds)
    keypoints: list[list[np.ndarray]] = [[] for _ in cameras]
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(xyz))]
    for j, ((camera, cam_from_world), depth) in enumerate(zip(cameras, depths, strict=True)):
        x_cam = xyz @ cam_from_world.R.T + cam_from_world.t
        z = x_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (x_cam @ camera.K.T)[:, :2] / z[:, None]
        inside = (z > 0) & camera.contains(uv)
        idx = np.flatnonzero(inside)
        d = depth[uv[idx, 1].astype(int), uv[idx, 0].astype(int)]
        visible = idx[(d > 0) & (np.abs(d - z[idx]) < rel_tol * z[idx])]
        for p in visible:
            tracks[p].append((j, len(keypoints[j])))
            keypoints[j].append(uv[p])
    points = [(xyz[p], tracks[p]) for p in range(len(xyz)) if len(tracks[p]) >= 2]
    # Observations of dropped points stay as 2D keypoints without a 3D point, as in real models.
    return [np.array(k).reshape(-1, 2) for k in keypoints], points

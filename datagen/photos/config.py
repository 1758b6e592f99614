"""What determines a reconstruction of photo collections (:class:`SfMSettings`, saved as ``reconstruct.json``),
and the ``datagen reconstruct`` flags generated from it (as ``datagen build``'s are from its config)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from datagen.config import _setting

PAIRS, FEATURES, MAPPING, GATE = "pairs", "features", "mapping", "quality gate"
PAIR_MODES = ("auto", "exhaustive", "retrieval")


@dataclass
class SfMSettings:
    """Everything that determines a reconstruction's output (``reconstruct.json`` holds it).

    Attributes:
        photos: the folder of photo collections (one sub-folder a scene, see :mod:`datagen.photos.collections`).
        scenes: only these scenes (``None``: every one found).
        pairs: which pairs are matched: ``exhaustive``, ``retrieval`` (each image with its :attr:`retrieval`
            most similar, :mod:`oetr.pair_selection.retrieval`) or ``auto`` (exhaustive up to :attr:`exhaustive_up_to`
            images, retrieval above).
        matcher, max_keypoints, long_side: the features and their budget (``oetr match``'s ``--matcher``,
            ``--max-keypoints``, ``--long-side``); matched plainly (no overlap guidance: the data a model is
            trained on must not depend on a model).
        camera_mode, camera_model: the cameras (``oetr reconstruct``'s); ``auto`` gives the images of a
            scene from one device (same size, same or no EXIF camera) one camera, self-calibrated.
        mapping_trials, min_model_size: pycolmap's incremental mapping, tried with this many seeds; models
            of fewer images are dropped.
        min_registered, max_reprojection_error, min_track_length, min_points_per_image: the quality gate a
            scene's largest model must pass to be laid out as a workspace (:func:`datagen.photos.scene.gate`).
        seed: seed of RANSAC, of the mapping's first trial and of retrieval's vocabulary sampling.
    """

    photos: str
    scenes: list[str] | None = None
    pairs: str = _setting("auto", "which pairs are matched", PAIRS, choices=PAIR_MODES)
    exhaustive_up_to: int = _setting(100, "--pairs auto: exhaustive pairs up to this many images", PAIRS, type=int)
    retrieval: int = _setting(20, "partners per image of retrieval pairs", PAIRS, type=int)
    matcher: str = _setting("colmap-sift", "local features (oetr match --matcher)", FEATURES)
    max_keypoints: int = _setting(
        16384, "keypoints per image, largest scale first (COLMAP: 8192 places, 2 orientations)", FEATURES, type=int
    )
    long_side: int = _setting(
        3200, "images longer than this are matched at this long side (px; COLMAP's max_image_size)", FEATURES, type=int
    )
    camera_mode: str = _setting(
        "auto",
        "which images share a camera (oetr reconstruct --camera-mode)",
        MAPPING,
        choices=["auto", "per_image", "per_folder", "single"],
    )
    camera_model: str = _setting("SIMPLE_RADIAL", "COLMAP camera model, self-calibrated", MAPPING)
    mapping_trials: int = _setting(3, "mappings tried, one seed each; the largest is kept", MAPPING, type=int)
    min_model_size: int = _setting(3, "models of fewer images are dropped", MAPPING, type=int)
    min_registered: float = _setting(0.5, "share of a scene's images the model registers", GATE, type=float)
    max_reprojection_error: float = _setting(1.5, "mean reprojection error (px)", GATE, type=float)
    min_track_length: float = _setting(2.5, "mean observations per 3D point", GATE, type=float)
    min_points_per_image: float = _setting(
        50.0, "3D points per registered image (sparse boxes need points)", GATE, type=float
    )
    seed: int = _setting(0, "random seed", MAPPING, type=int)

    def __post_init__(self):
        if self.pairs not in PAIR_MODES:
            raise ValueError(f"pairs must be one of {', '.join(PAIR_MODES)}, got {self.pairs!r}")
        for name in ("exhaustive_up_to", "retrieval", "max_keypoints", "long_side", "mapping_trials"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.min_model_size < 2:
            raise ValueError(f"min-model-size must be at least 2 (a model needs two images), got {self.min_model_size}")
        if not 0 <= self.min_registered <= 1:
            raise ValueError(f"min-registered is a share of the images, in [0, 1]; got {self.min_registered}")
        for name in ("max_reprojection_error", "min_track_length", "min_points_per_image"):
            value = getattr(self, name)
            if not (value >= 0 and value < float("inf")):
                raise ValueError(f"{name.replace('_', '-')} must be a finite number of at least 0, got {value}")

    def to_json(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    def scene_settings(self) -> dict:
        """The settings that determine one scene's result (what its done file is checked against)."""
        return {k: v for k, v in self.to_json().items() if k not in ("photos", "scenes")}

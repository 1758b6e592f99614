"""Camera pose accuracy of a reconstruction against ground-truth cameras.

Definitions (the report states them too):

* the model is aligned to the ground truth by the least-squares similarity of the camera centres of the
  images that are both registered and in the ground truth (:func:`oetr.sfm.alignment.align_centers`);
* rotation error of an image: the angle (degrees) between its ground-truth world-to-camera rotation and
  its estimated one expressed in the ground-truth frame (``R_est R_align^T``);
* position error: the distance between its ground-truth centre and its aligned estimated centre, in
  ground-truth units;
* scene extent: the median distance of *all* ground-truth centres to their centroid; position thresholds
  are fractions of it (default 1 % and 5 %), so that they mean the same in any unit;
* shares: the fraction of the ground-truth images within a threshold; an image that is not registered, or
  every image when the alignment is not determined (fewer than three registered, or collinear centres),
  counts as a failure.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from oetr.geometry.cameras import Camera, Pose
from oetr.geometry.pinhole import rotation_error
from oetr.sfm.alignment import Similarity, align_centers

ROTATION_THRESHOLDS = (1.0, 5.0, 10.0)  # degrees
POSITION_THRESHOLDS = (0.01, 0.05)  # fractions of the scene extent


@dataclass(frozen=True, eq=False)
class PoseAccuracy:
    """Per-image pose errors and the shares within thresholds.

    Attributes:
        num_gt: images in the ground truth (the denominator of the shares).
        num_registered: of those, the images the model registered.
        alignment: model-to-ground-truth similarity, ``None`` when not determined.
        scene_extent: median distance of the ground-truth centres to their centroid (ground-truth units).
        rotation_errors: ``{name: degrees}`` of the registered ground-truth images (empty without alignment).
        position_errors: ``{name: ground-truth units}``, the same images.
        rotation_shares: ``{threshold in degrees: share of the ground-truth images within it}``.
        position_shares: ``{threshold as a fraction of scene_extent: share within it}``.
    """

    num_gt: int
    num_registered: int
    alignment: Similarity | None
    scene_extent: float
    rotation_errors: dict[str, float]
    position_errors: dict[str, float]
    rotation_shares: dict[float, float]
    position_shares: dict[float, float]

    @property
    def median_rotation_error(self) -> float | None:
        """Degrees, over the registered images (``None`` without any)."""
        return float(np.median(list(self.rotation_errors.values()))) if self.rotation_errors else None

    @property
    def median_position_error(self) -> float | None:
        """Ground-truth units, over the registered images (``None`` without any)."""
        return float(np.median(list(self.position_errors.values()))) if self.position_errors else None

    def to_dict(self) -> dict:
        alignment = None
        if self.alignment is not None:
            a = self.alignment
            alignment = {"scale": a.scale, "R": a.R.tolist(), "t": a.t.tolist()}
        return {
            "num_gt": self.num_gt,
            "num_registered": self.num_registered,
            "alignment": alignment,
            "scene_extent": self.scene_extent,
            "median_rotation_error_deg": self.median_rotation_error,
            "median_position_error": self.median_position_error,
            "rotation_within_deg": {f"{t:g}": s for t, s in self.rotation_shares.items()},
            "position_within_extent": {f"{t:g}": s for t, s in self.position_shares.items()},
            "rotation_errors_deg": self.rotation_errors,
            "position_errors": self.position_errors,
        }


def scene_extent(centers: np.ndarray) -> float:
    """Median distance of ``(N, 3)`` camera centres to their centroid."""
    centers = np.asarray(centers, np.float64)
    return float(np.median(np.linalg.norm(centers - centers.mean(axis=0), axis=1)))


def _shares(errors: dict[str, float], thresholds: Sequence[float], scale: float, num_gt: int) -> dict[float, float]:
    values = np.array(list(errors.values()), np.float64)
    return {t: float(np.count_nonzero(values <= t * scale)) / num_gt for t in thresholds}


def pose_accuracy(
    estimated: dict[str, Pose],
    ground_truth: dict[str, tuple[Camera, Pose]],
    rotation_thresholds: Sequence[float] = ROTATION_THRESHOLDS,
    position_thresholds: Sequence[float] = POSITION_THRESHOLDS,
) -> PoseAccuracy:
    """Align ``estimated`` to ``ground_truth`` and measure every registered image's pose error.

    Args:
        estimated: ``{image name: cam_from_world}`` (world-to-camera) of the registered images, in the model's
            frame (:attr:`oetr.sfm.ReconstructionResult.poses`). Images without ground truth are ignored.
        ground_truth: ``{image name: (camera, cam_from_world)}``; the camera is not used (intrinsics are not
            compared) but is part of the ground truth as readers give it (:func:`oetr.eval.strecha.read_camera`).
        rotation_thresholds: degrees.
        position_thresholds: fractions of the scene extent.
    Returns:
        The errors and shares as defined in the module docstring.
    """
    if not ground_truth:
        raise ValueError("no ground-truth cameras given")
    gt_centers = {name: pose.center for name, (_, pose) in ground_truth.items()}
    extent = scene_extent(np.stack(list(gt_centers.values())))
    common = sorted(set(estimated) & set(ground_truth))
    alignment = None
    if common:
        alignment = align_centers(
            np.stack([estimated[n].center for n in common]), np.stack([gt_centers[n] for n in common])
        )
    rotation_errors, position_errors = {}, {}
    if alignment is not None:
        for name in common:
            aligned = alignment.align_pose(estimated[name])
            rotation_errors[name] = rotation_error(aligned.R, ground_truth[name][1].R)
            position_errors[name] = float(np.linalg.norm(aligned.center - gt_centers[name]))
    num_gt = len(ground_truth)
    return PoseAccuracy(
        num_gt=num_gt,
        num_registered=len(common),
        alignment=alignment,
        scene_extent=extent,
        rotation_errors=rotation_errors,
        position_errors=position_errors,
        rotation_shares=_shares(rotation_errors, rotation_thresholds, 1.0, num_gt),
        position_shares=_shares(position_errors, position_thresholds, extent, num_gt),
    )

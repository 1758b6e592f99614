"""Statistics of a COLMAP model (a ``pycolmap.Reconstruction``) and its registered poses."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from oetr.geometry.cameras import Pose


@dataclass(frozen=True)
class ModelStats:
    """What a reconstruction recovered.

    Attributes:
        num_images: images given to the reconstruction (the registered share's denominator).
        num_registered: images with a pose in the model.
        num_points3D: 3D points.
        mean_track_length: mean number of observations per 3D point, ``None`` without points.
        mean_reprojection_error: pixels, pycolmap's ``compute_mean_reprojection_error`` (the mean over the
            points of each point's mean reprojection error), ``None`` without points.
        observations: ``{registered image name: keypoints of it that observe a 3D point}``.
    """

    num_images: int
    num_registered: int
    num_points3D: int
    mean_track_length: float | None
    mean_reprojection_error: float | None
    observations: dict[str, int]

    @classmethod
    def empty(cls, num_images: int) -> ModelStats:
        """The statistics of no model (a failed mapping)."""
        return cls(num_images, 0, 0, None, None, {})

    def to_dict(self) -> dict:
        return asdict(self)


def model_stats(rec, num_images: int) -> ModelStats:
    """The statistics of ``rec`` (a ``pycolmap.Reconstruction``) made from ``num_images`` images."""
    has_points = rec.num_points3D() > 0
    return ModelStats(
        num_images=num_images,
        num_registered=rec.num_reg_images(),
        num_points3D=rec.num_points3D(),
        mean_track_length=float(rec.compute_mean_track_length()) if has_points else None,
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()) if has_points else None,
        observations={rec.images[i].name: rec.images[i].num_points3D for i in sorted(rec.reg_image_ids())},
    )


def registered_poses(rec) -> dict[str, Pose]:
    """``{image name: cam_from_world}`` (world-to-camera, the model's frame and units) of the registered images."""
    images = (rec.images[image_id] for image_id in sorted(rec.reg_image_ids()))
    return {image.name: Pose.from_rigid3d(image.cam_from_world()) for image in images}

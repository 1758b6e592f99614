"""Structure from motion from the toolkit's matches, to measure what overlap guidance buys a reconstruction.

Keypoints and matches held in memory go into a COLMAP database (:mod:`oetr.sfm.database`), pycolmap verifies
them and maps incrementally (:mod:`oetr.sfm.reconstruct`); the model is summarised (:mod:`oetr.sfm.stats`),
aligned to ground-truth cameras and scored (:mod:`oetr.sfm.alignment`, :mod:`oetr.sfm.accuracy`), and runs
are compared side by side (:mod:`oetr.sfm.report`)::

    result = reconstruct(images_dir, keypoints, matches, out_dir)  # out_dir/database.db, out_dir/sparse/0
    acc = pose_accuracy(result.poses, ground_truth)  # ground_truth: {name: (Camera, cam_from_world Pose)}
    write_report([Run("none", result, acc, match_time=12.3)], report_dir)

Pixels are COLMAP's (the toolkit's, :mod:`oetr.geometry.cameras`); poses are world-to-camera. pycolmap is imported
inside the functions that use it, after cv2 (the other order breaks ``cv2.imwrite`` of PNG files).

May import: :mod:`oetr.geometry`, :mod:`oetr.utils`.
"""

from oetr.sfm.accuracy import PoseAccuracy, pose_accuracy
from oetr.sfm.alignment import Similarity, align_centers
from oetr.sfm.reconstruct import ReconstructionResult, ReconstructionSettings, reconstruct
from oetr.sfm.report import Run, write_report
from oetr.sfm.stats import ModelStats, model_stats, registered_poses

__all__ = [
    "ModelStats",
    "PoseAccuracy",
    "ReconstructionResult",
    "ReconstructionSettings",
    "Run",
    "Similarity",
    "align_centers",
    "model_stats",
    "pose_accuracy",
    "reconstruct",
    "registered_poses",
    "write_report",
]

"""MegaDepth's folder names, written once: what the ``megadepth`` source reads and ``datagen synth`` writes."""

from __future__ import annotations

SFM_DIR = "Undistorted_SfM"  # <scene>/images/, <scene>/sparse/ (the undistorted COLMAP model)
DEPTH_ROOT = "phoenix/S6/zl548/MegaDepth_v1"  # D2-Net / LoFTR: <scene>/dense*/depths/<stem>.h5
DEPTH_DIRS = (f"{DEPTH_ROOT}/{{scene}}", "depth_undistorted/{scene}")  # where a scene's depth is looked for

"""The EPFL/Strecha multi-view benchmark as a SuperGlue pairs file for ``oetr evaluate``.

A scene folder holds ``images/NNNN.jpg`` and ``gt_dense_cameras/NNNN.jpg.camera``: three rows of K,
one row of distortion (zeros: the images are undistorted), three rows of R (camera-to-world
rotation), one row with the camera centre C, one with ``W H``; so ``x ~ K R^T (X - C)``.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from oetr.geometry.cameras import Camera, PairGeometry, Pose

SCENES = ("fountain-P11", "Herz-Jesus-P8")


def read_camera(path: str | Path) -> tuple[Camera, Pose]:
    """The camera and the world-to-camera pose of a ``.camera`` file."""
    rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    K, R, C = np.array(rows[0:3], float), np.array(rows[4:7], float), np.array(rows[7], float)
    width, height = (int(float(v)) for v in rows[8][:2])
    return Camera(K, width, height), Pose.from_center(R.T, C)


def write_pairs_file(root: str | Path, out: str | Path, scenes=SCENES) -> Path:
    """A SuperGlue pairs file (``name0 name1 0 0 K0 K1 T_0to1``) of every pair of consecutive views of
    each scene under ``root``; image names relative to ``root``."""
    root, out = Path(root), Path(out)

    def numbers(m) -> str:
        return " ".join(f"{v:.12g}" for v in np.ravel(m))

    lines = []
    for scene in scenes:
        cameras = sorted((root / scene / "gt_dense_cameras").glob("*.jpg.camera"))
        for a, b in itertools.pairwise(cameras):
            geometry = PairGeometry.from_views(*read_camera(a), *read_camera(b))
            names = [f"{scene}/images/{c.name[: -len('.camera')]}" for c in (a, b)]
            K0, K1, T = geometry.camera0.K, geometry.camera1.K, geometry.T_0to1.matrix
            lines.append(" ".join([*names, "0", "0", numbers(K0), numbers(K1), numbers(T)]))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    return out

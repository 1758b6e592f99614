"""Cameras, rigid poses and two-view geometry: the one vocabulary every part of the toolkit speaks.

Conventions (the same everywhere):

* pixels are COLMAP's: ``(0, 0)`` is the top-left corner of the top-left pixel, the centre of pixel
  ``(col u, row v)`` is ``(u + 0.5, v + 0.5)``; with this convention resizing an image by ``(sx, sy)``
  scales ``K`` by ``diag(sx, sy, 1)`` exactly, and cropping at ``(x0, y0)`` shifts the principal point;
* ``K`` maps camera coordinates to those pixels, ``[u, v, 1]^T ~ K x_cam``; cameras look down +z, y down;
* a :class:`Pose` ``b_from_a`` maps frame-a coordinates to frame-b coordinates, ``x_b = R x_a + t``;
  a view's pose is ``cam_from_world``; a pair's is ``T_0to1`` (camera 0 -> camera 1);
* everything is float64 numpy.

Glue-factory's ``geometry/wrappers.py`` has the same idea in torch; these are the numpy types of
datagen, the training data and the evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oetr.geometry.pinhole import project, transform, unproject


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform ``x_b = R x_a + t``.

    Attributes:
        matrix: ``(4, 4)`` float64, ``[[R, t], [0, 0, 0, 1]]``.
    """

    matrix: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "matrix", np.asarray(self.matrix, np.float64))

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(4))

    @classmethod
    def from_rt(cls, R: np.ndarray, t: np.ndarray) -> Pose:
        """``[[R, t], [0, 0, 0, 1]]`` of a ``(3, 3)`` rotation ``R`` and a ``(3,)`` translation ``t``."""
        matrix = np.eye(4)
        matrix[:3, :3], matrix[:3, 3] = R, t
        return cls(matrix)

    @classmethod
    def from_center(cls, R: np.ndarray, center: np.ndarray) -> Pose:
        """The ``cam_from_world`` of a camera at ``center`` (``(3,)``, world frame) turned by ``R`` (``(3, 3)``,
        world axes to camera axes): ``t = -R C``, so that :attr:`center` gives ``C`` back."""
        return cls.from_rt(R, -R @ np.asarray(center, np.float64))

    @classmethod
    def from_rigid3d(cls, rigid) -> Pose:
        """A pycolmap ``Rigid3d`` (e.g. ``image.cam_from_world()``): its ``(3, 4)`` ``matrix()`` ``[R, t]``,
        the same convention (``x_b = R x_a + t``), made ``(4, 4)``."""
        matrix = np.eye(4)
        matrix[:3] = rigid.matrix()
        return cls(matrix)

    @property
    def R(self) -> np.ndarray:
        """``(3, 3)`` rotation."""
        return self.matrix[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """``(3,)`` translation."""
        return self.matrix[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """``(3,)`` origin of frame b in frame a, ``-R^T t`` (a camera's centre, for ``cam_from_world``)."""
        return -self.R.T @ self.t

    def inv(self) -> Pose:
        """``a_from_b``. LAPACK's inverse rather than the closed form ``[R^T, -R^T t]``: the records
        of every build so far were computed with it, and a rebuild must give the same bytes."""
        return Pose(np.linalg.inv(self.matrix))

    def __matmul__(self, other: Pose) -> Pose:
        """Composition: ``(c_from_b @ b_from_a)`` is ``c_from_a``."""
        return Pose(self.matrix @ other.matrix)

    def transform(self, points: np.ndarray) -> np.ndarray:
        """``(..., 3)`` frame-a points -> ``(..., 3)`` frame-b points."""
        return transform(self.matrix, points)

    def mirrored(self) -> Pose:
        """The same motion between mirrored frames (``X -> -X`` in both): ``S T S``, ``S = diag(-1, 1, 1, 1)``."""
        S = np.diag([-1.0, 1.0, 1.0, 1.0])
        return Pose(S @ self.matrix @ S)


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera (no distortion) and the size of its image.

    Attributes:
        K: ``(3, 3)`` float64 intrinsics (pixels as in the module docstring).
        width, height: image size in pixels.
    """

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, np.float64))

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)`` in pixels."""
        return self.width, self.height

    @property
    def pinhole_params(self) -> list[float]:
        """COLMAP's ``PINHOLE`` parameters ``[fx, fy, cx, cy]`` (pixels); a skew ``K[0, 1]`` has no place in them."""
        K = self.K
        return [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]

    def resized(self, width: int, height: int) -> Camera:
        """The camera of the image resized to ``width x height``: ``K' = diag(sx, sy, 1) K``,
        ``sx = width / W``, ``sy = height / H``."""
        return self.scaled(width / self.width, height / self.height, width, height)

    def scaled(self, sx: float, sy: float, width: int | None = None, height: int | None = None) -> Camera:
        """``K' = diag(sx, sy, 1) K``: the image scaled by ``(sx, sy)``, its size ``width x height``
        (default: the scaled size, rounded)."""
        width = round(self.width * sx) if width is None else width
        height = round(self.height * sy) if height is None else height
        return Camera(np.diag([sx, sy, 1.0]) @ self.K, width, height)

    def cropped(self, x0: int, y0: int, x1: int, y1: int) -> Camera:
        """The camera of the crop ``[x0, x1) x [y0, y1)`` of the image (pixels): principal point shifted."""
        K = self.K.copy()
        K[:2, 2] -= [x0, y0]
        return Camera(K, x1 - x0, y1 - y0)

    def mirrored(self) -> Camera:
        """The camera of the left-right mirrored image (pixel ``x -> W - x``) in the mirrored frame
        (``X -> -X``): ``K' = [[fx, -s, W - cx], [0, fy, cy], [0, 0, 1]]``, focal length still positive.
        Pair it with :meth:`Pose.mirrored`."""
        K = self.K.copy()
        K[0, 1], K[0, 2] = -K[0, 1], self.width - K[0, 2]
        return Camera(K, self.width, self.height)

    def rot90(self, turns: int) -> tuple[Camera, Pose]:
        """The camera of ``np.rot90(image, turns)`` (counter-clockwise quarter turns) and the turn of the
        camera frame about its optical axis (``new_from_old``, a rotation ``Q``).

        Pixel ``p`` of the image is pixel ``A p`` of the turned one, and ``K' Q x = A K x``, so
        ``K' = A K Q^T`` (upper triangular again); a pair's pose becomes ``turn1 @ T_0to1 @ turn0.inv()``.
        """
        w, h = self.width, self.height
        A = {
            0: [[1, 0, 0], [0, 1, 0]],
            1: [[0, 1, 0], [-1, 0, w]],  # (x, y) -> (y, W - x)
            2: [[-1, 0, w], [0, -1, h]],  # (x, y) -> (W - x, H - y)
            3: [[0, -1, h], [1, 0, 0]],  # (x, y) -> (H - y, x)
        }[turns % 4]
        A = np.array([*A, [0, 0, 1]], np.float64)
        Q = np.eye(3)
        Q[:2, :2] = A[:2, :2]
        size = (h, w) if turns % 2 else (w, h)
        return Camera(A @ self.K @ Q.T, *size), Pose.from_rt(Q, np.zeros(3))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(..., 3)`` camera-frame points -> ``(..., 2)`` pixels (meaningless where not in front) and
        ``(...)`` z-depths (``> 0``: in front)."""
        return project(points, self.K)

    def unproject(self, xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """``(..., 2)`` pixels with ``(...)`` z-depths -> ``(..., 3)`` camera-frame points."""
        return unproject(xy, depth, self.K)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """``(...)`` bool: pixels ``(..., 2)`` inside the image, ``0 <= x < W`` and ``0 <= y < H``."""
        return (xy[..., 0] >= 0) & (xy[..., 0] < self.width) & (xy[..., 1] >= 0) & (xy[..., 1] < self.height)


@dataclass(frozen=True, eq=False)
class PairGeometry:
    """The geometry of an image pair: both cameras and the relative pose ``T_0to1`` (camera 0 -> camera 1)."""

    camera0: Camera
    camera1: Camera
    T_0to1: Pose

    @classmethod
    def from_views(cls, camera0: Camera, cam0_from_world: Pose, camera1: Camera, cam1_from_world: Pose) -> PairGeometry:
        """The pair of two posed views: ``T_0to1 = cam1_from_world @ cam0_from_world^-1``."""
        return cls(camera0, camera1, cam1_from_world @ cam0_from_world.inv())

    @property
    def mean_focal_length(self) -> float:
        """``mean(fx0, fy0, fx1, fy1)`` in pixels: what the field divides a pixel threshold by to make it a
        threshold in normalised image coordinates (SuperGlue, LoFTR, OETR)."""
        K0, K1 = self.camera0.K, self.camera1.K
        return float(np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]))

    def swapped(self) -> PairGeometry:
        """The same pair with its images swapped: cameras exchanged, ``T_1to0 = T_0to1^-1``."""
        return PairGeometry(self.camera1, self.camera0, self.T_0to1.inv())

"""COLMAP models read the one checked way (:func:`read_colmap_model`), for ``oetr pairs --covisibility`` and
``datagen``'s sources alike: the folder must hold a model, the records of a binary model's ``.bin`` files are
walked and every count and length checked against the bytes there (:func:`check_binary_model`), and only then
does pycolmap read it.

COLMAP reads binary files without checking the stream: a truncated or garbage file makes it read past the end,
allocate what a garbage count says (a truncated ``points3D.bin`` grew ``oetr pairs`` to 16.9 GB), fail with an
unrelated ``IndexError``, or loop for ever. Here each of those is one :class:`ColmapModelError` naming the file.
Text models are left to pycolmap (its text reader checks).
"""

from __future__ import annotations

import functools
import mmap
import struct
from pathlib import Path

BINARY_FILES = ("cameras.bin", "images.bin", "points3D.bin")  # all three: COLMAP reads the binary model


class ColmapModelError(ValueError):
    """A folder that holds no COLMAP model, or a model file that cannot be read: ``"<path>: <problem>"``."""

    def __init__(self, path: str | Path, problem: str, kind: str = "bad-model"):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem, self.kind = Path(path), problem, kind


def is_model_dir(path: Path) -> bool:
    """True when ``path`` holds a COLMAP model (its cameras and images, binary or text)."""
    return any((path / f"cameras{ext}").is_file() and (path / f"images{ext}").is_file() for ext in (".bin", ".txt"))


def read_colmap_model(model_dir: str | Path):
    """The ``pycolmap.Reconstruction`` of ``model_dir``, its binary files checked first.

    Raises:
        ColmapModelError: no such folder or no model in it (``kind`` ``"no-model"``), a binary file whose
            records do not fit its bytes or a model pycolmap cannot read (``"bad-model"``).
    """
    from oetr.utils.colmap import pycolmap

    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ColmapModelError(model_dir, "no such model folder", "no-model")
    if not is_model_dir(model_dir):
        raise ColmapModelError(model_dir, "no COLMAP model here (cameras.bin/images.bin or .txt)", "no-model")
    check_binary_model(model_dir)
    try:
        return pycolmap.Reconstruction(model_dir)
    except Exception as e:  # pycolmap raises ValueError, RuntimeError, IndexError, MemoryError, ... on bad files
        raise ColmapModelError(model_dir, f"cannot read the COLMAP model ({type(e).__name__}: {e})") from e


def check_binary_model(model_dir: Path) -> None:
    """Walk the records of a binary model's files (COLMAP's layout: ``rigs.bin`` and ``frames.bin`` when
    present, ``cameras.bin``, ``images.bin``, ``points3D.bin``) without reading their values; a count that the
    rest of the file cannot hold, or a record that runs past its end, raises :class:`ColmapModelError`."""
    if not all((model_dir / name).is_file() for name in BINARY_FILES):
        return
    for name, walk in _WALKERS.items():
        path = model_dir / name
        if path.is_file():
            with _BinaryFile(path) as records:
                walk(records)


class _BinaryFile:
    """Bounds-checked reading of one binary model file (little-endian, as COLMAP writes it)."""

    def __init__(self, path: Path):
        self.path, self.pos = path, 0
        self._file = open(path, "rb")  # noqa: SIM115  (closed by __exit__)
        size = path.stat().st_size
        self.data = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) if size else b""

    def __enter__(self) -> _BinaryFile:
        return self

    def __exit__(self, *exc) -> None:
        if isinstance(self.data, mmap.mmap):
            self.data.close()
        self._file.close()

    def error(self, problem: str) -> ColmapModelError:
        return ColmapModelError(self.path, f"truncated or corrupt COLMAP model file ({problem})")

    def _cut(self, what: str) -> ColmapModelError:
        return self.error(f"the file ends at byte {len(self.data)}, inside {what}")

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise self._cut(what)
        values = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return values

    def skip(self, size: int, what: str) -> None:
        if self.pos + size > len(self.data):
            raise self._cut(what)
        self.pos += size

    def count(self, what: str, min_record: int) -> int:
        """A record count, checked against the bytes left (each record takes at least ``min_record``)."""
        (n,) = self.take("<Q", f"the number of {what}")
        left = len(self.data) - self.pos
        if n * min_record > left:
            raise self.error(f"it counts {n} {what}, more than the {left} bytes after the count can hold")
        return n

    def string(self, what: str) -> None:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise self._cut(what)
        self.pos = end + 1


def _walk_rigs(f: _BinaryFile) -> None:
    for i in range(f.count("rigs", 8)):
        _, sensors = f.take("<II", f"rig {i}")
        if sensors > 0:
            f.take("<iI", f"rig {i}'s reference sensor")
        for j in range(max(sensors - 1, 0)):
            (_, _, has_pose) = f.take("<iIB", f"rig {i}'s sensor {j}")
            if has_pose:
                f.skip(7 * 8, f"rig {i}'s sensor {j} pose")


def _walk_cameras(f: _BinaryFile) -> None:
    for i in range(f.count("cameras", 24)):
        _, model_id, _, _ = f.take("<IiQQ", f"camera {i}")
        params = _camera_params(model_id)
        if params is None:
            raise f.error(f"camera {i} has camera model id {model_id}, which COLMAP does not know")
        f.skip(8 * params, f"camera {i}'s parameters")


def _walk_frames(f: _BinaryFile) -> None:
    for i in range(f.count("frames", 68)):
        f.skip(8 + 7 * 8, f"frame {i}")
        (data_ids,) = f.take("<I", f"frame {i}")
        f.skip(16 * data_ids, f"frame {i}'s data ids")


def _walk_images(f: _BinaryFile) -> None:
    for i in range(f.count("images", 4 + 7 * 8 + 4 + 1 + 8)):
        f.skip(4 + 7 * 8 + 4, f"image {i}")
        f.string(f"image {i}'s name")
        (points,) = f.take("<Q", f"image {i}'s number of 2D points")
        f.skip(24 * points, f"image {i}'s {points} 2D points")


def _walk_points3D(f: _BinaryFile) -> None:
    for i in range(f.count("3D points", 43 + 8)):
        f.skip(43, f"3D point {i}")
        (track,) = f.take("<Q", f"3D point {i}'s track length")
        f.skip(8 * track, f"3D point {i}'s track of {track}")


# In COLMAP's reading order.
_WALKERS = {
    "rigs.bin": _walk_rigs,
    "cameras.bin": _walk_cameras,
    "frames.bin": _walk_frames,
    "images.bin": _walk_images,
    "points3D.bin": _walk_points3D,
}


@functools.cache
def _camera_params(model_id: int) -> int | None:
    """How many parameters COLMAP's camera model ``model_id`` has; ``None`` for an unknown id."""
    from oetr.utils.colmap import pycolmap

    try:
        return len(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId(model_id), 1.0, 1, 1).params)
    except (ValueError, TypeError, RuntimeError):
        return None

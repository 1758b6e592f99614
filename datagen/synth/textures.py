"""Texture banks for synthetic worlds: crops of real photos, mosaics of photos, or procedural patterns.

Textures are float32 RGB in [0, 1], square, with a mip pyramid so that distant surfaces are filtered
rather than aliased. Photo crops and procedural patterns are mirror-tiled (seamless when they
repeat); a mosaic is a grid of distinct photos at their own resolution, meant to cover one surface
once (a poster wall), so that nothing in it repeats.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datagen.errors import BadInputError, logger
from datagen.synth.photos import photo_files


class TextureBank:
    """A list of textures, each a mip pyramid.

    Attributes:
        pyramids: ``pyramids[i][level]`` is an ``(S / 2**level, S / 2**level, 3)`` float32 array.
    """

    def __init__(self, textures: list[np.ndarray], levels: int = 6):
        self.pyramids = []
        for tex in textures:
            pyramid = [tex.astype(np.float32)]
            for _ in range(levels - 1):
                if min(pyramid[-1].shape[:2]) < 8:
                    break
                pyramid.append(cv2.pyrDown(pyramid[-1]))
            self.pyramids.append(pyramid)

    def __len__(self) -> int:
        return len(self.pyramids)

    @classmethod
    def from_photos(
        cls, folder: str | Path, n: int, rng: np.random.Generator, size: int = 512, split: str = "all"
    ) -> TextureBank:
        """``n`` textures from random photos of ``folder`` (of photo ``split``, see
        :mod:`datagen.synth.photos`), each a random square crop resized to ``size``, mirror-tiled."""
        files = photo_files(folder, split)
        textures = [_mirror_tile(_random_square(rgb, rng, size)) for rgb in _read_photos(files, n, rng)]
        return cls(textures)

    @classmethod
    def mosaic(
        cls, folder: str | Path, grid: int, rng: np.random.Generator, tile: int = 320, split: str = "all"
    ) -> TextureBank:
        """One texture: a ``grid x grid`` mosaic of distinct photos of ``folder`` (of photo ``split``),
        each a random square crop of ``tile`` pixels, so ``grid * tile`` texels a side."""
        files = photo_files(folder, split)
        tiles = [_random_square(rgb, rng, tile) for rgb in _read_photos(files, grid * grid, rng)]
        distinct = len(tiles)
        tiles += [tiles[i % distinct] for i in range(grid * grid - distinct)]  # fewer photos than cells: repeat
        rows = [np.concatenate(tiles[r * grid : (r + 1) * grid], axis=1) for r in range(grid)]
        return cls([np.ascontiguousarray(np.concatenate(rows, axis=0))])

    @classmethod
    def procedural(cls, n: int, rng: np.random.Generator, size: int = 512) -> TextureBank:
        """``n`` textures of multi-scale coloured noise with shapes drawn on top (rich in corners)."""
        return cls([_mirror_tile(_procedural(rng, size)) for _ in range(n)])

    def sample(self, texture: int, level: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear, wrapping lookup of texture ``texture``.

        Args:
            level: ``(N,)`` int mip level per sample (clipped to the pyramid).
            u, v: ``(N,)`` texel coordinates at level 0 (any real value: the texture tiles).
        Returns:
            ``(N, 3)`` float32 RGB in [0, 1].
        """
        pyramid = self.pyramids[texture]
        out = np.empty((u.size, 3), np.float32)
        level = np.clip(level, 0, len(pyramid) - 1)
        for lv in np.unique(level):
            sel = level == lv
            tex = pyramid[lv]
            h, w = tex.shape[:2]
            x = u[sel] / 2.0**lv - 0.5
            y = v[sel] / 2.0**lv - 0.5
            x0, y0 = np.floor(x), np.floor(y)
            fx, fy = (x - x0)[:, None], (y - y0)[:, None]
            x0, y0 = x0.astype(np.int64) % w, y0.astype(np.int64) % h
            x1, y1 = (x0 + 1) % w, (y0 + 1) % h
            out[sel] = (tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx) * (1 - fy) + (
                tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx
            ) * fy
        return out


def _read_photos(files: list[Path], n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Up to ``n`` distinct photos of ``files`` picked at random, decoded to RGB; undecodable ones are
    logged and skipped.

    Raises:
        BadInputError: not a single one could be decoded.
    """
    photos = []
    for index in rng.choice(len(files), size=min(n, len(files)), replace=False):
        bgr = cv2.imread(str(files[index]), cv2.IMREAD_COLOR)
        if bgr is None:
            logger.warning("skipped texture %s: not a decodable image", files[index])
            continue
        photos.append(np.ascontiguousarray(bgr[..., ::-1]))
    if not photos:
        raise BadInputError(files[0].parent, "no texture image could be decoded", "no-textures")
    return photos


def _random_square(rgb: np.ndarray, rng: np.random.Generator, size: int) -> np.ndarray:
    h, w = rgb.shape[:2]
    side = min(h, w)
    y, x = int(rng.integers(h - side + 1)), int(rng.integers(w - side + 1))
    crop = np.ascontiguousarray(rgb[y : y + side, x : x + side])
    if side != size:
        crop = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if side > size else cv2.INTER_LINEAR)
    return crop.astype(np.float32) / 255.0


def _mirror_tile(tex: np.ndarray) -> np.ndarray:
    """``(S, S, 3)`` -> ``(2S, 2S, 3)``: the texture and its mirror images, seamless under wrap."""
    top = np.concatenate([tex, tex[:, ::-1]], axis=1)
    return np.ascontiguousarray(np.concatenate([top, top[::-1]], axis=0))


def _procedural(rng: np.random.Generator, size: int) -> np.ndarray:
    tex = np.zeros((size, size, 3), np.float32)
    base = rng.uniform(0.2, 0.8, 3).astype(np.float32)
    for cells, weight in ((4, 0.5), (16, 0.3), (64, 0.2), (size // 2, 0.15)):
        noise = rng.uniform(-1, 1, (cells, cells, 3)).astype(np.float32)
        tex += weight * cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    tex = base + 0.35 * tex
    for _ in range(int(rng.integers(20, 40))):
        color = tuple(float(c) for c in rng.uniform(0, 1, 3))
        x, y = (int(c) for c in rng.integers(0, size, 2))
        r = int(rng.integers(size // 64, size // 8))
        shape = rng.integers(3)
        if shape == 0:
            cv2.circle(tex, (x, y), r, color, -1, cv2.LINE_AA)
        elif shape == 1:
            cv2.rectangle(tex, (x - r, y - r // 2), (x + r, y + r // 2), color, -1, cv2.LINE_AA)
        else:
            x2, y2 = (int(c) for c in rng.integers(0, size, 2))
            cv2.line(tex, (x, y), (x2, y2), color, max(1, r // 6), cv2.LINE_AA)
    return np.clip(tex, 0, 1)

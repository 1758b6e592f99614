"""Texture banks for synthetic worlds: crops of real photos, or procedural patterns.

Textures are float32 RGB in [0, 1], square, and seamless when tiled (mirror-tiled), with a mip
pyramid so that distant surfaces are filtered rather than aliased.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datagen.errors import BadInputError, logger
from datagen.io import IMAGE_SUFFIXES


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
    def from_photos(cls, folder: str | Path, n: int, rng: np.random.Generator, size: int = 512) -> TextureBank:
        """``n`` textures from random photos of ``folder``, each a random crop, mirror-tiled to 2*size."""
        folder = Path(folder)
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []
        if not files:
            raise BadInputError(folder, "texture folder holds no images", "no-textures")
        textures = []
        for index in rng.choice(len(files), size=min(n, len(files)), replace=False):
            bgr = cv2.imread(str(files[index]), cv2.IMREAD_COLOR)
            if bgr is None:
                logger.warning("skipped texture %s: not a decodable image", files[index])
                continue
            textures.append(_mirror_tile(_random_square(bgr[..., ::-1], rng, size)))
        if not textures:
            raise BadInputError(folder, "no texture image could be decoded", "no-textures")
        return cls(textures)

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


def _random_square(rgb: np.ndarray, rng: np.random.Generator, size: int) -> np.ndarray:
    h, w = rgb.shape[:2]
    side = min(h, w)
    y, x = int(rng.integers(h - side + 1)), int(rng.integers(w - side + 1))
    crop = np.ascontiguousarray(rgb[y : y + side, x : x + side])
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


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

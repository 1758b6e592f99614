"""Contact sheets: what a scene's views and depth maps look like, at a glance."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datagen.errors import BadInputError
from datagen.io import write_image
from datagen.scene import Scene


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """``(H, W)`` depth -> ``(H, W, 3)`` uint8 RGB (turbo, near = red; invalid = black)."""
    valid = depth > 0
    out = np.zeros((*depth.shape, 3), np.uint8)
    if valid.any():
        inv = np.zeros_like(depth)
        inv[valid] = 1.0 / depth[valid]
        lo, hi = np.percentile(inv[valid], [2, 98])
        scaled = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
        turbo = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
        out[valid] = turbo[valid]
    return out


def _fit(image: np.ndarray, size: int) -> np.ndarray:
    """Letterbox ``image`` into a ``size x size`` tile."""
    h, w = image.shape[:2]
    s = size / max(h, w)
    resized = cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    tile = np.full((size, size, 3), 32, np.uint8)
    y, x = (size - resized.shape[0]) // 2, (size - resized.shape[1]) // 2
    tile[y : y + resized.shape[0], x : x + resized.shape[1]] = resized
    return tile


def scene_sheet(scene: Scene, max_views: int = 8, tile: int = 240) -> np.ndarray:
    """RGB sheet: one column per view, its image above its depth map, names on top."""
    columns = []
    for view in scene.views[:max_views]:
        try:
            image = view.load_image()
            depth = colorize_depth(view.load_depth()) if view.has_depth else np.zeros_like(image)
        except BadInputError:
            image = depth = np.zeros((tile, tile, 3), np.uint8)
        column = np.concatenate([_fit(image, tile), _fit(depth, tile)], axis=0)
        cv2.putText(column, view.name[:28], (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        columns.append(column)
    sheet = np.concatenate(columns, axis=1)
    banner = np.full((24, sheet.shape[1], 3), 0, np.uint8)
    text = f"{scene.id}: {len(scene.views)} views, {len(scene.point3D_ids)} sparse points"
    cv2.putText(banner, text, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([banner, sheet], axis=0)


def write_sheets(scenes: list[Scene], path: str | Path, max_views: int = 8) -> Path:
    """Stack the sheets of ``scenes`` into one PNG at ``path``."""
    sheets = [scene_sheet(s, max_views) for s in scenes]
    width = max(s.shape[1] for s in sheets)
    padded = [np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0))) for s in sheets]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, np.concatenate(padded, axis=0))
    return path

"""Exact covisibility of synthetic views by ray casting: the analytic truth for overlap tests.

A pixel of view i is covisible with view j when its surface point projects inside j, in front of
it, and the ray from j's centre to the point hits nothing before it (occlusion by ray casting, no
depth test). Surfaces seen almost edge-on from j are ambiguous: they cover next to no area of j's
image, so no depth map can decide them. They count in the ``loose`` overlap and not in the
``strict`` one (which keeps only points seen at least ``EDGE_ON_COS`` away from edge-on).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.synth.render import Renderer, pixel_rays

EDGE_ON_COS = 0.05  # cos(87 degrees)


@dataclass
class ExactOverlap:
    strict: float  # share of i's surface pixels visible in j, edge-on surfaces excluded
    loose: float  # the same with edge-on surfaces included
    box: np.ndarray | None  # tight xyxy box of the strictly visible pixels (COLMAP convention)


def exact_overlap(renderer: Renderer, view_i, view_j) -> ExactOverlap:
    """Exact overlap of ``view_i`` with ``view_j`` at pixel resolution."""
    origin, dirs = pixel_rays(view_i.camera, view_i.cam_from_world)
    t = renderer.cast(origin, dirs)["t_hit"].astype(np.float64)
    hit = np.isfinite(t)
    points = origin + dirs.reshape(-1, 3) * np.where(hit, t, 0)[:, None]
    xy, z = view_j.camera.project(view_j.cam_from_world.transform(points))
    inside = hit & (z > 0) & view_j.camera.contains(xy)
    idx = np.flatnonzero(inside)
    centre_j = view_j.cam_from_world.center
    to_point = points[idx] - centre_j
    hits = renderer.cast(centre_j, to_point)
    unoccluded = hits["t_hit"] >= 1 - 1e-4
    cos = np.abs(np.sum(hits["primitive_normals"] * to_point, axis=1)) / np.linalg.norm(to_point, axis=1)
    strict, loose = np.zeros(len(points), bool), np.zeros(len(points), bool)
    loose[idx] = unoccluded
    strict[idx] = unoccluded & (cos >= EDGE_ON_COS)
    n = max(hit.sum(), 1)
    box = None
    if strict.any():
        rows, cols = np.divmod(np.flatnonzero(strict), view_i.camera.width)
        box = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], float)
    return ExactOverlap(strict.sum() / n, loose.sum() / n, box)

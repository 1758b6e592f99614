"""Ray-cast rendering of a textured world: RGB images and exact z-depth.

Rays pass through pixel centres (COLMAP convention: pixel ``(u, v)`` has its centre at
``(u + 0.5, v + 0.5)``); their camera-frame direction is ``K^-1 [x, y, 1]^T``, with unit z, so the
ray parameter of a hit *is* its z-depth. Shading is Lambertian under a fixed directional light,
hence identical from every viewpoint: a surface point has one colour, as matching assumes.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from datagen.synth.textures import TextureBank
from datagen.synth.world import World
from oetr.geometry.cameras import Camera, Pose

SKY_HORIZON = np.array([0.86, 0.88, 0.92], np.float32)
SKY_ZENITH = np.array([0.45, 0.62, 0.90], np.float32)


def pixel_rays(camera: Camera, cam_from_world: Pose, supersample: int = 1):
    """World-frame rays through the (sub-)pixel centres of a pinhole camera.

    Returns:
        origins: ``(3,)`` camera centre in world coordinates.
        directions: ``(H * s, W * s, 3)`` float64 world directions whose camera-frame z is 1.
    """
    s = supersample
    u = (np.arange(camera.width * s) + 0.5) / s
    v = (np.arange(camera.height * s) + 0.5) / s
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    cam_dirs = pix @ np.linalg.inv(camera.K).T
    R, t = cam_from_world.R, cam_from_world.t
    return -R.T @ t, cam_dirs @ R  # row-vector form of R^T @ d


class Renderer:
    """Casts rays into a world; one instance per world (building the BVH is the costly part)."""

    def __init__(self, world: World, textures: TextureBank, light=(0.45, -0.55, 0.7)):
        self.world = world
        self.textures = textures
        self.light = np.asarray(light, np.float64) / np.linalg.norm(light)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.u_axes, self.v_axes = [], []
        for prim in world.primitives:
            mesh = prim.mesh()
            mesh.compute_triangle_normals()
            normals = np.asarray(mesh.triangle_normals)
            # Per-triangle planar texture axes from the normal alone: coplanar triangles (box
            # faces, planes) share axes and origin, so their texture is continuous.
            ref = np.where(np.abs(normals[:, 2:3]) > 0.9, [[1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
            u_axis = np.cross(normals, ref)
            u_axis /= np.linalg.norm(u_axis, axis=1, keepdims=True)
            self.u_axes.append(u_axis)
            self.v_axes.append(np.cross(normals, u_axis))
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    def cast(self, origin: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Raw hits for ``(..., 3)`` directions from one origin: ``t_hit`` (inf on a miss),
        ``geometry_ids``, ``primitive_ids``, ``primitive_normals``, flattened to ``(N, ...)``."""
        d = directions.reshape(-1, 3)
        rays = np.concatenate([np.broadcast_to(origin, d.shape), d], axis=1).astype(np.float32)
        hits = self.scene.cast_rays(o3d.core.Tensor(rays))
        return {k: v.numpy() for k, v in hits.items()}

    def depth(self, camera: Camera, cam_from_world: Pose) -> np.ndarray:
        """``(H, W)`` float32 z-depth at pixel centres, 0 where the ray hits nothing."""
        origin, dirs = pixel_rays(camera, cam_from_world)
        t = self.cast(origin, dirs)["t_hit"].reshape(camera.height, camera.width)
        return np.where(np.isfinite(t), t, 0).astype(np.float32)

    def render(
        self,
        camera: Camera,
        cam_from_world: Pose,
        supersample: int = 2,
        rng: np.random.Generator | None = None,
        photometric: float = 0.15,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render one view.

        Args:
            camera, cam_from_world: the camera and its world-to-camera pose.
            supersample: colour rays per pixel side (anti-aliasing); depth uses pixel centres.
            rng: when given, a per-view exposure gain, colour cast and sensor noise are applied.
            photometric: the exposure gain lies in ``[1 - p, 1 + p]``, the colour cast in a third of that.
        Returns:
            rgb ``(H, W, 3)`` uint8 and depth ``(H, W)`` float32 (z-depth, 0 = sky).
        """
        s = supersample
        origin, dirs = pixel_rays(camera, cam_from_world, s)
        flat_dirs = dirs.reshape(-1, 3)
        hits = self.cast(origin, dirs)
        t = hits["t_hit"].astype(np.float64)
        hit = np.isfinite(t)
        unit = flat_dirs / np.linalg.norm(flat_dirs, axis=1, keepdims=True)
        elevation = np.clip(unit[:, 2], 0, 1)[:, None]
        colour = (SKY_HORIZON * (1 - elevation) + SKY_ZENITH * elevation).astype(np.float32)

        idx = np.flatnonzero(hit)
        points = origin + flat_dirs[idx] * t[idx, None]
        normals = hits["primitive_normals"][idx].astype(np.float64)
        cos_view = np.maximum(np.abs(np.sum(normals * unit[idx], axis=1)), 0.15)
        shade = 0.45 + 0.55 * np.abs(normals @ self.light)
        focal = float(np.sqrt(camera.K[0, 0] * camera.K[1, 1]))
        geometry = hits["geometry_ids"][idx]
        triangles = hits["primitive_ids"][idx]
        for g in np.unique(geometry):
            sel = geometry == g
            prim = self.world.primitives[g]
            tri = triangles[sel]
            density = prim.texels_per_unit
            u = np.sum(points[sel] * self.u_axes[g][tri], axis=1) * density
            v = np.sum(points[sel] * self.v_axes[g][tri], axis=1) * density
            # Texels covered by one sample: (z-depth / focal / s) world units, foreshortened.
            footprint = t[idx[sel]] / (focal * s) * density / cos_view[sel]
            level = np.floor(np.log2(np.maximum(footprint, 1.0))).astype(np.int64)
            colour[idx[sel]] = self.textures.sample(prim.texture % len(self.textures), level, u, v)
        colour[idx] *= shade[:, None].astype(np.float32)

        width, height = camera.size
        image = colour.reshape(height * s, width * s, 3)
        if s > 1:
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        if rng is not None:
            p = photometric
            gain = rng.uniform(1 - p, 1 + p) * rng.uniform(1 - p / 3, 1 + p / 3, 3)
            image = image * gain.astype(np.float32) + rng.normal(0, 1.5 / 255, image.shape).astype(np.float32)
        rgb = np.clip(image * 255 + 0.5, 0, 255).astype(np.uint8)
        return rgb, self.depth(camera, cam_from_world)

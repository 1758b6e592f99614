"""Worlds of textured primitives: a ground plane, walls, boxes, cylinders and spheres.

World coordinates: z up, metres-like units; the ground is the plane ``z = 0``. A world is a plain
JSON-serialisable description, so a scene's exact geometry is stored beside its images and can be
rebuilt later (e.g. to compute exact visibility in tests).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import open3d as o3d

KINDS = ("plane", "box", "cylinder", "sphere")


@dataclass
class Primitive:
    """One textured solid.

    Attributes:
        kind: one of ``KINDS``.
        size: ``(sx, sy, sz)`` for boxes and planes (a plane uses sx, sy and is horizontal unless
            rotated), ``(radius, radius, height)`` for cylinders, ``(radius,) * 3`` for spheres.
        center: ``(3,)`` world position of the centre.
        yaw: rotation about the world z axis, radians.
        pitch: rotation about the primitive's x axis before the yaw, radians (tilts planes).
        texture: index into the world's texture bank.
        texels_per_unit: texture density on the surface.
    """

    kind: str
    size: tuple[float, float, float]
    center: tuple[float, float, float]
    yaw: float = 0.0
    pitch: float = 0.0
    texture: int = 0
    texels_per_unit: float = 64.0

    def rotation(self) -> np.ndarray:
        """``(3, 3)`` world-from-primitive rotation, ``Rz(yaw) @ Rx(pitch)``."""
        cy, sy = np.cos(self.yaw), np.sin(self.yaw)
        cp, sp = np.cos(self.pitch), np.sin(self.pitch)
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
        return rz @ rx

    def mesh(self) -> o3d.geometry.TriangleMesh:
        """Triangle mesh in world coordinates, outward normals."""
        sx, sy, sz = self.size
        if self.kind == "box":
            mesh = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
            mesh.translate((-sx / 2, -sy / 2, -sz / 2))
        elif self.kind == "plane":
            vertices = np.array(
                [[-sx / 2, -sy / 2, 0], [sx / 2, -sy / 2, 0], [sx / 2, sy / 2, 0], [-sx / 2, sy / 2, 0]]
            )
            mesh = o3d.geometry.TriangleMesh(
                o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
            )
        elif self.kind == "cylinder":
            mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=sx, height=sz, resolution=48, split=4)
        elif self.kind == "sphere":
            mesh = o3d.geometry.TriangleMesh.create_sphere(radius=sx, resolution=24)
        else:
            raise ValueError(f"unknown primitive kind {self.kind!r}; expected one of {KINDS}")
        mesh.rotate(self.rotation(), center=(0, 0, 0))
        mesh.translate(self.center)
        return mesh


@dataclass
class World:
    """A list of primitives plus the region cameras should look at.

    Attributes:
        primitives: the solids; index = geometry id in the raycasting scene.
        focus: ``(3,)`` centre of the interesting region (where cameras aim).
        radius: radius of that region.
    """

    primitives: list[Primitive]
    focus: tuple[float, float, float] = (0.0, 0.0, 1.0)
    radius: float = 4.0
    meta: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "primitives": [asdict(p) for p in self.primitives],
            "focus": list(self.focus),
            "radius": self.radius,
            "meta": self.meta,
        }

    @classmethod
    def from_json(cls, data: dict) -> World:
        prims = [Primitive(**{**p, "size": tuple(p["size"]), "center": tuple(p["center"])}) for p in data["primitives"]]
        return cls(prims, tuple(data["focus"]), float(data["radius"]), dict(data.get("meta", {})))


def random_world(rng: np.random.Generator, n_textures: int, n_objects: tuple[int, int] = (6, 12)) -> World:
    """A random street-like arrangement: ground, one or two facades, and objects in between.

    Sizes are such that cameras at 3-30 units see both detail and context.
    """

    def texture() -> int:
        return int(rng.integers(n_textures))

    prims = [Primitive("plane", (80.0, 80.0, 0.0), (0.0, 0.0, 0.0), texture=texture(), texels_per_unit=48.0)]
    # A facade behind the objects, facing -y (towards the cameras), and sometimes a side wall.
    prims.append(
        Primitive(
            "box",
            (float(rng.uniform(14, 22)), 0.6, float(rng.uniform(5, 9))),
            (float(rng.uniform(-2, 2)), float(rng.uniform(5, 7)), 0.0),
            yaw=float(rng.uniform(-0.25, 0.25)),
            texture=texture(),
        )
    )
    if rng.random() < 0.6:
        side = float(rng.choice([-1, 1]))
        prims.append(
            Primitive(
                "box",
                (0.6, float(rng.uniform(8, 12)), float(rng.uniform(4, 7))),
                (side * float(rng.uniform(7, 9)), float(rng.uniform(0, 2)), 0.0),
                yaw=float(rng.uniform(-0.2, 0.2)),
                texture=texture(),
            )
        )
    for _ in range(int(rng.integers(n_objects[0], n_objects[1] + 1))):
        kind = str(rng.choice(["box", "box", "cylinder", "sphere"]))
        x, y = float(rng.uniform(-6, 6)), float(rng.uniform(-4, 4.5))
        if kind == "box":
            size = tuple(float(s) for s in rng.uniform([0.6, 0.6, 0.5], [2.5, 2.5, 3.5]))
            prims.append(Primitive("box", size, (x, y, 0.0), yaw=float(rng.uniform(0, np.pi)), texture=texture()))
        elif kind == "cylinder":
            r, h = float(rng.uniform(0.25, 0.8)), float(rng.uniform(1.0, 4.0))
            prims.append(Primitive("cylinder", (r, r, h), (x, y, 0.0), texture=texture()))
        else:
            r = float(rng.uniform(0.4, 1.2))
            prims.append(Primitive("sphere", (r, r, r), (x, y, r), texture=texture()))
    # Boxes and cylinders stand on the ground: their centre is half their height up.
    for p in prims[1:]:
        if p.kind in ("box", "cylinder"):
            p.center = (p.center[0], p.center[1], p.size[2] / 2)
    return World(prims, focus=(0.0, 1.0, 1.5), radius=5.0)


PLANE_SIDE = 8.0  # world units of a planar world's square plane


def planar_world(texels: int) -> World:
    """A single vertical square plane of side :data:`PLANE_SIDE`, centred at the origin and facing -y
    (towards the cameras), covered by one texture of ``texels`` a side exactly once (texture 0: e.g. a
    photo mosaic). Views of it are related by homographies: the extreme-viewpoint case."""
    plane = Primitive(
        "plane", (PLANE_SIDE, PLANE_SIDE, 0.0), (0.0, 0.0, 0.0), pitch=np.pi / 2, texels_per_unit=texels / PLANE_SIDE
    )
    return World([plane], focus=(0.0, 0.0, 0.0), radius=PLANE_SIDE / 2, meta={"kind": "planar"})

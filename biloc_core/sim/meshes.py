"""Primitive shapes accumulated into one triangle soup with a material id per triangle.

All coordinates are map metres (ENU, z up). Shapes are closed where it matters for ray casting (boxes, prisms,
cylinders, ellipsoids); bottoms that sit on the ground are left out.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_BOX_V = (
    np.array(
        [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], np.float64
    )
    * 0.5
)
_BOX_F = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],  # bottom
        [4, 5, 6],
        [4, 6, 7],  # top
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ],
    np.int64,
)


@lru_cache(maxsize=4)
def _unit_sphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere of radius 1: vertices (V, 3), faces (F, 3)."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = [
        [-1, t, 0],
        [1, t, 0],
        [-1, -t, 0],
        [1, -t, 0],
        [0, -1, t],
        [0, 1, t],
        [0, -1, -t],
        [0, 1, -t],
        [t, 0, -1],
        [t, 0, 1],
        [-t, 0, -1],
        [-t, 0, 1],
    ]
    f = [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ]
    verts = [np.array(p, np.float64) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int, cache: dict[tuple[int, int], int] = cache) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                p = verts[a] + verts[b]
                verts.append(p / np.linalg.norm(p))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new
    return np.array(verts), np.array(faces, np.int64)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class MeshBuilder:
    """Accumulates triangles; :meth:`arrays` returns the soup.

    Each ``add_*`` takes map coordinates in metres and a material id (see :mod:`biloc_core.sim.materials`).
    """

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._f: list[np.ndarray] = []
        self._m: list[np.ndarray] = []
        self._n = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, material: int | np.ndarray) -> None:
        """Raw vertices (V, 3) and faces (F, 3) (local indices), one material id or (F,) ids."""
        self._v.append(np.asarray(vertices, np.float64))
        self._f.append(np.asarray(faces, np.int64) + self._n)
        self._m.append(np.broadcast_to(np.asarray(material, np.uint8), (len(faces),)).copy())
        self._n += len(vertices)

    def add_box(
        self,
        center_xy: tuple[float, float],
        size: tuple[float, float, float],
        yaw: float,
        z0: float,
        material: int,
        bottom: bool = False,
    ) -> None:
        """Box of size (length along yaw, width, height) standing on z0."""
        v = _BOX_V * np.asarray(size, np.float64) @ _rot_z(yaw).T
        v += np.array([center_xy[0], center_xy[1], z0 + size[2] / 2.0])
        self.add(v, _BOX_F if bottom else _BOX_F[2:], material)

    def add_prism(
        self, polygon_xy: np.ndarray, z0: float, z1: float, material: int, top_material: int | None = None
    ) -> None:
        """Vertical prism over a convex or star-shaped (about its centroid) polygon (K, 2), counter-clockwise."""
        p = np.asarray(polygon_xy, np.float64)
        k = len(p)
        c = p.mean(axis=0)
        v = np.concatenate([np.c_[p, np.full(k, z0)], np.c_[p, np.full(k, z1)], [[c[0], c[1], z1]]])
        i = np.arange(k)
        j = (i + 1) % k
        sides = np.concatenate([np.c_[i, j, j + k], np.c_[i, j + k, i + k]])
        top = np.c_[i + k, j + k, np.full(k, 2 * k)]
        mats = np.concatenate(
            [np.full(len(sides), material), np.full(k, material if top_material is None else top_material)]
        )
        self.add(v, np.concatenate([sides, top]), mats.astype(np.uint8))

    def add_quad_prisms(self, quads: np.ndarray, z0: float, z1: float, material: int) -> None:
        """K vertical prisms over quadrilaterals (K, 4, 2) (counter-clockwise), without bottoms, in one call."""
        q = np.asarray(quads, np.float64)
        k = q.shape[0]
        if k == 0:
            return
        v = np.concatenate([np.dstack([q, np.full((k, 4, 1), z0)]), np.dstack([q, np.full((k, 4, 1), z1)])], axis=1)
        i = np.arange(4)
        j = (i + 1) % 4
        local = np.concatenate([np.c_[i, j, j + 4], np.c_[i, j + 4, i + 4], [[4, 5, 6], [4, 6, 7]]])
        faces = (local[None] + 8 * np.arange(k)[:, None, None]).reshape(-1, 3)
        self.add(v.reshape(-1, 3), faces, material)

    def add_cylinder(
        self, center_xy: tuple[float, float], radius: float, z0: float, z1: float, material: int, sides: int = 8
    ) -> None:
        """Upright cylinder (a ``sides``-gon prism)."""
        a = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
        poly = np.c_[center_xy[0] + radius * np.cos(a), center_xy[1] + radius * np.sin(a)]
        self.add_prism(poly, z0, z1, material)

    def add_ellipsoid(
        self,
        center: tuple[float, float, float],
        radii: tuple[float, float, float],
        material: int,
        subdivisions: int = 1,
    ) -> None:
        """Axis-aligned ellipsoid from an icosphere (80 triangles at subdivision 1)."""
        v, f = _unit_sphere(subdivisions)
        self.add(v * np.asarray(radii) + np.asarray(center), f, material)

    @property
    def n_triangles(self) -> int:
        return int(sum(len(f) for f in self._f))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """vertices (V, 3) float64, faces (F, 3) int64, materials (F,) uint8."""
        if not self._v:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.uint8)
        return np.concatenate(self._v), np.concatenate(self._f), np.concatenate(self._m)

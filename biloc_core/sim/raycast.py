"""Ray casting: Embree (through embreex) against the static scene, and moving vehicles as oriented boxes.

Embree builds a BVH over the scene once per drive and traces rays multi-threaded in C++; the per-firing moving
vehicles are few boxes, intersected analytically (slab test) with each ray at the ray's own time.
"""

from __future__ import annotations

import numpy as np


class SceneCaster:
    """Nearest hits of rays against a triangle soup.

    Args:
        vertices: (V, 3) float32 map metres; faces: (F, 3) int32.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self._scene,
            vertices=np.ascontiguousarray(vertices, np.float32),
            indices=np.ascontiguousarray(faces, np.int32),
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Trace rays.

        Args:
            origins: (N, 3) metres; directions: (N, 3) unit vectors.
        Returns:
            distance (N,) float32 metres (inf where nothing is hit), triangle (N,) int32 (-1 where nothing is hit),
            unit geometric normal (N, 3) float32 (zeros where nothing is hit).
        """
        res = self._scene.run(
            np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(directions, np.float32), output=1
        )
        prim = np.asarray(res["primID"], np.int32)
        hit = prim >= 0
        dist = np.where(hit, np.asarray(res["tfar"], np.float32), np.float32(np.inf))
        ng = np.asarray(res["Ng"], np.float32)
        norm = np.linalg.norm(ng, axis=1, keepdims=True)
        ng = np.where(hit[:, None], ng / np.maximum(norm, 1e-20), 0.0).astype(np.float32)
        return dist, prim, ng


def intersect_boxes(
    origins: np.ndarray,
    directions: np.ndarray,
    times: np.ndarray,
    centers0: np.ndarray,
    velocities: np.ndarray,
    yaws0: np.ndarray,
    yaw_rates: np.ndarray,
    half_sizes: np.ndarray,
    groups: np.ndarray | None = None,
    firing_azimuth: np.ndarray | None = None,
    ray_firing: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest entry of each ray into one of B boxes moving during the sweep (each ray sees them at its own time).

    Args:
        origins, directions: (N, 3) rays (unit directions); times: (N,) s after the reference time.
        centers0: (B, 3) box centres at the reference time; velocities: (B, 3) m/s; yaws0: (B,) rad;
        yaw_rates: (B,) rad/s; half_sizes: (B, 3) half extents along the box's own x (heading), y, z;
        groups: (B,) boxes of one rigid object share an id (and their ray culling); default one group per box.
        firing_azimuth: (F,) map azimuth (rad) of each firing and ray_firing: (N,) the firing of each ray: when given,
            rays are culled per firing (cheaper than per ray; a firing's lasers share their azimuth).
    Returns:
        distance (N,) float32 (inf = no hit), box index (N,) int32 (-1), unit normal (N, 3) float32 in the map frame.
        Rays starting inside a box do not hit it.
    """
    n = origins.shape[0]
    best = np.full(n, np.inf, np.float32)
    which = np.full(n, -1, np.int32)
    normal = np.zeros((n, 3), np.float32)
    if n == 0:
        return best, which, normal
    t_max = float(times.max())
    per_firing = firing_azimuth is not None and ray_firing is not None
    ray_az = firing_azimuth if per_firing else np.arctan2(directions[:, 1], directions[:, 0])
    origin_ref = origins[0, :2]
    # how far any ray origin strays from the first one during the sweep (the vehicle carrying the sensor moves)
    spread = float(np.abs(origins[:, :2] - origin_ref).max())
    groups = np.arange(centers0.shape[0]) if groups is None else np.asarray(groups)
    cand_of: dict[int, np.ndarray] = {}
    for b in range(centers0.shape[0]):
        g = int(groups[b])
        if g not in cand_of:
            # cull by azimuth: rays within the object's angular extent (swept over the sweep), seen from the sensor
            members = groups == g
            radius = float(np.linalg.norm(half_sizes[members], axis=1).max())
            radius += float(np.linalg.norm(velocities[b, :2])) * t_max + spread + 0.5
            rel0 = centers0[b, :2] - origin_ref
            dist0 = float(np.hypot(*rel0))
            if dist0 > radius:
                half_angle = np.float32(np.arcsin(radius / dist0))
                diff = np.abs(
                    np.mod(ray_az - np.float32(np.arctan2(rel0[1], rel0[0]) - np.pi), np.float32(2 * np.pi))
                    - np.float32(np.pi)
                )
                close = diff < half_angle
                cand_of[g] = np.nonzero(close[ray_firing] if per_firing else close)[0]
            else:
                cand_of[g] = np.arange(n)
        cand = cand_of[g]
        if cand.size == 0:
            continue
        tt = times[cand]
        yaw = yaws0[b] + yaw_rates[b] * tt
        c, s = np.cos(yaw), np.sin(yaw)
        rel = origins[cand] - (centers0[b] + tt[:, None] * velocities[b])
        dc = directions[cand]
        # into the box frame: rotate by -yaw about z
        o = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)
        d = np.stack([c * dc[:, 0] + s * dc[:, 1], -s * dc[:, 0] + c * dc[:, 1], dc[:, 2]], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (-half_sizes[b] - o) * inv
            t2 = (half_sizes[b] - o) * inv
        tmin = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
        tmax = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
        axis = np.argmax(tmin, axis=1)
        rows = np.arange(cand.size)
        t_near = tmin[rows, axis]
        t_far = tmax.min(axis=1)
        ok = (t_near <= t_far) & (t_near > 0.0) & (t_near < best[cand])
        if not ok.any():
            continue
        idx = cand[ok]
        best[idx] = t_near[ok]
        which[idx] = b
        ax = axis[ok]
        nl = np.zeros((idx.size, 3))
        nl[np.arange(idx.size), ax] = -np.sign(d[ok][np.arange(idx.size), ax])
        ch, sh = c[ok], s[ok]
        normal[idx] = np.stack([ch * nl[:, 0] - sh * nl[:, 1], sh * nl[:, 0] + ch * nl[:, 1], nl[:, 2]], axis=1)
    return best, which, normal

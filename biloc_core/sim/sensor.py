"""The HDL-32E model: firing schedule, ray casting with motion during the sweep, noise, dropouts, intensity.

- 32 lasers at the published elevations (laser ids in firing order; ring = rank by elevation, ring 0 lowest as the
  ROS velodyne driver numbers them). All beams start at the sensor origin (the HDL-32E has no vertical offsets),
  so every point's elevation atan2(z, hypot(x, y)) equals its laser's table value.
- One firing of all 32 lasers every 46.08 us (laser slots 1.152 us apart); at 10 Hz that is 2,170 firings per
  turn (0.166 deg azimuth step), 69,440 rays per sweep (the datasheet's ~695,000 points/s). ``firings_per_sweep``
  decimates (the tiny preset); the firing period then stretches to fill the sweep.
- The head spins clockwise seen from above (azimuth decreasing), starting behind the vehicle (azimuth 180 deg).
- Motion: every firing is cast from the sensor pose at its own time (the vehicle moves during the sweep);
  moving vehicles are placed at each ray's time. Points are reported in the sensor frame at the firing time, as
  the driver does (no de-skewing), with ``time`` = seconds after the sweep start (the header stamp).
- The ego vehicle (:data:`EGO_BODY`: body and cabin boxes in base_link, base_link at the rear axle on the ground)
  hides what lies below its roof line. Rays that hit it closer than ``min_range_m`` (0.9 m, the velodyne driver's
  default) give no return; farther ones (hood, trunk) return from the car's paint, fixed in the sensor frame, as
  raw Velodyne clouds do.
- Returns: nearest surface within [min_range, max_range]; no hit (sky, beyond the district) = no return; range
  noise N(0, sigma); dropouts and intensity from :mod:`biloc_core.sim.materials` (window panes of facades are
  glass); foliage lets rays through with the season's probability (the ray continues to what is behind the
  leaves).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from biloc_core.sensors import get_sensor
from biloc_core.sim import materials as mats
from biloc_core.sim.drives import MovingVehicle, Trajectory
from biloc_core.sim.raycast import SceneCaster, intersect_boxes
from biloc_core.sim.roads import GroundRaster

# HDL-32E laser elevations (deg) by laser id, i.e. in firing order (HDL-32E user manual, vertical angle table)
HDL32E_LASER_ELEVATIONS_DEG: tuple[float, ...] = get_sensor("hdl32e").laser_elevations_deg()
# ego vehicle boxes in base_link: (x0, x1, y half width, z0, z1) metres
EGO_BODY: tuple[tuple[float, float, float, float, float], ...] = (
    (-1.0, 3.6, 0.93, 0.15, 1.0),
    (0.1, 2.3, 0.86, 1.0, 1.52),
)
HDL32E_FIRING_PERIOD_S = 46.08e-6
HDL32E_LASER_SLOT_S = 1.152e-6


@dataclass(frozen=True)
class LidarModel:
    """A spinning 32-beam LiDAR.

    Attributes:
        laser_elevations_deg: elevation of each laser id, in firing order.
        sweep_period_s: one turn (0.1 s at 600 rpm).
        firings_per_sweep: firings per turn (2170 = the HDL-32E at 10 Hz).
        max_range_m, min_range_m: returns outside are dropped (100 m: the HDL-32E's rating, reached by bright
            targets only; :mod:`biloc_core.sim.materials` fades dark ones out well before). range_noise_m: sigma
            of the range noise.
        laser_slot_s: time between two lasers of one firing.
        start_azimuth_rad: azimuth of the first firing (sensor frame, counter-clockwise from x).
    """

    laser_elevations_deg: tuple[float, ...] = HDL32E_LASER_ELEVATIONS_DEG
    sweep_period_s: float = 0.1
    firings_per_sweep: int = 2170
    max_range_m: float = 100.0
    min_range_m: float = 0.9
    range_noise_m: float = 0.02
    laser_slot_s: float = HDL32E_LASER_SLOT_S
    start_azimuth_rad: float = float(np.pi)

    @property
    def n_lasers(self) -> int:
        return len(self.laser_elevations_deg)

    @property
    def ring_of_laser(self) -> np.ndarray:
        """(L,) ring number of each laser id: rank by elevation, 0 = lowest."""
        el = np.asarray(self.laser_elevations_deg)
        ring = np.empty(el.size, np.int64)
        ring[np.argsort(el, kind="stable")] = np.arange(el.size)
        return ring

    @property
    def ring_elevations_deg(self) -> tuple[float, ...]:
        """Elevation of each ring number 0..L-1 (ascending)."""
        return tuple(sorted(self.laser_elevations_deg))

    @property
    def firing_period_s(self) -> float:
        return self.sweep_period_s / self.firings_per_sweep

    def with_firings(self, firings_per_sweep: int) -> LidarModel:
        return replace(self, firings_per_sweep=int(firings_per_sweep))

    def ray_schedule(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Time (F, L) s after the sweep start, azimuth (F, L) rad and unit direction (F, L, 3) in the sensor frame."""
        f = np.arange(self.firings_per_sweep, dtype=np.float64)[:, None]
        slot = np.arange(self.n_lasers, dtype=np.float64)[None, :]
        t = f * self.firing_period_s + slot * self.laser_slot_s
        az = self.start_azimuth_rad - 2 * np.pi * t / self.sweep_period_s
        el = np.radians(np.asarray(self.laser_elevations_deg))[None, :]
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), az.shape)], -1)
        return t, az, d


def rotation_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )


@dataclass
class Sweep:
    """One sweep's returns in the sensor frame, in firing order.

    Attributes:
        xyz: (N, 3) float32 m; intensity: (N,) float32 0-255; ring: (N,) uint16 (0 = lowest);
        time: (N,) float32 s after the sweep start; n_rays: rays cast (firings x lasers).
    """

    xyz: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    time: np.ndarray
    n_rays: int


class SweepSimulator:
    """Casts sweeps of one LiDAR against one drive's scene.

    Args:
        model: the LiDAR; caster: the drive's Embree scene; face_materials: (F,) uint8 material per triangle;
        ground: the ground raster (material of ``ground`` triangles); foliage_pass_through: probability;
        extrinsic_t: (3,) base_link -> sensor translation; extrinsic_r: (3, 3) its rotation.
    """

    def __init__(
        self,
        model: LidarModel,
        caster: SceneCaster,
        face_materials: np.ndarray,
        ground: GroundRaster,
        foliage_pass_through: float,
        extrinsic_t: np.ndarray,
        extrinsic_r: np.ndarray,
    ) -> None:
        self.model = model
        self.caster = caster
        self.face_materials = face_materials
        self.ground = ground
        self.pass_through = float(foliage_pass_through)
        self.ext_t = np.asarray(extrinsic_t, np.float64)
        self.ext_r = np.asarray(extrinsic_r, np.float64)
        self.table = mats.material_table()
        self.times, _, self.dirs_sensor = model.ray_schedule()
        self.ring_of_laser = model.ring_of_laser.astype(np.uint16)
        ego_dist, ego_normal = self._ego_hits()
        self.self_hidden = np.isfinite(ego_dist)
        self.visible = np.nonzero(~self.self_hidden)[0]  # only these rays are cast against the scene
        self.ego_rays = np.nonzero(self.self_hidden & (ego_dist >= model.min_range_m))[0]
        self.ego_dist = ego_dist[self.ego_rays]
        d_base = self.dirs_sensor.reshape(-1, 3)[self.ego_rays] @ self.ext_r.T
        self.ego_cos = np.abs((d_base * ego_normal[self.ego_rays]).sum(1)).astype(np.float32)
        self.ray_times = self.times.reshape(-1)[self.visible]
        self.ray_firing = self.visible // model.n_lasers
        self._car_paint = mats.material_id("car_paint")
        self._car_glass = mats.material_id("car_glass")
        self._glass = mats.material_id("glass")

    def _ego_hits(self) -> tuple[np.ndarray, np.ndarray]:
        """Distance (F * L,) (inf: no hit) and unit normal (F * L, 3) in base_link of each ray's hit on the ego body."""
        d = (self.dirs_sensor.reshape(-1, 3) @ self.ext_r.T).astype(np.float64)
        o = np.broadcast_to(self.ext_t, d.shape)
        boxes = np.array([[(x0 + x1) / 2, 0.0, (z0 + z1) / 2] for x0, x1, _, z0, z1 in EGO_BODY])
        halves = np.array([[(x1 - x0) / 2, hw, (z1 - z0) / 2] for x0, x1, hw, z0, z1 in EGO_BODY])
        zeros = np.zeros(len(boxes))
        dist, _, normal = intersect_boxes(o, d, np.zeros(len(d)), boxes, np.zeros_like(boxes), zeros, zeros, halves)
        return dist, normal

    def sensor_rays(self, traj: Trajectory, t0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays of the sweep starting at drive time ``t0``, from the sensor pose at each firing's time.

        Returns:
            origins and directions in map, (R, 3) each, of the R rays the ego body does not hide (ray ids
            ``self.visible``), and the map azimuth (F,) float32 of each firing.
        """
        f_times = t0 + self.times[:, 0]
        pose = traj.sample(f_times)
        r_mb = rotation_zyx(pose["yaw"], pose["pitch"], pose["roll"])  # (F, 3, 3)
        pos = np.c_[pose["xy"], np.zeros(len(f_times))]
        origin = pos + r_mb @ self.ext_t
        r_ms = r_mb @ self.ext_r
        d = np.matmul(self.dirs_sensor, r_ms.transpose(0, 2, 1))  # (F, L, 3)
        firing_azimuth = np.arctan2(d[:, 0, 1], d[:, 0, 0]).astype(np.float32)
        n_l = self.model.n_lasers
        return np.repeat(origin, n_l, axis=0)[self.visible], d.reshape(-1, 3)[self.visible], firing_azimuth

    def sweep(self, traj: Trajectory, t0: float, vehicles: list[MovingVehicle], rng: np.random.Generator) -> Sweep:
        """Simulate the sweep starting at drive time ``t0`` (s)."""
        o64, d64, firing_azimuth = self.sensor_rays(traj, t0)
        o32, d32 = o64.astype(np.float32), d64.astype(np.float32)
        o, d = o32, d32
        dist, prim, normal = self.caster.cast(o32, d32)
        mat = np.zeros(dist.shape, np.uint8)
        hit = prim >= 0
        mat[hit] = self.face_materials[prim[hit]]
        # foliage: a share of the rays passes through the leaves and goes on
        for _ in range(2):
            through = np.nonzero(hit & self.table["foliage"][mat])[0]
            if through.size == 0:
                break
            through = through[rng.random(through.size) < self.pass_through]
            if through.size == 0:
                break
            start = o32[through] + d32[through] * (dist[through, None] + np.float32(0.05))
            d2, p2, n2 = self.caster.cast(start, d32[through])
            dist[through] = dist[through] + np.float32(0.05) + d2
            prim[through] = p2
            normal[through] = n2
            h2 = p2 >= 0
            mat[through] = np.where(h2, self.face_materials[np.maximum(p2, 0)], 0)
            hit[through] = h2
        # moving vehicles at each ray's own time (linear motion over the sweep)
        ego = traj.sample(np.array([t0]))["xy"][0]
        period = self.model.sweep_period_s
        c0, vel, yaw0, yaw_rate, halves, groups = [], [], [], [], [], []
        for j, v in enumerate(vehicles):
            s = v.trajectory.sample(np.array([t0, t0 + period]))
            if np.hypot(*(s["xy"][0] - ego)) > self.model.max_range_m + 10.0:
                continue
            for k in range(2):
                c0.append([s["xy"][0][0], s["xy"][0][1], v.z_centers[k]])
                vel.append([*(s["xy"][1] - s["xy"][0]) / period, 0.0])
                yaw0.append(s["yaw"][0])
                yaw_rate.append((s["yaw"][1] - s["yaw"][0]) / period)
                halves.append(v.half_sizes[k])
                groups.append(j)
        if c0:
            bd, bi, bn = intersect_boxes(
                o,
                d,
                self.ray_times,
                np.array(c0),
                np.array(vel),
                np.array(yaw0),
                np.array(yaw_rate),
                np.array(halves),
                np.array(groups),
                firing_azimuth,
                self.ray_firing,
            )
            closer = bd < dist
            dist[closer] = bd[closer]
            normal[closer] = bn[closer]
            mat[closer] = np.where(bi[closer] % 2 == 0, self._car_paint, self._car_glass)
            hit |= closer
        idx = np.nonzero(hit & (dist < self.model.max_range_m + 1.0))[0]
        dist_h = dist[idx].astype(np.float64)
        mat_h = mat[idx]
        ground = mat_h == 0
        if ground.any():
            gi = idx[ground]
            hit_xy = o[gi, :2] + d[gi, :2] * dist_h[ground, None]
            mat_h[ground] = self.ground.lookup(hit_xy)
        facade = np.nonzero(self.table["windows"][mat_h] & (np.abs(normal[idx, 2]) < 0.3))[0]
        if facade.size:
            fi = idx[facade]
            pane = mats.window_panes(o[fi] + d[fi] * dist_h[facade, None], normal[fi])
            mat_h[facade[pane]] = self._glass
        cos_inc = np.abs(np.einsum("ij,ij->i", d[idx], normal[idx])).astype(np.float32)
        p_drop = mats.dropout_probability(mat_h, cos_inc, dist_h, self.table)
        r_meas = dist_h + rng.normal(0.0, self.model.range_noise_m, idx.size)
        keep = (
            (rng.random(idx.size) >= p_drop) & (r_meas >= self.model.min_range_m) & (r_meas <= self.model.max_range_m)
        )
        inten = mats.intensity(mat_h, cos_inc, rng.normal(0.0, 1.0, idx.size), self.table)
        # self-returns from the ego body, merged back into firing order
        n_ego = self.ego_rays.size
        ego_mat = np.full(n_ego, self._car_paint, np.uint8)
        ego_r = self.ego_dist + rng.normal(0.0, self.model.range_noise_m, n_ego)
        ego_i = mats.intensity(ego_mat, self.ego_cos, rng.normal(0.0, 1.0, n_ego), self.table)
        ego_keep = ego_r >= self.model.min_range_m
        ray = np.concatenate([self.visible[idx[keep]], self.ego_rays[ego_keep]])
        order = np.argsort(ray, kind="stable")
        ray = ray[order]
        r_all = np.concatenate([r_meas[keep], ego_r[ego_keep]])[order]
        ds = self.dirs_sensor.reshape(-1, 3)[ray]
        return Sweep(
            xyz=(ds * r_all[:, None]).astype(np.float32),
            intensity=np.concatenate([inten[keep], ego_i[ego_keep]])[order],
            ring=self.ring_of_laser[ray % self.model.n_lasers],
            time=self.times.reshape(-1)[ray].astype(np.float32),
            n_rays=int(self.times.size),
        )

"""Sensor presets: per-ring elevations and vertical field of view of the LiDARs BiLoc-ROS knows.

Elevations are indexed by the VENDOR's ring number (the ``ring`` field of the driver's PointCloud2): Velodyne ring 0 is
the lowest beam, Ouster ring (row) 0 the highest. Values are MEASURED elevations of points in the cloud's own frame,
atan2(z, hypot(x, y)) in degrees, not copied datasheet constants, because that is what a projection of the published
cloud sees:
- ``hdl32e``: the published HDL-32E table (+10.67 .. -30.67 deg, 4/3 deg apart), which the Oxford and NCLT clouds and
  sim-town reproduce exactly (the HDL-32E fires all lasers from the sensor origin).
- ``vlp32c``: measured on ``shared/data/real/vlp32c_garage`` (5 scans; equal to the calibration's vert_correction).
- ``os1_32_g``, ``os2_32_u0``, ``os0_32_u1``: measured in ``os_sensor`` on the real Ouster frames of
  ``shared/data/real/ouster_os1_32``; they sit 0.06 .. 1.37 deg above the json beam_altitude_angles because the
  os_sensor origin lies below the lidar origin and the beams start off-axis.
:func:`measure_ring_elevations` derives the same table from any user's clouds.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from biloc_core.errors import ConfigError


@dataclass(frozen=True)
class SensorPreset:
    """A LiDAR's beam layout.

    Attributes:
        name: registry key.
        ring_elevations_deg: elevation (deg) of each ring number 0..n-1 in the vendor's numbering.
        scan_period_s: nominal sweep period.
        description: human-readable origin of the numbers.
        laser_to_ring: ring of each laser id in FIRING order, where the driver or dataset numbers lasers that way
            (the HDL-32E's two banks interleave: laser 0 is the lowest beam, laser 1 the 17th), else None.
    """

    name: str
    ring_elevations_deg: tuple[float, ...]
    scan_period_s: float
    description: str
    laser_to_ring: tuple[int, ...] | None = None

    def laser_elevations_deg(self) -> tuple[float, ...]:
        """Elevation of each laser id in firing order (needs ``laser_to_ring``)."""
        if self.laser_to_ring is None:
            raise ConfigError(f"sensor {self.name!r} has no firing-order laser table")
        return tuple(self.ring_elevations_deg[r] for r in self.laser_to_ring)

    @property
    def n_rings(self) -> int:
        return len(self.ring_elevations_deg)

    def fov_deg(self) -> tuple[float, float]:
        """(fov_up, fov_down) in degrees: the outermost beams plus half the spacing to their neighbours."""
        e = np.sort(np.asarray(self.ring_elevations_deg))
        return float(e[-1] + 0.5 * (e[-1] - e[-2])), float(e[0] - 0.5 * (e[1] - e[0]))


def _hdl32e() -> tuple[float, ...]:
    # (4 i - 92) / 3 degrees for ring i = 0 (lowest) .. 31: -30.67, -29.33, ..., 0.00, ..., +10.67
    return tuple(round((4 * i - 92) / 3, 2) for i in range(32))


SENSORS: dict[str, SensorPreset] = {
    p.name: p
    for p in (
        SensorPreset(
            "hdl32e",
            _hdl32e(),
            0.1,
            "Velodyne HDL-32E (Oxford Radar RobotCar, NCLT, sim-town); ring 0 lowest",
            # laser id l (firing order, the HDL-32E manual's vertical angle table) -> ring l // 2 + 16 (l % 2)
            tuple(i // 2 + 16 * (i % 2) for i in range(32)),
        ),
        SensorPreset(
            "vlp32c",
            (
                -25.0,
                -15.639,
                -11.31,
                -8.843,
                -7.254,
                -6.148,
                -5.333,
                -4.667,
                -4.0,
                -3.667,
                -3.333,
                -3.0,
                -2.667,
                -2.333,
                -2.0,
                -1.667,
                -1.333,
                -1.0,
                -0.667,
                -0.333,
                0.0,
                0.333,
                0.667,
                1.0,
                1.333,
                1.667,
                2.333,
                3.333,
                4.667,
                7.0,
                10.333,
                15.0,
            ),
            0.1,
            "Velodyne VLP-32C, measured on shared/data/real/vlp32c_garage; ring 0 lowest",
        ),
        SensorPreset(
            "os1_32_g",
            (
                12.904,
                10.173,
                7.404,
                4.606,
                3.546,
                2.477,
                2.144,
                1.774,
                1.417,
                1.054,
                0.725,
                0.364,
                0.007,
                -0.346,
                -0.688,
                -1.02,
                -1.388,
                -1.724,
                -2.081,
                -2.435,
                -2.799,
                -3.475,
                -4.176,
                -4.861,
                -5.54,
                -6.913,
                -8.304,
                -9.673,
                -11.013,
                -12.344,
                -13.671,
                -14.948,
            ),
            0.1,
            "Ouster OS-1-32-G (gradient layout), measured in os_sensor; ring 0 highest",
        ),
        SensorPreset(
            "os2_32_u0",
            (
                11.181,
                10.535,
                9.852,
                9.163,
                8.477,
                7.798,
                7.105,
                6.415,
                5.712,
                5.026,
                4.316,
                3.597,
                2.895,
                2.197,
                1.508,
                0.81,
                0.141,
                -0.569,
                -1.243,
                -1.943,
                -2.633,
                -3.3,
                -4.003,
                -4.694,
                -5.363,
                -6.043,
                -6.706,
                -7.384,
                -8.069,
                -8.728,
                -9.384,
                -10.027,
            ),
            0.05,
            "Ouster OS-2-32-U0 (uniform 0.69 deg, 20 Hz), measured in os_sensor; ring 0 highest",
        ),
        SensorPreset(
            "os0_32_u1",
            (
                43.939,
                40.981,
                38.042,
                35.104,
                32.207,
                29.324,
                26.425,
                23.569,
                20.702,
                17.857,
                15.01,
                12.192,
                9.411,
                6.592,
                3.819,
                1.004,
                -1.784,
                -4.567,
                -7.358,
                -10.134,
                -12.935,
                -15.714,
                -18.459,
                -21.223,
                -23.999,
                -26.794,
                -29.605,
                -32.426,
                -35.284,
                -38.164,
                -41.083,
                -44.033,
            ),
            0.1,
            "Ouster OS-0-32-U1 (uniform wide FOV), measured in os_sensor; ring 0 highest",
        ),
    )
}


def get_sensor(name: str) -> SensorPreset:
    try:
        return SENSORS[name]
    except KeyError as err:
        raise ConfigError(f"unknown sensor preset {name!r}; known: {sorted(SENSORS)}") from err


def measure_ring_elevations(clouds: Iterable[tuple[np.ndarray, np.ndarray]]) -> dict[int, float]:
    """Mean elevation (deg) of each ring over (xyz (N, 3), ring (N,)) pairs: atan2(z, hypot(x, y))."""
    sums: dict[int, float] = {}
    counts: dict[int, int] = {}
    for xyz, ring in clouds:
        xyz = np.asarray(xyz, np.float64)
        el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
        rings = np.asarray(ring)
        uniq, inv = np.unique(rings, return_inverse=True)
        s = np.bincount(inv, weights=el, minlength=uniq.size)
        c = np.bincount(inv, minlength=uniq.size)
        for r, si, ci in zip(uniq.tolist(), s, c, strict=True):
            sums[r] = sums.get(r, 0.0) + float(si)
            counts[r] = counts.get(r, 0) + int(ci)
    return {r: sums[r] / counts[r] for r in sorted(sums)}

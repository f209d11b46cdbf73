"""Surface materials of sim-town and the HDL-32E's intensity / dropout response to them.

Intensity is the driver's 0-255 calibrated reflectivity: ``I = 255 * rho * (a + (1 - a) * cos(theta))`` with
``rho`` the material's reflectivity, ``theta`` the incidence angle and ``a`` the share that does not depend on
the angle (1 for retro-reflectors), plus noise, rounded and clipped to [0, 255]. Values follow what Velodyne
clouds of streets show: asphalt ~5-10, concrete ~20-30, vegetation ~10-25, lane paint ~80-100, retro-reflective
signs > 200.

A return is lost (dropout) with probability ``p = 1 - (1 - p_material) * P_detect``: a base rate of the material
(glass is mostly transparent or specular) and the detection probability of the echo's power
``P = rho * sqrt(cos(theta)) / r^2`` (a target filling the beam; rough surfaces such as asphalt scatter back more at
grazing incidence than a Lambertian cos law): ``P_detect = 1 / (1 + (P0 / P)^2)``. ``P0``
(:data:`DETECTION_POWER`) puts 50 % detection at 50 m for ``rho = 0.2`` head-on. A head-on hit shows intensity
``255 rho``, which Velodyne's calibration (0-100 = diffuse reflectivity in percent) reads as a reflectivity of
``2.55 rho``: 50 % detection at 70 m for a white (100 %) diffuse target, 50 m for a 50 % one, 22 m for a 10 % one
(the HDL-32E manual gives only "usable returns up to 100 m"; early spec sheets quoted 70 m; this curve is the
model's assumption, set with docs/simulation.md). Head-on, plaster fades at ~42 m, concrete ~37 m, brick ~33 m
(earlier at grazing incidence along a street), dark cars and foliage at ~30 m, asphalt seen by the low beams at
12-15 m; retro-reflective signs return to the 100 m maximum.
Facades (brick, plaster, facade concrete) have windows (:func:`window_panes`): hits on a pane are glass.
Foliage lets a share of the rays through (gaps between leaves); that share changes with the season.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    """One surface type.

    Attributes:
        name: registry name.
        reflectivity: rho in [0, 1].
        angle_free: share of the intensity independent of incidence (0 = Lambertian, 1 = retro-reflector).
        dropout: base probability that a hit gives no return.
        foliage: True for crowns: rays pass through with the scene's foliage pass-through probability.
        windows: True for building facades: hits on window panes (:func:`window_panes`) are glass.
    """

    name: str
    reflectivity: float
    angle_free: float = 0.0
    dropout: float = 0.0
    foliage: bool = False
    windows: bool = False


# Registry order defines the material ids stored per triangle (uint8). GROUND is resolved per hit through the
# ground raster of :mod:`biloc_core.sim.roads` (asphalt, markings, sidewalk, grass, ...).
MATERIALS: tuple[Material, ...] = (
    Material("ground", 0.0),  # placeholder: resolved by the ground raster
    Material("asphalt", 0.035, dropout=0.01),
    Material("road_marking", 0.36, angle_free=0.3),
    Material("concrete", 0.11),
    Material("brick", 0.085, windows=True),
    Material("plaster", 0.14, windows=True),
    Material("glass", 0.03, angle_free=0.2, dropout=0.55),
    Material("metal", 0.06, angle_free=0.1, dropout=0.05),
    Material("car_paint", 0.07, angle_free=0.1, dropout=0.08),
    Material("car_glass", 0.025, dropout=0.6),
    Material("vegetation", 0.075, angle_free=0.5, foliage=True),
    Material("bark", 0.06),
    Material("grass", 0.065, angle_free=0.5),
    Material("gravel", 0.09, angle_free=0.3),
    Material("retroreflector", 0.93, angle_free=0.9),
    Material("barrier", 0.45, angle_free=0.4),
    Material("wood", 0.10),
    Material("facade_concrete", 0.11, windows=True),
)
MATERIAL_IDS: dict[str, int] = {m.name: i for i, m in enumerate(MATERIALS)}


def material_id(name: str) -> int:
    """Id (index into :data:`MATERIALS`) of a material name; KeyError lists the known names."""
    try:
        return MATERIAL_IDS[name]
    except KeyError:
        raise KeyError(f"unknown material {name!r}; known: {sorted(MATERIAL_IDS)}") from None


def material_table() -> dict[str, np.ndarray]:
    """Per-id arrays of the registry: reflectivity, angle_free, dropout (float32), foliage and windows (bool), (M,)."""
    return {
        "reflectivity": np.array([m.reflectivity for m in MATERIALS], np.float32),
        "angle_free": np.array([m.angle_free for m in MATERIALS], np.float32),
        "dropout": np.array([m.dropout for m in MATERIALS], np.float32),
        "foliage": np.array([m.foliage for m in MATERIALS], bool),
        "windows": np.array([m.windows for m in MATERIALS], bool),
    }


def intensity(mat: np.ndarray, cos_inc: np.ndarray, noise: np.ndarray, table: dict[str, np.ndarray]) -> np.ndarray:
    """Driver intensity (0-255, integer-valued float32) of hits.

    Args:
        mat: (N,) material ids; cos_inc: (N,) |cos| of the incidence angle; noise: (N,) standard normal draws;
        table: :func:`material_table`.
    Returns:
        (N,) float32 intensities.
    """
    rho = table["reflectivity"][mat]
    a = table["angle_free"][mat]
    val = 255.0 * rho * (a + (1.0 - a) * cos_inc) + noise * (0.8 + 6.0 * rho)
    return np.clip(np.rint(val), 0.0, 255.0).astype(np.float32)


# facade windows: a pane 1.5 m tall from 0.9 m above each 3.2 m storey, 1.4 m wide every 2.6 m along the facade
# (about a quarter of a facade's area is glazing)
FLOOR_HEIGHT_M = 3.2
WINDOW_SILL_M = 0.9
WINDOW_HEIGHT_M = 1.5
WINDOW_PITCH_M = 2.6
WINDOW_WIDTH_M = 1.4


def window_panes(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Which hits on vertical facades lie on a window pane.

    Args:
        points: (N, 3) hit points in the map frame, metres (z above the flat ground); normals: (N, 3) the facade's
            unit normal (horizontal).
    Returns:
        (N,) bool.
    """
    along = points[:, 1] * normals[:, 0] - points[:, 0] * normals[:, 1]  # position along the facade
    z = points[:, 2] - WINDOW_SILL_M
    return (z > 0.0) & (np.mod(z, FLOOR_HEIGHT_M) < WINDOW_HEIGHT_M) & (np.mod(along, WINDOW_PITCH_M) < WINDOW_WIDTH_M)


DETECTION_POWER = 0.2 / 50.0**2  # rho * sqrt(cos) / r^2 at 50 % detection


def dropout_probability(
    mat: np.ndarray, cos_inc: np.ndarray, rng_m: np.ndarray, table: dict[str, np.ndarray]
) -> np.ndarray:
    """Probability (N,) that each hit gives no return (see the module docstring).

    Args:
        mat: (N,) material ids; cos_inc: (N,) |cos| of the incidence angle; rng_m: (N,) true ranges in metres.
    """
    rho = table["reflectivity"][mat]
    a = table["angle_free"][mat]
    power = rho * (a + (1.0 - a) * np.sqrt(cos_inc)) / np.maximum(rng_m, 0.5) ** 2
    detect = 1.0 / (1.0 + (DETECTION_POWER / np.maximum(power, 1e-12)) ** 2)
    return 1.0 - (1.0 - table["dropout"][mat]) * detect

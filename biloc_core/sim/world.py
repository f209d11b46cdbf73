"""The sim-town district: static structure from a world seed, and the scene of one drive.

:func:`build_world` lays out (all from one ``numpy`` generator seeded by the world seed):
roads and the ground raster (:mod:`biloc_core.sim.roads`); raised sidewalks with kerbs; buildings along the
streets (varied frontages, depths, setbacks and heights; boxes, L-shapes and podium towers; brick, plaster,
concrete or glass, the first three with window panes resolved per hit by
:func:`biloc_core.sim.materials.window_panes`); fences and walls in the gaps between them; street lamps; traffic
signs with retro-reflective plates at junction approaches; street trees and a park with trees, hedges and benches;
a parking lot; the roundabout's island; parked-car slots along the kerbs and in the lot; and construction sites
that appear on later drives.

:func:`build_scene` turns the world into the triangle soup of one drive: the static part plus the drive's
parked cars (slots occupied, cars of varied sizes, jittered), tree crowns of the drive's season, and the
construction sites active at the drive's place in time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biloc_core.sim.materials import material_id
from biloc_core.sim.meshes import MeshBuilder
from biloc_core.sim.roads import (
    KERB_HEIGHT,
    PARKING_OFFSET,
    ROAD_HALF_WIDTH,
    SIDEWALK_OUTER,
    GroundRaster,
    RoadNetwork,
    build_ground_raster,
    build_road_network,
    in_quad,
)

DISTRICT_HALF_SIZE = 262.0  # m: buildings stay inside [-262, 262]^2
GROUND_HALF_SIZE = 400.0  # m: the ground plane; its material raster covers [-270, 270]^2 (grass beyond)


@dataclass
class Building:
    """Footprint rectangle (center, length along yaw, width) and height, metres / radians."""

    x: float
    y: float
    length: float
    width: float
    yaw: float
    height: float

    def corners(self) -> np.ndarray:
        """(4, 2) counter-clockwise footprint corners."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        hl, hw = self.length / 2, self.width / 2
        local = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
        return local @ np.array([[c, s], [-s, c]]) + np.array([self.x, self.y])


@dataclass
class ConstructionSite:
    """Objects placed from drive ``start_chrono`` on (chronological drive index); kind: container|barriers|fence."""

    x: float
    y: float
    yaw: float
    kind: str
    start_chrono: int


@dataclass
class World:
    """The district.

    Attributes:
        seed: world seed. roads, ground: see :mod:`biloc_core.sim.roads`.
        vertices (V, 3) float64, faces (F, 3) int64, materials (F,) uint8: the static triangle soup.
        buildings: footprints (for previews and placement).
        trees: (T, 6) [x, y, trunk radius, trunk height, crown radius, crown half height] metres.
        parking_slots: (P, 3) [x, y, yaw] of places where a car may be parked.
        construction: sites appearing on later drives.
        park, parking: (4, 2) quadrilaterals of the open areas.
    """

    seed: int
    roads: RoadNetwork
    ground: GroundRaster
    vertices: np.ndarray
    faces: np.ndarray
    materials: np.ndarray
    buildings: list[Building]
    trees: np.ndarray
    parking_slots: np.ndarray
    construction: list[ConstructionSite]
    park: np.ndarray
    parking: np.ndarray


@dataclass(frozen=True)
class DriveConditions:
    """What changes from drive to drive.

    Attributes:
        chrono: the drive's place in time (0 = first drive); construction sites with start_chrono <= chrono exist.
        season: 0 (winter: small, sparse crowns) .. 1 (summer: full crowns).
        parked_fraction: probability that a parking slot is occupied.
        seed: seed of the drive's parked-car and tree draws.
    """

    chrono: int
    season: float
    parked_fraction: float
    seed: int

    @property
    def foliage_pass_through(self) -> float:
        """Probability that a ray hitting a crown passes through a gap between leaves."""
        return 0.7 - 0.5 * self.season


def _block_quad(net: RoadNetwork, r: int, c: int) -> np.ndarray:
    cols = net.grid_shape[1]
    i = [r * cols + c, r * cols + c + 1, (r + 1) * cols + c + 1, (r + 1) * cols + c]
    return net.nodes[i].copy()


def _tangent_normal(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length (K,), unit tangents (K, 2), left normals (K, 2) of a polyline (K, 2)."""
    d = np.gradient(p, axis=0)
    t = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = np.c_[-t[:, 1], t[:, 0]]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    return s, t, n


def _at(p: np.ndarray, s_arr: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Point and unit tangent of polyline p at arc length s."""
    x = np.interp(s, s_arr, p[:, 0])
    y = np.interp(s, s_arr, p[:, 1])
    k = int(np.clip(np.searchsorted(s_arr, s) - 1, 0, len(p) - 2))
    t = p[k + 1] - p[k]
    return np.array([x, y]), t / np.linalg.norm(t)


class _Occupancy:
    """1 m raster of what is already taken (buildings, lots)."""

    def __init__(self, half: float) -> None:
        self.half = half
        self.grid = np.zeros((int(2 * half), int(2 * half)), bool)

    def _idx(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor(xy + self.half).astype(np.int64)
        return np.clip(ij[:, 1], 0, self.grid.shape[0] - 1), np.clip(ij[:, 0], 0, self.grid.shape[1] - 1)

    def free(self, xy: np.ndarray) -> bool:
        r, c = self._idx(xy)
        return not self.grid[r, c].any()

    def mark(self, xy: np.ndarray) -> None:
        r, c = self._idx(xy)
        self.grid[r, c] = True


def _footprint_samples(b: Building, step: float = 2.0, pad: float = 0.0) -> np.ndarray:
    nl = max(2, int(np.ceil((b.length + 2 * pad) / step)) + 1)
    nw = max(2, int(np.ceil((b.width + 2 * pad) / step)) + 1)
    u, v = np.meshgrid(
        np.linspace(-0.5, 0.5, nl) * (b.length + 2 * pad), np.linspace(-0.5, 0.5, nw) * (b.width + 2 * pad)
    )
    c, s = np.cos(b.yaw), np.sin(b.yaw)
    return np.c_[b.x + c * u.ravel() - s * v.ravel(), b.y + s * u.ravel() + c * v.ravel()]


def _world_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), 0x5117])


def street_plan(seed: int) -> RoadNetwork:
    """The streets of the district of ``seed`` alone (the first draws of :func:`build_world`; milliseconds), e.g. to
    draw trajectories over the map."""
    return build_road_network(_world_rng(seed))


def build_world(seed: int) -> World:
    """The district of ``seed`` (deterministic: same seed, same arrays)."""
    rng = _world_rng(seed)
    net = build_road_network(rng)
    rows, cols = net.grid_shape
    blocks = [(r, c) for r in range(rows - 1) for c in range(cols - 1)]
    ring_rc = divmod(net.roundabout, cols)
    candidates = [b for b in blocks if abs(b[0] - ring_rc[0]) + abs(b[1] - ring_rc[1]) > 2]
    pick = rng.choice(len(candidates), 2, replace=False)
    park = _block_quad(net, *candidates[int(pick[0])])
    parking = _block_quad(net, *candidates[int(pick[1])])
    margin = SIDEWALK_OUTER + 4.0
    px0, px1 = max(parking[0, 0], parking[3, 0]) + margin, min(parking[1, 0], parking[2, 0]) - margin
    py0, py1 = max(parking[0, 1], parking[1, 1]) + margin, min(parking[2, 1], parking[3, 1]) - margin
    parking_rect = (float(px0), float(py0), float(px1), float(py1))
    ground = build_ground_raster(net, 270.0, 0.25, park, parking, parking_rect)

    mb = MeshBuilder()
    g = GROUND_HALF_SIZE
    mb.add(np.array([[-g, -g, 0.0], [g, -g, 0.0], [g, g, 0.0], [-g, g, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]]), 0)
    concrete, grass = material_id("concrete"), material_id("grass")
    occ = _Occupancy(300.0)
    for quad in (park, parking):
        xs, ys = np.meshgrid(
            np.linspace(quad[:, 0].min(), quad[:, 0].max(), 120), np.linspace(quad[:, 1].min(), quad[:, 1].max(), 120)
        )
        pts = np.c_[xs.ravel(), ys.ravel()]
        occ.mark(pts[in_quad(pts[:, 0], pts[:, 1], quad)])

    # sidewalks: prisms between the kerb and the outer edge, dropped where they would cover another road
    sides = []
    for e in range(len(net.edges)):
        p = net.polylines[e]
        _, _, nrm = _tangent_normal(p)
        for side in (1.0, -1.0):
            sides.append((p, nrm, side))
    ring = net.ring_polyline()
    _, _, rn = _tangent_normal(ring)
    sides.append((ring, rn, -1.0))  # outer side of the counter-clockwise ring is its right
    for p, nrm, side in sides:
        a_in = p[:-1] + side * nrm[:-1] * ROAD_HALF_WIDTH
        b_in = p[1:] + side * nrm[1:] * ROAD_HALF_WIDTH
        a_out = p[:-1] + side * nrm[:-1] * SIDEWALK_OUTER
        b_out = p[1:] + side * nrm[1:] * SIDEWALK_OUTER
        # probes just inside the four corners; a corner over another road's asphalt drops the piece
        a_pr = p[:-1] + side * nrm[:-1] * (ROAD_HALF_WIDTH + 0.4)
        b_pr = p[1:] + side * nrm[1:] * (ROAD_HALF_WIDTH + 0.4)
        probe = np.concatenate(
            [0.9 * a_pr + 0.1 * b_pr, 0.1 * a_pr + 0.9 * b_pr, 0.9 * a_out + 0.1 * b_out, 0.1 * a_out + 0.9 * b_out]
        )
        d = ground.distance(probe).reshape(4, -1)
        ok = (d > ROAD_HALF_WIDTH).all(axis=0)
        quads = np.stack([a_in, b_in, b_out, a_out], axis=1)[ok]
        mb.add_quad_prisms(quads if side > 0 else quads[:, ::-1], 0.0, KERB_HEIGHT, concrete)
    # roundabout island with a monument
    a = np.linspace(0.0, 2 * np.pi, 20, endpoint=False)
    r_is = net.ring_radius - ROAD_HALF_WIDTH
    mb.add_prism(net.ring_center + r_is * np.c_[np.cos(a), np.sin(a)], 0.0, KERB_HEIGHT, concrete, top_material=grass)
    mb.add_cylinder(tuple(net.ring_center), 1.2, KERB_HEIGHT, 4.5, concrete, sides=12)
    mb.add_box(tuple(net.ring_center), (1.0, 1.0, 2.0), 0.3, 4.5, material_id("metal"))

    buildings: list[Building] = []
    trees: list[list[float]] = []
    slots: list[list[float]] = []
    sites: list[ConstructionSite] = []
    facade = [material_id(n) for n in ("brick", "plaster", "facade_concrete", "glass")]
    metal, wood, retro = material_id("metal"), material_id("wood"), material_id("retroreflector")
    degree = {i: net.degree(i) for i in range(len(net.nodes))}
    for e, (na, nb) in enumerate(net.edges.tolist()):
        p = net.polylines[e]
        s_arr, tang, nrm = _tangent_normal(p)
        length = float(s_arr[-1])
        for side in (1.0, -1.0):
            # buildings and the gaps between them
            s = 8.0 + rng.uniform(0.0, 6.0)
            while s < length - 14.0:
                frontage = float(rng.uniform(9.0, 32.0))
                if rng.random() < 0.03:
                    s += rng.uniform(4.0, 8.0)
                    continue
                setback = float(rng.choice([0.3, 0.5, 1.0, 2.0], p=[0.4, 0.3, 0.2, 0.1]))
                depth = float(rng.uniform(10.0, 26.0))
                height = float(np.clip(np.exp(rng.normal(np.log(11.0), 0.55)), 4.0, 48.0))
                fits = False
                for shrink in (1.0, 0.7, 0.5):  # smaller footprints fit at corners and in narrow blocks
                    fr, dp = frontage * shrink, max(8.0, depth * shrink)
                    mid, t = _at(p, s_arr, min(s + fr / 2, length))
                    nvec = side * np.array([-t[1], t[0]])
                    centre = mid + nvec * (SIDEWALK_OUTER + setback + dp / 2)
                    b = Building(float(centre[0]), float(centre[1]), fr, dp, float(np.arctan2(t[1], t[0])), height)
                    pts = _footprint_samples(b)
                    fits = (
                        bool(np.all(np.abs(pts) < DISTRICT_HALF_SIZE))
                        and ground.distance(pts).min() > SIDEWALK_OUTER - 0.05
                        and occ.free(_footprint_samples(b, 1.0, 0.5))
                    )
                    if fits:
                        frontage, depth = fr, dp
                        break
                if fits:
                    occ.mark(_footprint_samples(b, 1.0))
                    buildings.append(b)
                    mat = facade[int(rng.choice(4, p=[0.35, 0.3, 0.2, 0.15]))]
                    kind = rng.random()
                    if kind < 0.2 and depth > 14:
                        # L-shape: a lower wing at the back
                        mb.add_box((b.x, b.y), (frontage, depth * 0.45, height), b.yaw, 0.0, mat)
                        back = np.array([b.x, b.y]) - nvec * depth * 0.2 + t * frontage * 0.25
                        mb.add_box(tuple(back), (frontage * 0.5, depth * 0.6, height * 0.6), b.yaw, 0.0, mat)
                    elif kind < 0.32 and height > 12:
                        # podium + tower
                        mb.add_box((b.x, b.y), (frontage, depth, 5.0), b.yaw, 0.0, concrete)
                        mb.add_box((b.x, b.y), (frontage * 0.6, depth * 0.6, height * 1.5), b.yaw, 5.0, mat)
                    else:
                        mb.add_box((b.x, b.y), (frontage, depth, height), b.yaw, 0.0, mat)
                        if rng.random() < 0.3:  # canopy / awning over the sidewalk side
                            front = np.array([b.x, b.y]) - nvec * (depth / 2 + 0.6)
                            mb.add_box(tuple(front), (frontage * 0.8, 1.2, 0.25), b.yaw, 3.0, metal)
                elif rng.random() < 0.7:
                    # fence or wall along the gap, at the outer edge of the sidewalk
                    f0, _ = _at(p, s_arr, s)
                    fc = (f0 + mid) / 2 + nvec * (SIDEWALK_OUTER + 0.4)
                    probe = np.array([fc, f0 + nvec * (SIDEWALK_OUTER + 0.4), mid + nvec * (SIDEWALK_OUTER + 0.4)])
                    if ground.distance(probe).min() > SIDEWALK_OUTER and occ.free(probe):
                        if rng.random() < 0.5:
                            mb.add_box(
                                tuple(fc), (frontage / 2, 0.3, float(rng.uniform(2.0, 3.5))), b.yaw, 0.0, concrete
                            )
                        else:
                            mb.add_box(
                                tuple(fc),
                                (frontage / 2, 0.06, float(rng.uniform(1.1, 2.0))),
                                b.yaw,
                                0.0,
                                rng.choice([metal, wood]),
                            )
                s += frontage + rng.uniform(0.0, 1.5)
            # street lamps on the kerb side of the sidewalk
            s = rng.uniform(5.0, 25.0)
            while s < length - 5.0:
                q, t = _at(p, s_arr, s)
                nvec = side * np.array([-t[1], t[0]])
                pos = q + nvec * (ROAD_HALF_WIDTH + 0.5)
                if ground.distance(pos[None])[0] > ROAD_HALF_WIDTH + 0.3:
                    h = float(rng.uniform(6.0, 8.5))
                    mb.add_cylinder(tuple(pos), 0.12, KERB_HEIGHT, h, metal, sides=6)
                    arm = pos - nvec * 0.9
                    mb.add_box(tuple(arm), (0.25, 1.8, 0.2), float(np.arctan2(t[1], t[0])), h - 0.2, metal)
                s += rng.uniform(26.0, 38.0)
            # street trees
            if rng.random() < 0.9:
                s = rng.uniform(4.0, 10.0)
                while s < length - 6.0:
                    q, t = _at(p, s_arr, s)
                    nvec = side * np.array([-t[1], t[0]])
                    pos = q + nvec * (ROAD_HALF_WIDTH + 0.9)
                    if ground.distance(pos[None])[0] > ROAD_HALF_WIDTH + 0.6:
                        # avenue trees: crowns overhang the road above the traffic
                        cr = float(rng.uniform(2.5, 4.5))
                        trees.append(
                            [
                                pos[0],
                                pos[1],
                                float(rng.uniform(0.15, 0.3)),
                                float(rng.uniform(3.0, 4.2)),
                                cr,
                                cr * float(rng.uniform(0.7, 1.0)),
                            ]
                        )
                    s += rng.uniform(6.0, 9.0)
            # parked-car slots in the parking lane
            if rng.random() < 0.85:
                s = 18.0
                while s < length - 18.0:
                    q, t = _at(p, s_arr, s)
                    nvec = side * np.array([-t[1], t[0]])
                    pos = q + nvec * PARKING_OFFSET
                    yaw = float(np.arctan2(t[1], t[0]) + (0.0 if side < 0 else np.pi))
                    if ground.distance(pos[None])[0] > PARKING_OFFSET - 0.2:
                        slots.append([pos[0], pos[1], yaw])
                    s += 6.2
            # a traffic sign before a junction (right-hand side of travel towards node b or a)
            for end, node in ((length - 13.0, nb), (13.0, na)):
                if degree[node] >= 3 and rng.random() < 0.6 and 13.0 < length - 13.0:
                    q, t = _at(p, s_arr, end)
                    nvec = side * np.array([-t[1], t[0]])
                    pos = q + nvec * (ROAD_HALF_WIDTH + 0.4)
                    mb.add_cylinder(tuple(pos), 0.04, KERB_HEIGHT, 2.9, metal, sides=4)
                    mb.add_box(
                        tuple(pos + t * 0.06 * side), (0.04, 0.7, 0.7), float(np.arctan2(t[1], t[0])), 2.1, retro
                    )
    # construction sites on later drives: in the parking lane of random streets
    for k in range(6):
        e = int(rng.integers(len(net.edges)))
        p = net.polylines[e]
        s_arr, _, _ = _tangent_normal(p)
        if s_arr[-1] < 50.0:
            continue
        q, t = _at(p, s_arr, float(rng.uniform(20.0, s_arr[-1] - 20.0)))
        side = float(rng.choice([-1.0, 1.0]))
        pos = q + side * np.array([-t[1], t[0]]) * (PARKING_OFFSET + 0.3)
        kind = ["container", "barriers", "fence"][k % 3]
        sites.append(
            ConstructionSite(float(pos[0]), float(pos[1]), float(np.arctan2(t[1], t[0])), kind, int(rng.integers(4, 8)))
        )

    # park: trees, hedges, benches
    qmin, qmax = park.min(axis=0), park.max(axis=0)
    for _ in range(400):
        pos = rng.uniform(qmin, qmax)
        if not in_quad(np.array([pos[0]]), np.array([pos[1]]), park)[0]:
            continue
        if ground.distance(pos[None])[0] < SIDEWALK_OUTER + 3.0:
            continue
        r = rng.random()
        if r < 0.25:
            cr = float(rng.uniform(2.0, 4.5))
            trees.append(
                [
                    pos[0],
                    pos[1],
                    float(rng.uniform(0.15, 0.4)),
                    float(rng.uniform(2.0, 4.0)),
                    cr,
                    cr * float(rng.uniform(0.7, 1.2)),
                ]
            )
        elif r < 0.28:
            mb.add_box(
                tuple(pos),
                (float(rng.uniform(4.0, 12.0)), 1.0, float(rng.uniform(0.8, 1.6))),
                float(rng.uniform(0, np.pi)),
                0.0,
                material_id("vegetation"),
            )
        elif r < 0.31:
            mb.add_box(tuple(pos), (1.8, 0.5, 0.45), float(rng.uniform(0, np.pi)), 0.0, wood)
    # parking lot: rows of stalls
    x0, y0, x1, y1 = parking_rect
    yy = y0 + 2.5
    while yy < y1 - 2.5:
        for y_row, yaw in ((yy, np.pi / 2), (yy + 11.0, -np.pi / 2)):  # the two stall bands of a 16 m period
            if y_row > y1 - 2.5:
                continue
            xx = x0 + 1.3
            while xx < x1 - 1.3:
                slots.append([xx, y_row, yaw])
                xx += 2.6
        mb.add_cylinder((float((x0 + x1) / 2), float(yy + 5.5)), 0.15, 0.0, 9.0, metal, sides=6)  # aisle lamp
        yy += 16.0
    v, f, m = mb.arrays()
    return World(
        seed=int(seed),
        roads=net,
        ground=ground,
        vertices=v,
        faces=f,
        materials=m,
        buildings=buildings,
        trees=np.array(trees, np.float64).reshape(-1, 6),
        parking_slots=np.array(slots, np.float64).reshape(-1, 3),
        construction=sites,
        park=park,
        parking=parking,
    )


def add_car(mb: MeshBuilder, x: float, y: float, yaw: float, length: float, width: float, height: float) -> None:
    """A car: body (paint) and cabin (glass), standing on the ground."""
    mb.add_box((x, y), (length, width, height * 0.55), yaw, 0.2, material_id("car_paint"))
    c, s = np.cos(yaw), np.sin(yaw)
    off = -0.08 * length
    mb.add_box(
        (x + c * off, y + s * off),
        (length * 0.55, width * 0.94, height * 0.45 - 0.2),
        yaw,
        0.2 + height * 0.55,
        material_id("car_glass"),
    )


@dataclass
class Scene:
    """The triangle soup of one drive: vertices (V, 3) float32, faces (F, 3) int32, materials (F,) uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    materials: np.ndarray
    foliage_pass_through: float
    n_parked: int
    n_trees: int
    n_construction: int


def build_scene(world: World, cond: DriveConditions) -> Scene:
    """The world as it is on one drive (parked cars, crowns of the season, active construction sites)."""
    rng = np.random.default_rng([int(cond.seed), 0x5CE2])
    mb = MeshBuilder()
    n_parked = 0
    for x, y, yaw in world.parking_slots.tolist():
        if rng.random() >= cond.parked_fraction:
            continue
        van = rng.random() < 0.2
        length = float(rng.uniform(5.0, 6.0) if van else rng.uniform(3.8, 4.9))
        width = float(rng.uniform(1.9, 2.1) if van else rng.uniform(1.7, 1.9))
        height = float(rng.uniform(2.0, 2.6) if van else rng.uniform(1.35, 1.6))
        j = float(rng.uniform(-0.7, 0.7))
        add_car(mb, x + j * np.cos(yaw), y + j * np.sin(yaw), yaw + float(rng.normal(0.0, 0.03)), length, width, height)
        n_parked += 1
    veg, bark = material_id("vegetation"), material_id("bark")
    n_trees = 0
    for x, y, tr, th, cr, ch in world.trees.tolist():
        if rng.random() < 0.03:  # felled or not yet planted on this drive
            continue
        scale = (0.7 + 0.35 * cond.season) * float(rng.uniform(0.9, 1.1))
        mb.add_cylinder((x, y), tr, 0.0, th + ch * 0.5, bark, sides=6)
        r = cr * scale
        mb.add_ellipsoid((x, y, th + ch * scale * 0.8), (r, r, ch * scale), veg)
        n_trees += 1
    n_con = 0
    metal, barrier = material_id("metal"), material_id("barrier")
    for site in world.construction:
        if site.start_chrono > cond.chrono:
            continue
        n_con += 1
        c, s = np.cos(site.yaw), np.sin(site.yaw)
        if site.kind == "container":
            mb.add_box((site.x, site.y), (6.1, 2.45, 2.6), site.yaw, 0.0, metal)
        elif site.kind == "barriers":
            for k in range(-4, 5):
                mb.add_box((site.x + c * 2.1 * k, site.y + s * 2.1 * k), (2.0, 0.6, 0.85), site.yaw, 0.0, barrier)
        else:
            for k in range(-3, 4):
                mb.add_box((site.x + c * 3.5 * k, site.y + s * 3.5 * k), (3.4, 0.05, 2.0), site.yaw, 0.0, metal)
    v, f, m = mb.arrays()
    n_static = len(world.vertices)
    return Scene(
        vertices=np.concatenate([world.vertices, v]).astype(np.float32),
        faces=np.concatenate([world.faces, f + n_static]).astype(np.int32),
        materials=np.concatenate([world.materials, m]),
        foliage_pass_through=cond.foliage_pass_through,
        n_parked=n_parked,
        n_trees=n_trees,
        n_construction=n_con,
    )

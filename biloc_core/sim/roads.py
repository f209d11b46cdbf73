"""The road network of sim-town and the ground's material raster.

The network is a jittered grid of junctions (not a perfect grid): some streets are curved (quadratic Bezier
centre lines), a few interior streets are removed so that T-junctions appear, and one junction is a roundabout
(a ring road around a raised grass island). Roads are two-lane with parking lanes: asphalt to
:data:`ROAD_HALF_WIDTH` metres from the centre line, then a raised sidewalk to :data:`SIDEWALK_OUTER`.
Vehicles drive at :data:`LANE_OFFSET` to the right of the centre line (right-hand traffic) and park at
:data:`PARKING_OFFSET`.

The ground is a flat plane at z = 0 whose material at any (x, y) comes from a raster (:class:`GroundRaster`):
asphalt, dashed centre lines, lane lines, zebra crossings at junctions, sidewalk concrete, grass (park), the
parking lot with stall lines, and yard concrete elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from biloc_core.sim.materials import material_id

ROAD_HALF_WIDTH = 5.0  # m, centre line to kerb
SIDEWALK_OUTER = 8.0  # m, centre line to the outer edge of the sidewalk
LANE_OFFSET = 1.8  # m, centre line to the centre of the driving lane
PARKING_OFFSET = 4.0  # m, centre line to the centre of a parked car
KERB_HEIGHT = 0.15  # m
RING_RADIUS = 17.0  # m, roundabout centre-line radius


@dataclass
class RoadNetwork:
    """Junctions and streets.

    Attributes:
        nodes: (N, 2) junction positions, metres.
        edges: (E, 2) node indices (a, b) of each street.
        polylines: E centre lines (K_e, 2) running from node a's end to node b's end (streets meeting the
            roundabout end on its ring).
        roundabout: node index of the roundabout; ring_center (2,) and ring_radius its ring.
        grid_shape: (rows, cols) of the junction grid; node index = row * cols + col.
    """

    nodes: np.ndarray
    edges: np.ndarray
    polylines: list[np.ndarray]
    roundabout: int
    ring_center: np.ndarray
    ring_radius: float
    grid_shape: tuple[int, int]
    _adjacency: dict[int, list[tuple[int, int]]] | None = field(default=None, init=False, repr=False, compare=False)

    def neighbours(self, node: int) -> list[tuple[int, int]]:
        """(edge index, other node) of every street at ``node``."""
        if self._adjacency is None:
            adj: dict[int, list[tuple[int, int]]] = {i: [] for i in range(len(self.nodes))}
            for e, (a, b) in enumerate(self.edges.tolist()):
                adj[a].append((e, b))
                adj[b].append((e, a))
            self._adjacency = adj
        return list(self._adjacency[node])

    def degree(self, node: int) -> int:
        return len(self.neighbours(node))

    def edge_length(self, e: int) -> float:
        return float(np.linalg.norm(np.diff(self.polylines[e], axis=0), axis=1).sum())

    def ring_polyline(self, step_m: float = 2.0) -> np.ndarray:
        """(K, 2) closed ring centre line, counter-clockwise, first point repeated at the end."""
        n = max(12, int(np.ceil(2 * np.pi * self.ring_radius / step_m)))
        a = np.linspace(0.0, 2 * np.pi, n + 1)
        return self.ring_center + self.ring_radius * np.c_[np.cos(a), np.sin(a)]

    def segments(self) -> np.ndarray:
        """(S, 4) every centre-line segment (x0, y0, x1, y1), streets and ring."""
        parts = [np.c_[p[:-1], p[1:]] for p in self.polylines]
        r = self.ring_polyline()
        parts.append(np.c_[r[:-1], r[1:]])
        return np.concatenate(parts)


def _connected(n: int, edges: list[tuple[int, int]]) -> bool:
    adj: dict[int, list[int]] = {i: [] for i in range(n)}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen = {0}
    stack = [0]
    while stack:
        for j in adj[stack.pop()]:
            if j not in seen:
                seen.add(j)
                stack.append(j)
    return len(seen) == n


def _trim_to_ring(p: np.ndarray, center: np.ndarray, radius: float, at_end: bool) -> np.ndarray:
    """Cut a polyline where it enters the ring (the end at the roundabout node)."""
    if not at_end:
        return _trim_to_ring(p[::-1], center, radius, True)[::-1]
    d = np.linalg.norm(p - center, axis=1)
    k = int(np.argmax(d < radius))  # first sample inside
    a, b = p[k - 1], p[k]
    da, db = d[k - 1], d[k]
    f = (da - radius) / (da - db)
    return np.concatenate([p[:k], [a + f * (b - a)]])


def build_road_network(
    rng: np.random.Generator, rows: int = 8, cols: int = 8, spacing_m: float = 68.0, jitter_m: float = 14.0
) -> RoadNetwork:
    """A jittered grid of junctions with curved streets, T-junctions and one roundabout.

    Args:
        rng: the world's generator; rows, cols: junction grid; spacing_m: nominal junction spacing;
        jitter_m: uniform jitter of interior junctions.
    """
    ys, xs = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    nodes = np.c_[(xs.ravel() - (cols - 1) / 2) * spacing_m, (ys.ravel() - (rows - 1) / 2) * spacing_m]
    nodes = nodes + rng.uniform(-jitter_m, jitter_m, nodes.shape)
    idx = np.arange(rows * cols).reshape(rows, cols)
    edges = [(int(idx[r, c]), int(idx[r, c + 1])) for r in range(rows) for c in range(cols - 1)]
    edges += [(int(idx[r, c]), int(idx[r + 1, c])) for r in range(rows - 1) for c in range(cols)]
    interior = [int(idx[r, c]) for r in range(1, rows - 1) for c in range(1, cols - 1)]
    roundabout = interior[int(rng.integers(len(interior)))]
    # T-junctions: remove interior streets away from the roundabout, keeping the network connected
    deg = np.zeros(rows * cols, int)
    for a, b in edges:
        deg[a] += 1
        deg[b] += 1
    removed = 0
    order = list(edges)
    for k in rng.permutation(len(edges)).tolist():
        if removed >= 12:
            break
        a, b = order[k]
        if roundabout in (a, b) or deg[a] < 4 or deg[b] < 4:
            continue
        trial = [ed for ed in edges if ed != (a, b)]
        if _connected(rows * cols, trial):
            edges = trial
            deg[a] -= 1
            deg[b] -= 1
            removed += 1
    center = nodes[roundabout].copy()
    polylines = []
    for a, b in edges:
        pa, pb = nodes[a], nodes[b]
        length = float(np.linalg.norm(pb - pa))
        n = max(2, int(np.ceil(length / 4.0)) + 1)
        s = np.linspace(0.0, 1.0, n)[:, None]
        if roundabout not in (a, b) and rng.random() < 0.5:
            normal = np.array([-(pb - pa)[1], (pb - pa)[0]]) / length
            ctrl = (pa + pb) / 2 + normal * rng.choice([-1.0, 1.0]) * rng.uniform(7.0, 16.0)
            p = (1 - s) ** 2 * pa + 2 * (1 - s) * s * ctrl + s**2 * pb
        else:
            p = (1 - s) * pa + s * pb
        if a == roundabout:
            p = _trim_to_ring(p, center, RING_RADIUS, at_end=False)
        elif b == roundabout:
            p = _trim_to_ring(p, center, RING_RADIUS, at_end=True)
        polylines.append(p)
    return RoadNetwork(nodes, np.array(edges, np.int64), polylines, roundabout, center, RING_RADIUS, (rows, cols))


def distance_to_segments(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(P,) distance (m) of each point (P, 2) to the nearest of the segments (S, 4)."""
    a = segments[None, :, :2]
    ab = segments[None, :, 2:] - segments[None, :, :2]
    ap = points[:, None, :] - a
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    d = ap - t[..., None] * ab
    return np.sqrt((d * d).sum(-1)).min(axis=1)


@dataclass
class GroundRaster:
    """Material id of the ground plane on a regular grid.

    Attributes:
        origin: (x0, y0) map metres of cell (0, 0)'s corner; resolution: cell size in metres;
        material: (H, W) uint8 material ids, row = y, column = x.
        road_distance: (H, W) float32 distance to the nearest centre line, metres (inf beyond 12 m).
    """

    origin: tuple[float, float]
    resolution: float
    material: np.ndarray
    road_distance: np.ndarray

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """(N,) material ids at points (N, 2); outside the raster: grass."""
        col = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        h, w = self.material.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        out = np.full(xy.shape[0], material_id("grass"), np.uint8)
        out[inside] = self.material[row[inside], col[inside]]
        return out

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """(N,) distance to the nearest centre line at points (N, 2) (inf where > 12 m or outside)."""
        col = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        h, w = self.road_distance.shape
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        out = np.full(xy.shape[0], np.inf, np.float32)
        out[inside] = self.road_distance[row[inside], col[inside]]
        return out


def _cell_centres(
    origin: tuple[float, float], res: float, r0: int, r1: int, c0: int, c1: int
) -> tuple[np.ndarray, np.ndarray]:
    y = origin[1] + (np.arange(r0, r1) + 0.5) * res
    x = origin[0] + (np.arange(c0, c1) + 0.5) * res
    return np.meshgrid(x, y)


def build_ground_raster(
    net: RoadNetwork,
    extent_m: float,
    resolution: float,
    park: np.ndarray,
    parking: np.ndarray,
    parking_rect: tuple[float, float, float, float],
) -> GroundRaster:
    """Rasterise the ground materials.

    Args:
        net: the road network; extent_m: the raster covers [-extent, extent]^2; resolution: cell size (m);
        park, parking: (4, 2) counter-clockwise quadrilaterals of the park and the parking lot blocks;
        parking_rect: (x0, y0, x1, y1) the lot's paved rectangle with stall lines.
    """
    origin = (-extent_m, -extent_m)
    n = int(round(2 * extent_m / resolution))
    dist = np.full((n, n), np.inf, np.float32)
    lat = np.zeros((n, n), np.float32)
    mark = np.zeros((n, n), bool)
    margin = SIDEWALK_OUTER + 4.0
    degree = {i: net.degree(i) for i in range(len(net.nodes))}

    def paint(
        poly: np.ndarray, s_start: np.ndarray, length: float, junction_a: bool, junction_b: bool, ring: bool
    ) -> None:
        for k in range(len(poly) - 1):
            a, b = poly[k], poly[k + 1]
            lo = np.minimum(a, b) - margin
            hi = np.maximum(a, b) + margin
            c0, r0 = np.floor((lo - origin) / resolution).astype(int)
            c1, r1 = np.ceil((hi - origin) / resolution).astype(int)
            c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, n), min(r1, n)
            if c1 <= c0 or r1 <= r0:
                continue
            x, y = _cell_centres(origin, resolution, r0, r1, c0, c1)
            ab = b - a
            seg_len = float(np.hypot(*ab))
            t = np.clip(((x - a[0]) * ab[0] + (y - a[1]) * ab[1]) / max(seg_len**2, 1e-12), 0.0, 1.0)
            dx, dy = x - (a[0] + t * ab[0]), y - (a[1] + t * ab[1])
            d = np.sqrt(dx * dx + dy * dy)
            signed = np.sign(ab[0] * (y - a[1]) - ab[1] * (x - a[0])) * d
            s = s_start[k] + t * seg_len
            sub = dist[r0:r1, c0:c1]
            better = d < sub
            sub[better] = d[better]
            lat[r0:r1, c0:c1][better] = signed[better]
            # markings of this segment (only where it is the nearest centre line)
            inner = (s > 14.0) & (s < length - 14.0)
            centre = (np.abs(signed) < 0.125) & (np.mod(s, 9.0) < 3.0) & inner & ~ring
            lane = (np.abs(np.abs(signed) - 3.5) < 0.125) & inner
            zebra_a = junction_a & (s > 9.0) & (s < 12.0)
            zebra_b = junction_b & (s > length - 12.0) & (s < length - 9.0)
            zebra = (zebra_a | zebra_b) & (np.mod(signed + 20.0, 1.0) < 0.5) & (np.abs(signed) < 4.7)
            m = centre | lane | zebra
            mark[r0:r1, c0:c1][better] = m[better]

    for e, (a, b) in enumerate(net.edges.tolist()):
        p = net.polylines[e]
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
        ja = degree[a] >= 3 or a == net.roundabout
        jb = degree[b] >= 3 or b == net.roundabout
        chord = p[-1] - p[0]
        off = np.abs(chord[0] * (p[:, 1] - p[0, 1]) - chord[1] * (p[:, 0] - p[0, 0])) / max(np.hypot(*chord), 1e-9)
        if off.max() < 1e-6:  # a straight street: one segment (a smaller total window than its 4 m pieces)
            p, s = p[[0, -1]], s[[0, -1]]
        paint(p, s, float(s[-1]), ja, jb, False)
    r = net.ring_polyline()
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(r, axis=0), axis=1))]
    paint(r, s, float(s[-1]) + 100.0, False, False, True)

    xg, yg = _cell_centres(origin, resolution, 0, n, 0, n)
    mat = np.full((n, n), material_id("concrete"), np.uint8)
    outside = (np.abs(xg) > 262.0) | (np.abs(yg) > 262.0)
    mat[outside] = material_id("grass")
    for quad, name in ((park, "grass"), (parking, "gravel")):
        win = _window(origin, resolution, n, quad.min(axis=0), quad.max(axis=0))
        mat[win][in_quad(xg[win], yg[win], quad)] = material_id(name)
    x0, y0, x1, y1 = parking_rect
    win = _window(origin, resolution, n, np.array([x0, y0]), np.array([x1, y1]))
    xw, yw = xg[win], yg[win]
    paved = (xw > x0) & (xw < x1) & (yw > y0) & (yw < y1)
    mat[win][paved] = material_id("asphalt")
    # stall lines: rows of 5 m stalls, 2.6 m wide, a 6 m aisle between row pairs (16 m period)
    yy = np.mod(yw - y0, 16.0)
    stall_band = (yy < 5.0) | ((yy > 11.0) & (yy < 16.0))
    mat[win][paved & stall_band & (np.mod(xw - x0, 2.6) < 0.12)] = material_id("road_marking")
    mat[dist < SIDEWALK_OUTER] = material_id("concrete")
    mat[dist < ROAD_HALF_WIDTH] = material_id("asphalt")
    mat[(dist < ROAD_HALF_WIDTH) & mark] = material_id("road_marking")
    island = np.hypot(xg - net.ring_center[0], yg - net.ring_center[1]) < net.ring_radius - ROAD_HALF_WIDTH
    mat[island] = material_id("grass")
    dist[dist > 12.0] = np.inf
    return GroundRaster(origin, resolution, mat, dist)


def _window(origin: tuple[float, float], res: float, n: int, lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice]:
    """Raster (rows, cols) slices covering the box [lo, hi] (metres)."""
    c0, r0 = np.floor((lo - np.asarray(origin)) / res).astype(int)
    c1, r1 = np.ceil((hi - np.asarray(origin)) / res).astype(int) + 1
    return slice(max(r0, 0), min(r1, n)), slice(max(c0, 0), min(c1, n))


def in_quad(x: np.ndarray, y: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """Boolean mask of the points (x, y arrays of one shape) inside a convex counter-clockwise quadrilateral (4, 2)."""
    inside = np.ones(x.shape, bool)
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        inside &= (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0
    return inside

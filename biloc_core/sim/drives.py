"""Routes, speed profiles and trajectories of the drives and of the moving vehicles around them.

A route is a random walk over the street graph (no U-turns). The first training drive walks freely; every later
drive, training, test or validation, starts on a street an earlier training drive took and prefers streets driven
in the same direction in training, but still takes some others: so the training drives repeat most of their
places, as Oxford's and NCLT's training sequences do (a place learnt from one pass is not learnt), and test drives
add novel stretches. The centre line of the walk
(through the roundabout counter-clockwise on its ring) is smoothed, offset to the right by a lane offset that
wanders by a few decimetres, and time-parameterised with a speed profile: a cruise speed per street
(5-14.5 m/s), a lateral-acceleration limit in turns (never below 3 m/s), stops at some junctions,
acceleration and braking limits, and a start and end at rest.

Poses of base_link: x, y on the lane, z = 0 (the district is flat), yaw along the path, and small pitch and roll
from the longitudinal and lateral accelerations (what the suspension does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biloc_core.sim.roads import LANE_OFFSET, RoadNetwork

A_LAT_MAX = 2.0  # m/s^2 in turns
A_ACC = 1.4  # m/s^2
A_DEC = 2.4  # m/s^2
DS = 0.5  # m, path resampling
TRAJ_RATE_HZ = 200.0  # dense trajectory samples


@dataclass
class Route:
    """A walk: edge indices with their direction, and the nodes passed."""

    edges: list[int]
    forward: list[bool]
    nodes: list[int]

    def directed(self) -> set[tuple[int, bool]]:
        """(edge, forward) pairs driven."""
        return set(zip(self.edges, self.forward, strict=True))


def plan_route(
    net: RoadNetwork,
    rng: np.random.Generator,
    length_m: float,
    seen: set[tuple[int, bool]] | None,
    prefer_seen: bool,
    after: Route | None = None,
) -> Route:
    """Random walk of at least ``length_m`` metres.

    Args:
        seen: directed streets (edge, forward) of earlier training drives (None: no preference).
        prefer_seen: True: start on, and mostly keep to, streets driven in the same direction in ``seen`` ("seen"
            places, as evaluation labels them by position and heading; what every drive after the first does);
            False: prefer streets and directions not in ``seen`` (exploration).
        after: continue this walk (from its last node, no U-turn onto its last street) instead of starting anew;
            the result holds both, and ``length_m`` counts the new streets only.
    """
    if after is not None:
        node = after.nodes[-1]
    elif seen and prefer_seen:
        e0, fwd0 = sorted(seen)[int(rng.integers(len(seen)))]
        node = int(net.edges[e0, 0] if fwd0 else net.edges[e0, 1])
    else:
        node = int(rng.integers(len(net.nodes)))
    prev_edge = after.edges[-1] if after is not None and after.edges else -1
    edges: list[int] = list(after.edges) if after is not None else []
    forward: list[bool] = list(after.forward) if after is not None else []
    nodes = list(after.nodes) if after is not None else [node]
    total = 0.0
    used: set[int] = set(edges)
    while total < length_m:
        options = [(e, o) for e, o in net.neighbours(node) if e != prev_edge] or net.neighbours(node)
        w = np.ones(len(options))
        for i, (e, _) in enumerate(options):
            key = (e, bool(net.edges[e, 0] == node))
            if seen is not None:
                if prefer_seen:
                    w[i] = 10.0 if key in seen else 0.4
                else:
                    w[i] = 0.5 if key in seen else 4.0
            if e in used:
                w[i] *= 0.3
        k = int(rng.choice(len(options), p=w / w.sum()))
        e, other = options[k]
        edges.append(e)
        forward.append(bool(net.edges[e, 0] == node))
        used.add(e)
        total += net.edge_length(e)
        prev_edge = e
        node = other
        nodes.append(node)
    return Route(edges, forward, nodes)


def _resample(p: np.ndarray, ds: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.r_[True, seg > 1e-6]
    p = p[keep]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    q = np.arange(0.0, s[-1], ds)
    return np.c_[np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])]


def _smooth(p: np.ndarray, window: int) -> np.ndarray:
    if window < 2:
        return p
    k = np.ones(window) / window
    pad = np.concatenate([np.repeat(p[:1], window, 0), p, np.repeat(p[-1:], window, 0)])
    out = np.c_[np.convolve(pad[:, 0], k, "same"), np.convolve(pad[:, 1], k, "same")]
    return out[window:-window]


def route_centerline(net: RoadNetwork, route: Route) -> tuple[np.ndarray, np.ndarray]:
    """Centre line (K, 2) of a route, and the indices of its samples nearest to each junction passed."""
    parts: list[np.ndarray] = []
    for i, (e, fwd) in enumerate(zip(route.edges, route.forward, strict=True)):
        p = net.polylines[e] if fwd else net.polylines[e][::-1]
        if parts and route.nodes[i] == net.roundabout:
            c, r = net.ring_center, net.ring_radius
            a0 = np.arctan2(*(parts[-1][-1] - c)[::-1])
            a1 = np.arctan2(*(p[0] - c)[::-1])
            if a1 <= a0 + 0.05:
                a1 += 2 * np.pi
            a = np.linspace(a0, a1, max(3, int((a1 - a0) * r / 1.0)))
            parts.append(c + r * np.c_[np.cos(a), np.sin(a)])
        parts.append(p)
    line = _resample(np.concatenate(parts), DS)
    junctions = [net.ring_center if n == net.roundabout else net.nodes[n] for n in route.nodes[1:-1]]
    idx = np.array([int(np.argmin(np.linalg.norm(line - j, axis=1))) for j in junctions], np.int64)
    return line, idx


@dataclass
class Trajectory:
    """Dense base_link poses in map (ENU), sampled at :data:`TRAJ_RATE_HZ` from t = 0 (drive start).

    Attributes:
        t: (K,) seconds. xy: (K, 2) metres. yaw, pitch, roll: (K,) radians (yaw unwrapped).
        speed: (K,) m/s along the path.
    """

    t: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    speed: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.xy, axis=0), axis=1).sum())

    def sample(self, times: np.ndarray) -> dict[str, np.ndarray]:
        """Poses at ``times`` (N,) seconds (clamped to the drive): xy (N, 2), yaw, pitch, roll, speed (N,)."""
        tt = np.clip(times, self.t[0], self.t[-1])
        out = {"xy": np.c_[np.interp(tt, self.t, self.xy[:, 0]), np.interp(tt, self.t, self.xy[:, 1])]}
        for k in ("yaw", "pitch", "roll", "speed"):
            out[k] = np.interp(tt, self.t, getattr(self, k))
        return out


def time_parameterise(
    path: np.ndarray,
    vmax: np.ndarray,
    stops: dict[int, float],
    rate_hz: float = TRAJ_RATE_HZ,
) -> Trajectory:
    """Speed profile along ``path`` (K, 2) sampled every DS metres.

    Args:
        vmax: (K,) speed limit at each sample (m/s); stops: sample index -> dwell seconds (speed 0 there).
    """
    v2 = vmax.astype(np.float64) ** 2
    stop_idx = np.array(sorted(stops), np.int64)
    v2[stop_idx] = 0.0
    v2[0] = v2[-1] = 0.0
    # acceleration / braking limits, vectorised: v2[i] <= min_j (v2[j] + 2 a DS |i - j|) over j before / after i
    ramp = 2 * A_ACC * DS * np.arange(len(v2))
    v2 = np.minimum(v2, np.minimum.accumulate(v2 - ramp) + ramp)
    ramp = 2 * A_DEC * DS * np.arange(len(v2))[::-1]
    v2 = np.minimum(v2, (np.minimum.accumulate((v2 - ramp)[::-1]) + ramp[::-1])[::-1])
    v = np.sqrt(np.maximum(v2, 0.0))
    dt = 2 * DS / np.maximum(v[:-1] + v[1:], 1e-3)
    t_s = np.r_[0.0, np.cumsum(dt)]
    # dwell at stops: time passes while s stays (each stop sample appears twice, before and after its dwell)
    dwell = np.zeros(len(v))
    for i, d in stops.items():
        dwell[i] = d
    shift_after = np.cumsum(dwell)
    shift_before = shift_after - dwell
    ki = np.arange(len(v), dtype=np.float64)
    kt = np.concatenate([t_s + shift_before, (t_s + shift_after)[stop_idx]])
    ki = np.concatenate([ki, ki[stop_idx]])
    order = np.argsort(kt, kind="stable")
    kt, ki = kt[order], ki[order]
    t = np.arange(0.0, kt[-1], 1.0 / rate_hz)
    fi = np.interp(t, kt, ki)
    s_idx = np.arange(len(path), dtype=np.float64)
    xy = np.c_[np.interp(fi, s_idx, path[:, 0]), np.interp(fi, s_idx, path[:, 1])]
    tang = np.gradient(path, axis=0)
    heading = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
    yaw = np.interp(fi, s_idx, heading)
    speed = np.gradient(fi, t) * DS if len(t) > 1 else np.zeros_like(t)
    acc = np.gradient(speed, t) if len(t) > 1 else np.zeros_like(t)
    yaw_rate = np.gradient(yaw, t) if len(t) > 1 else np.zeros_like(t)
    k = max(1, int(0.3 * rate_hz))
    kern = np.ones(k) / k
    acc = np.convolve(acc, kern, "same")
    lat = np.convolve(speed * yaw_rate, kern, "same")
    pitch = -0.004 * acc  # braking dips the nose (positive pitch about base_link y)
    roll = 0.006 * lat  # a left turn rolls the body to the right
    return Trajectory(t, xy, yaw, pitch, roll, speed)


def curvature(path: np.ndarray) -> np.ndarray:
    """(K,) |curvature| (1/m) of a DS-sampled path."""
    d1 = np.gradient(path, DS, axis=0)
    d2 = np.gradient(d1, DS, axis=0)
    num = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    return num / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-9)


def drive_trajectory(
    net: RoadNetwork, route: Route, rng: np.random.Generator, stop_probability: float = 0.35, trim_m: float = 15.0
) -> Trajectory:
    """The ego trajectory along a route (lane offset, speeds, stops); see the module docstring."""
    line, junction_idx = route_centerline(net, route)
    line = _smooth(line, int(14.0 / DS))
    tang = np.gradient(line, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    right = np.c_[tang[:, 1], -tang[:, 0]]
    n = len(line)
    wander = np.interp(
        np.arange(n), np.linspace(0, n - 1, max(2, n // 120)), rng.uniform(-0.35, 0.35, max(2, n // 120))
    )
    path = _smooth(line + right * (LANE_OFFSET + rng.uniform(-0.2, 0.2) + wander)[:, None], int(4.0 / DS))
    # cut the first and last metres (routes start and end mid-street), re-index junctions
    cut = int(trim_m / DS)
    path = path[cut : n - cut]
    junction_idx = junction_idx - cut
    junction_idx = junction_idx[(junction_idx > 10) & (junction_idx < len(path) - 10)]
    # speed limits: a cruise speed per street (changing at junctions) and the turn limit
    bounds = np.r_[0, junction_idx, len(path)]
    vmax = np.empty(len(path))
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        vmax[a:b] = rng.uniform(5.0, 14.5)
    kappa = curvature(path)
    k_smooth = np.convolve(kappa, np.ones(9) / 9, "same")
    vmax = np.minimum(vmax, np.maximum(3.0, np.sqrt(A_LAT_MAX / np.maximum(k_smooth, 1e-6))))
    stops = {
        int(i) - int(6.0 / DS): float(rng.uniform(1.5, 6.0)) for i in junction_idx if rng.random() < stop_probability
    }
    stops = {i: d for i, d in stops.items() if 0 < i < len(path) - 1}
    return time_parameterise(path, vmax, stops)


@dataclass
class MovingVehicle:
    """Another car driving its own route during the ego drive.

    Attributes:
        trajectory: its poses (t from the ego drive's start; it parks at its end).
        half_sizes: (2, 3) half extents of its body and cabin boxes; z_centers: (2,) their centre heights (m).
    """

    trajectory: Trajectory
    half_sizes: np.ndarray
    z_centers: np.ndarray


def moving_vehicles(net: RoadNetwork, rng: np.random.Generator, duration_s: float, count: int) -> list[MovingVehicle]:
    """``count`` vehicles on random routes, cruising 6-12 m/s without stops, for the whole drive."""
    out = []
    for _ in range(count):
        cruise = rng.uniform(6.0, 12.0)
        route = plan_route(net, rng, cruise * duration_s + 200.0, None, False)
        line, _ = route_centerline(net, route)
        line = _smooth(line, int(12.0 / DS))
        tang = np.gradient(line, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        path = line + np.c_[tang[:, 1], -tang[:, 0]] * LANE_OFFSET
        kappa = np.convolve(curvature(path), np.ones(9) / 9, "same")
        vmax = np.minimum(cruise, np.maximum(3.0, np.sqrt(A_LAT_MAX / np.maximum(kappa, 1e-6))))
        vmax[0] = vmax[-1] = cruise
        traj = time_parameterise(path, vmax, {}, rate_hz=20.0)
        # start it already moving: shift so that t = 0 is some way into its route
        t0 = rng.uniform(5.0, 40.0)
        keep = traj.t >= t0
        traj = Trajectory(
            traj.t[keep] - t0, traj.xy[keep], traj.yaw[keep], traj.pitch[keep], traj.roll[keep], traj.speed[keep]
        )
        length = rng.uniform(3.9, 4.9)
        width = rng.uniform(1.7, 1.9)
        height = rng.uniform(1.4, 1.6)
        half = np.array([[length / 2, width / 2, height * 0.275], [length * 0.275, width * 0.47, height * 0.225 - 0.1]])
        zc = np.array([0.2 + height * 0.275, 0.2 + height * 0.55 + height * 0.225 - 0.1])
        out.append(MovingVehicle(traj, half, zc))
    return out

"""Ground-truth pose tracks and static extrinsics, and their interpolation to cloud stamps (float64 throughout).

Supported pose topics: nav_msgs/Odometry (frame_id -> child_frame_id), geometry_msgs/PoseStamped and
PoseWithCovarianceStamped (frame_id -> a child named by the caller, default base_link), tf2_msgs/TFMessage
(a named parent -> child pair on /tf or any TF topic).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from biloc_core.bags.messages import ODOMETRY, POSE_COV_STAMPED, POSE_STAMPED, POSE_TYPES, TF_MESSAGE, stamp_to_ns
from biloc_core.bags.reader import iter_messages, topics_of_type
from biloc_core.errors import PoseError, TopicError
from biloc_core.geometry import compose, invert, quat_normalize, slerp


@dataclass
class PoseTrack:
    """Poses of ``child_frame_id`` in ``frame_id`` over time.

    Attributes:
        stamps_ns: (M,) int64 strictly increasing.
        t: (M, 3) float64 metres; q: (M, 4) float64 (w, x, y, z).
    """

    stamps_ns: np.ndarray
    t: np.ndarray
    q: np.ndarray
    frame_id: str
    child_frame_id: str

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def rate_hz(self) -> float:
        if len(self) < 2:
            return 0.0
        return float(1e9 / np.median(np.diff(self.stamps_ns)))

    def interpolate(self, stamps_ns: np.ndarray, max_gap_s: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses at ``stamps_ns`` (N,): linear translation, slerp rotation between the bracketing samples.

        Returns:
            t (N, 3), q (N, 4), valid (N,) bool. A stamp is invalid when it lies outside the track's time range or
            when its bracketing samples are more than ``max_gap_s`` apart; invalid rows hold NaN.
        """
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        n = stamps.shape[0]
        t_out = np.full((n, 3), np.nan)
        q_out = np.full((n, 4), np.nan)
        if len(self) == 0:
            return t_out, q_out, np.zeros(n, bool)
        hi = np.searchsorted(self.stamps_ns, stamps, side="left")
        exact = (hi < len(self)) & (self.stamps_ns[np.minimum(hi, len(self) - 1)] == stamps)
        inside = (hi > 0) & (hi < len(self))
        lo = np.clip(hi - 1, 0, len(self) - 1)
        hi_c = np.clip(hi, 0, len(self) - 1)
        gap = (self.stamps_ns[hi_c] - self.stamps_ns[lo]) * 1e-9
        valid = (inside & (gap <= max_gap_s)) | exact
        idx = np.nonzero(valid & ~exact)[0]
        if idx.size:
            t0, t1 = self.stamps_ns[lo[idx]], self.stamps_ns[hi_c[idx]]
            s = ((stamps[idx] - t0) / (t1 - t0).astype(np.float64))[:, None]
            t_out[idx] = (1 - s) * self.t[lo[idx]] + s * self.t[hi_c[idx]]
            q_out[idx] = slerp(self.q[lo[idx]], self.q[hi_c[idx]], s[:, 0])
        ex = np.nonzero(exact)[0]
        if ex.size:
            t_out[ex] = self.t[hi_c[ex]]
            q_out[ex] = self.q[hi_c[ex]]
        return t_out, q_out, valid


def _pose_of(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    p, o = msg.position, msg.orientation
    return np.array([p.x, p.y, p.z], np.float64), np.array([o.w, o.x, o.y, o.z], np.float64)


def _track(stamps: list[int], ts: list[np.ndarray], qs: list[np.ndarray], frame: str, child: str) -> PoseTrack:
    if not stamps:
        return PoseTrack(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4)), frame, child)
    st = np.asarray(stamps, np.int64)
    order = np.argsort(st, kind="stable")
    st = st[order]
    keep = np.concatenate([[True], np.diff(st) > 0])  # drop duplicate stamps (first kept)
    t = np.stack(ts)[order][keep]
    q = quat_normalize(np.stack(qs)[order][keep])
    return PoseTrack(st[keep], t, q, frame, child)


def read_pose_track(reader: Any, topic: str, parent: str | None = None, child: str | None = None) -> PoseTrack:
    """Read a pose topic of an open reader into a :class:`PoseTrack` (header stamps).

    Args:
        parent, child: for TF topics the pair to extract (required); for PoseStamped the child's name
            (default base_link); for Odometry optional filters checked against the messages.
    """
    stamps: list[int] = []
    ts: list[np.ndarray] = []
    qs: list[np.ndarray] = []
    frame = parent or ""
    child_name = child or ""
    pairs_seen: set[tuple[str, str]] = set()
    for _, msgtype, msg in iter_messages(reader, topic, POSE_TYPES):
        if msgtype == TF_MESSAGE:
            if parent is None or child is None:
                raise PoseError(f"TF topic {topic}: name the parent and child frames to extract")
            for tr in msg.transforms:
                pair = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
                pairs_seen.add(pair)
                if pair == (parent.lstrip("/"), child.lstrip("/")):
                    tt, rr = tr.transform.translation, tr.transform.rotation
                    stamps.append(stamp_to_ns(tr.header.stamp))
                    ts.append(np.array([tt.x, tt.y, tt.z]))
                    qs.append(np.array([rr.w, rr.x, rr.y, rr.z]))
            continue
        if msgtype == ODOMETRY:
            t, q = _pose_of(msg.pose.pose)
            msg_child = str(msg.child_frame_id)
        elif msgtype == POSE_COV_STAMPED:
            t, q = _pose_of(msg.pose.pose)
            msg_child = child or "base_link"
        elif msgtype == POSE_STAMPED:
            t, q = _pose_of(msg.pose)
            msg_child = child or "base_link"
        else:  # pragma: no cover - iter_messages filters types
            continue
        msg_frame = str(msg.header.frame_id)
        pairs_seen.add((msg_frame, msg_child))
        if (parent and msg_frame != parent) or (child and msg_child != child):
            continue
        frame, child_name = msg_frame, msg_child
        stamps.append(stamp_to_ns(msg.header.stamp))
        ts.append(t)
        qs.append(q)
    if not stamps and pairs_seen:
        raise PoseError(
            f"no poses {parent or '*'} -> {child or '*'} on {topic}; found frame pairs {sorted(pairs_seen)}"
        )
    return _track(stamps, ts, qs, frame, child_name)


def read_static_transforms(
    reader: Any, topic: str = "/tf_static"
) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """All (parent, child) -> (t, q) on /tf_static (empty if the bag has none)."""
    out: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
    if topic not in topics_of_type(reader, (TF_MESSAGE,)):
        return out
    for _, _, msg in iter_messages(reader, topic, (TF_MESSAGE,)):
        for tr in msg.transforms:
            tt, rr = tr.transform.translation, tr.transform.rotation
            key = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
            out[key] = (np.array([tt.x, tt.y, tt.z]), quat_normalize(np.array([rr.w, rr.x, rr.y, rr.z])))
    return out


def lookup_transform(
    static: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]], parent: str, child: str
) -> tuple[np.ndarray, np.ndarray]:
    """Pose of ``child`` in ``parent`` chained through the static tree (edges usable both ways)."""
    parent, child = parent.lstrip("/"), child.lstrip("/")
    if parent == child:
        return np.zeros(3), np.array([1.0, 0, 0, 0])
    graph: dict[str, list[tuple[str, tuple[np.ndarray, np.ndarray]]]] = {}
    for (p, c), (t, q) in static.items():
        graph.setdefault(p, []).append((c, (t, q)))
        graph.setdefault(c, []).append((p, invert(t, q)))
    seen = {parent: (np.zeros(3), np.array([1.0, 0, 0, 0]))}
    todo = deque([parent])
    while todo:
        node = todo.popleft()
        t_n, q_n = seen[node]
        for nxt, (t, q) in graph.get(node, []):
            if nxt not in seen:
                seen[nxt] = compose(t_n, q_n, t, q)
                if nxt == child:
                    return seen[nxt]
                todo.append(nxt)
    raise PoseError(f"no static transform {parent} -> {child}; /tf_static has {sorted(static) or 'nothing'}")


def default_pose_topic(reader: Any) -> str:
    """/ground_truth if present, else the only pose-typed topic other than TF; else TopicError."""
    cands = topics_of_type(reader, (ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED))
    if "/ground_truth" in cands:
        return "/ground_truth"
    if len(cands) == 1:
        return cands[0]
    raise TopicError(f"cannot choose a pose topic: found {cands or 'none'}; pass one explicitly")

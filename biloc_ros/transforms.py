"""TF for the localizer node without tf2_ros (not on PyPI): the static tree from /tf_static, a short odom -> base
history from /tf, and TransformStamped messages of the estimate.

tf2_msgs is imported optionally (:func:`tf_message_type`): a real ROS install has it, the tests build a wire-identical
stand-in, and where neither imports the node says so once and publishes no TF. Chaining and interpolation reuse
biloc_core's (``lookup_transform`` over the static edges, ``PoseTrack.interpolate``: linear translation, slerp).
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import numpy as np

from biloc_core.bags.messages import stamp_to_ns
from biloc_core.bags.poses import PoseTrack, lookup_transform
from biloc_core.errors import PoseError
from biloc_core.geometry import compose, invert, quat_normalize

ODOM_HISTORY_S = 10.0  # odom -> base samples kept (s of stamps before the newest)
ODOM_MAX_GAP_S = 0.5  # bracketing odom samples further apart than this do not interpolate


def tf_message_type() -> Any:
    """tf2_msgs/msg/TFMessage, or None where tf2_msgs does not import."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


def _pose_of(tr: Any) -> tuple[np.ndarray, np.ndarray]:
    t, r = tr.transform.translation, tr.transform.rotation
    return np.array([t.x, t.y, t.z], np.float64), quat_normalize(np.array([r.w, r.x, r.y, r.z], np.float64))


def _frame(name: str) -> str:
    return str(name).lstrip("/")


class StaticTree:
    """Every (parent, child) edge seen on /tf_static (a latched topic: each publisher's last message holds its
    edges). Thread-safe: updated by the executor, read by the worker."""

    def __init__(self) -> None:
        self._edges: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()

    def add(self, msg: Any) -> None:
        with self._lock:
            for tr in msg.transforms:
                self._edges[(_frame(tr.header.frame_id), _frame(tr.child_frame_id))] = _pose_of(tr)

    def lookup(self, parent: str, child: str) -> tuple[np.ndarray, np.ndarray] | None:
        """Pose (t (3,) m, q (4,) w x y z) of ``child`` in ``parent`` through the static edges, None if unknown."""
        with self._lock:
            edges = dict(self._edges)
        if not edges:
            return None
        try:
            return lookup_transform(edges, parent, child)
        except PoseError:
            return None


class OdomHistory:
    """The last :data:`ODOM_HISTORY_S` s of ``odom_frame -> base_frame`` from /tf, interpolated at a stamp."""

    def __init__(self, odom_frame: str, base_frame: str) -> None:
        self.pair = (_frame(odom_frame), _frame(base_frame))
        self._samples: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self._lock = threading.Lock()

    def add(self, msg: Any) -> None:
        with self._lock:
            for tr in msg.transforms:
                if (_frame(tr.header.frame_id), _frame(tr.child_frame_id)) != self.pair:
                    continue
                stamp = stamp_to_ns(tr.header.stamp)
                if self._samples and stamp <= self._samples[-1][0]:
                    if stamp < self._samples[-1][0] - int(ODOM_HISTORY_S * 1e9):
                        self._samples.clear()  # time jumped back (a bag loop): start over
                    else:
                        continue  # duplicate or late sample
                t, q = _pose_of(tr)
                self._samples.append((stamp, t, q))
                while self._samples and self._samples[0][0] < stamp - int(ODOM_HISTORY_S * 1e9):
                    self._samples.popleft()

    def at(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        """odom -> base at ``stamp_ns`` (interpolated), None outside the history or across a gap."""
        with self._lock:
            samples = list(self._samples)
        if not samples:
            return None
        track = PoseTrack(
            np.array([s[0] for s in samples], np.int64),
            np.stack([s[1] for s in samples]),
            np.stack([s[2] for s in samples]),
            *self.pair,
        )
        t, q, valid = track.interpolate(np.array([stamp_ns], np.int64), max_gap_s=ODOM_MAX_GAP_S)
        return (t[0], q[0]) if valid[0] else None


def map_to_odom(
    t_map_base: np.ndarray, q_map_base: np.ndarray, t_odom_base: np.ndarray, q_odom_base: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """map -> odom such that (map -> odom) o (odom -> base) = map -> base (REP 105)."""
    return compose(t_map_base, q_map_base, *invert(t_odom_base, q_odom_base))


def transform_stamped(stamp_msg: Any, parent: str, child: str, t: np.ndarray, q: np.ndarray) -> Any:
    """geometry_msgs/TransformStamped (rclpy) of child in parent; ``stamp_msg`` a builtin_interfaces/Time."""
    from geometry_msgs.msg import TransformStamped

    m = TransformStamped()
    m.header.stamp = stamp_msg
    m.header.frame_id = parent
    m.child_frame_id = child
    m.transform.translation.x, m.transform.translation.y, m.transform.translation.z = (float(v) for v in t)
    q = quat_normalize(np.asarray(q, np.float64))
    m.transform.rotation.w, m.transform.rotation.x = float(q[0]), float(q[1])
    m.transform.rotation.y, m.transform.rotation.z = float(q[2]), float(q[3])
    return m

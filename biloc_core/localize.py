"""``biloc localize``: the online pipeline over recorded bags, without ROS; writes what the node would publish.

Every PointCloud2 of each bag goes, in header-stamp order, through one
:class:`~biloc_core.inference.OnlineLocalizer` (the node's core: the same stamp rule, sensor check, window rule and
noise contract). Each bag is its own stream (the localizer is reset between bags, as offline evaluation never lets
a window cross bags). Outputs under OUT:

- ``estimates/``: a ROS 2 bag (sqlite3 or mcap) with ``/pose`` (geometry_msgs/PoseWithCovarianceStamped: header
  stamp = the cloud's stamp, frame = the model's map frame, the pose of base_link and the 6x6 covariance in ROS's
  convention) and ``/pose_hypotheses`` (geometry_msgs/PoseArray, the K hypotheses, same header), each written at its
  stamp, so that ``biloc score`` scores it like a recording of the node;
- ``predictions/<bag>.npz`` / ``.csv``: evaluate's :class:`~biloc_core.evaluate.Predictions` (t_hyp / q_hyp = the K
  hypotheses, hypothesis 0 = the K = 1 answer; the truth interpolated from the bag's ground truth where it has one,
  NaN otherwise; extra: ``t_published`` / ``q_published``, ``covariance`` (N, 6, 6), ``covariance_diagonal`` (N, 6),
  ``spread_m``, ``ambiguous``, ``reset`` (the stream reset this scan started: "", "backwards" or "gap"),
  ``window_stamps_ns`` (N, 3)) and ``predictions/<bag>_estimates.csv`` (per stamp: the
  published pose, its errors, the covariance diagonal; :func:`biloc_core.score.write_estimates_csv`);
- ``summary.json``: model, settings, counts of scans without an estimate by :class:`~biloc_core.inference.DropReason`,
  per-bag counts and stream resets (a jump back or a gap beyond ``max_gap_s``), median stage times.

Typed errors: a missing or unreadable model (ModelFileError), a bag without a PointCloud2 topic or without clouds
(TopicError / BagError), clouds that do not fit the model's sensor (ConfigError, with the check's detail).
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biloc_core.bags import messages as m
from biloc_core.bags.messages import POINTCLOUD2, stamp_to_ns
from biloc_core.bags.reader import bag_name, default_cloud_topic, iter_messages, open_bag
from biloc_core.bags.writer import BagWriter
from biloc_core.data.cache import CacheSettings
from biloc_core.errors import BagError, ConfigError, PoseError, TopicError
from biloc_core.evaluate import Predictions, write_json
from biloc_core.inference import DropReason, Estimate, LocalizerSettings, NoEstimate, OnlineLocalizer
from biloc_core.pointcloud import decode_message
from biloc_core.score import DEFAULT_TOPIC as POSE_TOPIC
from biloc_core.score import HYPOTHESES_TOPIC, read_truth, write_estimates_csv

ESTIMATES_BAG = "estimates"


@dataclass
class BagResult:
    """One bag's stream: its estimates (stamp order) and the reason of every scan without one."""

    name: str
    path: str
    cloud_topic: str
    clouds: int
    estimates: list[Estimate] = field(default_factory=list)
    dropped: list[NoEstimate] = field(default_factory=list)
    resets: dict[str, int] = field(default_factory=dict)  # stream resets inside the bag by cause (backwards, gap)
    predictions: Predictions | None = None


@dataclass
class LocalizeResult:
    """What :func:`localize_bags` produced (``bags`` in the order given)."""

    bags: list[BagResult]
    frame_id: str
    settings: LocalizerSettings
    warnings: list[str]

    def drop_counts(self) -> dict[str, int]:
        """Scans without an estimate, by reason, over all bags (reasons in the enum's order)."""
        c = Counter(d.reason for b in self.bags for d in b.dropped)
        return {r.value: c[r] for r in DropReason if c[r]}


def model_frame_id(loc: OnlineLocalizer) -> str:
    """The map frame of the model's poses: the parent frame of the ground truth it was trained on."""
    return str(loc.info.training_data.get("pose_parent") or CacheSettings.pose_parent)


def _stamp_order(reader: Any, topic: str) -> np.ndarray:
    """(N,) header stamps (ns) of the clouds on ``topic`` in the bag's message order."""
    return np.array([stamp_to_ns(msg.header.stamp) for _, _, msg in iter_messages(reader, topic, (POINTCLOUD2,))])


def _clouds_in_stamp_order(reader: Any, topic: str, stamps: np.ndarray):
    """Yield (stamp ns, cloud) in header-stamp order (ties in message order). Messages are read in the bag's order
    and held back only until every earlier stamp has been yielded, so memory grows with how far out of order the
    bag is, not with its length."""
    rank = np.empty(stamps.shape[0], np.int64)
    rank[np.argsort(stamps, kind="stable")] = np.arange(stamps.shape[0])
    pending: dict[int, tuple[int, Any]] = {}
    nxt = 0
    for i, (_, _, msg) in enumerate(iter_messages(reader, topic, (POINTCLOUD2,))):
        pending[int(rank[i])] = (stamp_to_ns(msg.header.stamp), msg)
        while nxt in pending:
            stamp, held = pending.pop(nxt)
            yield stamp, decode_message(held)
            nxt += 1


def _truth_at(
    path: str | os.PathLike, stamps_ns: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray, str | None]:
    """The bag's ground truth interpolated to ``stamps_ns`` ((N, 3), (N, 4)), NaN where it has none, and why it has
    none at all (None when it has some)."""
    n = stamps_ns.shape[0]
    t, q = np.full((n, 3), np.nan), np.full((n, 4), np.nan)
    try:
        track, _ = read_truth(path)
    except (TopicError, PoseError) as err:
        return t, q, f"bag {os.fspath(path)}: no ground truth for the predictions (their truth is NaN): {err}"
    ti, qi, valid = track.interpolate(stamps_ns, max_gap_s)
    t[valid], q[valid] = ti[valid], qi[valid]
    return t, q, None


def _predictions(res: BagResult, frame_of: dict[int, int], truth_gap_s: float, warnings: list[str]) -> Predictions:
    est = res.estimates
    stamps = np.array([e.stamp_ns for e in est], np.int64)
    t_gt, q_gt, why = _truth_at(res.path, stamps, truth_gap_s)
    if why:
        warnings.append(why)
    cov = np.stack([e.covariance for e in est])
    return Predictions(
        name=res.name,
        frame=np.array([frame_of[int(s)] for s in stamps], np.int64),
        stamp_ns=stamps,
        t_gt=t_gt,
        q_gt=q_gt,
        t_hyp=np.stack([e.t_hyp for e in est]),
        q_hyp=np.stack([e.q_hyp for e in est]),
        extra={
            "t_published": np.stack([e.t for e in est]),
            "q_published": np.stack([e.q for e in est]),
            "covariance": cov,
            "covariance_diagonal": np.diagonal(cov, axis1=1, axis2=2).copy(),
            "spread_m": np.array([e.spread_m for e in est]),
            "ambiguous": np.array([e.ambiguous for e in est]),
            "reset": np.array([e.reset for e in est]),
            "window_stamps_ns": np.stack([e.window_stamps_ns for e in est]),
        },
    )


def localize_bags(
    model: str | os.PathLike,
    bags: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    settings: LocalizerSettings | None = None,
    cloud_topic: str | None = None,
    frame_id: str | None = None,
    storage: str = "sqlite3",
    truth_gap_s: float = 0.5,
    on_scan: Callable[[str, int, int], None] | None = None,
    on_bag: Callable[[str, int], None] | None = None,
) -> LocalizeResult:
    """Run :class:`~biloc_core.inference.OnlineLocalizer` over every cloud of ``bags`` and write the module's files.

    Args:
        model: any model file (:func:`~biloc_core.inference.load_localizer`). settings: the localizer's settings.
        cloud_topic: the clouds' topic (default: each bag's only PointCloud2 topic, else /velodyne_points).
        frame_id: header frame of the estimates (default the model's map frame, :func:`model_frame_id`).
        storage: the estimates bag's storage ("sqlite3" or "mcap"). truth_gap_s: largest ground-truth gap the
            predictions' truth is interpolated across.
        on_bag(name, clouds): called before each bag; on_scan(name, i, n): after each of its clouds.
    Raises:
        ModelFileError: the model is missing or unreadable. TopicError / BagError: a bag without clouds.
        ConfigError: clouds that do not fit the model's sensor, or settings the model cannot use.
    """
    settings = settings or LocalizerSettings()
    out = Path(out_dir)
    bag_out = out / ESTIMATES_BAG
    if bag_out.exists():
        raise BagError(f"{bag_out} already exists; choose a new --out directory")
    loc = OnlineLocalizer.from_file(model, settings)
    frame = frame_id or model_frame_id(loc)
    (out / "predictions").mkdir(parents=True, exist_ok=True)
    results: list[BagResult] = []
    warnings: list[str] = []
    # check every bag before writing anything: a bag without clouds fails at once, not after an hour of others
    plans: list[tuple[str | os.PathLike, str, np.ndarray]] = []
    for path in bags:
        with open_bag(path) as reader:
            try:
                topic = cloud_topic or default_cloud_topic(reader)
            except TopicError as err:
                raise TopicError(f"bag {os.fspath(path)}: no clouds to localize: {err}") from err
            try:
                stamps = _stamp_order(reader, topic)
            except TopicError as err:
                raise TopicError(f"bag {os.fspath(path)}: {err}") from err
        if stamps.size == 0:
            raise BagError(f"bag {os.fspath(path)}: no PointCloud2 messages on {topic}; nothing to localize")
        plans.append((path, topic, stamps))
    with BagWriter(bag_out, storage=storage) as writer:
        for path, topic, stamps in plans:
            name = bag_name(path)
            res = BagResult(name, os.fspath(path), topic, int(stamps.size))
            loc.reset()
            resets_before = Counter(loc.resets)
            if on_bag:
                on_bag(name, int(stamps.size))
            order = np.sort(stamps, kind="stable")
            frame_of = {int(s): i for i, s in reversed(list(enumerate(order)))}  # first frame of a repeated stamp
            with open_bag(path) as reader:
                for i, (stamp, cloud) in enumerate(_clouds_in_stamp_order(reader, topic, stamps)):
                    out_ = loc.push(cloud, stamp)
                    if isinstance(out_, Estimate):
                        res.estimates.append(out_)
                        _write_estimate(writer, out_, frame)
                    else:
                        if out_.reason is DropReason.SENSOR_MISMATCH:
                            raise ConfigError(
                                f"bag {res.path}: the clouds on {topic} do not fit the model's sensor "
                                f"({loc.info.sensor!r}): {out_.detail}; --sensor names another preset of the same "
                                "ring count"
                            )
                        res.dropped.append(out_)
                    if on_scan:
                        on_scan(name, i + 1, res.clouds)
            res.resets = dict(Counter(loc.resets) - resets_before)
            if res.estimates:
                res.predictions = _predictions(res, frame_of, truth_gap_s, warnings)
                _save(res.predictions, out / "predictions")
            results.append(res)
    result = LocalizeResult(results, frame, settings, [*loc.warnings, *warnings])
    write_json(out / "summary.json", summary(result, os.fspath(model), loc))
    return result


def _write_estimate(writer: BagWriter, e: Estimate, frame: str) -> None:
    writer.write_raw(
        POSE_TOPIC, m.POSE_COV_STAMPED, e.stamp_ns, m.make_pose_cov_stamped(e.stamp_ns, frame, e.t, e.q, e.covariance)
    )
    writer.write_raw(HYPOTHESES_TOPIC, m.POSE_ARRAY, e.stamp_ns, m.make_pose_array(e.stamp_ns, frame, e.t_hyp, e.q_hyp))


def _save(p: Predictions, folder: Path) -> None:
    p.save_npz(folder / f"{p.name}.npz")
    p.save_csv(folder / f"{p.name}.csv")
    published = Predictions(
        p.name, p.frame, p.stamp_ns, p.t_gt, p.q_gt, p.extra["t_published"][:, None], p.extra["q_published"][:, None]
    )
    write_estimates_csv(folder / f"{p.name}_estimates.csv", published, p.extra["covariance"])


def summary(result: LocalizeResult, model: str, loc: OnlineLocalizer) -> dict[str, Any]:
    """summary.json's content: inputs, settings, counts, median stage times (s)."""
    times: dict[str, list[float]] = {}
    for b in result.bags:
        for e in b.estimates:
            for k, v in e.times_s.items():
                times.setdefault(k, []).append(v)
    return {
        "model": model,
        "kernel_path": loc.kernel_path,
        "settings": result.settings.to_dict(),
        "ddim_steps": loc.steps,
        "frame_id": result.frame_id,
        "topics": {"pose": POSE_TOPIC, "hypotheses": HYPOTHESES_TOPIC},
        "warnings": result.warnings,
        "bags": [
            {
                "name": b.name,
                "path": b.path,
                "cloud_topic": b.cloud_topic,
                "clouds": b.clouds,
                "estimates": len(b.estimates),
                "dropped": dict(Counter(d.reason.value for d in b.dropped)),
                "resets": b.resets,
            }
            for b in result.bags
        ],
        "dropped": result.drop_counts(),
        "median_times_s": {k: float(np.median(v)) for k, v in times.items()},
    }

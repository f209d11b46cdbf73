"""Scoring recorded pose estimates against a bag's ground truth (``biloc score``); ROS-free.

The estimates are a bag, or a folder of bags, holding the localizer's output:
``geometry_msgs/PoseWithCovarianceStamped`` on ``/pose`` (header stamp = the scan's stamp, frame ``map``, the pose of
``base_link``) and optionally ``geometry_msgs/PoseArray`` on ``/pose_hypotheses`` (the K hypotheses, same stamp), as
the ``record`` executable or ``biloc localize`` write them. PoseStamped, Odometry and TF estimates are read too
(without covariance for PoseStamped / TF), through the readers of :mod:`biloc_core.bags.poses`.

Each estimate is scored against the truth bag's ground truth interpolated to its stamp
(:meth:`~biloc_core.bags.poses.PoseTrack.interpolate`: linear + slerp). Estimates outside the truth's time range, or
between truth samples further apart than ``max_gap_s``, are dropped and counted; so are repeated stamps (the first
estimate of a stamp is kept, e.g. after a looped replay).

Errors are evaluate's: position |t^ - t| (m, 3D), orientation 2 arccos|<q^, q>| (deg).

Calibration of the messages' covariance (ROS's 6x6: x, y, z, rotation about the map's fixed X, Y, Z axes; m^2,
rad^2) against the error vector of :func:`biloc_core.inference.pose_error_vector` (t_true - t_est,
rotvec(q_true q_est^-1)), block by block (translation 3D, horizontal xy 2D, rotation 3D, pose 6D): NEES and the
shares inside the 1- and 2-sigma ellipsoids against chi-square (:func:`biloc_core.consistency.covariance_calibration`).
Blocks that are not finite and positive definite (no covariance, all zeros, ROS's -1 "unknown") are left out of that
block and counted.

Baselines with training bags: the mean training pose and Scan Context retrieval (:mod:`biloc_core.retrieval`) over
the training bags' clouds; the query of an estimate is the truth bag's cloud with the estimate's stamp. The
descriptors are built from the raw clouds (``biloc evaluate`` builds them from the model's range images, which hold
fewer points, so its retrieval row can differ a little on the same drive). The seen / novel split and the rows by
training passes are evaluate's (:func:`~biloc_core.evaluate.training_passes`, :func:`~biloc_core.evaluate.report`).
"""

from __future__ import annotations

import csv
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biloc_core.bags.messages import (
    ODOMETRY,
    POINTCLOUD2,
    POSE_ARRAY,
    POSE_COV_STAMPED,
    POSE_TYPES,
    TF_MESSAGE,
    stamp_to_ns,
)
from biloc_core.bags.poses import PoseTrack, default_pose_topic, read_pose_track
from biloc_core.bags.reader import (
    bag_name,
    connections_for,
    default_cloud_topic,
    describe_topics,
    iter_messages,
    open_bag,
    topics,
)
from biloc_core.consistency import BLOCK_TITLES, BLOCKS, covariance_calibration
from biloc_core.errors import BagError, PoseError, TopicError
from biloc_core.evaluate import (
    Predictions,
    known_pose_errors,
    markdown_table,
    mean_pose,
    report,
    summarize,
    table,
    training_passes,
    write_json,
)
from biloc_core.geometry import pose_errors, quat_normalize
from biloc_core.inference.hypotheses import pose_error_vector
from biloc_core.pointcloud import decode_message
from biloc_core.retrieval import ScanContextConfig, ScanContextIndex, scan_context

DEFAULT_TOPIC = "/pose"
HYPOTHESES_TOPIC = "/pose_hypotheses"

PUBLISHED_ROW = "published pose"
HYPOTHESIS0_ROW = "hypothesis 0"


# --- reading estimates ----------------------------------------------------------------------------------------------


@dataclass
class Estimates:
    """Recorded pose estimates, sorted by stamp, one per stamp (float64 poses, q (w, x, y, z)).

    Attributes:
        stamps_ns: (N,) int64 strictly increasing header stamps.
        t, q: (N, 3) metres, (N, 4): the published poses of ``child_frame_id`` in ``frame_id``.
        covariance: (N, 6, 6) ROS covariances (NaN where a message carried none), or None when the message type has
            no covariance (PoseStamped, TF).
        t_hyp, q_hyp: (N, K, 3), (N, K, 4) hypotheses of the same stamps, or None when none were recorded.
        msgtype: the estimates' message type; bags: the bags read, in order.
        counts: ``messages`` (estimate messages read), ``other_frames`` (dropped: in frames other than the ones
            asked for), ``duplicate_stamps`` (dropped: a stamp already seen).
    """

    stamps_ns: np.ndarray
    t: np.ndarray
    q: np.ndarray
    covariance: np.ndarray | None
    t_hyp: np.ndarray | None
    q_hyp: np.ndarray | None
    msgtype: str
    frame_id: str
    child_frame_id: str
    bags: list[str]
    counts: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def hypotheses(self) -> int:
        """K, or 0 when no hypotheses were recorded."""
        return 0 if self.t_hyp is None else int(self.t_hyp.shape[1])

    def select(self, keep: np.ndarray) -> Estimates:
        """The estimates at the rows ``keep`` (bool (N,) or indices)."""
        return Estimates(
            self.stamps_ns[keep],
            self.t[keep],
            self.q[keep],
            None if self.covariance is None else self.covariance[keep],
            None if self.t_hyp is None else self.t_hyp[keep],
            None if self.q_hyp is None else self.q_hyp[keep],
            self.msgtype,
            self.frame_id,
            self.child_frame_id,
            list(self.bags),
            dict(self.counts),
        )


def find_bags(path: str | os.PathLike) -> list[Path]:
    """The bags at ``path``: one bag (a ROS 2 bag directory with metadata.yaml, a .db3 / .mcap file of one, or a
    ROS 1 .bag), or a folder of them (its ROS 2 bag directories and .bag files, sorted by name)."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"estimates not found: {p} (expected a bag or a folder of bags)")
    if p.is_file() or (p / "metadata.yaml").exists():
        return [p]
    found = sorted(c for c in p.iterdir() if (c.is_dir() and (c / "metadata.yaml").exists()) or c.suffix == ".bag")
    if not found:
        listing = sorted(c.name for c in p.iterdir())[:10]
        raise BagError(
            f"no bags in {p}: expected a ROS 2 bag directory (with metadata.yaml), a ROS 1 .bag file or a folder "
            f"of them; found {listing or 'an empty folder'}"
        )
    return found


def _resolve_topic(reader: Any, topic: str) -> str:
    """``topic`` as the bag names it: a name given without the leading slash matches the recorded /name."""
    names = {t.name for t in topics(reader)}
    if topic not in names and not topic.startswith("/") and f"/{topic}" in names:
        return f"/{topic}"
    return topic


def _scan_estimates(reader: Any, topic: str, frame_id: str, child_frame_id: str) -> tuple[dict[int, np.ndarray], int]:
    """One pass over a non-TF estimates topic: (stamp ns -> (6, 6) covariance of the first PoseWithCovarianceStamped
    / Odometry of each stamp in the frames asked for (empty for PoseStamped), how many messages are in those
    frames)."""
    covs: dict[int, np.ndarray] = {}
    in_frames = 0
    for _, msgtype, msg in iter_messages(reader, topic, POSE_TYPES):
        child = str(msg.child_frame_id) if msgtype == ODOMETRY else child_frame_id
        if str(msg.header.frame_id) != frame_id or child != child_frame_id:
            continue
        in_frames += 1
        stamp = stamp_to_ns(msg.header.stamp)
        if msgtype in (POSE_COV_STAMPED, ODOMETRY) and stamp not in covs:
            covs[stamp] = np.asarray(msg.pose.covariance, np.float64).reshape(6, 6)
    return covs, in_frames


def _hypotheses(reader: Any, topic: str, frame_id: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """stamp ns -> (t (K, 3), q (K, 4)) of the first PoseArray of each stamp on ``topic`` (frame checked)."""
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for _, _, msg in iter_messages(reader, topic, (POSE_ARRAY,)):
        frame = str(msg.header.frame_id).lstrip("/")
        if frame != frame_id.lstrip("/"):
            raise PoseError(f"hypotheses on {topic} are in frame {frame!r}; expected the estimates' frame {frame_id!r}")
        stamp = stamp_to_ns(msg.header.stamp)
        if stamp in out:
            continue
        ps = list(msg.poses)
        t = np.array([[p.position.x, p.position.y, p.position.z] for p in ps], np.float64).reshape(-1, 3)
        q = np.array(
            [[p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z] for p in ps], np.float64
        ).reshape(-1, 4)
        out[stamp] = (t, quat_normalize(q) if len(ps) else q)
    return out


def read_estimates(
    paths: Sequence[str | os.PathLike],
    topic: str = DEFAULT_TOPIC,
    frame_id: str = "map",
    child_frame_id: str = "base_link",
    hypotheses_topic: str | None = HYPOTHESES_TOPIC,
) -> Estimates:
    """Read and pool the estimates of one or more bags (a stamp seen twice keeps its first estimate).

    Args:
        paths: the estimate bags, read in this order.
        topic: the estimates (PoseWithCovarianceStamped, Odometry, PoseStamped or TF).
        frame_id, child_frame_id: the frames the estimates must be in (the truth's): pose of child in frame.
        hypotheses_topic: PoseArray topic of the K hypotheses; used where present in every bag, ignored when None
            or absent. Every estimate must then have hypotheses of its stamp, with the same K.
    Raises:
        TopicError: the topic is missing (the message lists what the bag has) or of another type.
        PoseError: estimates in other frames, hypotheses missing for some estimates or with varying K.
    """
    tracks: list[PoseTrack] = []
    covs: dict[int, np.ndarray] = {}
    hyps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    have_hyps: list[bool] = []
    messages = in_frames = 0
    msgtypes: set[str] = set()
    for path in paths:
        with open_bag(path) as reader:
            name = _resolve_topic(reader, topic)
            try:
                conns = connections_for(reader, name, POSE_TYPES)
            except TopicError as err:
                raise TopicError(f"estimates bag {path}: {err}") from err
            msgtypes.update(c.msgtype for c in conns)
            messages += sum(c.msgcount for c in conns)
            track = read_pose_track(reader, name, frame_id, child_frame_id)
            tracks.append(track)
            if any(c.msgtype == TF_MESSAGE for c in conns):
                in_frames += len(track)
            else:
                bag_covs, n_in = _scan_estimates(reader, name, frame_id, child_frame_id)
                in_frames += n_in
                for stamp, c in bag_covs.items():
                    covs.setdefault(stamp, c)
            hname = _resolve_topic(reader, hypotheses_topic) if hypotheses_topic else None
            present = hname is not None and any(t.name == hname for t in topics(reader))
            have_hyps.append(present)
            if present:
                assert hname is not None
                try:
                    found = _hypotheses(reader, hname, frame_id)
                except TopicError as err:
                    raise TopicError(f"estimates bag {path}: {err}") from err
                for stamp, h in found.items():
                    hyps.setdefault(stamp, h)
    if len(msgtypes) > 1:
        raise TopicError(f"estimates on {topic} have several types {sorted(msgtypes)}; expected one")
    msgtype = next(iter(msgtypes))
    stamps = np.concatenate([tr.stamps_ns for tr in tracks])
    t = np.concatenate([tr.t for tr in tracks])
    q = np.concatenate([tr.q for tr in tracks])
    order = np.argsort(stamps, kind="stable")
    stamps, t, q = stamps[order], t[order], q[order]
    keep = np.concatenate([[True], np.diff(stamps) > 0]) if stamps.size else np.zeros(0, bool)
    stamps, t, q = stamps[keep], t[keep], q[keep]
    cov = None
    if msgtype in (POSE_COV_STAMPED, ODOMETRY):
        cov = np.full((stamps.size, 6, 6), np.nan)
        for i, s in enumerate(stamps):
            if int(s) in covs:
                cov[i] = covs[int(s)]
    t_hyp = q_hyp = None
    if any(have_hyps) and stamps.size:
        if not all(have_hyps):
            raise PoseError(
                f"hypotheses on {hypotheses_topic} in some estimate bags only ({sum(have_hyps)} of {len(have_hyps)}); "
                "record them in every bag, or score without them (no hypotheses topic, --hypotheses-topic '')"
            )
        missing = [int(s) for s in stamps if int(s) not in hyps]
        if missing:
            raise PoseError(
                f"{len(missing)} of {stamps.size} estimates on {topic} have no hypotheses on {hypotheses_topic} with "
                f"their stamp (first at {missing[0]} ns); expected one PoseArray per estimate (score without them: "
                "no hypotheses topic, --hypotheses-topic '')"
            )
        ks = sorted({hyps[int(s)][0].shape[0] for s in stamps})
        if len(ks) > 1 or ks[0] == 0:
            raise PoseError(f"hypotheses on {hypotheses_topic} have K = {ks}; expected one K >= 1 for every estimate")
        t_hyp = np.stack([hyps[int(s)][0] for s in stamps])
        q_hyp = np.stack([hyps[int(s)][1] for s in stamps])
    return Estimates(
        stamps_ns=stamps,
        t=t,
        q=q,
        covariance=cov,
        t_hyp=t_hyp,
        q_hyp=q_hyp,
        msgtype=msgtype,
        frame_id=frame_id,
        child_frame_id=child_frame_id,
        bags=[os.fspath(p) for p in paths],
        counts={
            "messages": int(messages),
            "other_frames": int(messages - in_frames) if msgtype != TF_MESSAGE else 0,
            "duplicate_stamps": int(in_frames - stamps.size),
        },
    )


def read_truth(path: str | os.PathLike, topic: str | None = None) -> tuple[PoseTrack, str]:
    """The ground-truth track of a bag (``topic`` or the bag's default: /ground_truth, else its only pose topic).

    Returns (track, topic). Raises TopicError when the bag has no pose topic (listing what it has), PoseError when
    it has fewer than 2 poses.
    """
    with open_bag(path) as reader:
        if topic is None:
            try:
                topic = default_pose_topic(reader)
            except TopicError as err:
                raise TopicError(
                    f"truth bag {path}: no ground-truth pose topic chosen ({err}); expected /ground_truth or one "
                    "Odometry / PoseStamped / PoseWithCovarianceStamped topic, or a topic named (--truth-topic); "
                    f"the bag has: {describe_topics(reader)}"
                ) from err
        name = _resolve_topic(reader, topic)
        try:
            if any(c.topic == name and c.msgtype == TF_MESSAGE for c in reader.connections):
                track = read_pose_track(reader, name, "map", "base_link")
            else:
                track = read_pose_track(reader, name)
        except TopicError as err:
            raise TopicError(f"truth bag {path}: {err}") from err
    if len(track) < 2:
        raise PoseError(f"truth bag {path}: {len(track)} poses on {name}; expected at least 2 to interpolate")
    return track, name


# --- clouds and baselines -------------------------------------------------------------------------------------------


def _descriptors_at(
    path: str | os.PathLike,
    stamps_ns: np.ndarray,
    cloud_topic: str | None,
    tolerance_ns: int,
    config: ScanContextConfig,
) -> np.ndarray:
    """Scan Context descriptors (N, rings, sectors) of the bag's clouds nearest to ``stamps_ns`` (sorted (N,))."""
    n = stamps_ns.shape[0]
    out = np.zeros((n, config.rings, config.sectors), np.float32)
    best = np.full(n, np.iinfo(np.int64).max)
    with open_bag(path) as reader:
        topic = cloud_topic or default_cloud_topic(reader)
        try:
            conns = connections_for(reader, _resolve_topic(reader, topic), (POINTCLOUD2,))
        except TopicError as err:
            raise TopicError(f"truth bag {path} (clouds for Scan Context): {err}") from err
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = stamp_to_ns(msg.header.stamp)
            i = int(np.searchsorted(stamps_ns, stamp))
            for j in (i - 1, i):
                if 0 <= j < n:
                    off = abs(int(stamps_ns[j]) - stamp)
                    if off <= tolerance_ns and off < best[j]:
                        best[j] = off
                        out[j] = scan_context(decode_message(msg).xyz, config)
    missing = np.nonzero(best > tolerance_ns)[0]
    if missing.size:
        raise BagError(
            f"truth bag {path}: {missing.size} of {n} scored estimates have no cloud on {topic} within "
            f"{tolerance_ns * 1e-6:g} ms of their stamp (first at {int(stamps_ns[missing[0]])} ns); Scan Context "
            "needs the drive's clouds (the estimate stamp is the scan's)"
        )
    return out


@dataclass
class TrainingDatabase:
    """Training clouds with poses: Scan Context descriptors (M, rings, sectors), base poses t (M, 3), q (M, 4) and
    the (t, q) of each training bag (for :func:`~biloc_core.evaluate.training_passes`)."""

    descriptors: np.ndarray
    t: np.ndarray
    q: np.ndarray
    per_sequence: list[tuple[np.ndarray, np.ndarray]]
    bags: list[str]


def training_database(
    bags: Sequence[str | os.PathLike],
    cloud_topic: str | None = None,
    pose_topic: str | None = None,
    frame_id: str = "map",
    child_frame_id: str = "base_link",
    max_gap_s: float = 0.5,
    config: ScanContextConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> TrainingDatabase:
    """Every cloud of the training bags with a ground-truth pose (interpolated to its stamp, as the frame cache
    does; clouds outside the poses' range or across a gap are left out) and its Scan Context descriptor."""
    config = config or ScanContextConfig()
    descs: list[np.ndarray] = []
    per_seq: list[tuple[np.ndarray, np.ndarray]] = []
    for bag in bags:
        if progress:
            progress(f"Scan Context of training bag {bag}")
        with open_bag(bag) as reader:
            ptopic = pose_topic or default_pose_topic(reader)
            track = read_pose_track(reader, _resolve_topic(reader, ptopic), frame_id, child_frame_id)
            ctopic = cloud_topic or default_cloud_topic(reader)
            stamps: list[int] = []
            bag_descs: list[np.ndarray] = []
            for _, _, msg in iter_messages(reader, _resolve_topic(reader, ctopic), (POINTCLOUD2,)):
                stamps.append(stamp_to_ns(msg.header.stamp))
                bag_descs.append(scan_context(decode_message(msg).xyz, config))
        t, q, valid = track.interpolate(np.asarray(stamps, np.int64), max_gap_s)
        if not valid.any():
            raise PoseError(f"training bag {bag}: no cloud on {ctopic} has a ground-truth pose on {ptopic}")
        per_seq.append((t[valid], q[valid]))
        descs.extend(d for d, ok in zip(bag_descs, valid, strict=True) if ok)
    return TrainingDatabase(
        np.stack(descs),
        np.concatenate([s[0] for s in per_seq]),
        np.concatenate([s[1] for s in per_seq]),
        per_seq,
        [os.fspath(b) for b in bags],
    )


# --- the whole scoring ----------------------------------------------------------------------------------------------


@dataclass
class Score:
    """What :func:`score_estimates` produced.

    Attributes:
        predictions: evaluate's format (``frame`` = the estimate's index among the stamp-sorted estimates, repeats
            removed); t_hyp / q_hyp = the recorded hypotheses, or the published pose as hypothesis 0 when none were
            recorded; extra: ``t_published`` / ``q_published`` (N, 3) / (N, 4), ``covariance`` (N, 6, 6), ``error``
            (N, 6) (:func:`~biloc_core.inference.pose_error_vector` of the published pose), ``nees_<block>`` (N,),
            the baselines' ``t_meanpose`` ... ``retrieval_distance``.
        published: the same frames with the published pose as hypothesis 0 (what the rows and plots score).
        rows: {row name: evaluate.table(...)}.
        calibration: :func:`~biloc_core.consistency.covariance_calibration`'s summary (or {}).
        info: inputs, topics, frames and counts (``messages``, ``other_frames``, ``duplicate_stamps``,
            ``outside_truth_range``, ``across_truth_gap``, ``scored``).
    """

    predictions: Predictions
    published: Predictions
    rows: dict[str, dict]
    calibration: dict[str, Any]
    info: dict[str, Any]


def _rename_rows(rows: dict[str, dict]) -> dict[str, dict]:
    """evaluate.report's rows of the published pose (scored as 'model (K=1)') under the published pose's name."""
    out: dict[str, dict] = {}
    for name, tab in rows.items():
        out[name.replace("model (K=1)", PUBLISHED_ROW)] = tab
    return out


def score_estimates(
    estimates: str | os.PathLike,
    truth: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    topic: str = DEFAULT_TOPIC,
    hypotheses_topic: str | None = HYPOTHESES_TOPIC,
    truth_topic: str | None = None,
    train_bags: Sequence[str | os.PathLike] | None = None,
    cloud_topic: str | None = None,
    seen_radius_m: float = 5.0,
    seen_heading_deg: float = 30.0,
    max_gap_s: float = 0.5,
    cloud_tolerance_s: float = 0.001,
    progress: Callable[[str], None] | None = None,
) -> Score:
    """Score the recorded estimates of ``estimates`` (a bag or a folder of bags) against ``truth``'s ground truth.

    Args:
        topic: the estimates' topic; hypotheses_topic: their PoseArray (None: ignore).
        truth_topic: the truth's pose topic (default /ground_truth, else its only pose topic).
        train_bags: training bags for the mean-pose and Scan Context baselines, the seen / novel split and the rows
            by training passes; their clouds and poses use ``cloud_topic`` and the truth's topic rule.
        seen_radius_m, seen_heading_deg: evaluate's seen rule. max_gap_s: largest truth gap to interpolate across.
        cloud_tolerance_s: how far a truth cloud's stamp may be from an estimate's (Scan Context queries).
        out_dir: when given, receives results.json, results.md, predictions/<truth>.npz|csv and
            predictions/<truth>_estimates.csv (published pose, covariance diagonal, NEES per stamp).
    Raises:
        TopicError / PoseError / BagError: no estimates topic (the bags' topics are listed), a truth bag without
        poses, no estimate within the truth's time range, frames that differ.
    """
    say = progress or (lambda _msg: None)
    track, truth_name = read_truth(truth, truth_topic)
    frame, child = track.frame_id.lstrip("/"), track.child_frame_id.lstrip("/")
    bags = find_bags(estimates)
    say(f"reading estimates on {topic} from {len(bags)} bag(s)")
    est = read_estimates(bags, topic, frame, child, hypotheses_topic)
    counts = dict(est.counts)
    if len(est) == 0:
        raise PoseError(f"no estimates on {topic} in {[os.fspath(b) for b in bags]} ({counts['messages']} messages)")
    t_gt, q_gt, valid = track.interpolate(est.stamps_ns, max_gap_s)
    inside = (est.stamps_ns >= track.stamps_ns[0]) & (est.stamps_ns <= track.stamps_ns[-1])
    counts["outside_truth_range"] = int((~inside).sum())
    counts["across_truth_gap"] = int((inside & ~valid).sum())
    counts["scored"] = int(valid.sum())
    if not valid.any():
        raise PoseError(
            f"no estimate overlaps the ground truth: {len(est)} estimates on {topic} stamped "
            f"{int(est.stamps_ns[0])} .. {int(est.stamps_ns[-1])} ns, truth {truth_name} of {truth} "
            f"{int(track.stamps_ns[0])} .. {int(track.stamps_ns[-1])} ns (max gap {max_gap_s} s); "
            f"{counts['outside_truth_range']} outside its range, {counts['across_truth_gap']} across gaps"
        )
    frame_index = np.nonzero(valid)[0]
    est = est.select(valid)
    t_gt, q_gt = t_gt[valid], q_gt[valid]
    n = len(est)
    name = bag_name(truth)

    if est.t_hyp is not None and est.q_hyp is not None:
        t_hyp, q_hyp = est.t_hyp, est.q_hyp
    else:
        t_hyp, q_hyp = est.t[:, None, :], est.q[:, None, :]
    err = pose_error_vector(est.t, est.q, t_gt, q_gt)
    extra: dict[str, np.ndarray] = {"t_published": est.t, "q_published": est.q, "error": err}
    calib: dict[str, Any] = {}
    nees_rows: dict[str, np.ndarray] = {}
    if est.covariance is not None:
        extra["covariance"] = est.covariance
        calib, nees_rows = covariance_calibration(err, est.covariance)
        for block, values in nees_rows.items():
            extra[f"nees_{block}"] = values

    baselines: dict[str, np.ndarray] = {}
    seen = passes = None
    sc_cfg = ScanContextConfig()
    if train_bags:
        db = training_database(train_bags, cloud_topic, truth_topic, frame, child, max_gap_s, sc_cfg, say)
        tm, qm = mean_pose(db.t, db.q)
        baselines["t_meanpose"] = np.tile(tm, (n, 1))
        baselines["q_meanpose"] = np.tile(qm, (n, 1))
        say(f"Scan Context over {db.t.shape[0]} training clouds for {n} estimates")
        index = ScanContextIndex(db.descriptors, db.t, db.q, sc_cfg)
        queries = _descriptors_at(truth, est.stamps_ns, cloud_topic, int(round(cloud_tolerance_s * 1e9)), sc_cfg)
        res = [index.estimate_pose(d) for d in queries]
        baselines["t_retrieval"] = np.stack([r[0] for r in res])
        baselines["q_retrieval"] = np.stack([r[1] for r in res])
        baselines["retrieval_distance"] = np.array([r[3] for r in res])
        passes = training_passes(t_gt, q_gt, db.per_sequence, seen_radius_m, seen_heading_deg)
        seen = passes > 0
    extra.update(baselines)
    pred = Predictions(
        name=name,
        frame=frame_index,
        stamp_ns=est.stamps_ns,
        t_gt=t_gt,
        q_gt=q_gt,
        t_hyp=t_hyp,
        q_hyp=q_hyp,
        extra=extra,
        seen=seen,
        passes=passes,
    )
    published = Predictions(
        name=name,
        frame=frame_index,
        stamp_ns=est.stamps_ns,
        t_gt=t_gt,
        q_gt=q_gt,
        t_hyp=est.t[:, None, :],
        q_hyp=est.q[:, None, :],
        extra=dict(baselines),
        seen=seen,
        passes=passes,
    )
    base_rows = _rename_rows(report([published]))
    rows: dict[str, dict] = {PUBLISHED_ROW: base_rows.pop(PUBLISHED_ROW)}
    if est.t_hyp is not None and est.q_hyp is not None:
        rows[HYPOTHESIS0_ROW] = table({name: summarize(*pose_errors(est.t_hyp[:, 0], est.q_hyp[:, 0], t_gt, q_gt))})
    rows.update(base_rows)
    info = {
        "estimates": [os.fspath(b) for b in bags],
        "topic": topic,
        "msgtype": est.msgtype,
        "hypotheses_topic": hypotheses_topic if est.hypotheses else None,
        "hypotheses": est.hypotheses,
        "truth": os.fspath(truth),
        "truth_topic": truth_name,
        "frame_id": frame,
        "child_frame_id": child,
        "max_gap_s": max_gap_s,
        "counts": counts,
        "train_bags": [os.fspath(b) for b in train_bags or []],
        "seen_rule": {"radius_m": seen_radius_m, "heading_deg": seen_heading_deg} if train_bags else None,
        "retrieval": "Scan Context (20 rings x 60 sectors, 80 m, 10 ring-key candidates) over the training clouds"
        if train_bags
        else None,
    }
    score = Score(pred, published, rows, calib, info)
    if out_dir is not None:
        write_outputs(score, out_dir, nees_rows)
    return score


# --- files ----------------------------------------------------------------------------------------------------------


def write_outputs(score: Score, out_dir: str | os.PathLike, nees_rows: dict[str, np.ndarray] | None = None) -> None:
    """results.json, results.md and predictions/ (see :func:`score_estimates`) under ``out_dir``."""
    out = Path(out_dir)
    (out / "predictions").mkdir(parents=True, exist_ok=True)
    p = score.predictions
    p.save_npz(out / "predictions" / f"{p.name}.npz")
    p.save_csv(out / "predictions" / f"{p.name}.csv")
    write_estimates_csv(
        out / "predictions" / f"{p.name}_estimates.csv", score.published, p.extra.get("covariance"), nees_rows
    )
    write_json(out / "results.json", {"info": score.info, "rows": score.rows, "calibration": score.calibration})
    (out / "results.md").write_text(results_markdown(score), encoding="utf-8")


def write_estimates_csv(
    path: str | os.PathLike,
    published: Predictions,
    covariance: np.ndarray | None = None,
    nees_rows: dict[str, np.ndarray] | None = None,
) -> None:
    """Per stamp: the published pose (hypothesis 0 of ``published``), its errors against ``published``'s truth (NaN
    without one), the covariance diagonal (var_x .. var_rz, m^2 and rad^2, when ``covariance`` (N, 6, 6) is given)
    and NEES per block of :data:`~biloc_core.consistency.BLOCKS` (when ``nees_rows`` is given)."""
    p = published
    te, re = known_pose_errors(p.t_pred, p.q_pred, p.t_gt, p.q_gt)
    nees_rows = nees_rows or {}
    cols = ["frame", "stamp_ns", "tx_hat", "ty_hat", "tz_hat", "qw_hat", "qx_hat", "qy_hat", "qz_hat"]
    cols += ["err_t_m", "err_r_deg"]
    if covariance is not None:
        cols += ["var_x", "var_y", "var_z", "var_rx", "var_ry", "var_rz"]
    if nees_rows:
        cols += [f"nees_{b}" for b in BLOCKS]
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in range(len(p.frame)):
            row: list[object] = [int(p.frame[i]), int(p.stamp_ns[i])]
            row += [f"{v:.6f}" for v in p.t_pred[i]] + [f"{v:.9f}" for v in p.q_pred[i]]
            row += [f"{te[i]:.6f}", f"{re[i]:.6f}"]
            if covariance is not None:
                row += [f"{v:.9g}" for v in np.diagonal(covariance[i])]
            if nees_rows:
                row += [f"{nees_rows[b][i]:.6f}" if b in nees_rows else "nan" for b in BLOCKS]
            w.writerow(row)


def results_markdown(score: Score) -> str:
    """The report: inputs and counts, the error table (evaluate's format), the calibration table."""
    info, c = score.info, score.info["counts"]
    md = [f"# Scores of `{info['topic']}` against `{info['truth']}`", ""]
    k = info["hypotheses"]
    md.append(
        f"Estimates: {', '.join(f'`{b}`' for b in info['estimates'])} ({info['msgtype'].split('/')[-1]}"
        + (f", K = {k} hypotheses on `{info['hypotheses_topic']}`" if k else ", no hypotheses")
        + f"). Truth: `{info['truth_topic']}` ({info['frame_id']} -> {info['child_frame_id']}), interpolated to each "
        "estimate's stamp."
    )
    md.append("")
    md.append(
        f"{c['messages']} estimates read, {c['other_frames']} in other frames and {c['duplicate_stamps']} with a "
        "repeated stamp dropped, "
        f"{c['outside_truth_range']} outside the truth's time range dropped, {c['across_truth_gap']} across a truth "
        f"gap over {info['max_gap_s']} s dropped: **{c['scored']} scored**."
    )
    md.append("")
    md.append("Errors: position |t^ - t| (m, 3D), orientation 2 arccos|<q, q^>| (deg).")
    md.append("")
    md.append(markdown_table(score.rows))
    cal = score.calibration
    if cal:
        md.append("## Calibration of the published covariance")
        md.append("")
        md.append(
            "Error e = (t_true - t_est, rotvec(q_true q_est^-1)), the rotation about the map frame's fixed axes as "
            "ROS's covariance; NEES = e^T Sigma^-1 e per block, expectations of chi-square in brackets."
        )
        md.append("")
        md.append("| Block | n | mean NEES | in 1 sigma | in 2 sigma |")
        md.append("|---|---|---|---|---|")
        for block, title in BLOCK_TITLES.items():
            b = cal[block]
            md.append(
                f"| {title} | {b['n']} | {b['mean_nees']:.2f} ({b['expected_mean_nees']:.0f}) | "
                f"{b['share_1sigma']:.3f} ({b['expected_share_1sigma']:.3f}) | "
                f"{b['share_2sigma']:.3f} ({b['expected_share_2sigma']:.3f}) |"
            )
        md.append("")
        md.append(
            f"Mean stated std: {cal['mean_std_t_m']:.3f} m (sqrt trace, translation), {cal['mean_std_r_deg']:.3f} deg "
            f"(rotation). Estimates without a usable covariance: {cal['pose_6d']['without_covariance']}."
        )
        md.append("")
    else:
        md.append(f"No calibration: {info['msgtype']} carries no covariance.")
        md.append("")
    return "\n".join(md) + "\n"

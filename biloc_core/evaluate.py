"""Evaluation: per-frame predictions of the newest frame of every window, errors, baselines, calibration, tables.

Errors (DiffLoc/BiLoc): position |t_hat - t| in metres (3D), orientation 2 arccos|<q_hat, q>| in degrees. The paper
reports K = 1 (one DDIM sample from one x_T); the K-hypothesis mean (mean translation, Markley quaternion mean) is
a second row. Tables give the MEAN per test sequence and the average over sequences, plus medians.

Seen / novel: a test frame is "seen" when some training frame lies within ``seen_radius_m`` (3D) with a heading
(yaw) difference of at most ``seen_heading_deg``; otherwise "novel". A seen frame's passes: how many training
sequences (bags) have such a frame (:func:`training_passes`); the report adds the model's and retrieval's rows
"passed by n training sequence(s)" for every n that occurs (a row's average is over the sequences that have such
frames). Learned models and retrieval differ most there: one pass of a place is enough for retrieval, seldom for a
model.

Calibration with K > 1: the covariance Sigma the node publishes (:func:`biloc_core.inference.hypothesis_stats`: the
hypotheses' sample covariance plus a floor of 1e-3 m^2 / 1e-5 rad^2, rotations as rotation vectors of q q_mean^-1
about the map's fixed axes) against the error e of the K-mean: NEES = e^T Sigma^-1 e
(3 degrees of freedom: mean 3 when calibrated), the share inside the 1-sigma and 2-sigma ellipsoids (NEES <= 1, 4;
chi-square(3) expects 0.199 and 0.739) and the horizontal 2-D ellipses of (x, y) (chi-square(2): 0.393, 0.865).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from biloc_core.consistency import chi2_cdf, nees
from biloc_core.data.cache import CacheSettings, FrameCache, build_cache, frame_poses
from biloc_core.data.windows import window_indices
from biloc_core.devices import resolve_device
from biloc_core.diffusion import x0_bounds
from biloc_core.errors import ConfigError
from biloc_core.geometry import (
    compose,
    euler_from_quat,
    invert,
    pose_errors,
    quat_mean,
)
from biloc_core.inference import decode_windows, encode_frames, hypothesis_stats, load_localizer, pose_error_vector
from biloc_core.retrieval import ScanContextConfig, ScanContextIndex, points_from_range_image, scan_context

#: chi-square CDF at 1 and 4 (1- and 2-sigma) for 3 and 2 degrees of freedom
CHI2_3DOF = (chi2_cdf(1.0, 3), chi2_cdf(4.0, 3))
CHI2_2DOF = (chi2_cdf(1.0, 2), chi2_cdf(4.0, 2))
STAT_KEYS = ("mean_t_m", "mean_r_deg", "median_t_m", "median_r_deg")
PERIOD_TOLERANCE = 0.1  # relative difference of a recording's scan period from the model's that is reported


# --- per-frame predictions ------------------------------------------------------------------------------------


@dataclass
class Predictions:
    """Per-frame results of one sequence (N scored frames, K hypotheses). Poses float64, q (w, x, y, z).

    Attributes:
        name: sequence (bag) name. frame: (N,) frame index in the sequence's cache; stamp_ns: (N,) int64.
        t_gt, q_gt: (N, 3), (N, 4) ground truth. t_hyp, q_hyp: (N, K, 3), (N, K, 4) hypotheses; hypothesis 0 is the
        K = 1 answer. Baselines (optional): t_meanpose/q_meanpose and t_retrieval/q_retrieval (N, 3)/(N, 4).
        seen: (N,) bool or None. passes: (N,) int or None: how many training sequences passed the frame's place
            (:func:`training_passes`; ``seen == passes > 0``).
    """

    name: str
    frame: np.ndarray
    stamp_ns: np.ndarray
    t_gt: np.ndarray
    q_gt: np.ndarray
    t_hyp: np.ndarray
    q_hyp: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    seen: np.ndarray | None = None
    passes: np.ndarray | None = None

    @property
    def t_pred(self) -> np.ndarray:
        return self.t_hyp[:, 0]

    @property
    def q_pred(self) -> np.ndarray:
        return self.q_hyp[:, 0]

    def kmean(self) -> tuple[np.ndarray, np.ndarray]:
        """(t (N, 3), q (N, 4)) mean of the K hypotheses."""
        return self.t_hyp.mean(axis=1), quat_mean(self.q_hyp)

    def save_npz(self, path: str | os.PathLike) -> None:
        arrays = {
            "frame": self.frame,
            "stamp_ns": self.stamp_ns,
            "t_gt": self.t_gt,
            "q_gt": self.q_gt,
            "t_hyp": self.t_hyp,
            "q_hyp": self.q_hyp,
        }
        if self.seen is not None:
            arrays["seen"] = self.seen
        if self.passes is not None:
            arrays["passes"] = self.passes
        for k, v in self.extra.items():
            arrays[f"extra_{k}"] = v
        np.savez_compressed(path, name=np.array(self.name), **arrays)

    @classmethod
    def load_npz(cls, path: str | os.PathLike) -> Predictions:
        with np.load(path, allow_pickle=False) as z:
            extra = {k[len("extra_") :]: z[k] for k in z.files if k.startswith("extra_")}
            return cls(
                name=str(z["name"]),
                frame=z["frame"],
                stamp_ns=z["stamp_ns"],
                t_gt=z["t_gt"],
                q_gt=z["q_gt"],
                t_hyp=z["t_hyp"],
                q_hyp=z["q_hyp"],
                extra=extra,
                seen=z["seen"] if "seen" in z.files else None,
                passes=z["passes"] if "passes" in z.files else None,
            )

    def save_csv(self, path: str | os.PathLike) -> None:
        """One row per frame: stamp, ground truth, K=1 prediction, errors (and the K-mean when K > 1)."""
        t_err, r_err = known_pose_errors(self.t_pred, self.q_pred, self.t_gt, self.q_gt)
        cols = ["frame", "stamp_ns", "tx", "ty", "tz", "qw", "qx", "qy", "qz"]
        cols += ["tx_hat", "ty_hat", "tz_hat", "qw_hat", "qx_hat", "qy_hat", "qz_hat", "err_t_m", "err_r_deg"]
        if self.seen is not None:
            cols.append("seen")
        if self.passes is not None:
            cols.append("passes")
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for i in range(len(self.frame)):
                row = [int(self.frame[i]), int(self.stamp_ns[i])]
                row += [f"{v:.6f}" for v in self.t_gt[i]] + [f"{v:.9f}" for v in self.q_gt[i]]
                row += [f"{v:.6f}" for v in self.t_pred[i]] + [f"{v:.9f}" for v in self.q_pred[i]]
                row += [f"{t_err[i]:.6f}", f"{r_err[i]:.6f}"]
                if self.seen is not None:
                    row.append(int(self.seen[i]))
                if self.passes is not None:
                    row.append(int(self.passes[i]))
                w.writerow(row)


# --- errors and summaries -------------------------------------------------------------------------------------


def known_pose_errors(
    t_hat: np.ndarray, q_hat: np.ndarray, t_gt: np.ndarray, q_gt: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~biloc_core.geometry.pose_errors` (m, deg) of (N, 3) / (N, 4) poses where the truth is known (finite),
    NaN where it is not (``biloc localize`` on frames without ground truth)."""
    t_gt, q_gt = np.asarray(t_gt, np.float64), np.asarray(q_gt, np.float64)
    ok = np.isfinite(t_gt).all(axis=-1) & np.isfinite(q_gt).all(axis=-1)
    t_err, r_err = np.full(ok.shape, np.nan), np.full(ok.shape, np.nan)
    if ok.any():
        t_err[ok], r_err[ok] = pose_errors(np.asarray(t_hat)[ok], np.asarray(q_hat)[ok], t_gt[ok], q_gt[ok])
    return t_err, r_err


def summarize(t_err: np.ndarray, r_err: np.ndarray) -> dict[str, float]:
    """{mean_t_m, mean_r_deg, median_t_m, median_r_deg, n}; NaN statistics for an empty selection."""
    n = int(np.size(t_err))
    if n == 0:
        return {"mean_t_m": math.nan, "mean_r_deg": math.nan, "median_t_m": math.nan, "median_r_deg": math.nan, "n": 0}
    return {
        "mean_t_m": float(np.mean(t_err)),
        "mean_r_deg": float(np.mean(r_err)),
        "median_t_m": float(np.median(t_err)),
        "median_r_deg": float(np.median(r_err)),
        "n": n,
    }


def table(per_sequence: dict[str, dict[str, float]]) -> dict:
    """The paper's table: ``{sequences: {name: stats}, average: {stat: mean over sequences}}``."""
    avg: dict[str, float] = {}
    for k in STAT_KEYS:
        vals = [s[k] for s in per_sequence.values() if s.get("n", 1) and not math.isnan(s[k])]
        avg[k] = float(np.mean(vals)) if vals else math.nan
    avg["n"] = int(sum(int(s.get("n", 0)) for s in per_sequence.values()))
    return {"sequences": per_sequence, "average": avg}


def seen_mask(
    t: np.ndarray,
    q: np.ndarray,
    t_train: np.ndarray,
    q_train: np.ndarray,
    radius_m: float = 5.0,
    heading_deg: float = 30.0,
    chunk: int = 1024,
) -> np.ndarray:
    """(N,) True where a training pose lies within ``radius_m`` (3D) with |heading difference| <= ``heading_deg``."""
    t = np.asarray(t, np.float64)
    t_train = np.asarray(t_train, np.float64)
    if t_train.shape[0] == 0:
        return np.zeros(t.shape[0], bool)
    yaw = euler_from_quat(q)[:, 2]
    yaw_train = euler_from_quat(q_train)[:, 2]
    cos_lim = math.cos(math.radians(heading_deg))
    out = np.zeros(t.shape[0], bool)
    for s in range(0, t.shape[0], chunk):
        d2 = ((t[s : s + chunk, None, :] - t_train[None, :, :]) ** 2).sum(-1)
        close = d2 <= radius_m**2
        same_heading = np.cos(yaw[s : s + chunk, None] - yaw_train[None, :]) >= cos_lim - 1e-12
        out[s : s + chunk] = np.any(close & same_heading, axis=1)
    return out


def training_passes(
    t: np.ndarray,
    q: np.ndarray,
    train: Sequence[tuple[np.ndarray, np.ndarray]],
    radius_m: float = 5.0,
    heading_deg: float = 30.0,
) -> np.ndarray:
    """(N,) int: for each pose, how many training sequences ``train`` (a list of (t (M, 3), q (M, 4)) per
    sequence) have a pose within the :func:`seen_mask` rule. 0 = novel; a place every sequence passed scores
    ``len(train)``."""
    out = np.zeros(np.asarray(t).shape[0], np.int64)
    for t_seq, q_seq in train:
        out += seen_mask(t, q, t_seq, q_seq, radius_m, heading_deg)
    return out


def passes_label(n: int) -> str:
    """The report row suffix of frames ``n`` training sequences passed."""
    return f"passed by {n} training sequence{'s' if n != 1 else ''}"


def mean_pose(t_train: np.ndarray, q_train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mean training pose: (mean translation (3,), Markley mean rotation (4,))."""
    return np.asarray(t_train, np.float64).mean(axis=0), quat_mean(np.asarray(q_train, np.float64))


# --- calibration ------------------------------------------------------------------------------------------------


def calibration(t_hyp: np.ndarray, q_hyp: np.ndarray, t_gt: np.ndarray, q_gt: np.ndarray) -> dict[str, float]:
    """Calibration of the K-hypothesis covariance (K >= 2) against the K-mean's error (see the module docstring).

    The covariance and the mean are :func:`biloc_core.inference.hypothesis_stats`' (what the node publishes: the
    sample covariance plus its floor, rotations about the map's fixed axes), the error that of
    :func:`biloc_core.inference.pose_error_vector`.
    """
    t_hyp = np.asarray(t_hyp, np.float64)
    k = t_hyp.shape[1]
    if k < 2:
        raise ConfigError(f"calibration needs K >= 2 hypotheses per frame; found K = {k}")
    t_mean, q_mean, cov = hypothesis_stats(t_hyp, q_hyp)
    err = pose_error_vector(t_mean, q_mean, t_gt, q_gt)
    nees_t = nees(err[:, :3], cov[:, :3, :3])[0]
    nees_xy = nees(err[:, :2], cov[:, :2, :2])[0]
    nees_r = nees(err[:, 3:], cov[:, 3:, 3:])[0]
    return {
        "k": int(k),
        "mean_nees_t": float(np.mean(nees_t)),
        "median_nees_t": float(np.median(nees_t)),
        "share_1sigma_t": float(np.mean(nees_t <= 1.0)),
        "share_2sigma_t": float(np.mean(nees_t <= 4.0)),
        "share_1sigma_xy": float(np.mean(nees_xy <= 1.0)),
        "share_2sigma_xy": float(np.mean(nees_xy <= 4.0)),
        "mean_nees_r": float(np.mean(nees_r)),
        "share_1sigma_r": float(np.mean(nees_r <= 1.0)),
        "share_2sigma_r": float(np.mean(nees_r <= 4.0)),
        "expected_share_1sigma_3d": CHI2_3DOF[0],
        "expected_share_2sigma_3d": CHI2_3DOF[1],
        "expected_share_1sigma_2d": CHI2_2DOF[0],
        "expected_share_2sigma_2d": CHI2_2DOF[1],
        "expected_mean_nees": 3.0,
        "mean_std_t_m": float(np.mean(np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2)))),
    }


# --- reports ----------------------------------------------------------------------------------------------------


def markdown_table(rows: dict[str, dict], digits: int = 2) -> str:
    """Rows {method: table(...)} -> a markdown table: one column per sequence + the average, cells 'm / deg'."""
    if not rows:
        return ""
    names = list(next(iter(rows.values()))["sequences"])
    head = "| Method | " + " | ".join(names) + " | Average |"
    sep = "|" + "---|" * (len(names) + 2)
    lines = [head, sep]
    for method, tab in rows.items():
        cells = []
        for n in names:
            s = tab["sequences"].get(n)
            cells.append(_cell(s, digits))
        cells.append(_cell(tab["average"], digits))
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Cells: mean position error (m) / mean orientation error (deg); medians in the JSON.")
    return "\n".join(lines) + "\n"


def _cell(s: dict | None, digits: int) -> str:
    if s is None or math.isnan(s["mean_t_m"]):
        return "-"
    return f"{s['mean_t_m']:.{digits}f} m / {s['mean_r_deg']:.{digits}f} deg"


def write_json(path: str | os.PathLike, obj: object) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=2, sort_keys=False, allow_nan=True)
        fh.write("\n")


#: The feature-use control row: each window decoded from another window's features (:func:`shuffled_windows`).
SHUFFLED_ROW = "control: model on shuffled features"


def shuffled_windows(n: int, seed: int) -> np.ndarray:
    """A fixed permutation of n windows (seeded) in which no window keeps its own place (for n >= 2): window i is
    decoded from the features of window perm[i] in the feature-use control. A model that localises from the scan
    does much worse on it; a model whose errors stay the same has only learned the pose prior."""
    if n < 2:
        return np.arange(n)
    order = np.random.default_rng(seed).permutation(n)
    perm = np.empty(n, np.int64)
    perm[order] = np.roll(order, -1)  # one n-cycle through a random order: nobody keeps its own window
    return perm


def report(preds: Sequence[Predictions]) -> dict[str, dict]:
    """All result rows over a set of sequences: model K=1, K-mean, baselines, seen/novel splits.

    Returns {row name: table(...)}; rows with no frames anywhere are left out.
    """
    rows: dict[str, dict[str, dict[str, float]]] = {
        "model (K=1)": {},
        "model (K-mean)": {},
        "mean training pose": {},
        "Scan Context retrieval": {},
        "model (K=1), seen": {},
        "model (K=1), novel": {},
        "Scan Context retrieval, seen": {},
        "Scan Context retrieval, novel": {},
        SHUFFLED_ROW: {},
    }
    for p in preds:
        te, re = pose_errors(p.t_pred, p.q_pred, p.t_gt, p.q_gt)
        rows["model (K=1)"][p.name] = summarize(te, re)
        if p.t_hyp.shape[1] > 1:
            tm, qm = p.kmean()
            rows["model (K-mean)"][p.name] = summarize(*pose_errors(tm, qm, p.t_gt, p.q_gt))
        if "t_meanpose" in p.extra:
            rows["mean training pose"][p.name] = summarize(
                *pose_errors(p.extra["t_meanpose"], p.extra["q_meanpose"], p.t_gt, p.q_gt)
            )
        if "t_retrieval" in p.extra:
            rte, rre = pose_errors(p.extra["t_retrieval"], p.extra["q_retrieval"], p.t_gt, p.q_gt)
            rows["Scan Context retrieval"][p.name] = summarize(rte, rre)
            if p.seen is not None:
                rows["Scan Context retrieval, seen"][p.name] = summarize(rte[p.seen], rre[p.seen])
                rows["Scan Context retrieval, novel"][p.name] = summarize(rte[~p.seen], rre[~p.seen])
        if "t_shuffled" in p.extra:
            rows[SHUFFLED_ROW][p.name] = summarize(
                *pose_errors(p.extra["t_shuffled"], p.extra["q_shuffled"], p.t_gt, p.q_gt)
            )
        if p.seen is not None:
            rows["model (K=1), seen"][p.name] = summarize(te[p.seen], re[p.seen])
            rows["model (K=1), novel"][p.name] = summarize(te[~p.seen], re[~p.seen])
        if p.passes is not None:  # the seen frames by how many training sequences passed them
            for n in np.unique(p.passes[p.passes > 0]):
                sel = p.passes == n
                rows.setdefault(f"model (K=1), {passes_label(int(n))}", {})[p.name] = summarize(te[sel], re[sel])
                if "t_retrieval" in p.extra:
                    rows.setdefault(f"Scan Context retrieval, {passes_label(int(n))}", {})[p.name] = summarize(
                        rte[sel], rre[sel]
                    )
    return {name: table(per) for name, per in rows.items() if per}


# --- the whole evaluation -----------------------------------------------------------------------------------------


@dataclass
class Evaluation:
    """What :func:`evaluate_model` produced: per-sequence predictions, result rows, calibration, model facts."""

    predictions: list[Predictions]
    rows: dict[str, dict]
    calibration: dict[str, dict[str, float]]
    info: dict[str, object]


def evaluate_model(
    model_path: str,
    bags: Sequence[str],
    out_dir: str | os.PathLike,
    train_bags: Sequence[str] | None = None,
    hypotheses: int | None = None,
    ddim_steps: int | None = None,
    x0_clip: float | None = None,
    frame: str = "base_link",
    cache_dir: str | None = None,
    seen_radius_m: float = 5.0,
    seen_heading_deg: float = 30.0,
    seed: int = 0,
    batch_size: int = 32,
    cloud_topic: str | None = None,
    pose_topic: str | None = None,
    progress: Callable[[str], None] | None = None,
    device: str = "cpu",
) -> Evaluation:
    """Evaluate a checkpoint or model file on test bags and write predictions, tables and JSON under ``out_dir``.

    Args:
        model_path: training checkpoint, run directory or exported model file.
        bags: test bags (one sequence each). train_bags: the training bags for the seen/novel split and the
            baselines (default: the bag paths recorded in the model, where they still exist; else no baselines).
        hypotheses: K (default the model's); ddim_steps: DDIM steps (default the model's); x0_clip: the DDIM x0
            clamp (default the model's; 0 = off; :mod:`biloc_core.diffusion`).
        frame: the pose frame scored: "base_link" or "sensor" (composed with each bag's extrinsic).
        cache_dir: frame cache (default ``out_dir/cache``).
        progress: called with a short message per stage (the CLI prints it). device: "cpu", "cuda" or "auto".
    Files written: ``predictions/<seq>.npz`` and ``.csv``, ``results.json`` (all rows), ``table.json`` (the paper's
    format for the K = 1 model), ``results.md``, ``calibration.json`` (K > 1).
    """
    say = progress or (lambda _msg: None)
    out = os.fspath(out_dir)
    os.makedirs(os.path.join(out, "predictions"), exist_ok=True)
    dev = resolve_device(device)
    model, info = load_localizer(model_path)
    model.to(dev)
    k = int(hypotheses or info.hypotheses)
    steps = int(ddim_steps or info.ddim_steps)
    if x0_clip is not None:
        x0_bounds(x0_clip)  # validates
        model.x0_clip = float(x0_clip)
    model_frame = info.pose_frame
    if frame not in ("base_link", "sensor"):
        raise ConfigError(f"frame must be 'base_link' or 'sensor'; found {frame!r}")
    proj = info.projection
    cloud_topic = cloud_topic or info.training_data.get("cloud_topic")
    pose_topic = pose_topic or info.training_data.get("pose_topic")
    settings = CacheSettings(projection=proj, cloud_topic=cloud_topic, pose_topic=pose_topic)
    cdir = cache_dir or os.path.join(out, "cache")
    say(f"caching {len(bags)} test bag(s)")
    build_cache(list(bags), cdir, settings)
    cache = FrameCache.open(cdir, list(bags), settings)
    t_gt_all, q_gt_all = frame_poses(cache, frame)
    t_model_all, q_model_all = frame_poses(cache, model_frame)  # what the model's output means, for conversion

    if train_bags is None:
        recorded = [p for p in info.training_data.get("bag_paths", []) if os.path.exists(p)]
        train_bags = recorded if recorded else None
    sc_cfg = ScanContextConfig()
    index = None
    t_tr = q_tr = None
    per_seq: list[tuple[np.ndarray, np.ndarray]] = []
    if train_bags:
        say(f"caching {len(train_bags)} training bag(s) for baselines")
        build_cache(list(train_bags), cdir, settings)
        tcache = FrameCache.open(cdir, list(train_bags), settings)
        t_tr, q_tr = frame_poses(tcache, frame)
        per_seq = [(t_tr[a:b], q_tr[a:b]) for a, b in zip(tcache.offsets[:-1], tcache.offsets[1:], strict=True)]
        say(f"Scan Context over {len(tcache)} training frames")
        descs = np.stack([_sc_of(tcache.image(i), proj, sc_cfg) for i in range(len(tcache))])
        index = ScanContextIndex(descs, t_tr, q_tr, sc_cfg)

    preds: list[Predictions] = []
    for b, part in enumerate(cache.bags):
        if abs(part.scan_period_s - info.scan_period_s) > PERIOD_TOLERANCE * info.scan_period_s:
            say(
                f"{part.name}: scan period {part.scan_period_s:.3f} s, the model's is {info.scan_period_s:.3f} s: "
                "windows pick frames by the model's period, so they hold other frames than in training"
            )
        windows, _ = window_indices(cache, [b], period_s=info.scan_period_s)
        if windows.shape[0] == 0:
            continue
        say(f"{part.name}: encoding {len(part)} frames, decoding {windows.shape[0]} windows (K={k}, {steps} steps)")
        lo = int(cache.offsets[b])
        feats = encode_frames(
            lambda x: model.encode(x.to(dev)), lambda idx, lo=lo: cache.images(idx + lo), len(part), batch_size
        )

        def decode(f: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
            return model.decode(f, steps=steps, k=x.shape[1], x_init=x)

        newest_stamps = cache.stamps_ns[windows[:, -1]]
        hyp = decode_windows(decode, feats, windows - lo, newest_stamps, k, seed, batch_size)
        # the control: every window decoded (K = 1) from ANOTHER window's features, so a model whose answers do not
        # change has learned the pose prior and ignores the scan
        perm = shuffled_windows(windows.shape[0], seed)
        hyp_shuffled = decode_windows(decode, feats, windows[perm] - lo, newest_stamps, 1, seed, batch_size)
        t_hyp, q_hyp = model.denormalize_poses(hyp)  # (N, K, 3), (N, K, 4) in the model's frame
        t_shuf, q_shuf = model.denormalize_poses(hyp_shuffled)
        newest = windows[:, -1]
        if model_frame != frame:
            conv = (t_model_all[newest], q_model_all[newest], t_gt_all[newest], q_gt_all[newest])
            t_hyp, q_hyp = _convert_frame(t_hyp, q_hyp, *conv)
            t_shuf, q_shuf = _convert_frame(t_shuf, q_shuf, *conv)
        p = Predictions(
            name=part.name,
            frame=newest - lo,
            stamp_ns=cache.stamps_ns[newest],
            t_gt=t_gt_all[newest],
            q_gt=q_gt_all[newest],
            t_hyp=t_hyp,
            q_hyp=q_hyp,
        )
        p.extra["t_shuffled"], p.extra["q_shuffled"] = t_shuf[:, 0], q_shuf[:, 0]
        if t_tr is not None and q_tr is not None and index is not None:
            tm, qm = mean_pose(t_tr, q_tr)
            p.extra["t_meanpose"] = np.tile(tm, (len(newest), 1))
            p.extra["q_meanpose"] = np.tile(qm, (len(newest), 1))
            est = [index.estimate_pose(_sc_of(cache.image(int(i)), proj, sc_cfg)) for i in newest]
            p.extra["t_retrieval"] = np.stack([e[0] for e in est])
            p.extra["q_retrieval"] = np.stack([e[1] for e in est])
            p.extra["retrieval_distance"] = np.array([e[3] for e in est])
            p.passes = training_passes(p.t_gt, p.q_gt, per_seq, seen_radius_m, seen_heading_deg)
            p.seen = p.passes > 0
        p.save_npz(os.path.join(out, "predictions", f"{part.name}.npz"))
        p.save_csv(os.path.join(out, "predictions", f"{part.name}.csv"))
        preds.append(p)
    if not preds:
        raise ConfigError(f"no valid windows in the test bags {list(bags)}")

    rows = report(preds)
    calib = {p.name: calibration(p.t_hyp, p.q_hyp, p.t_gt, p.q_gt) for p in preds} if k > 1 else {}
    facts = {
        "model": os.path.abspath(model_path),
        "architecture": info.model.name,
        "hypotheses": k,
        "ddim_steps": steps,
        "x0_clip": model.x0_clip,
        "prediction": model.prediction,
        "frame": frame,
        "train_bags": list(train_bags or []),
        "seen_rule": {"radius_m": seen_radius_m, "heading_deg": seen_heading_deg},
        "retrieval": "Scan Context (20 rings x 60 sectors, 80 m, 10 ring-key candidates) over the training frames"
        if index is not None
        else None,
        "seed": seed,
    }
    write_json(os.path.join(out, "results.json"), {"info": facts, "rows": rows, "calibration": calib})
    write_json(os.path.join(out, "table.json"), {k2: v for k2, v in rows["model (K=1)"].items()})
    if calib:
        write_json(os.path.join(out, "calibration.json"), calib)
    md = [f"# Evaluation of `{os.path.basename(model_path)}` ({info.model.name})", ""]
    md.append(
        f"K = {k} hypotheses, {steps} DDIM steps, frame scored: {frame}. Errors of the newest frame of every "
        "window: position |t^ - t| (m, 3D), orientation 2 arccos|<q, q^>| (deg)."
    )
    md.append("")
    md.append(markdown_table(rows))
    if calib:
        md.append("## Calibration of the K-hypothesis covariance")
        md.append("")
        md.append(
            "| Sequence | mean NEES t (3) | in 1 sigma (0.20) | in 2 sigma (0.74) | xy 1 / 2 sigma (0.39 / 0.86) "
            "| mean NEES r (3) |"
        )
        md.append("|---|---|---|---|---|---|")
        for name, c in calib.items():
            md.append(
                f"| {name} | {c['mean_nees_t']:.2f} | {c['share_1sigma_t']:.2f} | {c['share_2sigma_t']:.2f} | "
                f"{c['share_1sigma_xy']:.2f} / {c['share_2sigma_xy']:.2f} | {c['mean_nees_r']:.2f} |"
            )
        md.append("")
    with open(os.path.join(out, "results.md"), "w", encoding="utf-8") as fh:
        fh.write("\n".join(md) + "\n")
    return Evaluation(preds, rows, calib, facts)


def _sc_of(image_mask: tuple[np.ndarray, np.ndarray], proj: object, cfg: object) -> np.ndarray:
    img, mask = image_mask
    return scan_context(points_from_range_image(img, mask, proj.mean, proj.std), cfg)  # type: ignore[attr-defined]


def _convert_frame(
    t_hyp: np.ndarray, q_hyp: np.ndarray, t_from: np.ndarray, q_from: np.ndarray, t_to: np.ndarray, q_to: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Re-express predicted poses of frame A as poses of frame B using the known rigid offset A -> B of each frame
    (T_B = T_A * (T_A_gt^-1 T_B_gt)); (N, K, 3/4) predictions, (N, 3/4) ground truths of A and B."""
    ti, qi = invert(t_from, q_from)
    t_off, q_off = compose(ti, qi, t_to, q_to)  # (N, 3), (N, 4): pose of B in A
    kk = t_hyp.shape[1]
    t_off = np.repeat(t_off[:, None], kk, axis=1)
    q_off = np.repeat(q_off[:, None], kk, axis=1)
    return compose(t_hyp, q_hyp, t_off, q_off)

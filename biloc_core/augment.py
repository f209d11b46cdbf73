"""Rigid augmentation of LiDAR points with a consistently changed pose label.

A label is the pose ``T_gt = (t_gt, R_gt)`` that maps points of the cloud's frame into the map:
``p_map = R_gt p + t_gt``. Augmenting the points with ``A = (t_a, R_a)``, ``p' = R_a p + t_a``, describes the same
world seen from a sensor placed at ``T_gt A^-1``, so the consistent label is

    R' = R_gt R_a^T,        t' = t_gt - R_gt R_a^T t_a,

and ``R' p' + t' = R_gt p + t_gt`` for every point (tested). When the label is the pose of base_link while the points
are in the sensor frame (extrinsic ``E = T_base_sensor``), the label becomes ``T_gt E A^-1 E^-1``.

DiffLoc's training code instead sets the label rotation to ``R_a R_gt`` and leaves the translation unchanged; that
places the augmented cloud elsewhere in the map. It is kept only as ``label_mode="diffloc"`` for comparisons.

Augmentation acts on points, before projection. The frame cache stores range images, so augmented views are made
when the cache is built (``AugmentSection.copies`` extra copies per training frame, each from its own seeded
transform, label changed as above); offline teacher features are then computed for every stored copy, so the
auxiliary objective always compares teacher and student on the same augmented input (docs/objectives.md).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from biloc_core.bags.reader import default_cloud_topic, iter_clouds, open_bag
from biloc_core.data.cache import SHARD, CachedBag, CacheSettings, FrameCache, bag_key, partial_dir, publish_dir
from biloc_core.errors import CacheError, ConfigError
from biloc_core.geometry import compose, invert, quat_from_euler, quat_mul, quat_normalize, transform_points
from biloc_core.projection import project

LABEL_MODES = ("consistent", "diffloc")


def sample_augmentation(
    rng: np.random.Generator,
    p_translate: float = 0.5,
    translate_m: tuple[tuple[float, float], ...] = ((-5.0, 5.0), (-3.0, 3.0), (-1.0, 0.0)),
    p_rotate: float = 0.5,
    roll_deg: float = 5.0,
    pitch_deg: float = 5.0,
    yaw_deg: float = 45.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw one rigid transform A (DiffLoc's ranges by default).

    With probability ``p_translate`` a translation uniform in ``translate_m`` per axis (metres), else zero; with
    probability ``p_rotate`` roll/pitch/yaw uniform in +-the given degrees (R = Rz Ry Rx), else identity.

    Returns:
        (t_a (3,) float64 metres, q_a (4,) float64 (w, x, y, z)).
    """
    if len(translate_m) != 3:
        raise ConfigError(f"translate_m needs 3 (lo, hi) ranges; found {translate_m}")
    t = np.zeros(3)
    if rng.random() < p_translate:
        t = np.array([rng.uniform(lo, hi) for lo, hi in translate_m], dtype=np.float64)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    if rng.random() < p_rotate:
        r, p, y = (np.radians(rng.uniform(-a, a)) for a in (roll_deg, pitch_deg, yaw_deg))
        q = quat_normalize(quat_from_euler(r, p, y))
    return t, q


def augment_points(points: np.ndarray, t_a: np.ndarray, q_a: np.ndarray) -> np.ndarray:
    """p' = R_a p + t_a for points (N, 3) -> (N, 3) in the points' dtype."""
    return transform_points(t_a, q_a, points).astype(points.dtype, copy=False)


def augment_label(
    t_gt: np.ndarray,
    q_gt: np.ndarray,
    t_a: np.ndarray,
    q_a: np.ndarray,
    mode: str = "consistent",
    extrinsic: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The label of the augmented cloud.

    Args:
        t_gt, q_gt: (3,), (4,) the label (pose of the labelled frame in the map).
        t_a, q_a: the transform applied to the points (in the points' frame).
        mode: "consistent" (T_gt E A^-1 E^-1) or "diffloc" (rotation R_a R_gt, translation unchanged).
        extrinsic: (t, q) pose of the points' frame in the labelled frame (base_link -> sensor), or None when the
            label is the pose of the points' own frame.
    Returns:
        (t', q') float64.
    """
    if mode == "diffloc":
        return np.asarray(t_gt, np.float64).copy(), quat_normalize(quat_mul(q_a, q_gt))
    if mode != "consistent":
        raise ConfigError(f"label mode must be one of {LABEL_MODES}; found {mode!r}")
    t_ai, q_ai = invert(t_a, q_a)
    if extrinsic is not None:
        t_e, q_e = extrinsic
        t_ei, q_ei = invert(t_e, q_e)
        t_m, q_m = compose(t_e, q_e, *compose(t_ai, q_ai, t_ei, q_ei))
    else:
        t_m, q_m = t_ai, q_ai
    return compose(t_gt, q_gt, t_m, q_m)


# --- augmented copies in the frame cache ---------------------------------------------------------------------------


def frame_seed(seed: int, bag_name: str, copy: int, frame: int) -> int:
    """Seed of one frame's transform: fixed by (seed, bag, copy, frame), so rebuilding gives the same copies."""
    h = hashlib.blake2b(f"{seed}|{bag_name}|{copy}|{frame}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little")


def build_augmented_copies(
    bags: Sequence[str | Path],
    cache_dir: str | Path,
    settings: CacheSettings,
    copies: int,
    seed: int,
    label_mode: str = "consistent",
    params: dict[str, Any] | None = None,
) -> list[CachedBag]:
    """Augmented copies of every frame of ``bags`` in the frame-cache layout, beside the plain cache.

    Every cloud that the plain cache keeps is read again from its bag, its points are moved by a transform A drawn
    with :func:`sample_augmentation` (``params``: its keyword arguments) from :func:`frame_seed`, projected with the
    cache's projection, and stored with the label of :func:`augment_label` (points in the sensor frame, label of
    base_link: the bag's extrinsic is used). Copy c of bag B lives in ``<cache>/<B's key>-aug<c>-<id>``; its
    ``meta.json`` (written last) records the augmentation, and complete copies are reused.

    Returns:
        the :class:`~biloc_core.data.cache.CachedBag` parts, copy-major (copy 0 of every bag, then copy 1, ...).
    """
    if label_mode not in LABEL_MODES:
        raise ConfigError(f"label mode must be one of {LABEL_MODES}; found {label_mode!r}")
    params = dict(params or {})
    aug_ident = json.dumps({"seed": seed, "label_mode": label_mode, "params": params}, sort_keys=True)
    aug_id = hashlib.sha1(aug_ident.encode()).hexdigest()[:8]
    root = Path(cache_dir)
    plain = FrameCache.open(root, list(bags), settings)
    out: list[CachedBag] = []
    h, w = settings.projection.height, settings.projection.width
    for copy in range(copies):
        for bag, part in zip(bags, plain.bags, strict=True):
            d = root / f"{bag_key(Path(bag), settings)}-aug{copy}-{aug_id}"
            if not (d / "meta.json").exists():
                tmp = partial_dir(d)
                ext_t = np.asarray(part.meta["extrinsic"]["t"], np.float64)
                ext_q = np.asarray(part.meta["extrinsic"]["q"], np.float64)
                wanted = {int(s): i for i, s in enumerate(part.stamps_ns)}
                n = len(part)
                imgs = np.zeros((n, 5, h, w), np.dtype(settings.image_dtype))
                masks = np.zeros((n, h, w), bool)
                t_out = np.zeros((n, 3))
                q_out = np.zeros((n, 4))
                seen = np.zeros(n, bool)
                with open_bag(bag) as reader:
                    topic = part.meta["cloud_topic"] or default_cloud_topic(reader)
                    for stamp, _frame, cloud in iter_clouds(reader, topic):
                        i = wanted.get(int(stamp))
                        if i is None or seen[i]:
                            continue
                        rng = np.random.default_rng(frame_seed(seed, part.name, copy, i))
                        t_a, q_a = sample_augmentation(rng, **params)
                        xyz = augment_points(cloud.xyz, t_a, q_a)
                        ri = project(xyz, cloud.intensity, cloud.ring, settings.projection, True)
                        imgs[i], masks[i] = ri.image, ri.mask
                        t_out[i], q_out[i] = augment_label(part.t[i], part.q[i], t_a, q_a, label_mode, (ext_t, ext_q))
                        seen[i] = True
                if not seen.all():
                    raise CacheError(f"{bag}: {int((~seen).sum())} cached frames were not found again in the bag")
                n_shards = 0
                for s in range(0, n, SHARD):
                    np.save(tmp / f"images-{n_shards:06d}.npy", imgs[s : s + SHARD])
                    np.save(tmp / f"masks-{n_shards:06d}.npy", masks[s : s + SHARD])
                    n_shards += 1
                np.save(tmp / "stamps_ns.npy", part.stamps_ns)
                np.save(tmp / "t.npy", t_out)
                np.save(tmp / "q.npy", q_out)
                meta = dict(part.meta)
                meta["source"] = dict(part.meta["source"], name=f"{part.name}-aug{copy}")
                meta["shards"] = n_shards
                meta["augmentation"] = {"copy": copy, "of": part.key, "id": aug_id, **json.loads(aug_ident)}
                meta["pose_moments"] = {
                    "n": n,
                    "mean": t_out.mean(0).tolist(),
                    "m2": ((t_out - t_out.mean(0)) ** 2).sum(0).tolist(),
                }
                (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
                publish_dir(tmp, d)
            meta = json.loads((d / "meta.json").read_text())
            out.append(
                CachedBag(d.name, d, meta, np.load(d / "stamps_ns.npy"), np.load(d / "t.npy"), np.load(d / "q.npy"))
            )
    return out

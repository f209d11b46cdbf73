"""The frame cache: bags preprocessed once into memory-mappable range images, poses and metadata.

Layout of a cache directory (one sub-directory per source bag)::

    CACHE/
      <bag-name>-<key>/            key = hash of the bag's identity (path, size, mtime) and the cache settings
        images-000000.npy ...      (n, 5, H, W) float16 normalised range images, shards of SHARD frames
        masks-000000.npy ...       (n, H, W) bool validity masks
        stamps_ns.npy              (N,) int64 cloud header stamps
        t.npy, q.npy               (N, 3) / (N, 4) float64 pose of the base frame in the map frame at each stamp
        meta.json                  settings, source identity, counts, scan period, pose moments; written LAST,
                                   so a bag directory without meta.json is incomplete and is rebuilt.

Bags already cached with the same settings are skipped; an interrupted run resumes with the bags it had not
finished. Poses stay float64 (UTM northings of 5.7e6 m lose 0.5 m in float32).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from biloc_core.bags.poses import default_pose_topic, lookup_transform, read_pose_track, read_static_transforms
from biloc_core.bags.reader import default_cloud_topic, iter_clouds, open_bag
from biloc_core.errors import CacheError, ConfigError, PoseError
from biloc_core.geometry import compose
from biloc_core.pointcloud import sweep_convention
from biloc_core.projection import ProjectionConfig, project_cloud

SHARD = 512
CACHE_VERSION = 1
STAMP_CONVENTIONS = ("start", "end", "unknown")


@dataclass(frozen=True)
class CacheSettings:
    """What a cache is built with; part of each bag's key, so changing any of it rebuilds.

    Attributes:
        projection: range-image settings (their normalisation included).
        cloud_topic, pose_topic: topics; None picks the only cloud topic / /ground_truth.
        pose_parent, pose_child: frames of the ground truth (map -> base_link); for TF topics they select the pair.
        max_gap_s: largest gap between pose samples to interpolate across.
        extrinsic: base -> sensor as [x, y, z, qw, qx, qy, qz], or None to read it from /tf_static
            (a bag without it then fails, unless ``extrinsic_identity`` says the poses are the sensor's own).
        scan_period_s: nominal scan period P; None estimates it per bag (median stamp difference).
        image_dtype: "float16" (default; 1e-3 relative) or "float32".
    """

    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    cloud_topic: str | None = None
    pose_topic: str | None = None
    pose_parent: str = "map"
    pose_child: str = "base_link"
    max_gap_s: float = 0.5
    extrinsic: tuple[float, ...] | None = None
    extrinsic_identity: bool = False
    scan_period_s: float | None = None
    image_dtype: str = "float16"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["projection"] = self.projection.to_dict()
        if self.extrinsic is not None:
            d["extrinsic"] = list(self.extrinsic)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CacheSettings:
        d = dict(d)
        d["projection"] = ProjectionConfig.from_dict(d.get("projection", {}))
        if d.get("extrinsic") is not None:
            d["extrinsic"] = tuple(d["extrinsic"])
        return cls(**d)


@dataclass
class BuildReport:
    """What :func:`build_cache` did, per bag name."""

    built: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    counts: dict[str, dict[str, int]] = field(default_factory=dict)


def _bag_identity(bag: Path) -> dict[str, Any]:
    files = sorted(p for p in (bag.rglob("*") if bag.is_dir() else [bag]) if p.is_file())
    return {
        "path": str(bag.resolve()),
        "name": bag.name if bag.is_dir() else bag.stem,
        "size": sum(p.stat().st_size for p in files),
        "mtime_ns": max((p.stat().st_mtime_ns for p in files), default=0),
    }


def bag_key(bag: Path, settings: CacheSettings) -> str:
    ident = _bag_identity(bag)
    blob = json.dumps({"v": CACHE_VERSION, "bag": ident, "settings": settings.to_dict()}, sort_keys=True)
    return f"{ident['name']}-{hashlib.sha1(blob.encode()).hexdigest()[:10]}"


def _stamp_convention(times: list[float]) -> str:
    """'start' if per-point times run forward from the stamp, 'end' if they run up to it (per-cloud medians)."""
    return sweep_convention(np.asarray(times, np.float64))


def _extrinsic(reader: Any, settings: CacheSettings, sensor_frame: str) -> tuple[np.ndarray, np.ndarray, str]:
    if settings.extrinsic is not None:
        e = np.asarray(settings.extrinsic, np.float64)
        if e.shape != (7,):
            raise CacheError(f"extrinsic must be [x, y, z, qw, qx, qy, qz]; found {settings.extrinsic}")
        return e[:3], e[3:], "setting"
    static = read_static_transforms(reader)
    try:
        t, q = lookup_transform(static, settings.pose_child, sensor_frame)
        return t, q, "/tf_static"
    except PoseError:
        if settings.extrinsic_identity:
            return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), "identity"
        raise


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def partial_dir(out: Path) -> Path:
    """A fresh directory beside the cache entry ``out`` that only this process writes,
    ``<out>.partial-<pid>``: two processes building the same entry at once (two trainings sharing a cache) never
    write into, or rename away, each other's files. Leftovers of processes that are gone (an interrupted build)
    are removed."""
    for old in out.parent.glob(f"{out.name}.partial*"):
        pid = old.name.rsplit("-", 1)[-1]
        if old.name.endswith(".partial") or (pid.isdigit() and (int(pid) == os.getpid() or not _pid_alive(int(pid)))):
            shutil.rmtree(old, ignore_errors=True)
    tmp = out.with_name(f"{out.name}.partial-{os.getpid()}")
    tmp.mkdir(parents=True)
    return tmp


def publish_dir(tmp: Path, out: Path) -> None:
    """Move the completed entry ``tmp`` (its ``meta.json`` written last) to ``out``. When another process
    published ``out`` meanwhile, its entry is kept and ``tmp`` dropped: an entry's content is fixed by its key."""
    if (out / "meta.json").exists():
        shutil.rmtree(tmp, ignore_errors=True)
        return
    if out.exists():  # an entry without meta.json: incomplete
        shutil.rmtree(out, ignore_errors=True)
    try:
        os.replace(tmp, out)
    except OSError:
        if not (out / "meta.json").exists():
            raise
        shutil.rmtree(tmp, ignore_errors=True)


def _build_bag(bag: Path, out: Path, settings: CacheSettings, progress: Callable[[int], None] | None) -> dict[str, int]:
    tmp = partial_dir(out)
    dtype = np.dtype(settings.image_dtype)
    h, w = settings.projection.height, settings.projection.width
    counts = {
        "clouds": 0,
        "frames": 0,
        "outside_pose_range": 0,
        "across_pose_gap": 0,
        "empty": 0,
        "nonfinite_points": 0,
    }
    stamps: list[int] = []
    ts: list[np.ndarray] = []
    qs: list[np.ndarray] = []
    time_medians: list[float] = []
    all_stamps: list[int] = []
    shard_img = np.zeros((SHARD, 5, h, w), dtype)
    shard_mask = np.zeros((SHARD, h, w), bool)
    fill = 0
    n_shards = 0

    def flush() -> None:
        nonlocal fill, n_shards
        if fill:
            np.save(tmp / f"images-{n_shards:06d}.npy", shard_img[:fill])
            np.save(tmp / f"masks-{n_shards:06d}.npy", shard_mask[:fill])
            n_shards += 1
            fill = 0

    with open_bag(bag) as reader:
        cloud_topic = settings.cloud_topic or default_cloud_topic(reader)
        pose_topic = settings.pose_topic or default_pose_topic(reader)
        track = read_pose_track(reader, pose_topic, settings.pose_parent, settings.pose_child)
        if len(track) < 2:
            raise CacheError(f"{bag}: pose topic {pose_topic} has {len(track)} poses; need at least 2")
        sensor_frame = None
        ext: tuple[np.ndarray, np.ndarray, str] | None = None
        for stamp, frame_id, cloud in iter_clouds(reader, cloud_topic):
            counts["clouds"] += 1
            counts["nonfinite_points"] += cloud.n_nonfinite
            all_stamps.append(stamp)
            if progress:
                progress(1)
            if ext is None:
                sensor_frame = frame_id
                ext = _extrinsic(reader, settings, frame_id)
            t, q, valid = track.interpolate(np.array([stamp]), settings.max_gap_s)
            if not valid[0]:
                inside = track.stamps_ns[0] <= stamp <= track.stamps_ns[-1]
                counts["across_pose_gap" if inside else "outside_pose_range"] += 1
                continue
            if len(cloud) == 0:
                counts["empty"] += 1
                continue
            if cloud.time is not None and cloud.time.size:
                time_medians.append(float(np.median(cloud.time)))
            ri = project_cloud(cloud, settings.projection)
            shard_img[fill] = ri.image
            shard_mask[fill] = ri.mask
            fill += 1
            stamps.append(stamp)
            ts.append(t[0])
            qs.append(q[0])
            if fill == SHARD:
                flush()
        flush()
    counts["frames"] = len(stamps)
    if not stamps:
        raise CacheError(f"{bag}: no cloud on {cloud_topic} has a ground-truth pose on {pose_topic} ({counts})")
    t_arr = np.asarray(ts, np.float64)
    np.save(tmp / "stamps_ns.npy", np.asarray(stamps, np.int64))
    np.save(tmp / "t.npy", t_arr)
    np.save(tmp / "q.npy", np.asarray(qs, np.float64))
    period = settings.scan_period_s
    if period is None:
        period = float(np.median(np.diff(all_stamps))) * 1e-9 if len(all_stamps) > 1 else 0.1
    assert ext is not None
    meta = {
        "version": CACHE_VERSION,
        "source": _bag_identity(bag),
        "settings": settings.to_dict(),
        "cloud_topic": cloud_topic,
        "pose_topic": pose_topic,
        "sensor_frame": sensor_frame,
        "extrinsic": {"t": ext[0].tolist(), "q": ext[1].tolist(), "source": ext[2]},
        "stamp_convention": _stamp_convention(time_medians),
        "scan_period_s": period,
        "n_frames": len(stamps),
        "shards": n_shards,
        "counts": counts,
        # per-bag translation moments (Chan et al. merge in pose_statistics): count, mean, M2
        "pose_moments": {
            "n": len(stamps),
            "mean": t_arr.mean(0).tolist(),
            "m2": ((t_arr - t_arr.mean(0)) ** 2).sum(0).tolist(),
        },
    }
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    publish_dir(tmp, out)
    return counts


def build_cache(
    bags: Sequence[str | Path],
    cache_dir: str | Path,
    settings: CacheSettings | None = None,
    progress: Callable[[int], None] | None = None,
) -> BuildReport:
    """Preprocess ``bags`` into ``cache_dir``; bags already cached with these settings are skipped.

    Args:
        progress: called with the number of clouds processed (for a progress bar in the CLI).
    """
    settings = settings or CacheSettings()
    root = Path(cache_dir)
    root.mkdir(parents=True, exist_ok=True)
    report = BuildReport()
    for bag in bags:
        bag = Path(bag)
        key = bag_key(bag, settings)
        out = root / key
        if (out / "meta.json").exists():
            report.skipped.append(key)
            continue
        report.counts[key] = _build_bag(bag, out, settings, progress)
        report.built.append(key)
    return report


@dataclass
class CachedBag:
    """One bag's part of a cache (arrays memory-mapped on demand)."""

    key: str
    path: Path
    meta: dict[str, Any]
    stamps_ns: np.ndarray
    t: np.ndarray
    q: np.ndarray
    _images: list[np.ndarray] = field(default_factory=list, repr=False)
    _masks: list[np.ndarray] = field(default_factory=list, repr=False)

    @property
    def name(self) -> str:
        return str(self.meta["source"]["name"])

    @property
    def scan_period_s(self) -> float:
        return float(self.meta["scan_period_s"])

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def _load(self) -> None:
        if not self._images:
            for s in range(int(self.meta["shards"])):
                self._images.append(np.load(self.path / f"images-{s:06d}.npy", mmap_mode="r"))
                self._masks.append(np.load(self.path / f"masks-{s:06d}.npy", mmap_mode="r"))

    def image(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(5, H, W) float32 normalised image and (H, W) bool mask of local frame i."""
        self._load()
        s, j = divmod(int(i), SHARD)
        return np.asarray(self._images[s][j], np.float32), np.asarray(self._masks[s][j])


class FrameCache:
    """Frames of one or more cached bags, indexed globally in bag order.

    Attributes:
        bags: the :class:`CachedBag` parts. stamps_ns (N,) int64, t (N, 3) float64, q (N, 4) float64,
        bag_index (N,) int32: concatenated over bags. projection: the shared :class:`ProjectionConfig`.
    """

    def __init__(self, bags: Sequence[CachedBag]) -> None:
        if not bags:
            raise CacheError("a FrameCache needs at least one cached bag")
        self.bags = list(bags)
        proj = {json.dumps(b.meta["settings"]["projection"], sort_keys=True) for b in self.bags}
        if len(proj) > 1:
            raise CacheError(f"cached bags use different projection settings: {sorted(proj)}")
        self.projection = ProjectionConfig.from_dict(self.bags[0].meta["settings"]["projection"])
        self.stamps_ns = np.concatenate([b.stamps_ns for b in self.bags])
        self.t = np.concatenate([b.t for b in self.bags])
        self.q = np.concatenate([b.q for b in self.bags])
        self.bag_index = np.concatenate([np.full(len(b), i, np.int32) for i, b in enumerate(self.bags)])
        self.offsets = np.concatenate([[0], np.cumsum([len(b) for b in self.bags])]).astype(np.int64)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @classmethod
    def open(
        cls, cache_dir: str | Path, bags: Sequence[str | Path] | None = None, settings: CacheSettings | None = None
    ) -> FrameCache:
        """Open the complete bags of ``cache_dir``; with ``bags`` (and their ``settings``), exactly those, in order."""
        root = Path(cache_dir)
        if not root.is_dir():
            raise CacheError(f"no frame cache at {root}")
        if bags is None:
            dirs = sorted(p for p in root.iterdir() if (p / "meta.json").exists())
        else:
            settings = settings or CacheSettings()
            dirs = [root / bag_key(Path(b), settings) for b in bags]
            missing = [str(b) for b, d in zip(bags, dirs, strict=True) if not (d / "meta.json").exists()]
            if missing:
                raise CacheError(f"bags not cached (or cached with other settings) in {root}: {missing}")
        if not dirs:
            raise CacheError(f"frame cache {root} holds no complete bag")
        parts = []
        for d in dirs:
            meta = json.loads((d / "meta.json").read_text())
            if meta.get("version") != CACHE_VERSION:
                raise CacheError(f"{d}: cache version {meta.get('version')}; expected {CACHE_VERSION}: rebuild it")
            parts.append(
                CachedBag(d.name, d, meta, np.load(d / "stamps_ns.npy"), np.load(d / "t.npy"), np.load(d / "q.npy"))
            )
        return cls(parts)

    def locate(self, i: int) -> tuple[int, int]:
        """Global frame index -> (bag number, local index)."""
        b = int(np.searchsorted(self.offsets, i, side="right") - 1)
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range 0..{len(self) - 1}")
        return b, int(i - self.offsets[b])

    def image(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        b, j = self.locate(i)
        return self.bags[b].image(j)

    def images(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        """(len(indices), 5, H, W) float32."""
        return (
            np.stack([self.image(int(i))[0] for i in indices])
            if len(indices)
            else np.zeros((0, 5, self.projection.height, self.projection.width), np.float32)
        )

    def pose_statistics(self, bag_names: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Translation mean (3,) and std (3,) in metres over the frames of the named bags (default: all)."""
        parts = [b for b in self.bags if bag_names is None or b.name in bag_names]
        if not parts:
            raise CacheError(f"no cached bag named {list(bag_names or [])}; have {[b.name for b in self.bags]}")
        n, mean, m2 = 0, np.zeros(3), np.zeros(3)
        for b in parts:
            pm = b.meta["pose_moments"]
            nb, mb, m2b = pm["n"], np.asarray(pm["mean"]), np.asarray(pm["m2"])
            delta = mb - mean
            tot = n + nb
            mean = mean + delta * nb / tot
            m2 = m2 + m2b + delta**2 * n * nb / tot
            n = tot
        return mean, np.sqrt(m2 / max(n, 1))


def frame_poses(cache: FrameCache, pose_frame: str) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 3), (N, 4) of the scored frame: the cached base_link poses, or composed with the bag's extrinsic."""
    if pose_frame == "base_link":
        return cache.t, cache.q
    if pose_frame != "sensor":
        raise ConfigError(f"pose frame must be 'base_link' or 'sensor'; found {pose_frame!r}")
    ts, qs = [], []
    for b, part in enumerate(cache.bags):
        e = part.meta["extrinsic"]
        sl = slice(int(cache.offsets[b]), int(cache.offsets[b + 1]))
        t, q = compose(cache.t[sl], cache.q[sl], np.asarray(e["t"]), np.asarray(e["q"]))
        ts.append(t)
        qs.append(q)
    return np.concatenate(ts), np.concatenate(qs)

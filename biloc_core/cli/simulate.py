"""Generate sim-town drives: a procedural district ray-cast with an HDL-32E model, written as ROS 2 bags.

Writes one bag per drive (OUT/train_00, OUT/val_00, OUT/test_00, ...) with /velodyne_points (PointCloud2, XYZIRT,
frame velodyne), /ground_truth (nav_msgs/Odometry map -> base_link, 50 Hz) and /tf_static (base_link -> velodyne),
plus OUT/splits.yaml naming the train, validation and test bags. --seed sets both the world seed (the district) and
the drive seed (routes, parked cars, seasons, traffic, noise); set them apart to drive new routes through the same
district. Validation drives come from another drive seed (--validation-seed, default drive seed + 1). The same
seeds give byte-identical bags. Presets: tiny (tests, ~20 s), small (demo, a few minutes), standard (benchmark).
"""

from __future__ import annotations

import argparse
import time

from biloc_core.cli.argtypes import positive_int

EPILOG = """\
examples:
  biloc simulate --preset tiny --out data/tiny
  biloc simulate --preset tiny --out data/tiny --overwrite          # write it again (after a Ctrl-C)
  biloc simulate --preset standard --out data/simtown --seed 3
  biloc simulate --preset standard --out data/simtown_new_drives --world-seed 3 --drive-seed 11
  biloc simulate --preset small --out /tmp/demo --storage mcap --preview
  biloc simulate --preset standard --out /tmp/speed --drives train_00 --max-scans 100   # measure scans/s
"""

INTERRUPTED = (
    "the bags finished so far are complete and the one being written was removed (splits.yaml is written last); "
    "run the same command plus --overwrite, or choose a new --out"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from biloc_core.sim.presets import SIM_PRESETS

    p.add_argument("--preset", choices=sorted(SIM_PRESETS), default="tiny", help="how much to generate")
    p.add_argument(
        "--out", required=True, help="output directory (created; must not hold a dataset yet unless --overwrite)"
    )
    p.add_argument("--seed", type=int, default=0, help="world seed and drive seed (default 0)")
    p.add_argument("--world-seed", type=int, default=None, help="district seed (default: --seed)")
    p.add_argument("--drive-seed", type=int, default=None, help="train/test drives seed (default: --seed)")
    p.add_argument("--validation-seed", type=int, default=None, help="validation drives seed (default: drive seed + 1)")
    p.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="rosbag2 storage plugin")
    p.add_argument("--drives", nargs="+", default=None, help="only these drives (e.g. train_00 test_01)")
    p.add_argument(
        "--max-scans", type=positive_int, default=None, help="at most this many scans per drive (measurements)"
    )
    p.add_argument("--preview", action="store_true", help="also write OUT/preview_map.png and OUT/preview_scans.png")
    p.add_argument(
        "--stats",
        action="store_true",
        help="read the bags back: range-image channel mean/std as DiffLoc computes them (vs Oxford / NCLT), "
        "per-ring elevations vs the HDL-32E table, points per scan",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace a dataset or drive bags already in --out (none are kept)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from biloc_core.cli.progress import progress_bar
    from biloc_core.sim.generate import generate
    from biloc_core.sim.presets import get_sim_preset

    preset = get_sim_preset(args.preset)
    world_seed = args.seed if args.world_seed is None else args.world_seed
    drive_seed = args.seed if args.drive_seed is None else args.drive_seed
    bar: list = []

    def on_plans(plans: list) -> None:
        total = sum(
            len(p.sweep_starts) if args.max_scans is None else min(args.max_scans, len(p.sweep_starts)) for p in plans
        )
        bar.append(progress_bar(args.no_progress, total=total, unit="scan"))

    def on_scan(name: str, i: int, n: int) -> None:
        bar[0].set_description(name)
        bar[0].update(1)

    t0 = time.perf_counter()
    summary = generate(
        preset,
        args.out,
        world_seed=world_seed,
        drive_seed=drive_seed,
        validation_seed=args.validation_seed,
        storage=args.storage,
        drives=args.drives,
        max_scans=args.max_scans,
        on_scan=on_scan,
        on_plans=on_plans,
        overwrite=args.overwrite,
    )
    if bar:
        bar[0].close()
    wall = time.perf_counter() - t0
    print(
        f"sim-town {preset.name}: world seed {summary.world_seed}, drive seed {summary.drive_seed}, "
        f"validation seed {summary.validation_seed}, storage {args.storage}"
    )
    print(f"{'drive':<10} {'split':<10} {'scans':>6} {'pts/scan':>9} {'length m':>9} {'time s':>7} {'scans/s':>8}")
    for d in summary.drives:
        rate = d.scans / d.seconds if d.seconds > 0 else float("nan")
        pts = d.points / d.scans if d.scans else 0.0
        print(f"{d.name:<10} {d.split:<10} {d.scans:>6} {pts:>9.0f} {d.length_m:>9.0f} {d.seconds:>7.1f} {rate:>8.1f}")
    sweeps = summary.sweep_seconds
    print(
        f"world + plans {summary.world_seconds:.1f} s; {summary.scans} scans in {sweeps:.1f} s = "
        f"{summary.scans / max(sweeps, 1e-9):.1f} scans/s (ray casting + encoding + writing); total {wall:.1f} s"
    )
    if args.preview:
        paths = write_previews(
            Path(args.out), summary.world_seed, summary.drive_seed, args.validation_seed, preset.name
        )
        for path in paths:
            print(f"preview: {path}")
    if args.stats:
        print_statistics([Path(d.path) for d in summary.drives], preset.firings_per_sweep * 32)
    print(f"splits: {Path(args.out) / 'splits.yaml'}")
    return 0


def print_statistics(bags: list, rays_per_scan: int) -> None:
    """Channel statistics (DiffLoc's definition), ring elevations and points per scan of generated bags."""
    import numpy as np

    from biloc_core.bags.reader import iter_clouds, open_bag
    from biloc_core.sensors import SENSORS, measure_ring_elevations
    from biloc_core.sim.stats import REFERENCE_STATISTICS, channel_statistics, relative_deviation

    points: list[int] = []
    rings: list[tuple] = []

    def scans():
        for bag in bags:
            with open_bag(bag) as reader:
                for _, _, c in iter_clouds(reader, "/velodyne_points"):
                    points.append(len(c))
                    if len(rings) < 50:
                        rings.append((c.xyz, c.ring))
                    yield c.xyz, c.intensity

    st = channel_statistics(scans())
    names = ("range", "x", "y", "z", "intensity")
    print(
        f"range-image channel statistics over {st.frames} scans (32 x 512, FOV +10/-30 deg, empty pixels = -1), "
        f"valid pixels {st.valid_fraction:.3f}"
    )
    print(
        f"{'channel':<10} {'mean':>7} {'std':>7} | {'oxford':>13} {'dev':>9} | {'nclt':>13} {'dev':>9} | "
        f"{'valid mean':>10} {'valid std':>9}"
    )
    dev = {
        k: (relative_deviation(st.mean, m), relative_deviation(st.std, s)) for k, (m, s) in REFERENCE_STATISTICS.items()
    }
    for i, n in enumerate(names):
        cols = []
        for k, (m, s) in REFERENCE_STATISTICS.items():
            cols.append(f"{m[i]:>6.2f}/{s[i]:<6.2f} {100 * dev[k][0][i]:>3.0f}/{100 * dev[k][1][i]:<3.0f}%")
        print(
            f"{n:<10} {st.mean[i]:>7.2f} {st.std[i]:>7.2f} | {cols[0]:>23} | {cols[1]:>23} | "
            f"{st.valid_mean[i]:>10.2f} {st.valid_std[i]:>9.2f}"
        )
    measured = measure_ring_elevations(rings)
    table = SENSORS["hdl32e"].ring_elevations_deg
    worst = max(abs(measured[r] - table[r]) for r in measured)
    print(f"ring elevations: {len(measured)} rings seen, max |measured - published| = {worst:.4f} deg")
    print("  " + " ".join(f"{r}:{measured[r]:+.2f}" for r in sorted(measured)))
    print(
        f"points per scan: mean {np.mean(points):.0f} (min {min(points)}, max {max(points)}) of {rays_per_scan} rays "
        f"cast per scan ({rays_per_scan * 10} rays/s at 10 Hz; HDL-32E ~69,500 / ~695,000)"
    )


def write_previews(out, world_seed: int, drive_seed: int, validation_seed: int | None, preset_name: str) -> list:
    """The bird's-eye map of all drives and range images of three scans of the first drive."""
    from biloc_core.bags.reader import iter_clouds, open_bag
    from biloc_core.projection import project
    from biloc_core.sim.generate import plan_drives
    from biloc_core.sim.presets import get_sim_preset
    from biloc_core.sim.preview import save_map, save_range_images
    from biloc_core.sim.stats import diffloc_projection
    from biloc_core.sim.world import build_world

    world = build_world(world_seed)
    plans = plan_drives(world, get_sim_preset(preset_name), drive_seed, validation_seed)
    map_png = save_map(world, [(p.name, p.trajectory.xy) for p in plans], out / "preview_map.png")
    first = next(p for p in plans if (out / p.name).exists())
    with open_bag(out / first.name) as reader:
        clouds = [c for _, _, c in iter_clouds(reader, "/velodyne_points")]
    pick = [clouds[i] for i in sorted({0, len(clouds) // 2, len(clouds) - 1})]
    images = [
        (f"{first.name} scan {i}", project(c.xyz, c.intensity, None, diffloc_projection(), normalise=False).image)
        for i, c in zip(sorted({0, len(clouds) // 2, len(clouds) - 1}), pick, strict=True)
    ]
    scans_png = save_range_images(images, out / "preview_scans.png")
    return [map_png, scans_png]

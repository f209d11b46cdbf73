"""The sim-town presets: ``tiny`` (tests), ``small`` (a quick look), ``standard`` (the benchmark), ``demo`` (the
shipped default model and ``make demo``).

Sizing of ``standard`` (docs/simulation.md): the training issue has ~10 runs of <= 90 min on 2 CPU cores, and a
teacher trained from scratch localises only where its training drives passed several times (docs/training.md), so the
benchmark is ``small``'s district walked by 4 training drives of ~500 m (846 frames, most places 2-4 passes),
recorded every 4th sweep of the 10 Hz sensor (0.4 s apart: NCLT's frame spacing after its ~5 Hz sync and stride 2),
full HDL-32E resolution, 2 test drives (one all seen, one half) and 1 validation drive from another drive seed whose
second half leaves the training streets, so the pilot sees both regimes: 1,515 scans with world and drive seed 0.

``demo`` is how a robot's operating area is covered in practice (docs/demo-model.md): ``small``'s district, an
operating area of ~400 m of streets (the demo drive's route, from its own seed ``area_seed``), 7 training drives
of ~400 m over it at other times with other
traffic, parked cars, speeds and lanes, 1 validation drive, and 3 held-out drives on other drive seeds: ``demo``
(the area's route itself, ~180 scans: one to two minutes of replay) and ``test_00``, ``test_01``.
"""

from __future__ import annotations

from dataclasses import dataclass

from biloc_core.errors import ConfigError


@dataclass(frozen=True)
class SimPreset:
    """How much to generate.

    Attributes:
        name: registry key. n_train, n_test, n_validation: drives per split.
        route_length_m: minimum street length walked by a train/test drive (the trajectory is ~30 m shorter);
        validation_route_length_m: the same for validation drives.
        sweep_stride: record every n-th sweep of the 10 Hz sensor (scan period = 0.1 s * stride).
        firings_per_sweep: azimuth samples per turn (2170 = full HDL-32E; fewer = decimated).
        gt_rate_hz: ground-truth rate. moving_vehicles: other cars driving during each drive.
        description: one line for the help text.
        validation_novel_fraction: share of each validation route, at its end, that prefers streets no training
            drive took (0: the validation drives repeat places like the test drives).
        area_route_length_m: > 0: an operating area, a route of this length planned first from ``area_seed``
            (so new drive seeds drive through the same area); every drive then prefers the area's streets in their
            direction (instead of the streets of the earlier training drives), and the first held-out (test)
            drive, named ``demo``, drives the area's route itself. area_seed: the area's seed.
        test_seed_offset: > 0: held-out drive i is drawn from drive seed ``drive_seed + test_seed_offset + i``
            (other drive seeds than the training drives'); 0: from the drive seed, on the test stream.
    """

    name: str
    n_train: int
    n_test: int
    n_validation: int
    route_length_m: float
    validation_route_length_m: float
    sweep_stride: int
    firings_per_sweep: int
    gt_rate_hz: float
    moving_vehicles: int
    description: str
    validation_novel_fraction: float = 0.0
    area_route_length_m: float = 0.0
    area_seed: int = 0
    test_seed_offset: int = 0

    @property
    def scan_period_s(self) -> float:
        return 0.1 * self.sweep_stride


SIM_PRESETS: dict[str, SimPreset] = {
    p.name: p
    for p in (
        SimPreset(
            name="tiny",
            n_train=1,
            n_test=1,
            n_validation=1,
            route_length_m=100.0,
            validation_route_length_m=100.0,
            sweep_stride=6,
            firings_per_sweep=512,
            gt_rate_hz=50.0,
            moving_vehicles=10,
            description="tests: 1 train, 1 test, 1 validation drive of ~100 m, decimated sensor (512 firings)",
        ),
        SimPreset(
            name="small",
            n_train=2,
            n_test=2,
            n_validation=1,
            route_length_m=500.0,
            validation_route_length_m=400.0,
            sweep_stride=4,
            firings_per_sweep=2170,
            gt_rate_hz=50.0,
            moving_vehicles=16,
            description="demo: 2 train, 2 test, 1 validation drive of ~500 m, full HDL-32E",
        ),
        SimPreset(
            name="standard",
            n_train=4,
            n_test=2,
            n_validation=1,
            route_length_m=500.0,
            validation_route_length_m=400.0,
            sweep_stride=4,
            firings_per_sweep=2170,
            gt_rate_hz=50.0,
            moving_vehicles=16,
            description="benchmark: 4 train drives of ~500 m over shared streets, 2 test, 1 half-novel validation",
            validation_novel_fraction=0.5,
        ),
        SimPreset(
            name="demo",
            n_train=7,
            n_test=3,
            n_validation=1,
            route_length_m=400.0,
            validation_route_length_m=400.0,
            sweep_stride=4,
            firings_per_sweep=2170,
            gt_rate_hz=50.0,
            moving_vehicles=16,
            description="default model: an operating area of ~400 m, 7 train drives over it, 1 validation, "
            "3 held-out (demo + 2) on other drive seeds, full HDL-32E",
            area_route_length_m=400.0,
            area_seed=1,
            test_seed_offset=2,
        ),
    )
}


def get_sim_preset(name: str) -> SimPreset:
    try:
        return SIM_PRESETS[name]
    except KeyError as err:
        raise ConfigError(f"unknown sim-town preset {name!r}; known: {sorted(SIM_PRESETS)}") from err

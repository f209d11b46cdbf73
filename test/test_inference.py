"""The inference seam: LocalizerSettings, the hypothesis covariance, load_localizer on every file format, and
OnlineLocalizer's stamp rule, sensor check, extrinsic handling and its agreement with offline evaluation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from biloc_core.bags.reader import iter_clouds, open_bag
from biloc_core.errors import ConfigError
from biloc_core.geometry import compose, invert, quat_exp, quat_normalize
from biloc_core.inference import (
    DropReason,
    Estimate,
    LocalizerSettings,
    NoEstimate,
    OnlineLocalizer,
    load_localizer,
    setting_specs,
)
from biloc_core.inference.hypotheses import FLOOR, hypothesis_stats, pose_error_vector, spread_m
from biloc_core.pointcloud import Cloud
from biloc_core.sim.generate import generate
from biloc_core.sim.presets import get_sim_preset

REPO = Path(__file__).resolve().parents[1]


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    return quat_exp(np.asarray(v, np.float64) / 2)  # quat_log is half the rotation vector


DEPLOY = REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors"
OLD_MODEL = REPO / "test/data/model_format1_before_seam.safetensors"


# --- settings --------------------------------------------------------------------------------------------------


def test_settings_defaults_and_specs_are_one_schema():
    s = LocalizerSettings()
    specs = {sp.name: sp for sp in setting_specs()}
    assert list(specs) == list(s.to_dict())
    assert set(specs) >= {
        "hypotheses",
        "ddim_steps",
        "threads",
        "seed",
        "min_valid_points",
        "max_gap_s",
        "max_scan_age_s",
        "ambiguity_threshold_m",
        "sensor",
        "extrinsic",
        "image_dtype",
    }
    assert s.hypotheses == 8 and specs["hypotheses"].default == 8 and specs["hypotheses"].min == 1
    assert specs["image_dtype"].choices == ("float16", "float32")
    assert all(sp.description for sp in specs.values())
    assert LocalizerSettings.from_mapping(s.to_dict()) == s


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"hypotheses": 0}, "hypotheses must be >= 1"),
        ({"hypotheses": 2.5}, "must be an integer"),
        ({"max_gap_s": float("nan")}, "finite"),
        ({"image_dtype": "int8"}, "one of"),
        ({"extrinsic": (0, 0, 0, 1, 0, 0)}, "7 finite numbers"),
        ({"extrinsic": (0, 0, 0, 2, 0, 0, 0)}, "unit quaternion"),
        ({"hypothesis": 8}, "unknown localizer settings"),
    ],
)
def test_settings_refuse_bad_values(bad, match):
    with pytest.raises(ConfigError, match=match):
        LocalizerSettings.from_mapping(bad)


# --- the covariance ---------------------------------------------------------------------------------------------


def test_covariance_is_the_sample_covariance_of_known_hypotheses_plus_the_floor():
    rng = np.random.default_rng(0)
    k = 4000
    sig_t = np.array([2.0, 0.5, 0.1])
    sig_r = np.array([0.01, 0.02, 0.2])  # rad about the parent's x, y, z
    t0, q0 = np.array([10.0, -3.0, 1.0]), quat_from_rotvec(np.array([0.0, 0.0, 0.7]))
    t = t0 + rng.normal(size=(k, 3)) * sig_t
    dq = quat_from_rotvec(rng.normal(size=(k, 3)) * sig_r)
    q = compose(np.zeros((k, 3)), dq, np.zeros(3), np.broadcast_to(q0, (k, 4)))[1]  # dq applied in the parent
    tm, qm, cov = hypothesis_stats(t, q)
    assert np.allclose(tm, t0, atol=0.1) and abs(abs(np.dot(qm, q0)) - 1) < 1e-4
    std = np.sqrt(np.diag(cov - FLOOR))
    assert np.allclose(std, np.concatenate([sig_t, sig_r]), rtol=0.06)
    off = (cov - np.diag(np.diag(cov))) / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.abs(off).max() < 0.06, "independent deviations are uncorrelated"
    assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    assert spread_m(t) == pytest.approx(np.sqrt((sig_t**2).sum()), rel=0.05)


def test_one_hypothesis_gives_exactly_the_floor_and_error_vector_sign():
    t, q = np.array([[1.0, 2.0, 3.0]]), np.array([[1.0, 0.0, 0.0, 0.0]])
    tm, qm, cov = hypothesis_stats(t, q)
    assert np.array_equal(cov, FLOOR) and np.array_equal(tm, t[0])
    q_true = quat_from_rotvec(np.array([0.0, 0.0, 0.1]))
    e = pose_error_vector(tm, qm, tm + [0.5, 0, 0], q_true)
    assert np.allclose(e, [0.5, 0, 0, 0, 0, 0.1])


# --- loading every format ---------------------------------------------------------------------------------------


def test_old_model_file_loads_with_its_pose_frame_and_sensor():
    model, info = load_localizer(OLD_MODEL)
    assert info.pose_frame == "sensor"
    assert info.projection.height == 16 and info.projection.width == 64
    assert info.sensor == info.projection.sensor
    assert np.allclose(info.extrinsic_t, [0.3, 0.0, 1.8])
    with torch.inference_mode():
        f = model.encode(torch.zeros(1, 5, 16, 64))
    assert f.shape[0] == 1 and torch.isfinite(f).all()


COMMITTED = sorted((REPO / "docs/results").glob("*/models/*.safetensors"))


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: f"{p.parents[1].name}/{p.name}")
def test_committed_model_files_load(path):
    assert len(COMMITTED) >= 6
    model, info = load_localizer(path)
    assert info.projection.height > 0 and info.pose_frame in ("base_link", "sensor")
    assert info.scan_period_s > 0 and model.schedule.timesteps >= info.ddim_steps


def test_a_missing_or_foreign_file_is_a_typed_error(tmp_path):
    from biloc_core.errors import BilocError

    with pytest.raises(BilocError):
        load_localizer(tmp_path / "nope.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(BilocError):
        load_localizer(junk)


# --- the online pipeline ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> tuple[Path, list[tuple[int, Cloud]]]:
    """sim-town tiny's test drive (32 scans, 0.4 s apart) and its clouds in stamp order."""
    root = tmp_path_factory.mktemp("inference")
    # the tiny preset at the committed model's scan period (0.4 s; tiny records every 6th sweep, 0.6 s)
    preset = dataclasses.replace(get_sim_preset("tiny"), sweep_stride=4)
    generate(preset, root / "sim", drives=["test_00"], max_scans=32)
    bag = root / "sim" / "test_00"
    with open_bag(bag) as reader:
        clouds = [(stamp, cloud) for stamp, _, cloud in iter_clouds(reader, "/velodyne_points")]
    assert len(clouds) == 32
    return bag, clouds


@pytest.fixture(scope="module")
def loaded():
    torch.set_num_threads(1)
    return load_localizer(DEPLOY)


def online(loaded, **kw) -> OnlineLocalizer:
    model, info = loaded
    return OnlineLocalizer(model, info, LocalizerSettings(**kw), source=str(DEPLOY))


def test_every_scan_of_a_regular_stream_is_answered(drive, loaded):
    _, clouds = drive
    loc = online(loaded)
    out = [loc.push(c, s) for s, c in clouds]
    assert all(isinstance(e, Estimate) for e in out)
    e = out[10]
    assert e.stamp_ns == clouds[10][0]
    assert e.window_stamps_ns.tolist() == [clouds[6][0], clouds[8][0], clouds[10][0]]
    assert out[0].window_stamps_ns.tolist() == [clouds[0][0]] * 3
    assert e.t_hyp.shape == (8, 3) and e.q_hyp.shape == (8, 4) and e.covariance.shape == (6, 6)
    t, q, cov = hypothesis_stats(e.t_hyp, e.q_hyp)
    assert np.array_equal(t, e.t) and np.array_equal(q, e.q) and np.array_equal(cov, e.covariance)
    assert e.spread_m == pytest.approx(float(spread_m(e.t_hyp)))
    assert set(e.times_s) == {"project", "encode", "decode"}
    assert loc.warnings == []


def test_stamp_rule_duplicates_out_of_order_and_resets(drive, loaded):
    _, clouds = drive
    loc = online(loaded)
    for s, c in clouds[:8]:
        assert isinstance(loc.push(c, s), Estimate)
    s7 = clouds[7][0]
    dup = loc.push(clouds[7][1], s7)
    assert isinstance(dup, NoEstimate) and dup.reason is DropReason.DUPLICATE_STAMP
    late = loc.push(clouds[5][1], clouds[5][0])
    assert isinstance(late, NoEstimate) and late.reason is DropReason.OUT_OF_ORDER
    # the dropped scans changed nothing: the next scan's estimate equals a clean stream's
    after = loc.push(clouds[8][1], clouds[8][0])
    clean = online(loaded)
    for s, c in clouds[:9]:
        ref = clean.push(c, s)
    assert np.array_equal(after.t_hyp, ref.t_hyp)
    # a jump back beyond max_gap (a bag loop): the scan starts a new stream and is answered from it alone
    back = loc.push(clouds[0][1], clouds[0][0])
    assert isinstance(back, Estimate) and back.reset == "backwards"
    assert back.window_stamps_ns.tolist() == [clouds[0][0]] * 3
    fresh = online(loaded).push(clouds[0][1], clouds[0][0])
    assert np.array_equal(back.t_hyp, fresh.t_hyp)
    # a forward gap beyond max_gap (default 5 P = 0.5 s)
    gap = loc.push(clouds[20][1], clouds[20][0])
    assert isinstance(gap, Estimate) and gap.reset == "gap" and gap.window_stamps_ns.tolist() == [clouds[20][0]] * 3
    assert loc.resets == {"backwards": 1, "gap": 1}
    # a forward gap within max_gap leaves a hole: an incomplete window, never a stretched one
    loc = online(loaded, max_gap_s=2.0)
    for i in (0, 1, 2, 3, 4, 5, 9):  # frames 6..8 dropped; frame 9's targets: 5 (P/2 ok), 7 (missing), 9
        last = loc.push(clouds[i][1], clouds[i][0])
    assert isinstance(last, NoEstimate) and last.reason is DropReason.WINDOW_INCOMPLETE


def test_estimates_do_not_depend_on_dropped_scans_or_reset(drive, loaded):
    """x_T is keyed by (seed, stamp): the same window decodes to the same hypotheses whatever came before."""
    _, clouds = drive
    a = online(loaded)
    for s, c in clouds[:13]:
        ea = a.push(c, s)
    b = online(loaded)
    for i in [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]:
        if i in (1, 3, 5, 7):  # encoded but not decoded: the node's "superseded" path
            r = b.push(clouds[i][1], clouds[i][0], decode=False)
            assert isinstance(r, NoEstimate) and r.reason is DropReason.SUPERSEDED
        else:
            eb = b.push(clouds[i][1], clouds[i][0])
    assert np.array_equal(ea.t_hyp, eb.t_hyp) and np.array_equal(ea.covariance, eb.covariance)
    other_seed = online(loaded, seed=1)
    for s, c in clouds[:13]:
        ec = other_seed.push(c, s)
    assert not np.array_equal(ea.t_hyp, ec.t_hyp)


def test_k1_warns_that_the_covariance_is_its_floor(drive, loaded):
    _, clouds = drive
    loc = online(loaded, hypotheses=1)
    assert len(loc.warnings) == 1 and "floor" in loc.warnings[0]
    e = loc.push(clouds[0][1], clouds[0][0])
    assert np.array_equal(e.covariance, FLOOR) and e.spread_m == 0.0
    k8 = online(loaded).push(clouds[0][1], clouds[0][0])
    # x_T of K = 1 is the first hypothesis of K = 8's draw from the same generator: hypothesis 0 is the K = 1 answer
    assert np.allclose(e.t_hyp[0], k8.t_hyp[0], atol=1e-6)


def test_too_few_points_and_ambiguity(drive, loaded):
    _, clouds = drive
    s, c = clouds[0]
    few = dataclasses.replace(
        c, xyz=c.xyz[:500], intensity=c.intensity[:500], ring=c.ring[:500], time=c.time[:500], row=c.row[:500]
    )
    r = online(loaded).push(few, s)
    assert isinstance(r, NoEstimate) and r.reason is DropReason.TOO_FEW_POINTS and "500" in r.detail
    e = online(loaded, ambiguity_threshold_m=0.0).push(c, s)
    assert e.ambiguous and e.spread_m > 0
    assert not online(loaded, ambiguity_threshold_m=1e6).push(c, s).ambiguous


def test_sensor_mismatch_is_sticky_and_named(drive, loaded):
    _, clouds = drive
    s, c = clouds[0]
    loc = online(loaded)
    no_ring = dataclasses.replace(c, ring=None)
    r = loc.push(no_ring, s)
    assert r.reason is DropReason.SENSOR_MISMATCH and "ring" in r.detail
    assert loc.sensor_mismatch is not None
    assert loc.push(c, clouds[1][0]).reason is DropReason.SENSOR_MISMATCH, "a mismatch is sticky"
    # VLP-32C-like geometry: the same ring numbers but every elevation tilted by 3 deg
    tilt = np.radians(3.0)
    xy = c.xyz.astype(np.float64)
    r_h = np.hypot(xy[:, 0], xy[:, 1])
    el = np.arctan2(xy[:, 2], r_h) + tilt
    rng_ = np.linalg.norm(xy, axis=1)
    az = np.arctan2(xy[:, 1], xy[:, 0])
    moved = np.stack([rng_ * np.cos(el) * np.cos(az), rng_ * np.cos(el) * np.sin(az), rng_ * np.sin(el)], 1)
    other = dataclasses.replace(c, xyz=moved.astype(np.float32))
    r2 = online(loaded).push(other, s)
    assert r2.reason is DropReason.SENSOR_MISMATCH and "median elevation" in r2.detail
    too_many = dataclasses.replace(c, ring=c.ring + 40)
    r3 = online(loaded).push(too_many, s)
    assert r3.reason is DropReason.SENSOR_MISMATCH and "ring numbers" in r3.detail


def test_extrinsic_setting_moves_the_base_pose_by_the_extrinsic_difference(drive, loaded):
    _, clouds = drive
    model, info = loaded
    s, c = clouds[0]
    ref = online(loaded).push(c, s)
    e_model = (np.asarray(info.extrinsic_t), np.asarray(info.extrinsic_q))
    e_new = (e_model[0] + [0.5, -0.2, 0.1], quat_normalize(quat_from_rotvec(np.array([0.0, 0.0, 0.05]))))
    loc = online(loaded, extrinsic=tuple(e_new[0]) + tuple(e_new[1]))
    assert loc.extrinsic_source == "setting"
    moved = loc.push(c, s)
    # same sensor poses: base_new = base_model * e_model * e_new^-1
    want_t, want_q = compose(ref.t_hyp, ref.q_hyp, *compose(*e_model, *invert(*e_new)))
    assert np.allclose(moved.t_hyp, want_t, atol=1e-9)
    assert np.allclose(np.abs((moved.q_hyp * want_q).sum(-1)), 1.0, atol=1e-9)
    loc2 = online(loaded)
    loc2.set_extrinsic(*e_new, source="/tf_static")
    assert loc2.extrinsic_source == "/tf_static"
    assert np.allclose(loc2.push(c, s).t_hyp, moved.t_hyp, atol=1e-12)


def test_sensor_frame_model_is_moved_to_the_base_frame():
    """A model trained on sensor poses (old format1 file, pose_frame 'sensor') answers base poses."""
    model, info = load_localizer(OLD_MODEL)
    loc = OnlineLocalizer(model, info, LocalizerSettings(hypotheses=2, min_valid_points=1))
    sensor_t = np.array([[1.0, 2.0, 3.0]])
    sensor_q = np.array([[1.0, 0.0, 0.0, 0.0]])
    t, q = loc._to_base(sensor_t, sensor_q)
    bt, bq = compose(sensor_t, sensor_q, *invert(np.asarray(info.extrinsic_t), np.asarray(info.extrinsic_q)))
    assert np.allclose(t, bt + np.asarray(info.map_origin)) and np.allclose(q, bq)


def test_online_equals_offline_evaluation(drive, loaded, tmp_path):
    """OnlineLocalizer on the clouds one by one == biloc evaluate on the recording (same K, seed): float16 images
    as the cache stores them, so the only difference is the batch the deploy runtime encodes (bound 1e-4 m)."""
    from biloc_core.evaluate import evaluate_model

    bag, clouds = drive
    for k in (1, 8):
        ev = evaluate_model(str(DEPLOY), [str(bag)], tmp_path / f"k{k}", train_bags=[], hypotheses=k, seed=0)
        p = ev.predictions[0]
        loc = online(loaded, hypotheses=k)
        est = {s: loc.push(c, s) for s, c in clouds}
        assert len(p.stamp_ns) == len(clouds) == 32
        t_on = np.stack([est[int(s)].t_hyp for s in p.stamp_ns])
        q_on = np.stack([est[int(s)].q_hyp for s in p.stamp_ns])
        assert np.abs(t_on - p.t_hyp).max() < 1e-4
        assert np.abs(np.abs((q_on * p.q_hyp).sum(-1)) - 1).max() < 1e-8
        assert np.abs(t_on).max() > 1.0, "the comparison is over real poses, not zeros"


def test_from_file_sets_threads_and_source(tmp_path):
    loc = OnlineLocalizer.from_file(DEPLOY, LocalizerSettings(threads=1, hypotheses=2))
    assert loc.source == str(DEPLOY) and loc.kernel_path and torch.get_num_threads() == 1
    assert dataclasses.asdict(loc.settings)["hypotheses"] == 2

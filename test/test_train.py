"""Training loop: loss agrees with the model's, kill/resume reproduces losses, the auxiliary gradient stops,
teacher features are computed once, results folder contents."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from biloc_core.checkpoint import load_checkpoint
from biloc_core.config import RunConfig
from biloc_core.errors import ConfigError
from biloc_core.models.registry import build_model
from biloc_core.objectives import AuxiliaryObjective
from biloc_core.train import model_config_from, train
from biloc_core.train_step import TrainModule, localization_loss, timestep_weights, window_noise

from synthetic_drives import tiny_recipe, write_drive

STUDENT_OVERRIDES = {
    "decoder": {
        "d_model": 16,
        "layers": 1,
        "heads": 2,
        "ffn_dim": 32,
        "head_hidden": 16,
        "time_dim": 16,
        "time_out": 16,
        "dropout": 0.0,
    },
}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> list[str]:
    root = tmp_path_factory.mktemp("drives")
    write_drive(root / "drive_a", 24)
    write_drive(root / "drive_b", 24, x0=30.0)
    return [str(root / "drive_a"), str(root / "drive_b")]


def _steps(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if '"kind": "step"' in x]


def test_localization_loss_equals_the_models_loss() -> None:
    cfg = RunConfig.from_dict(tiny_recipe(["unused"]))
    torch.manual_seed(0)
    model = build_model(model_config_from(cfg)).eval()
    feats = torch.randn(4, 3, model.feature_dim)
    poses = torch.randn(4, 3, 6)
    ref = model.loss({"poses": poses, "features": feats}, generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    t = torch.randint(0, model.schedule.timesteps, (4,), generator=g)
    noise = torch.randn((4, 3, 6), generator=g)
    mine = localization_loss(model, feats, poses, t, noise)
    for k in ("loss", "noise_l1", "delta_l1"):
        assert mine[k].item() == pytest.approx(ref[k].item(), abs=1e-7)
    # predicting x0: both fit the poses with the same two L1 terms
    model.prediction = "x0"
    ref = model.loss({"poses": poses, "features": feats}, generator=torch.Generator().manual_seed(5))
    mine = localization_loss(model, feats, poses, t, noise)
    with torch.no_grad():
        x0_hat = model.denoiser(model.schedule.q_sample(poses, t, noise), t, feats)
    assert "noise_l1" not in mine and mine["x0_l1"].item() == pytest.approx((x0_hat - poses).abs().mean().item())
    delta = (x0_hat.diff(dim=1) - poses.diff(dim=1)).abs().mean().item()
    assert mine["delta_l1"].item() == pytest.approx(delta, rel=1e-6)
    for k in ("loss", "x0_l1", "delta_l1"):
        assert mine[k].item() == pytest.approx(ref[k].item(), abs=1e-7)
    with pytest.raises(ConfigError, match="uniform"):
        localization_loss(model, feats, poses, t, noise, "x0_floor")
    with pytest.raises(ConfigError, match="uniform"):
        RunConfig.from_dict(tiny_recipe(["unused"])).with_overrides(
            ["model.prediction=x0", "train.loss_weighting=x0_floor"]
        )
    with pytest.raises(ConfigError, match="model.prediction"):
        RunConfig.from_dict(tiny_recipe(["unused"])).with_overrides(["model.prediction=v"])


def test_window_noise_depends_only_on_seed_epoch_and_window() -> None:
    t1, n1 = window_noise(0, 3, np.array([5, 9, 2]), 100)
    t2, n2 = window_noise(0, 3, np.array([9]), 100)
    assert t1[1] == t2[0] and torch.equal(n1[1], n2[0])
    t3, n3 = window_noise(0, 4, np.array([9]), 100)
    assert not torch.equal(n3[0], n2[0])


def test_noise_samples_are_window_major_draws_whose_first_is_the_single_draw() -> None:
    ids = np.array([4, 11, 7])
    t1, n1 = window_noise(2, 1, ids, 100)
    t3, n3 = window_noise(2, 1, ids, 100, samples=3)
    assert t3.shape == (9,) and n3.shape == (9, 3, 6)
    assert torch.equal(t3[::3], t1) and torch.equal(n3[::3], n1)  # S = 1 is the first of S draws
    assert not torch.equal(n3[1::3], n3[::3])
    # the loss over S draws is the mean of the per-draw losses (every draw counts alike)
    torch.manual_seed(0)
    model = build_model(model_config_from(RunConfig.from_dict(tiny_recipe(["unused"]))))
    feats, poses = torch.randn(3, 3, model.feature_dim), torch.randn(3, 3, 6)
    with torch.no_grad():
        model.eval()
        both = localization_loss(model, feats, poses, t3, n3)
        parts = [localization_loss(model, feats, poses, t3[j::3], n3[j::3])["noise_l1"] for j in range(3)]
    assert both["noise_l1"].item() == pytest.approx(float(torch.stack(parts).mean()), rel=1e-6)
    with pytest.raises(ConfigError, match="noise_samples"):
        window_noise(2, 1, ids, 100, samples=0)
    with pytest.raises(ConfigError, match="B \\* S rows"):
        localization_loss(model, feats, poses, t3[:4], n3[:4])


def test_x0_floor_weighting_weighs_each_sample_by_its_x0_space_error() -> None:
    model = build_model(model_config_from(RunConfig.from_dict(tiny_recipe(["unused"])))).eval()
    t = torch.tensor([0, 9, 36, 37, 60, 99])
    w = timestep_weights(model, t, "x0_floor")
    betas = np.linspace(1e-4, 0.1, 100)
    a = np.cumprod(1.0 - betas)[t.numpy()]
    np.testing.assert_allclose(w.numpy(), np.maximum(1.0, np.sqrt((1 - a) / a)), rtol=1e-5)
    assert w[:3].tolist() == [1.0, 1.0, 1.0] and float(w[3]) > 1.0 and 13.0 < float(w[-1]) < 13.6
    assert timestep_weights(model, t, "uniform") is None
    with pytest.raises(ConfigError, match="loss_weighting"):
        timestep_weights(model, t, "snr")
    torch.manual_seed(1)
    feats, poses, noise = torch.randn(6, 3, model.feature_dim), torch.randn(6, 3, 6), torch.randn(6, 3, 6)
    with torch.no_grad():
        plain = localization_loss(model, feats, poses, t, noise)
        weighted = localization_loss(model, feats, poses, t, noise, "x0_floor")
        eps = model.denoiser(model.schedule.q_sample(poses, t, noise), t, feats)
    per = (eps - noise).abs().mean(dim=(1, 2)) + (eps.diff(dim=1) - noise.diff(dim=1)).abs().mean(dim=(1, 2))
    assert weighted["loss"].item() == pytest.approx(float((w * per).mean()), rel=1e-5)
    assert weighted["noise_l1"].item() == pytest.approx(plain["noise_l1"].item(), rel=1e-6)  # logged unweighted
    with pytest.raises(ConfigError, match="loss_weighting"):
        RunConfig.from_dict(tiny_recipe(["unused"])).with_overrides(["train.loss_weighting=x0"])


def test_noise_scale_widens_each_window_by_one_factor_in_one_to_one_plus_c() -> None:
    ids = np.arange(400)
    t0, n0 = window_noise(1, 2, ids, 100)
    t1, n1 = window_noise(1, 2, ids, 100, noise_scale=1.0)
    assert torch.equal(t0, t1)  # same timesteps, same base noise: only the per-window factor is new
    factor = n1 / n0
    per_window = factor.reshape(len(ids), -1)
    assert torch.allclose(per_window, per_window[:, :1].expand_as(per_window), rtol=1e-5)
    f = per_window[:, 0]
    assert float(f.min()) >= 1.0 and float(f.max()) < 2.0
    assert abs(float(f.mean()) - 1.5) < 0.05  # U[1, 2)
    with pytest.raises(ConfigError, match="noise_scale"):
        window_noise(1, 2, ids, 100, noise_scale=-0.5)


def test_pose_head_adds_its_weighted_l1_to_the_total_and_leaves_the_localization_loss() -> None:
    torch.manual_seed(0)
    model = build_model(model_config_from(RunConfig.from_dict(tiny_recipe(["unused"])))).eval()
    plain, headed = TrainModule(model), TrainModule(model, pose_head_weight=0.5)
    assert plain.pose_head is None and isinstance(headed.pose_head, torch.nn.Linear)
    assert headed.pose_head.out_features == 6 and headed.pose_head.in_features == model.feature_dim
    images = torch.randn(4, 5, 16, 64)
    inverse = torch.tensor([[0, 1, 2], [1, 2, 3]])
    poses, targets = torch.randn(2, 3, 6), torch.randn(4, 6)
    t, noise = torch.tensor([10, 80]), torch.randn(2, 3, 6)
    with torch.no_grad():
        a = plain(images, inverse, poses, t, noise)
        b = headed(images, inverse, poses, t, noise, frame_poses=targets)
        ref = (headed.pose_head(model.encode(images)) - targets).abs().mean()
    assert b["loss"].item() == pytest.approx(a["loss"].item(), abs=1e-7)  # the localization loss is unchanged
    assert b["pose_l1"].item() == pytest.approx(ref.item(), rel=1e-6) and b["pose_l1"].item() > 0.1
    assert b["total"].item() == pytest.approx(a["total"].item() + 0.5 * ref.item(), rel=1e-6)
    assert "pose_l1" not in a
    with pytest.raises(ConfigError, match="frame_poses"):
        headed(images, inverse, poses, t, noise)
    with pytest.raises(ConfigError, match="pose_head_weight"):
        RunConfig.from_dict(tiny_recipe(["unused"], pose_head_weight=-1.0))


@pytest.mark.parametrize("pose_head_weight", [0.0, 0.5])
def test_kill_and_resume_reproduces_the_uninterrupted_losses(drives, tmp_path, pose_head_weight) -> None:
    cfg = RunConfig.from_dict(tiny_recipe(drives, epochs=3, val_every=1, pose_head_weight=pose_head_weight))
    cfg = cfg.with_overrides([f"data.val_bags={json.dumps(drives[1:])}", f"data.cache_dir={tmp_path / 'cache'}"])
    full = train(cfg, tmp_path / "full")
    ref = [s["total"] for s in _steps(tmp_path / "full")]
    if pose_head_weight:  # the head trains, and its state is in the checkpoint (restored on resume)
        assert all(s["pose_l1"] > 0 for s in _steps(tmp_path / "full"))
        extra = load_checkpoint(tmp_path / "full" / "checkpoint.safetensors").extra
        assert sorted(extra) == ["pose_head.bias", "pose_head.weight"]
    assert full.epochs_done == 3 and len(ref) == 3 * (full.global_step // 3)

    def kill(rec: dict) -> None:
        if rec["step"] == len(ref) // 3 + 2:  # in the middle of epoch 1
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "killed", on_step=kill)
    with pytest.raises(ConfigError, match="--resume"):
        train(cfg, tmp_path / "killed")
    resumed = train(cfg, tmp_path / "killed", resume=True)
    got = [s["total"] for s in _steps(tmp_path / "killed")]
    assert resumed.epochs_done == 3
    assert len(got) == len(ref)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
    # epoch 1's feature standardisation: the full run reuses epoch 0's validation features of the stat frames, the
    # resumed run encodes them afresh; both must be the same statistics
    stds = [
        [
            e["feature_std"]
            for e in map(json.loads, (tmp_path / d / "metrics.jsonl").read_text().splitlines())
            if e["kind"] == "epoch"
        ]
        for d in ("full", "killed")
    ]
    assert len(stds[0]) == 3 and stds[0][0] > 0
    np.testing.assert_allclose(stds[1][-3:], stds[0], rtol=1e-6)
    # the validation drive is a training drive: every frame's features retrieve that frame itself (0 m)
    epochs = [json.loads(x) for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines() if '"epoch"' in x]
    val = [e for e in epochs if e["kind"] == "epoch"]
    assert len(val) == 3 and all(e["val_feature_knn_median_t_m"] == 0.0 for e in val)
    assert all(0.0 <= e["val_feature_knn_mean_t_m"] < 1.0 for e in val)
    # a finished run resumed again does nothing
    again = train(cfg, tmp_path / "killed", resume=True)
    assert again.global_step == full.global_step
    # results folder
    run = tmp_path / "killed"
    assert (run / "config.yaml").exists() and (run / "checkpoint.safetensors").exists()
    assert (run / "best.safetensors").exists()
    assert set(json.loads((run / "git.json").read_text())) == {"commit", "dirty"}
    epochs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if '"kind": "epoch"' in x]
    assert [e["epoch"] for e in epochs] == [0, 1, 2]
    assert all(math.isfinite(e["val_mean_t_m"]) for e in epochs)
    lrs = [s["lr"] for s in _steps(run)]
    assert max(lrs) == pytest.approx(1e-3) and lrs[-1] == pytest.approx(0.0, abs=1e-12)


def test_gate_zero_gives_the_backbone_exactly_the_localization_gradient() -> None:
    cfg = RunConfig.from_dict(tiny_recipe(["unused"]))
    torch.manual_seed(0)
    model = build_model(model_config_from(cfg))
    model.denoiser.eval()  # no dropout: compare exact gradients
    aux = AuxiliaryObjective(model.feature_dim, 12)
    images = torch.randn(5, 5, 16, 64)
    inverse = torch.tensor([[0, 1, 2], [1, 2, 3], [2, 3, 4]])
    poses = torch.randn(3, 3, 6)
    tt, noise = window_noise(0, 0, np.arange(3), 100)
    z_star = torch.randn(5, 12)
    tf = torch.cumsum(torch.ones(5, 3), 0)
    qf = torch.tensor([[1.0, 0, 0, 0]]).repeat(5, 1)

    def backbone_grads(module: TrainModule, **kw) -> list[torch.Tensor]:
        module.zero_grad()
        out = module(images, inverse, poses, tt, noise, **kw)
        out["total"].backward()
        return [p.grad.clone() for p in model.backbone.parameters()], module.grad_norms, out

    plain, _, _ = backbone_grads(TrainModule(model))
    gated, norms0, out0 = backbone_grads(TrainModule(model, aux), z_star=z_star, t_frames=tf, q_frames=qf, aux_gate=0.0)
    opened, norms1, out1 = backbone_grads(TrainModule(model, aux), z_star=z_star, t_frames=tf, q_frames=qf)
    for a, b in zip(plain, gated, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert any((a - b).abs().max() > 0 for a, b in zip(plain, opened, strict=True))
    assert norms0["aux"].item() == 0.0 and norms1["aux"].item() > 0 and norms1["loc"].item() > 0
    # the auxiliary head still learns after the stop (its projection gets gradients)
    assert aux.projection.weight.grad.abs().sum() > 0
    assert math.log(5) <= out1["plan_entropy"].item() <= 2 * math.log(5) + 1e-6


def test_student_with_aux_objective_end_to_end(drives, tmp_path) -> None:
    cache = tmp_path / "cache"
    teacher_cfg = RunConfig.from_dict(tiny_recipe(drives, epochs=1, max_steps_per_epoch=2))
    teacher_cfg = teacher_cfg.with_overrides(
        ["data.projection={}", "model.overrides.image_hw=[32, 512]", f"data.cache_dir={cache}"]
    )
    train(teacher_cfg, tmp_path / "teacher")
    student = tiny_recipe(
        drives,
        stage="student",
        epochs=2,
        max_steps_per_epoch=2,
        teacher=str(tmp_path / "teacher"),
        pose_head_weight=0.5,
    )
    student["data"]["projection"] = {}
    student["data"]["cache_dir"] = str(cache)
    student["model"] = {"preset": "bhvit-t", "overrides": STUDENT_OVERRIDES, "ddim_steps": 2}
    student["aux"] = {"enabled": True, "stop_fraction": 0.5}  # the auxiliary gradient stops at epoch 1 of 2
    res = train(RunConfig.from_dict(student), tmp_path / "student")
    assert res.epochs_done == 2
    steps = _steps(tmp_path / "student")
    before = [s for s in steps if s["epoch"] == 0]
    after = [s for s in steps if s["epoch"] >= 1]
    assert before and after
    assert all(s["aux_grad_ratio"] > 0 for s in before)
    assert all(s["aux_grad_ratio"] == 0.0 for s in after)
    for s in steps:
        assert 0.5 <= s["mask_min"] <= s["mask_mean"] <= s["mask_max"] < 1.0
        assert 0.0 <= s["plan_entropy_rel"] <= 1.0 + 1e-6
        assert math.isfinite(s["aux_feat"]) and math.isfinite(s["aux_ot"])
        assert s["pose_l1"] > 0 and s["total"] > s["loss"]  # the pose head trains beside the auxiliary objective
    feats = sorted(cache.rglob("teacher-*.npy"))
    assert len(feats) == 2  # one file per cached bag, beside its frames
    assert np.load(feats[0]).shape[1] == 16
    # a teacher trained on other range images is refused
    other = tiny_recipe(drives, stage="student", epochs=1, max_steps_per_epoch=1, teacher=str(tmp_path / "teacher"))
    other["data"]["cache_dir"] = str(tmp_path / "cache16")
    other["aux"] = {"enabled": True}
    with pytest.raises(ConfigError, match="other range images"):
        train(RunConfig.from_dict(other), tmp_path / "other")
    with pytest.raises(ConfigError, match="train.teacher"):
        bad = dict(student)
        bad["train"] = dict(student["train"], teacher=None)
        train(RunConfig.from_dict(bad), tmp_path / "bad")


# --- torch.distributed (two gloo ranks on CPU) ----------------------------------------------------------------------


def _ddp_grad_worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        module = _tiny_module()
        ddp = torch.nn.parallel.DistributedDataParallel(module)
        images, inverse, poses, tt, noise = _global_batch()
        half = inverse.shape[0] // world
        sl = slice(rank * half, (rank + 1) * half)
        # this rank's windows and the distinct frames they use
        frames = inverse[sl]
        uniq, inv = torch.unique(frames, return_inverse=True)
        out = ddp(images[uniq], inv, poses[sl], tt[sl], noise[sl])
        out["total"].backward()
        grads = {n: p.grad for n, p in module.named_parameters() if p.grad is not None}
        if rank == 0:
            save_file({n: g.contiguous() for n, g in grads.items()}, f"{out_dir}/grads.safetensors")
    finally:
        dist.destroy_process_group()


def _tiny_module() -> TrainModule:
    cfg = RunConfig.from_dict(tiny_recipe(["unused"]))
    cfg = cfg.with_overrides(["model.overrides.decoder.dropout=0.0"])
    torch.manual_seed(0)
    return TrainModule(build_model(model_config_from(cfg)))


def _global_batch():
    g = torch.Generator().manual_seed(1)
    images = torch.randn(10, 5, 16, 64, generator=g)
    inverse = torch.stack([torch.arange(i, i + 3) for i in range(0, 8)])  # 8 windows over 10 frames
    poses = torch.randn(8, 3, 6, generator=g)
    tt, noise = window_noise(0, 0, np.arange(8), 100)
    return images, inverse, poses, tt, noise


def test_ddp_two_gloo_ranks_equal_one_process_with_the_global_batch(tmp_path) -> None:
    import torch.multiprocessing as mp

    mp.spawn(_ddp_grad_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    ddp_grads = load_file(tmp_path / "grads.safetensors")
    module = _tiny_module()
    images, inverse, poses, tt, noise = _global_batch()
    module(images, inverse, poses, tt, noise)["total"].backward()
    ref = {n: p.grad for n, p in module.named_parameters() if p.grad is not None}
    assert set(ref) == set(ddp_grads) and len(ref) > 10
    for n, g in ref.items():
        torch.testing.assert_close(ddp_grads[n], g, rtol=1e-5, atol=1e-6, msg=n)


def _ddp_train_worker(rank: int, world: int, port: int, recipe: dict, run: str) -> None:
    import os

    torch.set_num_threads(1)
    os.environ.update(
        {"WORLD_SIZE": str(world), "RANK": str(rank), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
    )
    import torch.distributed as dist

    try:
        res = train(RunConfig.from_dict(recipe), run)
        assert res.global_step == 2 and res.epochs_done == 1
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def test_batchnorm_preset_trains_under_ddp(drives, tmp_path) -> None:
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    recipe = tiny_recipe(drives, stage="student", epochs=1, max_steps_per_epoch=2, batch_size=8)
    recipe["data"]["projection"] = {}
    recipe["model"] = {"preset": "bhvit-t", "overrides": STUDENT_OVERRIDES, "ddim_steps": 2}
    mp.spawn(_ddp_train_worker, args=(2, port, recipe, str(tmp_path / "run")), nprocs=2, join=True)
    steps = _steps(tmp_path / "run")
    assert len(steps) == 2 and all(math.isfinite(s["loss"]) for s in steps)
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.safetensors")
    bn_means = [v for k, v in ck.model.items() if k.endswith("running_mean")]
    assert bn_means and any(v.abs().sum() > 0 for v in bn_means)  # BatchNorm statistics were updated


def test_training_with_augmented_copies(drives, tmp_path) -> None:
    recipe = tiny_recipe(drives, epochs=1, max_steps_per_epoch=1)
    recipe["augment"] = {"enabled": True, "copies": 1}
    recipe["data"]["cache_dir"] = str(tmp_path / "cache")
    res = train(RunConfig.from_dict(recipe), tmp_path / "run")
    assert res.global_step == 1
    assert len(list((tmp_path / "cache").glob("*-aug0-*"))) == 2
    info = load_checkpoint(tmp_path / "run" / "checkpoint.safetensors").model_config
    assert info["training_data"]["bags"] == ["drive_a", "drive_b"]  # the real bags, not the copies


def test_checkpoint_and_exported_model_file_load_the_same_model(drives, tmp_path) -> None:
    from biloc_core.inference import load_localizer as load_model
    from biloc_core.modelfile import save_model

    cfg = RunConfig.from_dict(tiny_recipe(drives[:1], epochs=1, max_steps_per_epoch=1))
    train(cfg, tmp_path / "run")
    model, info = load_model(str(tmp_path / "run"))  # a run directory resolves to its checkpoint
    assert info.training_data["bags"] == ["drive_a"] and info.ddim_steps == 3
    save_model(tmp_path / "m.safetensors", model, info)
    again, info2 = load_model(str(tmp_path / "m.safetensors"))
    feats = torch.randn(2, 3, model.feature_dim)
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    torch.testing.assert_close(model.decode(feats, generator=g1), again.decode(feats, generator=g2))
    assert info2.pose_stats == info.pose_stats
    # the packed deploy file (biloc export) loads through the same call: `biloc evaluate` scores what ships
    from biloc_core.deploy import export_deploy

    export_deploy(model, info, tmp_path / "m.deploy.safetensors")
    packed, info3 = load_model(str(tmp_path / "m.deploy.safetensors"))
    assert info3.pose_stats == info.pose_stats  # (before: "expected format biloc-checkpoint/1")
    g3 = torch.Generator().manual_seed(0)
    want = again.decode(feats, generator=g2.manual_seed(0))
    # the export folds the feature standardisation into the input projection: float rounding over 3 DDIM steps
    torch.testing.assert_close(packed.decode(feats, generator=g3), want, rtol=2e-3, atol=2e-3)
    # the decoder's feature standardisation was set from the fresh encoder's features (train.feature_standardisation)
    epoch = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if "epoch_time" in x]
    assert epoch[0]["feature_std"] > 0
    inv = again.denoiser.feature_inv_std
    assert not bool((inv == 1).all()) and float(1.0 / inv.mean()) == pytest.approx(epoch[0]["feature_std"], rel=0.5)
    cfg_off = cfg.with_overrides(["train.feature_standardisation=false"])
    train(cfg_off, tmp_path / "run_off")
    plain, _ = load_model(str(tmp_path / "run_off"))
    assert bool((plain.denoiser.feature_inv_std == 1).all()) and bool((plain.denoiser.feature_mean == 0).all())


def test_training_learns_the_poses_of_its_own_drive(tmp_path) -> None:
    """End to end (bags -> cache -> train -> evaluate): 1,000 steps of a tiny teacher on one 8 m drive bring the
    median position error on that drive well below the mean-pose baseline (2.0 m): the pose (de)normalisation,
    windows, loss and DDIM decoding fit together."""
    from biloc_core.evaluate import evaluate_model

    write_drive(tmp_path / "a", 40, speed=2.0)
    recipe = tiny_recipe([str(tmp_path / "a")], epochs=200, lr=3e-3, warmup_epochs=2.0)
    recipe["model"]["overrides"]["decoder"]["dropout"] = 0.0
    recipe["model"]["ddim_steps"] = 10
    train(RunConfig.from_dict(recipe), tmp_path / "run")
    epochs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if "train_loss" in x]
    assert epochs[-1]["train_loss"] < 0.5 * epochs[0]["train_loss"]
    ev = evaluate_model(str(tmp_path / "run"), [str(tmp_path / "a")], tmp_path / "eval", cache_dir=str(tmp_path / "c"))
    model = ev.rows["model (K=1)"]["average"]
    base = ev.rows["mean training pose"]["average"]
    assert base["median_t_m"] > 1.5
    assert model["median_t_m"] < 0.5 * base["median_t_m"]
    assert ev.rows["Scan Context retrieval"]["average"]["mean_t_m"] == 0.0  # its own scans are in the database

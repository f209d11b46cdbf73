"""The shipped default model (biloc_core/default_model, docs/demo-model.md): the resolver, the files' config against
the code that must reproduce them, and the deploy file localizing a stretch of the demo drive within its known
figure."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from biloc_core import default_model
from biloc_core.bags.poses import read_pose_track
from biloc_core.bags.reader import iter_clouds, open_bag
from biloc_core.config import load_config
from biloc_core.default_model import DEPLOY_FILE, MODEL_FILE, default_model_path, package_data_path
from biloc_core.errors import ModelFileError
from biloc_core.geometry import pose_errors
from biloc_core.inference import LocalizerSettings, OnlineLocalizer, load_localizer
from biloc_core.inference.online import Estimate
from biloc_core.sim.generate import generate
from biloc_core.sim.presets import get_sim_preset
from biloc_core.train import cache_settings_from, model_config_from

REPO = Path(__file__).resolve().parents[1]
HELD_OUT = ("demo", "test_00", "test_01")
#: the demo drive's first 70 scans are localized with the default settings (K = 8); scans 40-69 (every one passed by
#: all 7 training drives) are scored against the figures measured when the model shipped, on an AVX-512 core
#: (docs/demo-model.md, "The shipped-model test": the same as biloc evaluate's K = 8 mean on those frames); the bound
#: leaves room for other kernel paths' rounding only. The first 40 scans are places one to four training drives passed.
SHORT_DRIVE_SCANS = 70
SCORED = slice(40, 70)
KNOWN_MEDIAN_M = 1.127
KNOWN_MEDIAN_DEG = 2.625


@pytest.fixture(scope="module")
def recipe():
    return load_config(REPO / default_model.RECIPE, list(default_model.STUDENT_OVERRIDES))


def test_resolver_uses_the_package_data_without_an_ament_index(monkeypatch):
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    for kind, name in (("deploy", DEPLOY_FILE), ("model", MODEL_FILE)):
        path = default_model_path(kind)
        assert path == package_data_path(kind) and Path(path).name == name and Path(path).is_file()
        assert Path(path).parent == Path(default_model.__file__).parent


def test_resolver_prefers_the_installed_share_directory(tmp_path, monkeypatch):
    prefix = tmp_path / "install" / "biloc_ros"
    (prefix / "share" / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (prefix / "share" / "ament_index" / "resource_index" / "packages" / "biloc_ros").write_text("")
    models = prefix / "share" / "biloc_ros" / "models"
    models.mkdir(parents=True)
    shutil.copy(package_data_path("deploy"), models / DEPLOY_FILE)
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    assert default_model_path("deploy") == str(models / DEPLOY_FILE)
    # the package is installed there but without the model file: the package data serves it
    assert default_model_path("model") == package_data_path("model")


def test_resolver_errors_are_typed(monkeypatch):
    with pytest.raises(ModelFileError, match="unknown default-model file kind"):
        default_model_path("weights")
    monkeypatch.delenv("AMENT_PREFIX_PATH", raising=False)
    monkeypatch.setitem(default_model._KINDS, "deploy", "not-shipped.deploy.safetensors")
    with pytest.raises(ModelFileError, match="not in the biloc_core package"):
        default_model_path()


@pytest.mark.parametrize("kind", ["deploy", "model"])
def test_shipped_files_hold_the_config_the_code_builds(kind, recipe):
    """A changed biloc-t preset, projection, sensor preset or recipe breaks this loudly: retrain the default model
    (scripts/train_demo_model.sh) or restore the code."""
    _, info = load_localizer(default_model_path(kind))
    assert info.model.to_dict() == model_config_from(recipe).to_dict()
    assert info.projection == cache_settings_from(recipe).projection
    assert info.pose_frame == recipe.data.pose_frame
    assert info.extra["preset"] == "biloc-t" and info.extra["stage"] == "student" and info.extra["aux"] is True
    trained = info.training_data["bags"]
    assert trained == [Path(b).name for b in recipe.data.bags]
    assert not set(trained) & set(HELD_OUT)
    assert info.scan_period_s == pytest.approx(get_sim_preset("demo").scan_period_s)


def test_deploy_and_model_file_are_the_same_model():
    _, a = load_localizer(default_model_path("deploy"))
    _, b = load_localizer(default_model_path("model"))
    assert a.to_dict() == b.to_dict()


@pytest.fixture(scope="module")
def short_demo_drive(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_drive")
    generate(get_sim_preset("demo"), out, world_seed=0, drive_seed=0, drives=["demo"], max_scans=SHORT_DRIVE_SCANS)
    return out / "demo"


def test_default_model_localizes_a_stretch_of_the_demo_drive(short_demo_drive):
    loc = OnlineLocalizer.from_file(default_model_path(), LocalizerSettings())
    estimates = []
    with open_bag(short_demo_drive) as reader:
        for stamp, _, cloud in iter_clouds(reader, "/velodyne_points"):
            r = loc.push(cloud, stamp)
            if isinstance(r, Estimate):
                estimates.append(r)
        track = read_pose_track(reader, "/ground_truth")
    assert len(estimates) == SHORT_DRIVE_SCANS  # the window clamps at the stream's start: every scan answered
    t = np.stack([e.t for e in estimates])
    q = np.stack([e.q for e in estimates])
    t_gt, q_gt, valid = track.interpolate(np.array([e.stamp_ns for e in estimates]))
    assert valid.all()
    te, re = pose_errors(t[SCORED], q[SCORED], t_gt[SCORED], q_gt[SCORED])
    assert np.median(te) <= KNOWN_MEDIAN_M * 1.25 + 0.25, np.median(te)
    assert np.median(re) <= KNOWN_MEDIAN_DEG * 1.25 + 0.25, np.median(re)


def test_colcon_installs_the_default_model_where_the_resolver_looks_first(ros_prefix, monkeypatch):
    models = ros_prefix.share() / "models"
    for kind, name in (("deploy", DEPLOY_FILE), ("model", MODEL_FILE)):
        assert (models / name).read_bytes() == Path(package_data_path(kind)).read_bytes()
    monkeypatch.setenv("AMENT_PREFIX_PATH", ros_prefix.env["AMENT_PREFIX_PATH"])
    assert default_model_path() == str(models / DEPLOY_FILE)

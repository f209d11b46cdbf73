"""The shipped default model: a biloc-t student trained on the sim-town ``demo`` preset (docs/demo-model.md).

Two files ship with the package, as ``biloc_core`` package data (this directory) and, through colcon, in
``share/biloc_ros/models/``:

- :data:`DEPLOY_FILE`: the packed deploy model (``biloc export``: sign bits for the C kernels), what the node runs;
- :data:`MODEL_FILE`: the same weights as a real-valued model file (``biloc-model/1``), for evaluation and
  fine-tuning.

:func:`default_model_path` finds them: the ament index first (``share/biloc_ros/models`` of the installed
package, when ``ament_index_python`` is importable and the package is on ``AMENT_PREFIX_PATH``), then the package
data (found with :mod:`importlib.resources`, so it works from a source tree and an editable install alike). The node's
empty ``model`` parameter resolves through it. ROS-free: ``ament_index_python`` is optional and never required.
"""

from __future__ import annotations

import os
from importlib import resources

from biloc_core.errors import ModelFileError

#: The packed deploy file of the default model.
DEPLOY_FILE = "biloc-t-demo.deploy.safetensors"
#: The real-valued model file of the same weights.
MODEL_FILE = "biloc-t-demo.model.safetensors"
#: Where colcon installs the files, relative to the package's share directory.
SHARE_SUBDIR = "models"
#: The ROS package whose share directory holds them.
ROS_PACKAGE = "biloc_ros"

#: The recipe the default model was trained with (relative to the repository root), and the overrides of its student
#: stage (scripts/train_demo_model.sh passes them as ``--set``; the teacher runs the recipe as it is).
RECIPE = "config/demo.yaml"
STUDENT_OVERRIDES = ("train.stage=student", "model.preset=biloc-t", "model.overrides={}", "aux.enabled=true")

_KINDS = {"deploy": DEPLOY_FILE, "model": MODEL_FILE}


def _from_ament(name: str) -> str | None:
    """``<share>/biloc_ros/models/<name>`` when ament_index_python finds the package and the file is there."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return None
    try:
        share = get_package_share_directory(ROS_PACKAGE)
    except (PackageNotFoundError, ValueError, LookupError, OSError):  # OSError: AMENT_PREFIX_PATH unset or empty
        return None
    path = os.path.join(share, SHARE_SUBDIR, name)
    return path if os.path.isfile(path) else None


def package_data_path(kind: str = "deploy") -> str:
    """The package-data copy of the default model file ``kind`` ("deploy" or "model") as a file system path.

    Raises:
        ModelFileError: ``kind`` is unknown or the file is not in the package.
    """
    name = _file_name(kind)
    ref = resources.files(__name__).joinpath(name)
    path = os.fspath(ref) if isinstance(ref, os.PathLike) else str(ref)
    if not ref.is_file() or not os.path.isfile(path):
        raise ModelFileError(
            f"the default {kind} file {name!r} is not in the biloc_core package (expected at {path}); "
            "reinstall the package or pass a model path"
        )
    return path


def default_model_path(kind: str = "deploy") -> str:
    """Path of the default model's ``kind`` file: "deploy" (the packed deploy file, the default) or "model".

    Looks in the ament index first (``share/biloc_ros/models``), then in the package data.

    Raises:
        ModelFileError: ``kind`` is unknown or neither place holds the file.
    """
    found = _from_ament(_file_name(kind))
    return found if found is not None else package_data_path(kind)


def _file_name(kind: str) -> str:
    try:
        return _KINDS[kind]
    except KeyError:
        raise ModelFileError(f"unknown default-model file kind {kind!r}; expected one of {sorted(_KINDS)}") from None

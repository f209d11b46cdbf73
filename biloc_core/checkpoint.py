"""Training checkpoints: one safetensors file with the model, optimizer, scheduler and RNG states (no pickle).

Layout of a checkpoint file (``format = "biloc-checkpoint/1"`` in the metadata):

- tensors ``model/<name>``: the model's state dict; ``aux/<name>``: training-only modules (the auxiliary
  objective's projection and variance); ``optim/<param index>/<key>``: optimizer state tensors (AdamW's ``step``,
  ``exp_avg``, ``exp_avg_sq``); ``rng/torch``: the global torch CPU RNG state; ``rng/gen/<name>``: states of named
  ``torch.Generator`` objects; ``rng/cuda/<i>``: CUDA RNG states when CUDA was used; ``extra/<name>``: any other
  tensors.
- metadata (all strings, JSON): ``config`` (the run's :class:`~biloc_core.config.RunConfig` as a dict),
  ``model`` (a :class:`~biloc_core.modelfile.ModelInfo` dict: what rebuilds the model), ``optim`` (param groups and
  non-tensor state), ``scheduler``, ``rng`` (NumPy generator and Python ``random`` states), ``progress`` (epoch,
  step, ...), ``git``.

Writes are atomic: the file is written to a temporary name in the same directory, flushed to disk and moved over
the old one with ``os.replace``, so a run killed mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import json
import os
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from biloc_core import safetensors_io
from biloc_core.errors import ModelFileError

FORMAT = "biloc-checkpoint/1"
CHECKPOINT = "checkpoint.safetensors"  # a run folder's latest checkpoint (written every epoch)
BEST = "best.safetensors"  # a run folder's checkpoint of the lowest validation error


@dataclass
class Checkpoint:
    """Everything a training run needs to continue exactly where it stopped.

    Attributes:
        model: model state dict; aux: training-only modules' state dict; optimizer: a state dict ready for
        ``Optimizer.load_state_dict`` (or None); scheduler: scheduler state; rng: RNG states (see
        :func:`capture_rng` / :func:`restore_rng`); config: run config dict; model_config: model-rebuild dict;
        progress: epoch/step bookkeeping; extra: other tensors; git: commit description.
    """

    model: dict[str, torch.Tensor]
    config: dict[str, Any] = field(default_factory=dict)
    model_config: dict[str, Any] = field(default_factory=dict)
    aux: dict[str, torch.Tensor] = field(default_factory=dict)
    optimizer: dict[str, Any] | None = None
    scheduler: dict[str, Any] = field(default_factory=dict)
    rng: dict[str, Any] = field(default_factory=dict)
    progress: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, torch.Tensor] = field(default_factory=dict)
    git: dict[str, Any] = field(default_factory=dict)


def capture_rng(generators: dict[str, torch.Generator] | None = None, np_rng: np.random.Generator | None = None):
    """RNG states: global torch CPU, named torch generators, a NumPy generator and Python's ``random``."""
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "gen": {}, "python": _py_state_to_json(random.getstate())}
    for name, g in (generators or {}).items():
        state["gen"][name] = g.get_state()
    if np_rng is not None:
        state["numpy"] = np_rng.bit_generator.state
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(
    state: dict[str, Any],
    generators: dict[str, torch.Generator] | None = None,
    np_rng: np.random.Generator | None = None,
) -> None:
    """Put back what :func:`capture_rng` recorded (generators and np_rng are updated in place)."""
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    for name, g in (generators or {}).items():
        if name not in state.get("gen", {}):
            raise ModelFileError(
                f"checkpoint has no RNG state for generator {name!r}; has {sorted(state.get('gen', {}))}"
            )
        g.set_state(state["gen"][name])
    if np_rng is not None:
        if "numpy" not in state:
            raise ModelFileError("checkpoint has no NumPy RNG state")
        np_rng.bit_generator.state = state["numpy"]
    if "python" in state:
        random.setstate(_py_state_from_json(state["python"]))
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike, ckpt: Checkpoint) -> None:
    """Write ``ckpt`` atomically to ``path`` (safetensors)."""
    tensors: dict[str, torch.Tensor] = {}
    for prefix, sd in (("model", ckpt.model), ("aux", ckpt.aux), ("extra", ckpt.extra)):
        for k, v in sd.items():
            tensors[f"{prefix}/{k}"] = _plain(v)
    optim_meta: dict[str, Any] | None = None
    if ckpt.optimizer is not None:
        scalars: dict[str, dict[str, Any]] = {}
        for idx, st in ckpt.optimizer["state"].items():
            for key, val in st.items():
                if isinstance(val, torch.Tensor):
                    tensors[f"optim/{idx}/{key}"] = _plain(val)
                else:
                    scalars.setdefault(str(idx), {})[key] = val
        optim_meta = {
            "param_groups": ckpt.optimizer["param_groups"],
            "scalars": scalars,
            "indices": [int(i) for i in ckpt.optimizer["state"]],
        }
    rng_meta: dict[str, Any] = {}
    for key, val in ckpt.rng.items():
        if key == "torch":
            tensors["rng/torch"] = _plain(val)
        elif key == "gen":
            for name, g in val.items():
                tensors[f"rng/gen/{name}"] = _plain(g)
        elif key == "cuda":
            for i, g in enumerate(val):
                tensors[f"rng/cuda/{i}"] = _plain(g)
        else:
            rng_meta[key] = val
    metadata = {
        "format": FORMAT,
        "config": json.dumps(ckpt.config),
        "model": json.dumps(ckpt.model_config),
        "optim": json.dumps(optim_meta),
        "scheduler": json.dumps(ckpt.scheduler),
        "rng": json.dumps(rng_meta),
        "progress": json.dumps(ckpt.progress),
        "git": json.dumps(ckpt.git),
    }
    safetensors_io.write_file(path, tensors, metadata)


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The decoded JSON metadata of a checkpoint, without reading its tensors."""
    meta = safetensors_io.read_metadata(path, FORMAT, "checkpoint")
    return {k: (safetensors_io.json_entry(meta, k, path) if k != "format" else v) for k, v in meta.items()}


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint` (safetensors only; nothing is unpickled)."""
    meta = read_metadata(path)
    tensors = safetensors_io.read_tensors(path)
    model, aux, extra = {}, {}, {}
    opt_tensors: dict[int, dict[str, Any]] = {}
    rng: dict[str, Any] = dict(meta.get("rng") or {})
    gens: dict[str, torch.Tensor] = {}
    cuda: dict[int, torch.Tensor] = {}
    for key, val in tensors.items():
        head, _, rest = key.partition("/")
        if head == "model":
            model[rest] = val
        elif head == "aux":
            aux[rest] = val
        elif head == "extra":
            extra[rest] = val
        elif head == "optim":
            idx, _, name = rest.partition("/")
            opt_tensors.setdefault(int(idx), {})[name] = val
        elif key == "rng/torch":
            rng["torch"] = val
        elif key.startswith("rng/gen/"):
            gens[key[len("rng/gen/") :]] = val
        elif key.startswith("rng/cuda/"):
            cuda[int(key[len("rng/cuda/") :])] = val
        else:
            raise ModelFileError(f"{os.fspath(path)!r}: unexpected tensor {key!r}")
    rng["gen"] = gens
    if cuda:
        rng["cuda"] = [cuda[i] for i in sorted(cuda)]
    optimizer = None
    om = meta.get("optim")
    if om is not None:
        state: dict[int, dict[str, Any]] = {}
        for idx in om["indices"]:
            st = dict(opt_tensors.get(idx, {}))
            st.update(om["scalars"].get(str(idx), {}))
            state[idx] = st
        groups = []
        for g in om["param_groups"]:
            g = dict(g)
            if isinstance(g.get("betas"), list):
                g["betas"] = tuple(g["betas"])
            groups.append(g)
        optimizer = {"state": state, "param_groups": groups}
    return Checkpoint(
        model=model,
        config=meta.get("config") or {},
        model_config=meta.get("model") or {},
        aux=aux,
        optimizer=optimizer,
        scheduler=meta.get("scheduler") or {},
        rng=rng,
        progress=meta.get("progress") or {},
        extra=extra,
        git=meta.get("git") or {},
    )


def _plain(t: torch.Tensor) -> torch.Tensor:
    """A contiguous CPU copy that shares storage with nothing (safetensors refuses shared storage)."""
    return t.detach().to("cpu").contiguous().clone()


def _py_state_to_json(state: tuple) -> list:
    version, internal, gauss = state
    return [version, list(internal), gauss]


def _py_state_from_json(state: list) -> tuple:
    version, internal, gauss = state
    return (version, tuple(internal), gauss)

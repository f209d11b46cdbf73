"""The papers' train/test splits (DiffLoc, SGLoc, LightLoc, BiLoc) as named presets.

Source: ``shared/reference/diffloc-framework.md`` (read from DiffLoc's code). NCLT sequences are named by date,
Oxford Radar RobotCar sequences by their start time.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from biloc_core.errors import ConfigError

SPLITS: dict[str, dict[str, tuple[str, ...]]] = {
    "nclt": {
        "train": ("2012-01-22", "2012-02-02", "2012-02-18", "2012-05-11"),
        "test": ("2012-02-12", "2012-02-19", "2012-03-31", "2012-05-26"),
    },
    "oxford": {
        "train": ("2019-01-11-14-02-26", "2019-01-14-12-05-52", "2019-01-14-14-48-55", "2019-01-18-15-20-12"),
        "test": ("2019-01-15-13-06-37", "2019-01-17-13-26-39", "2019-01-17-14-03-00", "2019-01-18-14-14-42"),
    },
}
SPLIT_NAMES = ("train", "test", "all")


def split_sequences(dataset: str, split: str) -> tuple[str, ...]:
    """Sequence names of a preset split; ``all`` is train then test.

    Raises:
        ConfigError: unknown dataset or split name.
    """
    if dataset not in SPLITS:
        raise ConfigError(f"unknown dataset {dataset!r}; known: {sorted(SPLITS)}")
    if split not in SPLIT_NAMES:
        raise ConfigError(f"unknown split {split!r}; known: {list(SPLIT_NAMES)}")
    if split == "all":
        return SPLITS[dataset]["train"] + SPLITS[dataset]["test"]
    return SPLITS[dataset][split]


def resolve_sequences(dataset: str, names: Iterable[str] | None, splits: Iterable[str] | None) -> list[str]:
    """Explicit names plus the members of the named splits, in order, without duplicates.

    Raises:
        ConfigError: nothing selected, or an unknown split.
    """
    out: list[str] = []
    for name in list(names or []) + [s for sp in (splits or []) for s in split_sequences(dataset, sp)]:
        if name not in out:
            out.append(name)
    if not out:
        raise ConfigError(f"no {dataset} sequence selected: give sequence names or a split ({list(SPLIT_NAMES)})")
    return out


def split_of(dataset: str, name: str) -> str | None:
    """'train' or 'test' when ``name`` belongs to a preset split of ``dataset``, else None."""
    for split, members in SPLITS.get(dataset, {}).items():
        if name in members:
            return split
    return None


def write_splits_file(out_dir: str | Path, dataset: str, bag_names: Iterable[str]) -> Path:
    """Write (or extend) ``out_dir/splits.yaml``: ``{dataset, train: [...], test: [...], other: [...]}``.

    Bag names are folder names relative to the file. Names already listed by an earlier run are kept, so several
    ``biloc convert`` runs into one folder accumulate.
    """
    import yaml

    path = Path(out_dir) / "splits.yaml"
    lists: dict[str, list[str]] = {"train": [], "test": [], "other": []}
    if path.is_file():
        old = yaml.safe_load(path.read_text()) or {}
        if not isinstance(old, dict):
            raise ConfigError(f"{path} is not a mapping; expected keys dataset, train, test, other")
        if old.get("dataset") not in (None, dataset):
            raise ConfigError(f"{path} describes dataset {old.get('dataset')!r}; refusing to mix in {dataset!r} bags")
        for key in lists:
            if isinstance(old.get(key), list):
                lists[key] = [str(v) for v in old[key]]
    for name in bag_names:
        key = split_of(dataset, name) or "other"
        if name not in lists[key]:
            lists[key].append(name)
    data = {"dataset": dataset, **{k: sorted(v) for k, v in lists.items()}}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path

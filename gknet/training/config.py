"""The configuration of a training run: :class:`TrainConfig` (every setting, checked), the presets'
defaults, config files (:func:`load_config`) and the k-fold keys a config asks for (:func:`fold_keys`).

:mod:`gknet.training.run` runs a configuration; nothing here touches a model.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from gkdata.presets import DATASET_PRESETS, preset_name_for_source

__all__ = [
    "CONFIG_CAP",
    "TrainConfig",
    "TrainingError",
    "PRESET_DEFAULTS",
    "check_schedule",
    "load_config",
    "fold_keys",
    "split_file_settings",
    "split_line",
    "check_types",
]


#: the size cap of a ``--config`` file or a recipe file, bytes (a real one is under 2 KB)
CONFIG_CAP = 1 * 2**20

#: where a setting that overrides a recipe's came from (``TrainConfig.overrides``)
OVERRIDE_SOURCES = ("command line", "config file")


class TrainingError(Exception):
    """Training cannot go on (NaN loss, incompatible resume, unusable store or output folder).

    ``kind`` says which, for a caller that decides on it: ``"non_finite"`` (the loss became NaN or
    inf; the last good state is kept), else ``"stopped"``."""

    def __init__(self, message: str, *, kind: str = "stopped") -> None:
        super().__init__(message)
        self.kind = kind


#: Per preset, the defaults of the settings left unset (None). Schedules: the paper, "Deep Network
#: Architecture and Training": Cornell 20 epochs, lr / 10 at epochs 10 and 15; AJD 30 epochs, / 10
#: at 20 and 25. Sizes and classes: the paper's "Cornell Dataset" / "Jacquard Dataset" sections;
#: max grasps: the release's (32 Cornell, 128 AJD). Classes and input size: gkdata.presets (one table).
PRESET_DEFAULTS: dict[str, dict[str, Any]] = {
    name: {
        "num_classes": DATASET_PRESETS[name].num_classes,
        "input_size": DATASET_PRESETS[name].input_size,
        **d,
    }
    for name, d in {
        "cornell": {"max_grasps": 32, "epochs": 20, "lr_steps": [10, 15]},
        "ajd": {"max_grasps": 128, "epochs": 30, "lr_steps": [20, 25]},
    }.items()
}


@dataclass
class TrainConfig:
    """Everything a training run depends on (``gknet train --help`` explains each).

    ``preset`` (cornell / ajd) comes from the store's source when not given, and sets the default
    ``num_classes``, ``input_size``, ``max_grasps``, ``epochs`` and ``lr_steps``
    (:data:`PRESET_DEFAULTS`); decoder thresholds for validation are the preset's
    (:data:`gknet.decode.PRESETS`).

    ``init_layout``: the key layout of ``init`` by name (:data:`gknet.models.init_layouts.LAYOUTS`;
    None: recognised from the file). ``color_aug``: the release's colour augmentation
    (:class:`gknet.data.ColorOptions`), ``color_aug_depth``: applied to the depth channel too, as
    the release does. ``recipe``: the recipe the settings started from (:mod:`gknet.training.recipes`),
    ``overrides``: setting -> ``"command line"`` / ``"config file"`` for each that replaced the recipe's.
    ``split_file``: a split given in a file (:func:`gkdata.splits.read_split_file`'s record: path,
    sha256, form and lists); its parts replace ``train_split`` / ``val_split`` (and, for a fold
    file, the hashed folds: ``folds`` is its fold count, ``fold`` the one held out).
    """

    store: str = ""
    out: str = "runs/gknet"
    arch: str = "dla34"
    width: float | None = None
    non_local: bool = True
    preset: str | None = None
    num_classes: int | None = None
    input_size: int | None = None
    max_grasps: int | None = None
    radius: str = "corrected"
    epochs: int | None = None
    lr: float = 1.25e-4
    lr_steps: list[int] | None = None
    batch_size: int = 8
    device: str = "auto"
    amp: bool = False
    workers: int = 0
    seed: int = 0
    augment: bool = True
    aug_scale: list[float] = field(default_factory=lambda: [0.6, 1.3])
    aug_shift: float = 0.25
    aug_rotate: float = 0.0
    aug_flip: float = 0.0
    init: str | None = None
    init_partial: bool = False
    init_layout: str | None = None
    color_aug: bool = False
    color_aug_depth: bool = True
    save_every: int = 0
    val_every: int = 1
    val_batch_size: int = 4
    depth_array: str = "depth"
    train_split: str = "train"
    val_split: str = "val"
    image_wise_split: bool = False
    folds: int = 0
    fold: int = 0
    fold_mode: str = "image"
    recipe: str | None = None
    overrides: dict[str, str] = field(default_factory=dict)
    split_file: dict[str, Any] | None = None

    def resolved(self, source: str) -> TrainConfig:
        """A copy with the preset and its defaults filled in from the store's ``source``."""
        preset = self.preset or preset_name_for_source(source)
        if preset not in PRESET_DEFAULTS:
            raise ValueError(f"preset must be cornell or ajd, got {preset!r}")
        d = PRESET_DEFAULTS[preset]
        if self.num_classes is not None and self.num_classes != d["num_classes"]:
            raise ValueError(
                f"num_classes {self.num_classes} does not fit the {preset} preset (the store's, or the one "
                f"asked), whose decoder takes {d['num_classes']} orientation classes; give "
                f"{d['num_classes']} or leave it unset"
            )
        return replace(
            self,
            preset=preset,
            num_classes=self.num_classes or d["num_classes"],
            input_size=self.input_size or d["input_size"],
            max_grasps=self.max_grasps or d["max_grasps"],
            epochs=self.epochs or d["epochs"],
            lr_steps=list(d["lr_steps"] if self.lr_steps is None else self.lr_steps),
        )

    def check(self) -> None:
        if not self.store:
            raise ValueError("a store is needed (--store)")
        if (
            (self.epochs is not None and self.epochs < 1)
            or self.batch_size < 1
            or self.lr <= 0
            or not math.isfinite(self.lr)
        ):
            raise ValueError(
                f"epochs and batch size must be >= 1 and lr > 0 (got {self.epochs}, {self.batch_size}, {self.lr})"
            )
        if self.input_size is not None and self.input_size % 32:
            raise ValueError(f"input size must be a multiple of 32, got {self.input_size}")
        steps = self.lr_steps or []
        if any(s < 1 for s in steps) or sorted(steps) != list(steps):
            raise ValueError(f"lr steps must be increasing epochs >= 1, got {self.lr_steps}")
        if self.preset is not None and self.preset not in PRESET_DEFAULTS:
            raise ValueError(f"preset must be cornell or ajd, got {self.preset!r}")
        if self.num_classes is not None:
            allowed = {p: d["num_classes"] for p, d in PRESET_DEFAULTS.items()}
            want = [allowed[self.preset]] if self.preset else sorted(set(allowed.values()))
            if self.num_classes not in want:
                names = ", ".join(f"{n} ({p})" for p, n in allowed.items())
                raise ValueError(
                    f"num_classes must be the preset's orientation class count, {names}: the decoder's "
                    f"thresholds are the paper's for these; got {self.num_classes}"
                )
        for name in ("train_split", "val_split"):
            if getattr(self, name) not in ("train", "val", "test", "all"):
                raise ValueError(f"{name} must be train, val, test or all, got {getattr(self, name)!r}")
        if self.folds and (
            self.folds < 2 or not 0 <= self.fold < self.folds or self.fold_mode not in ("image", "object")
        ):
            raise ValueError(
                f"k-fold needs folds >= 2, 0 <= fold < folds and fold_mode image or object "
                f"(got {self.folds}, {self.fold}, {self.fold_mode!r})"
            )
        if self.val_split == "test":
            raise ValueError(
                "val_split 'test' would select checkpoints on the test split; use val (or all for overfit checks)"
            )
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        for name, low in (
            ("val_every", 1),
            ("val_batch_size", 1),
            ("save_every", 0),
            ("workers", 0),
            ("seed", 0),
        ):
            if getattr(self, name) < low:
                raise ValueError(f"{name} must be >= {low}, got {getattr(self, name)}")
        if len(self.aug_scale) != 2 or not 0 < self.aug_scale[0] <= self.aug_scale[1]:
            raise ValueError(f"aug_scale must be [low, high] with 0 < low <= high, got {self.aug_scale}")
        if not (self.aug_shift >= 0 and 0 <= self.aug_flip <= 1 and self.aug_rotate >= 0):
            raise ValueError(
                f"aug_shift and aug_rotate must be >= 0 and aug_flip in [0, 1] "
                f"(got {self.aug_shift}, {self.aug_rotate}, {self.aug_flip})"
            )
        if self.depth_array not in ("depth", "stereo_depth"):
            raise ValueError(f"depth_array must be depth or stereo_depth, got {self.depth_array!r}")
        from gkdata.render import RenderSettings
        from gknet.models import ARCHS

        if self.arch not in ARCHS:
            raise ValueError(f"unknown arch {self.arch!r}; known: {', '.join(ARCHS)}")
        RenderSettings((32, 32), 1, 4, self.radius)  # raises ValueError naming a bad radius rule
        if self.init_layout is not None:
            from gknet.models.init_layouts import LAYOUTS

            if self.init_layout not in LAYOUTS:
                raise ValueError(f"unknown init_layout {self.init_layout!r}; known: {', '.join(LAYOUTS)}")
        if self.split_file is not None:
            _check_split_record(self.split_file, self.folds, self.fold)
        bad = {k: v for k, v in self.overrides.items() if v not in OVERRIDE_SOURCES}
        if bad:
            raise ValueError(
                f"overrides must map settings to one of {', '.join(OVERRIDE_SOURCES)}, got {bad}"
            )


# the types a config file may give each TrainConfig field (ints are accepted where floats are)
_FIELD_TYPES: dict[str, tuple[type, ...]] = {
    "str": (str,),
    "int": (int,),
    "float": (int, float),
    "bool": (bool,),
    "float | None": (int, float, type(None)),
    "int | None": (int, type(None)),
    "str | None": (str, type(None)),
    "list[int]": (list,),
    "list[float]": (list,),
    "list[int] | None": (list, type(None)),
    "dict[str, str]": (dict,),
    "dict[str, Any] | None": (dict, type(None)),
}


#: settings whose null means the preset's default (:data:`PRESET_DEFAULTS`)
_PRESET_FIELDS = frozenset({"epochs", "lr_steps", "num_classes", "input_size", "max_grasps"})


def check_types(data: dict[str, Any], where: str) -> None:
    """ValueError naming ``where`` and the setting when a value of ``data`` (TrainConfig field
    names, as a config or recipe file holds them) has the wrong type for its field."""
    for f in fields(TrainConfig):
        if f.name not in data:
            continue
        v = data[f.name]
        want = _FIELD_TYPES[str(f.type)]
        ok = isinstance(v, want) and not (isinstance(v, bool) and bool not in want)
        if ok and isinstance(v, list):
            elem = (int,) if str(f.type).startswith("list[int]") else (int, float)
            ok = all(isinstance(x, elem) and not isinstance(x, bool) for x in v)
        if not ok:
            hint = " (null: the preset's)" if f.name in _PRESET_FIELDS else ""
            from gkdata.inputs import excerpt

            raise ValueError(
                f"{where}: setting {f.name!r} must be {f.type}{hint}, got {type(v).__name__} {excerpt(v)}"
            )


def _check_split_record(rec: Any, folds: int, fold: int) -> None:
    """The shape of a ``split_file`` record (a config file may carry one from an earlier run)."""
    from gkdata.splits import SPLIT_FILE_FORMS

    lists = (
        [rec.get(p) for p in ("train", "val", "test")] + list(rec.get("folds") or [])
        if isinstance(rec, dict)
        else [0]
    )
    ok = (
        isinstance(rec, dict)
        and rec.get("form") in SPLIT_FILE_FORMS
        and isinstance(rec.get("path"), str)
        and isinstance(rec.get("sha256"), str)
        and all(x is None or (isinstance(x, list) and all(isinstance(k, str) for k in x)) for x in lists)
        and (rec.get("form") != "folds" or isinstance(rec.get("folds"), list))
    )
    if not ok:
        raise ValueError(
            "split_file must be a split file's record (path, sha256, form, train / val / test or folds); "
            "give the file with --split-file"
        )
    n = len(rec["folds"]) if rec["form"] == "folds" else 0
    if folds != n or (n and not 0 <= fold < n):
        raise ValueError(
            f"split file {rec['path']}: "
            + (
                f"holds {n} folds, so folds must be {n} and fold 0 .. {n - 1} (got {folds}, {fold})"
                if n
                else f"gives train / val / test parts, not folds; --folds must not be given (got {folds})"
            )
        )


def _keys_and_objects(store: str) -> list[tuple[str, str | None]]:
    from gkdata.store import open_store

    s = open_store(store)
    try:
        objs = [(k, s.object_id(k)) for k in s.keys]
    finally:
        s.close()
    return [(k, None if o is None else str(o)) for k, o in objs]


def _split_file_parts(c: dict[str, Any], objs: list[tuple[str, str | None]]) -> dict[str, list[str]]:
    from gkdata.splits import split_file_parts

    rec = c["split_file"]
    return split_file_parts(
        rec,
        objs,
        fold=int(c["fold"]) if rec["form"] == "folds" else None,
        object_wise=c["fold_mode"] == "object",
    )


def fold_keys(cfg: TrainConfig | dict[str, Any], part: str) -> list[str]:
    """The keys of ``part`` (train / val / test) of the split a config asks for: its split file's
    (:func:`gkdata.splits.split_file_parts`), else its k-fold split's
    (:func:`gkdata.splits.kfold_split`; Cornell's image-wise or object-wise protocol)."""
    from gkdata.splits import kfold_keys

    c = asdict(cfg) if isinstance(cfg, TrainConfig) else cfg
    objs = _keys_and_objects(c["store"])
    if c.get("split_file"):
        return _split_file_parts(c, objs)[part]
    return kfold_keys(objs, int(c["folds"]), int(c["fold"]), object_wise=c["fold_mode"] == "object")[part]


def split_file_settings(path: str, store: str, given: dict[str, Any]) -> dict[str, Any]:
    """The settings a ``--split-file`` sets on ``store``: ``split_file`` (the checked record), and
    ``folds`` / ``fold`` (a fold file), ``image_wise_split`` and ``fold_mode`` as the file's parts
    are (:func:`gkdata.splits.split_kind`: object-wise only when they are). ``given``: the other
    settings (``folds``, ``fold``, ``fold_mode``, ``image_wise_split`` as asked).

    Raises:
        SplitFileError (a ValueError): the file cannot be used on the store, or does not fit the
            folds / mode asked.
    """
    from gkdata.splits import SplitFileError, read_split_file, split_file_parts, split_kind

    objs = _keys_and_objects(store)
    rec = read_split_file(path, [k for k, _ in objs], store)
    objects = dict(objs)
    out: dict[str, Any] = {"split_file": rec}
    if rec["form"] == "folds":
        n = len(rec["folds"])
        if given.get("folds") not in (None, 0, n):
            raise SplitFileError(f"{path}: holds {n} folds, --folds {given['folds']} asked", kind="form")
        fold = int(given.get("fold") or 0)
        if not 0 <= fold < n:
            raise SplitFileError(
                f"{path}: holds {n} folds; --fold must be 0 .. {n - 1}, got {fold}", kind="form"
            )
        out.update(folds=n, fold=fold)
        kind = split_kind(rec["folds"], objects)
        want = given.get("fold_mode")
    else:
        if given.get("folds"):
            raise SplitFileError(
                f"{path}: gives train / val / test parts, not folds; leave --folds out", kind="form"
            )
        out.update(folds=0, fold=0)
        p = split_file_parts(rec, objs)
        if not p["train"]:
            raise SplitFileError(f"{path}: leaves no key to train on", kind="empty")
        kind = split_kind([p["train"], p["val"], p["test"]], objects)
        want = (
            None
            if given.get("image_wise_split") is None
            else ("image" if given["image_wise_split"] else "object")
        )
    if want == "object" and kind == "image":
        raise SplitFileError(
            f"{path}: its parts are not object-wise (an object in two parts, a key without an object id, or "
            "one image per object); leave the object mode out",
            kind="form",
        )
    out.update(image_wise_split=kind == "image", fold_mode=kind)
    return out


def split_line(cfg: TrainConfig | dict[str, Any]) -> str | None:
    """``split: FILE (train 80 / val 9 / test 10)`` for a config with a split file (image- or
    object-wise as the parts are), else None."""
    from gkdata.splits import describe_split

    c = asdict(cfg) if isinstance(cfg, TrainConfig) else cfg
    rec = c.get("split_file")
    if not rec:
        return None
    parts = _split_file_parts(c, _keys_and_objects(c["store"]))
    fold = int(c["fold"]) if rec["form"] == "folds" else None
    kind = "image-wise" if c.get("image_wise_split") else "object-wise"
    return f"{describe_split(rec, parts, fold)}, {kind}"


def check_schedule(cfg: TrainConfig, source: str) -> None:
    """Refuse ``lr_steps`` outside the epochs: every drop must come after an epoch of the run,
    ``1 <= step <= epochs`` (the epochs given, else the preset's for the store's ``source``).

    Called for lr steps the user gives (``--lr-steps``, a ``--config`` file); a recipe's or the
    preset's own steps belong to that protocol's epochs.

    Raises:
        ValueError: naming the steps and the epochs.
    """
    r = cfg.resolved(source)
    epochs = int(r.epochs or 0)
    outside = [s for s in (cfg.lr_steps or []) if not 1 <= s <= epochs]
    if outside:
        raise ValueError(
            f"lr_steps {cfg.lr_steps} must lie inside the {epochs} epochs (each from 1 to {epochs}); "
            f"{'step' if len(outside) == 1 else 'steps'} {', '.join(map(str, outside))} would never be reached"
        )


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A config file (JSON, or TOML by its ``.toml`` suffix) -> a dict of :class:`TrainConfig` fields,
    read through :func:`gkdata.inputs.read_text` (at most ``CONFIG_CAP`` bytes, a regular file).

    Raises ValueError naming the file and the unknown key or bad value."""
    from gkdata.inputs import read_text

    p = Path(path)
    text = read_text(p, CONFIG_CAP, what="config file")  # InputError is a ValueError naming the file
    try:
        if p.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except Exception as exc:
        raise ValueError(f"{p}: not valid {'TOML' if p.suffix == '.toml' else 'JSON'} ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: the config must be an object of settings")
    names = {f.name for f in fields(TrainConfig)}
    for k in data:
        if k not in names:
            raise ValueError(f"{p}: unknown setting {k!r}; known: {', '.join(sorted(names))}")
    check_types(data, str(p))
    return data

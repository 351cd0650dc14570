"""Recipes: a training protocol as data, one JSON file per recipe in ``gknet/recipes/`` (shipped
with the package; schema ``schemas/recipe.schema.json``).

A recipe holds ``settings`` (:class:`gknet.training.TrainConfig` fields), ``sources`` (setting ->
where its value comes from: a section of the paper or a file of the release) and
``differences`` (what still differs from the release, and why). :func:`compose_settings` layers
them: the dataclass defaults, then the recipe, then a ``--config`` file, then the command line;
the settings that replaced a recipe value are recorded in ``overrides`` (setting -> ``"config
file"`` / ``"command line"``), and the recipe's name in ``recipe``, so ``config.json`` says how
the run was set up.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from .config import CONFIG_CAP, TrainConfig, check_schedule, check_types, load_config, split_file_settings

__all__ = [
    "Recipe",
    "RECIPES",
    "SCRATCH_LR",
    "load_recipe",
    "compose_settings",
    "build_config",
    "scratch_note",
    "RecipeError",
]

#: the recipes shipped with gknet (files ``gknet/recipes/<name>.json``)
RECIPES = ("paper-cornell", "paper-ajd")

#: settings a recipe may not hold (they name this run's files, not a protocol)
_NOT_IN_RECIPES = ("store", "out", "recipe", "overrides")


class RecipeError(ValueError):
    """A recipe that does not exist or does not hold valid settings (the file and field named)."""


@dataclass(frozen=True)
class Recipe:
    """One recipe file: ``settings`` (TrainConfig fields), ``sources`` (setting -> where the value
    comes from) and ``differences`` from the release."""

    name: str
    title: str
    settings: dict[str, Any]
    sources: dict[str, str] = field(default_factory=dict)
    differences: list[str] = field(default_factory=list)
    path: str = ""


def _recipe_text(name: str) -> tuple[str, str]:
    """(text, where) of a shipped recipe by name, or of a recipe file by path."""
    if name in RECIPES:
        ref = resources.files("gknet") / "recipes" / f"{name}.json"
        return ref.read_text(), str(ref)
    p = Path(name)
    if p.suffix == ".json" and p.exists():
        from gkdata.inputs import InputError, read_text

        try:
            return read_text(p, CONFIG_CAP, what="recipe file"), str(p)
        except InputError as exc:
            raise RecipeError(str(exc)) from None
    raise RecipeError(
        f"unknown recipe {name!r}; the recipes are {', '.join(RECIPES)} (or a recipe .json file)"
    )


def load_recipe(name: str) -> Recipe:
    """A shipped recipe by name (:data:`RECIPES`) or a recipe file by path, checked against
    ``schemas/recipe.schema.json`` and every setting against :class:`TrainConfig`'s types.

    Raises:
        RecipeError: no such recipe, not JSON, not a valid recipe (file and field named).
    """
    text, where = _recipe_text(name)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RecipeError(f"{where}: not valid JSON ({exc})") from None
    except RecursionError:
        raise RecipeError(f"{where}: the recipe nests too deeply to read") from None
    from gkdata.schemas import load_schema, validate

    errors = validate(doc, load_schema("recipe"))
    if errors:
        first = errors[0] if len(errors[0]) <= 200 else errors[0][:197] + "..."
        raise RecipeError(f"{where}: not a valid recipe: {first}")
    names = {f.name for f in fields(TrainConfig)}
    settings = doc["settings"]
    for k in settings:
        if k not in names or k in _NOT_IN_RECIPES:
            raise RecipeError(f"{where}: settings.{k}: not a setting a recipe may hold")
    try:
        check_types(settings, where)
    except ValueError as exc:
        raise RecipeError(str(exc)) from None
    return Recipe(
        name=str(doc["name"]),
        title=str(doc["title"]),
        settings=dict(settings),
        sources=dict(doc.get("sources", {})),
        differences=list(doc.get("differences", [])),
        path=where,
    )


def compose_settings(
    *,
    recipe: str | None = None,
    config_file: dict[str, Any] | None = None,
    command_line: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """TrainConfig keyword arguments: the recipe's settings, then ``config_file``'s, then
    ``command_line``'s (only the options actually given: None values are left out); with
    ``recipe`` and ``overrides`` (every setting of the recipe that a later layer replaced, and by
    which) filled in."""
    layers: list[tuple[str, dict[str, Any]]] = [
        ("config file", dict(config_file or {})),
        ("command line", {k: v for k, v in (command_line or {}).items() if v is not None}),
    ]
    settings: dict[str, Any] = {}
    overrides: dict[str, str] = {}
    base: dict[str, Any] = {}
    name = None
    if recipe is not None:
        r = load_recipe(recipe)
        base, name = r.settings, r.name
        settings.update(base)
    elif layers[0][1].get("recipe"):  # a config file written by an earlier run names its recipe
        name = layers[0][1]["recipe"]
    for source, layer in layers:
        for k, v in layer.items():
            if k in ("recipe", "overrides"):
                continue
            settings[k] = v
            if k in base:
                overrides[k] = source
    settings["recipe"] = name
    settings["overrides"] = overrides
    return settings


#: the Adam learning rate our from-scratch runs train at (``benchmarks/bench_train_synth.py``;
#: the demo's short run uses 3e-3): 1.25e-4, the paper's, fine-tunes from starting weights
SCRATCH_LR = 1e-3


def scratch_note(cfg: TrainConfig) -> str | None:
    """One line for a run that takes a recipe's learning rate without starting weights (no
    ``init``): the paper's lr assumes them; None otherwise (another lr given, or ``--init``)."""
    if cfg.recipe is None or cfg.init is not None or "lr" in cfg.overrides:
        return None
    try:
        recipe_lr = load_recipe(cfg.recipe).settings.get("lr")
    except RecipeError:
        return None
    if recipe_lr is None or cfg.lr != recipe_lr:
        return None
    return (
        f"note: recipe {cfg.recipe}'s lr {_sci(cfg.lr)} is the paper's for starting weights (ImageNet / "
        f"CenterNet COCO, given with --init); without them, --lr {_sci(SCRATCH_LR)} trains from scratch"
    )


def _sci(x: float) -> str:
    """``x`` as the paper writes a learning rate: 1.25e-4, 1e-3."""
    mantissa, exponent = f"{x:e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"


def build_config(
    store: str,
    *,
    recipe: str | None = None,
    config_path: str | None = None,
    command_line: dict[str, Any] | None = None,
    split_file: str | None = None,
) -> TrainConfig:
    """The checked :class:`TrainConfig` of a ``gknet train`` (or ``gknet cv``) call: the defaults,
    then ``recipe``, then the ``config_path`` file, then ``command_line`` (its None values are
    options not given), on ``store``; ``split_file``: the split given in that file
    (:func:`gknet.training.config.split_file_settings`, checked against the store). Raises
    ValueError (RecipeError for the recipe, SplitFileError for the split file) naming the file,
    the setting and the value that cannot be used."""
    file_settings = load_config(config_path) if config_path else {}
    settings = compose_settings(recipe=recipe, config_file=file_settings, command_line=command_line)
    settings["store"] = store
    if split_file is not None:
        settings.update(split_file_settings(split_file, store, settings))
    elif settings.get("split_file"):  # a config file of an earlier run: its record, checked on this store
        from gkdata.splits import check_split_record

        keys = _store_keys_or_none(store)
        if keys is not None:
            check_split_record(settings["split_file"], keys, store)
    known = {f.name for f in fields(TrainConfig)}
    try:
        cfg = TrainConfig(**{k: v for k, v in settings.items() if k in known})
    except TypeError as exc:
        raise ValueError(str(exc)) from exc
    cfg.check()
    source = _source_or_none(store)
    if source is not None:  # the bounds that need the store's preset (an unreadable store: train says so)
        cfg.resolved(source)  # num_classes must be the preset's
        if "lr_steps" in file_settings or (command_line or {}).get("lr_steps") is not None:
            check_schedule(cfg, source)
    return cfg


def _store_keys_or_none(store: str) -> list[str] | None:
    """The store's keys, or None when it cannot be opened (train says why)."""
    from gkdata.store import StoreError, open_store

    try:
        s = open_store(store)
    except (StoreError, OSError, ValueError):
        return None
    try:
        return list(s.keys)
    finally:
        s.close()


def _source_or_none(store: str) -> str | None:
    """The store's source (cornell, jacquard...), or None when it cannot be opened."""
    from gkdata.store import StoreError, open_store

    try:
        s = open_store(store)
    except (StoreError, OSError, ValueError):
        return None
    try:
        return str(s.source)
    finally:
        s.close()

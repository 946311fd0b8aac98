"""The run record (the JSON part of a checkpoint), checked before use.

A checkpoint may come from another model, another clnerf or a hand edit.
:func:`check_run_record` checks every field a command reads, for type and
range, so that a bad one is a :class:`DataError` naming it
(``<file>: run.train_config.lr: expected a number > 0, got -1``) rather than
a crash or a silent misreading later.

Fields missing from ``train_config`` and ``model_config`` take their
defaults (an older clnerf may not have written a newer option), except where
a run written before the option existed meant something else
(TRAIN_CONFIG_BEFORE); unknown ones are refused (a newer clnerf may have
given them a meaning this one would ignore).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing

from ..data.lens import COEFFICIENTS, LENS_MODELS, PINHOLE
from ..errors import DataError
from ..models import MODELS
from ..stages.loss import LOSS_DEFINES
from .step import DECAY_CHOICES, SWITCH_CHOICES, TrainConfig

DTYPES = ("float32", "float64")
SCENE_KINDS = ("auto", "bounded", "unbounded")
MAX_SEED = 2**64 - 1  # Philox keys and numpy generators take 64-bit seeds


# -- checks: callables (value, where) raising DataError ----------------------


def _fail(where: str, expected: str, value):
    raise DataError(f"{where}: expected {expected}, got {value!r}")


def integer(low: int, high: int | None = None):
    """An int in [low, high] (JSON has no other integers)."""
    expected = f"an integer >= {low}" if high is None else f"an integer in [{low}, {high}]"

    def check(value, where):
        if (isinstance(value, bool) or not isinstance(value, int) or value < low
                or (high is not None and value > high)):
            _fail(where, expected, value)
    return check


def number(expected: str = "a finite number", holds=lambda value: True):
    """A finite number for which ``holds(value)``; ``expected`` says which."""
    def check(value, where):
        if (isinstance(value, bool) or not isinstance(value, (int, float))
                or not math.isfinite(value) or not holds(value)):
            _fail(where, expected, value)
    return check


def one_of(choices):
    """A value in ``choices`` (read when checking, so models registered later count)."""
    def check(value, where):
        if value not in choices:
            _fail(where, f"one of {sorted(choices)}", value)
    return check


def vector(length: int, element):
    """A list of ``length`` values, each passing ``element``."""
    def check(value, where):
        if not isinstance(value, list) or len(value) != length:
            _fail(where, f"a list of {length} numbers", value)
        for index, item in enumerate(value):
            element(item, f"{where}[{index}]")
    return check


def numbers(element):
    """A list of any length, each value passing ``element``."""
    def check(value, where):
        if not isinstance(value, list):
            _fail(where, "a list of numbers", value)
        for index, item in enumerate(value):
            element(item, f"{where}[{index}]")
    return check


def optional(inner):
    """None, or a value passing ``inner``."""
    def check(value, where):
        if value is not None:
            inner(value, where)
    return check


def boolean(value, where):
    if not isinstance(value, bool):
        _fail(where, "true or false", value)


def text(value, where):
    if not isinstance(value, str):
        _fail(where, "a string", value)


def an_object(value, where):
    if not isinstance(value, dict):
        _fail(where, "an object", value)


def fields(rules: dict):
    """An object holding every field in ``rules``, each passing its check
    (other fields are not looked at)."""
    def check(value, where):
        an_object(value, where)
        for key, rule in rules.items():
            if key not in value:
                raise DataError(f"{where}: missing field '{key}'")
            rule(value[key], f"{where}.{key}")
    return check


# -- the record --------------------------------------------------------------

FINITE = number()
POSITIVE = number("a number > 0", lambda value: value > 0)
NON_NEGATIVE = number("a number >= 0", lambda value: value >= 0)
COLOUR = vector(3, number("a number in [0, 1]", lambda value: 0 <= value <= 1))
TRAIN_CONFIG_RULES = {  # one per TrainConfig field (tests/test_bad_input.py checks)
    "model": one_of(MODELS),
    "model_config": an_object,  # its fields: model_config_from
    "batch_rays": integer(1),
    "n_samples": integer(1),
    "loss": one_of(LOSS_DEFINES),
    "lr": POSITIVE,
    "lr_final": POSITIVE,
    "decay": one_of(DECAY_CHOICES),
    "decay_steps": integer(1),
    "warmup_steps": integer(0),
    "adam_eps": POSITIVE,
    "adam_beta2": number("a number in [0, 1)", lambda value: 0 <= value < 1),
    "grid_resolution": integer(0),
    "grid_update_every": integer(1),
    "march_steps_per_diagonal": integer(1),
    "scene": one_of(SCENE_KINDS),
    "appearance": one_of(SWITCH_CHOICES),
    "random_background": one_of(SWITCH_CHOICES),
    "distortion": NON_NEGATIVE,
    "cut_transmittance": number("a number in [0, 1)", lambda value: 0 <= value < 1),
    "target_samples": integer(0),
    "max_batch_rays": integer(1),
    "seed": integer(0, MAX_SEED),
    "dtype": one_of(DTYPES),
}
# what a run record written before an option existed means by its absence
TRAIN_CONFIG_BEFORE = {"appearance": "off",  # no colour transforms
                       "decay": "steps",  # over decay_steps
                       "random_background": "off",  # the data's background
                       "distortion": 0.0,  # no distortion loss
                       "cut_transmittance": 0.0}  # every marched sample trained
CAMERA_RULES = {"up": vector(3, FINITE), "centre": vector(3, FINITE), "radius": POSITIVE,
                "elevation_deg": number("a number in [-90, 90]", lambda value: abs(value) <= 90),
                "intrinsics": vector(4, FINITE), "height": integer(1), "width": integer(1),
                "lens": one_of(LENS_MODELS), "distortion": numbers(FINITE)}
# what a run record written before lens support means: a pinhole camera
CAMERA_DEFAULTS = {"lens": PINHOLE, "distortion": []}
SCENE_RULES = {"aabb": vector(6, FINITE), "near": NON_NEGATIVE, "far": POSITIVE,
               "contraction": boolean,
               "background": COLOUR, "height": integer(1), "width": integer(1),
               "camera": fields(CAMERA_RULES)}
DATA_RULES = {"path": optional(text), "downscale": integer(1), "background": COLOUR}
PROGRESS_RULES = {"step": integer(0), "train_seconds": NON_NEGATIVE, "next_eval_s": POSITIVE,
                  "batch_rays": integer(1), "samples_per_ray": NON_NEGATIVE,
                  "kept_share": number("a number in (0, 1]", lambda value: 0 < value <= 1)}
# what a run record written before a progress field existed means by its absence
PROGRESS_BEFORE = {"kept_share": 1.0}  # no estimate yet: the next cut has room for all


CONFIG_DATA_RULES = {"path": optional(text), "downscale": integer(1), "background": COLOUR}
# the rest of a run record (config.json): allowed in a config file, not used
RECORD_ONLY = ("scene", *PROGRESS_RULES)  # what a run record holds beyond its settings


def config_file_settings(document, source) -> dict:
    """What a config file for ``clnerf train --config`` sets, each field
    checked by the rules of a checkpoint's run record:
    ``{"train_config": {TrainConfig fields}, "data": {path, downscale,
    background}}``, with the model config of either ``model_config`` or
    ``train_config.model_config`` (the former wins) in
    ``train_config["model_config"]``. Any subset of the fields will do; a
    run folder's config.json (a full run record) repeats that run."""
    where = f"{source}"
    an_object(document, where)
    _refuse_unknown(document, ("train_config", "model_config", "data", *RECORD_ONLY), where,
                    "config file")
    stored = document.get("train_config", {})
    an_object(stored, f"{where}: train_config")
    _refuse_unknown(stored, TRAIN_CONFIG_RULES, f"{where}: train_config", "TrainConfig")
    for key, value in stored.items():
        TRAIN_CONFIG_RULES[key](value, f"{where}: train_config.{key}")
    model_config = document.get("model_config", {})
    an_object(model_config, f"{where}: model_config")
    train = {**stored, "model_config": {**stored.get("model_config", {}), **model_config}}
    data = document.get("data", {})
    an_object(data, f"{where}: data")
    for key, rule in CONFIG_DATA_RULES.items():
        if key in data:
            rule(data[key], f"{where}: data.{key}")
    return {"train_config": train, "data": {k: data[k] for k in CONFIG_DATA_RULES if k in data}}


def checked_model_config(model: str, overrides: dict, source):
    """The model's config with ``overrides``, every field checked (DataError)."""
    return _model_config(MODELS[model].config, overrides, f"{source}: model_config", model)


def check_run_record(run, source) -> None:
    """Raise DataError naming the first field of the run record ``run`` (read
    from the file ``source``) that a command could not use as it is."""
    where = f"{source}: run"
    if isinstance(run, dict):
        for key, value in PROGRESS_BEFORE.items():
            run.setdefault(key, value)
    fields(PROGRESS_RULES)(run, where)
    model_config_from(run, train_config_from(run, source), source)
    fields(DATA_RULES)(run.get("data"), f"{where}.data")
    _fill_camera_defaults(run.get("scene"))
    fields(SCENE_RULES)(run.get("scene"), f"{where}.scene")
    _check_scene_ranges(run["scene"], f"{where}.scene")


def train_config_from(run: dict, source) -> TrainConfig:
    """The TrainConfig stored in the run record, every field checked."""
    where = f"{source}: run.train_config"
    stored = run.get("train_config")
    an_object(stored, where)
    _refuse_unknown(stored, TRAIN_CONFIG_RULES, where, "TrainConfig")
    for key, value in stored.items():
        TRAIN_CONFIG_RULES[key](value, f"{where}.{key}")
    return TrainConfig(**{**TRAIN_CONFIG_BEFORE, **stored})


def model_config_from(run: dict, config: TrainConfig, source):
    """The model config stored in the run record, checked against its
    model's config class and against the overrides in ``config``."""
    config_cls = MODELS[config.model].config
    stored = _model_config(config_cls, run.get("model_config"), f"{source}: run.model_config",
                           config.model)
    overridden = _model_config(config_cls, config.model_config,
                               f"{source}: run.train_config.model_config", config.model)
    if stored != overridden:
        differ = sorted(k for k, v in dataclasses.asdict(stored).items()
                        if v != getattr(overridden, k))
        raise DataError(f"{source}: run.model_config disagrees with "
                        f"run.train_config.model_config on {', '.join(differ)}")
    return stored


def _model_config(config_cls, stored, where: str, model: str):
    an_object(stored, where)
    hints = typing.get_type_hints(config_cls)
    _refuse_unknown(stored, hints, where, f"model {model!r}")
    for key, value in stored.items():
        if not _has_type(value, hints[key]):
            _fail(f"{where}.{key}", _type_name(hints[key]), value)
    try:
        return config_cls(**stored)
    except (TypeError, ValueError) as exc:  # the config class's own range checks
        raise DataError(f"{where}: {exc}") from None


def _refuse_unknown(stored: dict, known, where: str, owner: str):
    unknown = sorted(set(stored) - set(known))
    if unknown:
        raise DataError(f"{where}: unknown field(s) {', '.join(unknown)} (a {owner} has "
                        f"{', '.join(sorted(known))}): from another model or clnerf version")


def _has_type(value, hint) -> bool:
    """Whether the JSON ``value`` fits the annotation ``hint`` (int, float,
    str, bool, None, unions of them; a list for a list or tuple)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return any(_has_type(value, option) for option in typing.get_args(hint))
    if hint is float:
        return (isinstance(value, (int, float)) and not isinstance(value, bool)
                and math.isfinite(value))
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is type(None):
        return value is None
    if typing.get_origin(hint) in (list, tuple):
        return isinstance(value, list)
    return isinstance(value, typing.get_origin(hint) or hint)


def _type_name(hint) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("NoneType", "None")


def _fill_camera_defaults(scene):
    """Give a camera record without lens fields (an older clnerf's) their defaults."""
    if isinstance(scene, dict) and isinstance(scene.get("camera"), dict):
        for key, value in CAMERA_DEFAULTS.items():
            scene["camera"].setdefault(key, value)


def _check_scene_ranges(scene: dict, where: str):
    low, high = scene["aabb"][:3], scene["aabb"][3:]
    if not all(a < b for a, b in zip(low, high)):
        _fail(f"{where}.aabb", "[min x, y, z, max x, y, z] with min < max", scene["aabb"])
    if not scene["near"] < scene["far"]:
        _fail(f"{where}.far", f"a number > near ({scene['near']})", scene["far"])
    camera = scene["camera"]
    names = COEFFICIENTS[camera["lens"]]
    if len(camera["distortion"]) != len(names):
        _fail(f"{where}.camera.distortion",
              f"{len(names)} coefficients for the {camera['lens']} lens ({', '.join(names)})"
              if names else "[] for a pinhole lens", camera["distortion"])

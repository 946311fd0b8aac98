"""Settings derived from the data and the device: nothing finer than the
images resolve or the hash table can hold, nothing coarser.

The scale that matters is the pixel footprint, the width one pixel covers at
the scene: ``footprint = distance / focal``, the median over the training
views of the camera's distance to the box centre over its focal length
(pixels). The box then spans ``cells = side / footprint`` pixels (side: its
longest edge), e.g. 104 for NeRF-synthetic lego at 100x100 and 830 at
800x800. Model ngp (a hash grid over the box, or over contracted space whose
foreground, the box, is half of it) takes:

- ``log2_table_size``: 17 up to a resolved level of 256 (tuned on lego
  100x100), one more per doubling above, at most 19 (instant-ngp's); on a
  CPU device at most the size whose table (L 2^T F float32 values) fits in
  the device's global-memory cache, but not below 2^17 (a runtime may report
  a core's L2 there): PoCL reports the last-level cache, 32 MiB on the AMD
  EPYC here, so 2^18 rows (25 MB: the coarse levels are dense and smaller).
  The table's random gathers then hit the cache: on fern the step ran 1.27x
  the samples/s of the 2^19-row table, while lego 800x800 ran 2^18 rows at
  the speed of 2^17 (13.8 and 13.5 steps/s) to 29.94 dB instead of 29.55
  after 4000 steps;
- ``max_resolution`` (finest hash level): what the images resolve, the power
  of two at or above 2 cells (two cells per pixel, the sampling theorem's
  factor), doubled for a contracted scene, within [128, 4096], but at most
  ``2^((T + 3) // 2)``, the finest level instant-ngp pairs with its table
  (2048 for 2^19 rows; 1024 for 2^17): a finer level in a small table is
  mostly hash collisions. 256 for lego 100x100 (the value tuned on it),
  2048 at 800x800 (instant-ngp's) with a 2^19 table, 1024 with 2^17 or
  2^18;
- ``grid_resolution`` (occupancy cells per axis): 64 with a table of up to
  2^18 rows, else 128 (instant-ngp's): its updates evaluate the density on
  every occupied cell (on a contracted scene the grid spans all of space),
  which on two CPU cores cost more than the samples the finer grid prunes:
  on fern 64^3 ran 1.6x the steps/s of 128^3; on lego 800x800 (2^18 rows,
  the updates evaluating the density alone) 1.18x, where 128^3 gave +0.3 dB
  at equal steps (30.23 against 29.94 after 4000), about what 18% more
  steps give there;
- ``march_steps_per_diagonal``: the power of two at or above 4 cells, but
  at most half the finest level, within [512, 1024], so a march step stays
  near a pixel footprint and a finest cell (512 tuned on lego 100x100, 1024
  instant-ngp's sqrt(3)/1024 of its unit cube with its 2048 level);
- ``target_samples`` (samples per step): in proportion to the table's
  rows, so that a step's samples read each row at about ROW_TOUCHES of
  their 8 L cell corners (:func:`samples_per_step`): 2^16 for the 3.1 M
  rows of lego 800x800 and fern (2^18, 1024), 2^15 for the 1.5 M of lego
  100x100 (2^17, 256). Smaller batches learn more per sample (lego
  800x800: 8000 steps of 2^15 samples 29.94 dB, 4000 of 2^16 29.55), but
  every step also pays for Adam over the whole table (4.5 ms of a 2^16
  step's 89 ms there) and its launches. Halving the batch from 2^16:
  at 100x100 (1.5 M rows), 2.0, 0.9 and 0.3 dB higher at 30, 60 and 120 s
  (29.76, 31.32, 31.86 against 27.78, 30.39, 31.61); at 800x800 with 3.1 M
  rows, level at five minutes (30.96 against 30.85 dB on 20 test views,
  5794 against 3510 steps) and 1 dB lower at 120 s in one run (27.0
  against 28.0, but only 1.23x the steps where a settled step takes 0.55x
  the time); with 2^17 rows there (1.6 M), level at five minutes (29.61
  against 29.71). Never below 2^15: 2^14 ran 0.62x the samples/s.

Five minutes of training on two CPU cores with a table within the cache,
against the settings from the footprint alone (2^19 rows, 2048, 128^3):
fern 504x378 23.7 against 22.9 dB, lego 800x800 28.8 against 27.6 dB (the
cap was half the cache then; README). Model tiny (no grid) keeps its own
settings. Whatever a config file or an option sets wins over these, and the
other settings follow what it sets (a table size set by hand bounds the
finest level derived for it).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..models.renderer import SceneBounds

MIN_MAX_RESOLUTION, MAX_MAX_RESOLUTION = 128, 4096
BASE_TABLE_LOG2, BASE_TABLE_RESOLUTION, MAX_TABLE_LOG2 = 17, 256, 19
COARSE_GRID_RESOLUTION, FINE_GRID_RESOLUTION = 64, 128  # occupancy cells per axis
MIN_STEPS, MAX_STEPS = 512, 1024
ROW_TOUCHES = 3  # cell-corner reads of a table row per training step, on average
MIN_TARGET_LOG2, MAX_TARGET_LOG2 = 15, 18  # samples per training step, log2


def pixel_footprint(train, bounds: SceneBounds) -> float:
    """The median width (world units) of a pixel of the training views
    ``train`` (a :class:`clnerf.data.Split`) at the centre of the box."""
    centre = (np.asarray(bounds.aabb[:3]) + np.asarray(bounds.aabb[3:])) / 2
    distance = np.linalg.norm(train.poses[:, :3, 3].astype(np.float64) - centre, axis=1)
    focal = np.asarray(train.intrinsics[:, :2], np.float64).mean(axis=1)
    return float(np.median(distance / focal))


def box_cells(train, bounds: SceneBounds) -> float:
    """How many pixel footprints the box's longest side spans."""
    side = float(np.max(np.subtract(bounds.aabb[3:], bounds.aabb[:3])))
    return side / pixel_footprint(train, bounds)


def power_of_two_at_least(x: float) -> int:
    return 1 << max(0, math.ceil(math.log2(max(x, 1.0))))


def table_cache_bytes(device) -> int | None:
    """The cache the hash table should fit half of on ``device``: its global
    memory cache on a CPU, None (no bound) elsewhere."""
    import pyopencl as cl

    if device is None or not device.type & cl.device_type.CPU:
        return None
    return int(device.global_mem_cache_size) or None


def with_data_defaults(config, overrides: dict, train, bounds: SceneBounds,
                       cache_bytes: int | None = None):
    """``config`` (a TrainConfig) with the data's defaults for the fields
    ``overrides`` (a config file's and the options') leave unset;
    ``cache_bytes`` as :func:`table_cache_bytes` gives it."""
    from .step import TrainConfig

    derived = data_defaults(config.model, train, bounds, cache_bytes,
                            overrides.get("model_config", {}))
    model_config = {**derived.pop("model_config", {}), **overrides.get("model_config", {})}
    return TrainConfig.for_model(config.model, **{**derived, **overrides,
                                                  "model_config": model_config})


def data_defaults(model: str, train, bounds: SceneBounds, cache_bytes: int | None = None,
                  model_overrides: dict | None = None) -> dict:
    """The TrainConfig fields (with ``model_config`` overrides) this data
    asks of ``model`` on a device whose hash table should fit half of
    ``cache_bytes`` (None: no bound); ``model_overrides``, the model fields
    set by hand, are taken as given. See the module docstring. Empty for a
    model without a hash grid."""
    if model != "ngp":
        return {}
    from ..models.ngp import NGPConfig

    given = model_overrides or {}
    model_config = NGPConfig(**given)
    cells = box_cells(train, bounds)
    resolved = power_of_two_at_least(2 * cells) * (2 if bounds.contraction else 1)
    resolved = int(np.clip(resolved, MIN_MAX_RESOLUTION, MAX_MAX_RESOLUTION))
    doublings = max(0, resolved.bit_length() - BASE_TABLE_RESOLUTION.bit_length())
    table = min(BASE_TABLE_LOG2 + doublings, MAX_TABLE_LOG2)
    if cache_bytes:
        row_bytes = model_config.n_levels * model_config.n_features * 4  # float32
        fitting = (cache_bytes // row_bytes).bit_length() - 1
        table = max(BASE_TABLE_LOG2, min(table, fitting))
    table = given.get("log2_table_size", table)
    finest = given.get("max_resolution", min(resolved, 1 << ((table + 3) // 2)))
    steps = int(np.clip(min(power_of_two_at_least(4 * cells), finest // 2),
                        MIN_STEPS, MAX_STEPS))
    rows = dataclasses.replace(model_config, max_resolution=finest,
                               log2_table_size=table).hash_config().n_rows
    return {"model_config": {"max_resolution": finest, "log2_table_size": table},
            "grid_resolution": (COARSE_GRID_RESOLUTION if table < MAX_TABLE_LOG2
                                else FINE_GRID_RESOLUTION),
            "march_steps_per_diagonal": steps,
            "target_samples": samples_per_step(rows, model_config.n_levels)}


def samples_per_step(rows: int, n_levels: int) -> int:
    """The samples a training step aims at (``target_samples``) for a hash
    table of ``rows`` rows over ``n_levels`` levels: the power of two nearest
    to ROW_TOUCHES rows / (8 n_levels), the samples whose cell corners touch
    each row about ROW_TOUCHES times, within 2^MIN_TARGET_LOG2 and
    2^MAX_TARGET_LOG2."""
    wanted = ROW_TOUCHES * rows / (8 * n_levels)
    return 1 << int(np.clip(round(math.log2(wanted)), MIN_TARGET_LOG2, MAX_TARGET_LOG2))

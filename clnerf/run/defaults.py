"""Settings derived from the data: nothing finer than the images resolve,
nothing coarser.

The scale that matters is the pixel footprint, the width one pixel covers at
the scene: ``footprint = distance / focal``, the median over the training
views of the camera's distance to the box centre over its focal length
(pixels). The box then spans ``cells = side / footprint`` pixels (side: its
longest edge), e.g. 104 for NeRF-synthetic lego at 100x100 and 830 at
800x800. Model ngp (a hash grid over the box, or over contracted space whose
foreground, the box, is half of it) takes:

- ``max_resolution`` (finest hash level): the power of two at or above
  2 cells (two cells per pixel, the sampling theorem's factor), doubled for
  a contracted scene, within [128, 4096]: 256 for lego 100x100 (the value
  tuned on it), 2048 at 800x800 (instant-ngp's for NeRF-synthetic);
- ``log2_table_size``: 17 up to a finest level of 256 (tuned on lego
  100x100), one more per doubling above, at most 19 (instant-ngp's);
- ``grid_resolution`` (occupancy cells per axis): 64 up to a finest level
  of 256, else 128 (instant-ngp's);
- ``march_steps_per_diagonal``: the power of two at or above 4 cells
  within [512, 1024], so a march step stays near a pixel footprint (512
  tuned on lego 100x100, 1024 instant-ngp's sqrt(3)/1024 of its unit cube).

Model tiny (no grid) keeps its own settings. Whatever a config file or an
option sets wins over these.
"""

from __future__ import annotations

import math

import numpy as np

from ..models.renderer import SceneBounds

MIN_MAX_RESOLUTION, MAX_MAX_RESOLUTION = 128, 4096
BASE_TABLE_LOG2, BASE_TABLE_RESOLUTION, MAX_TABLE_LOG2 = 17, 256, 19
FINE_GRID_RESOLUTION = 128
MIN_STEPS, MAX_STEPS = 512, 1024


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


def with_data_defaults(config, overrides: dict, train, bounds: SceneBounds):
    """``config`` (a TrainConfig) with the data's defaults for the fields
    ``overrides`` (a config file's and the options') leave unset."""
    from .step import TrainConfig

    derived = data_defaults(config.model, train, bounds)
    model_config = {**derived.pop("model_config", {}), **overrides.get("model_config", {})}
    return TrainConfig.for_model(config.model, **{**derived, **overrides,
                                                  "model_config": model_config})


def data_defaults(model: str, train, bounds: SceneBounds) -> dict:
    """The TrainConfig fields (with ``model_config`` overrides) this data
    asks of ``model``; see the module docstring. Empty for a model
    without a hash grid."""
    if model != "ngp":
        return {}
    cells = box_cells(train, bounds)
    finest = power_of_two_at_least(2 * cells) * (2 if bounds.contraction else 1)
    finest = int(np.clip(finest, MIN_MAX_RESOLUTION, MAX_MAX_RESOLUTION))
    doublings = max(0, finest.bit_length() - BASE_TABLE_RESOLUTION.bit_length())
    steps = int(np.clip(power_of_two_at_least(4 * cells), MIN_STEPS, MAX_STEPS))
    return {"model_config": {"max_resolution": finest,
                             "log2_table_size": min(BASE_TABLE_LOG2 + doublings, MAX_TABLE_LOG2)},
            "grid_resolution": 64 if finest <= BASE_TABLE_RESOLUTION else FINE_GRID_RESOLUTION,
            "march_steps_per_diagonal": steps}

"""A run read back from its checkpoint: the trained field with its occupancy
grid, for ``clnerf eval``, ``render`` and ``--resume``.

What a render needs is all in the checkpoint (parameters, grid densities and
bitfield, the training images' colour transforms, the scene record), so a
loaded model renders the pixels the run rendered.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..models import MODELS
from ..models.renderer import Renderer, SceneBounds
from .checkpoint import load_checkpoint, restore_grid, restore_parameters
from .record import check_run_record, model_config_from, train_config_from
from .step import TrainConfig, make_grid, view_renderer


def read_run_checkpoint(path) -> dict:
    """:func:`load_checkpoint` of a checkpoint file or a run folder, with
    ``"path"`` (for messages) added and its run record checked."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.npz"
    checkpoint = load_checkpoint(path)
    checkpoint["path"] = str(path)
    check_run_record(checkpoint["run"], path)
    return checkpoint


@dataclass
class SavedModel:
    """A trained field and its grid, rebuilt on a device from a checkpoint."""

    path: str  # the checkpoint file
    run: dict  # its run record (clnerf.run.record), checked
    config: TrainConfig
    field: object  # the model's field, parameters loaded
    grid: object | None  # its occupancy grid as trained, None for a model without one
    bounds: SceneBounds
    transforms: np.ndarray | None  # real [N, 12], the images' colour transforms (appearance on)

    @property
    def scene(self) -> dict:
        return self.run["scene"]

    @property
    def background(self) -> np.ndarray:
        return np.asarray(self.scene["background"], np.float32)

    def dataset(self, data, splits, usage: str, allow_outside: bool = False,
                progress: bool = True):
        """The dataset ``data`` (None: the data the run was trained on) with
        the ``splits`` asked for, at the model's resolution and background;
        DataError, with ``usage`` as the hint, when the training data is gone."""
        from ..data import load_dataset

        path = data if data is not None else self.run["data"]["path"]
        if data is None and path is not None and not Path(path).exists():
            raise DataError(f"{path}: the data this run was trained on is not there any more; "
                            f"give the dataset: {usage}")
        scene = self.scene
        return load_dataset(path, background=tuple(scene["background"]),
                            size=(scene["height"], scene["width"]), splits=splits,
                            allow_outside=allow_outside, seed=self.config.seed,
                            progress=progress)

    def renderer(self, near: float | None = None, crop=None) -> Renderer:
        """The view renderer the run evaluated with (with the mean colour
        transform of its training images, appearance on); ``near`` replaces
        the scene's near plane (0 for rays that start inside the box),
        ``crop`` (a box, world units) cuts the rays to it (SceneBounds.crop)."""
        bounds = self.bounds if near is None else replace(self.bounds, near=near)
        if crop is not None:
            bounds = replace(bounds, crop=tuple(float(v) for v in crop))
        return view_renderer(self.field.rt, self.field, bounds, self.config, self.grid,
                             self.transforms)


def load_saved_model(rt, path) -> SavedModel:
    """The model saved in ``path`` (a checkpoint or a run folder), on ``rt``."""
    checkpoint = read_run_checkpoint(path)
    run, source = checkpoint["run"], checkpoint["path"]
    config = train_config_from(run, source)
    model_config = model_config_from(run, config, source)
    dtype = np.dtype(config.dtype)
    field = MODELS[config.model].field(rt, dtype, model_config, seed=config.seed)
    restore_parameters(field, checkpoint["params"], source)
    scene = run["scene"]
    bounds = SceneBounds(tuple(scene["aabb"]), scene["near"], scene["far"],
                         contraction=scene["contraction"])
    grid = make_grid(rt, dtype, bounds, config)
    restore_grid(grid, checkpoint["grid"], source)
    transforms = checkpoint["transforms"]
    if (transforms is not None) != (config.appearance == "on"):
        holds = "no colour transforms" if transforms is None else "colour transforms"
        raise DataError(f"{source}: run.train_config.appearance is {config.appearance!r} but "
                        f"the checkpoint holds {holds}")
    return SavedModel(source, run, config, field, grid, bounds, transforms)

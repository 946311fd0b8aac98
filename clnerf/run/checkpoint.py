"""Checkpoints: one ``.npz`` holding everything a render needs and a run
needs to resume.

Layout (all plain arrays, loaded with ``allow_pickle=False``)::

    format        str    "clnerf-checkpoint"
    version       int    CHECKPOINT_VERSION
    run           str    JSON: train config, model config, scene, progress
                         (step, adapted rays per step, ...: clnerf.run.record)
    param/NNN     real   the field's parameters, in ``field.parameters()`` order
    adam_m/NNN, adam_v/NNN   Adam's moments, same order (with appearance on,
                         one more: the colour transforms' moments, last)
    adam_step     int
    grid/density  real [G^3]              the occupancy grid (models with one):
    grid/bitfield uint32 [ceil(G^3/32)]   its densities, occupied cells and
    grid/updates  int                     the number of updates so far
    appearance/transforms  real [N, 12]   the training images' colour
                         transforms (runs with appearance on; clnerf.stages.appearance)

The random draws of a step (pixels, sample jitter, grid cells) are keyed by
(seed, step), so the step is the whole RNG position: a resumed run draws
what the uninterrupted one would have.

Writes are atomic (:func:`atomic_file`): a temporary file in the same folder
is written, flushed, fsynced and renamed over the old checkpoint, so a kill
at any moment leaves either the old or the new checkpoint, never a torn one.

Loading refuses, with a DataError naming the file and the array or field:
a missing file, anything that is not a complete zip archive, arrays that
would need pickle, another format or version, misnumbered, non-float or
non-finite arrays. The run record's fields are checked by
:mod:`clnerf.run.record`.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import DataError

FORMAT = "clnerf-checkpoint"
CHECKPOINT_VERSION = 2  # 1: no occupancy grid, no adapted batch size
NUMBERED = ("param", "adam_m", "adam_v")  # prefixes of the per-parameter arrays
GRID = "grid/"  # prefix of the occupancy grid's arrays
TRANSFORMS = "appearance/transforms"  # the per-image colour transforms
READ_ERRORS = (OSError, EOFError, zipfile.BadZipFile, zlib.error)


@contextmanager
def atomic_file(path):
    """Yield a binary file that replaces ``path`` only once it is complete:
    written to a temporary file beside it, flushed, fsynced, then renamed
    over ``path`` (and the folder fsynced). On an exception ``path`` is left
    as it was and the temporary file removed."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}-", suffix=f"{path.suffix}.tmp",
                               dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def save_checkpoint(path, run: dict, params: list, adam_state: dict, grid_state: dict | None = None,
                    transforms: np.ndarray | None = None):
    """Write a checkpoint atomically.

    Args:
        path: the ``.npz`` file to (re)place.
        run: JSON-able dict (configs, scene description, step, seconds).
        params: host arrays of the parameters.
        adam_state: ``Adam.state_dict()``.
        grid_state: ``OccupancyGrid.state()``, or None for a model without a grid.
        transforms: the colour transforms, real [N, 12], or None (appearance off).
    """
    arrays = {"format": np.array(FORMAT), "version": np.array(CHECKPOINT_VERSION),
              "run": np.array(json.dumps(run)), "adam_step": np.array(adam_state["step"])}
    for prefix, group in zip(NUMBERED, (params, adam_state["m"], adam_state["v"])):
        for k, a in enumerate(group):
            arrays[f"{prefix}/{k:03d}"] = a
    if grid_state is not None:
        arrays.update({GRID + key: np.asarray(value) for key, value in grid_state.items()})
    if transforms is not None:
        arrays[TRANSFORMS] = transforms
    with atomic_file(path) as f:
        np.savez(f, **arrays)


def _fsync_folder(folder: Path):
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def load_checkpoint(path) -> dict:
    """Read and check a checkpoint (a file, or a run folder holding
    ``checkpoint.npz``).

    Returns ``{"run": dict, "params": [ndarray], "adam": {"step", "m", "v"},
    "grid": {"density", "bitfield", "updates"} or None, "transforms":
    ndarray [N, 12] or None}``.

    Raises:
        DataError: missing, not a clnerf checkpoint, another version, corrupt,
            or holding pickled objects.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.npz"
    if not path.is_file():
        raise DataError(f"{path}: no checkpoint there (expected a checkpoint.npz "
                        "written by `clnerf train`)")
    arrays = _read_arrays(path)
    if _scalar(arrays, "format", "U") != FORMAT:
        raise DataError(f"{path}: field 'format' is missing or not {FORMAT!r}: "
                        "not a clnerf checkpoint")
    version = _scalar(arrays, "version", "iu")
    if version != CHECKPOINT_VERSION:
        older = (" (version 1 kept no occupancy grid, so its renders were worse than the run; "
                 "train again)" if version == 1 else "")
        raise DataError(f"{path}: field 'version' is {version}, this clnerf reads checkpoint "
                        f"version {CHECKPOINT_VERSION}: written by another version of clnerf"
                        f"{older}")
    adam_step = _scalar(arrays, "adam_step", "iu")
    if adam_step is None or adam_step < 0:
        raise DataError(f"{path}: field 'adam_step' is missing or not an integer >= 0")
    params, m, v = (_numbered(arrays, prefix, path) for prefix in NUMBERED)
    return {"run": _run_record(arrays, path), "params": params,
            "adam": {"step": adam_step, "m": m, "v": v}, "grid": _grid(arrays, path),
            "transforms": _transforms(arrays, path)}


def _read_arrays(path: Path) -> dict:
    """Every array in the archive ``path``, none of them unpickled."""
    if not zipfile.is_zipfile(path):
        raise DataError(f"{path}: not a .npz (zip) archive: truncated, or another kind of file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: _read_array(npz, key, path) for key in npz.files}
    except READ_ERRORS as exc:
        raise DataError(f"{path}: damaged .npz archive ({exc})") from None


def _read_array(npz, key: str, path: Path) -> np.ndarray:
    try:
        return npz[key]
    except ValueError as exc:  # object arrays (they need pickle) or a damaged header
        raise DataError(f"{path}: array '{key}' cannot be loaded ({exc}); clnerf loads "
                        "plain numeric arrays only, never pickled objects") from None


def _scalar(arrays: dict, key: str, kinds: str):
    """The 0-d array ``key`` as a Python value if its dtype kind is in
    ``kinds``, else None."""
    value = arrays.get(key)
    if value is None or value.shape != () or value.dtype.kind not in kinds:
        return None
    return value.item()


def _run_record(arrays: dict, path: Path) -> dict:
    text = _scalar(arrays, "run", "U")
    try:
        run = json.loads(text) if text is not None else None
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: field 'run' is not valid JSON ({exc})") from None
    if not isinstance(run, dict):
        raise DataError(f"{path}: field 'run' is missing or not a JSON object")
    return run


def _grid(arrays: dict, path: Path) -> dict | None:
    """The occupancy grid's arrays, None when the checkpoint has none;
    DataError for a partial or malformed grid."""
    keys = {"density": "f", "bitfield": "u", "updates": "iu"}
    present = [key for key in keys if GRID + key in arrays]
    if not present:
        return None
    if len(present) != len(keys):
        missing = sorted(set(keys) - set(present))
        raise DataError(f"{path}: the occupancy grid lacks {', '.join(GRID + k for k in missing)}")
    grid = {key: arrays[GRID + key] for key in keys}
    for key, kinds in keys.items():
        if grid[key].dtype.kind not in kinds or (key == "updates") != (grid[key].shape == ()):
            raise DataError(f"{path}: array '{GRID + key}' is {grid[key].dtype} "
                            f"{list(grid[key].shape)}: damaged or from another version")
    density = grid["density"]
    if not np.isfinite(density).all() or (density < 0).any():
        raise DataError(f"{path}: array '{GRID}density' holds negative or non-finite values")
    grid["updates"] = int(grid["updates"])
    return grid


def _transforms(arrays: dict, path: Path) -> np.ndarray | None:
    """The colour transforms, None when the checkpoint has none; DataError
    for anything but finite floating-point numbers of shape [N, 12]."""
    transforms = arrays.get(TRANSFORMS)
    if transforms is None:
        return None
    if transforms.dtype.kind != "f" or transforms.ndim != 2 or transforms.shape[1] != 12 \
            or transforms.shape[0] < 1:
        raise DataError(f"{path}: array '{TRANSFORMS}' is {transforms.dtype} "
                        f"{list(transforms.shape)}, expected floating-point numbers [N, 12]")
    if not np.isfinite(transforms).all():
        raise DataError(f"{path}: array '{TRANSFORMS}' holds non-finite values")
    return transforms


def restore_parameters(field, arrays: list, source):
    """Copy host arrays into the field's parameter buffers, checking shapes."""
    params = [p for p, _ in field.parameters()]
    if len(arrays) != len(params):
        raise DataError(f"{source}: holds {len(arrays)} parameter arrays, the model "
                        f"has {len(params)}: from another model or version")
    for k, (array, param) in enumerate(zip(arrays, params)):
        if tuple(array.shape) != tuple(param.shape):
            raise DataError(f"{source}: param/{k:03d} has shape {tuple(array.shape)}, "
                            f"the model expects {tuple(param.shape)}")
        param.set(np.ascontiguousarray(array, dtype=param.dtype))


def restore_appearance(transforms, array: np.ndarray | None, source):
    """Load a checkpoint's colour transforms ``array`` into the device
    buffer ``transforms`` (real [N, 12], None with appearance off),
    checking that the two agree."""
    if (transforms is None) != (array is None):
        has, lacks = ("colour transforms", "none") if array is not None else ("none", "them")
        raise DataError(f"{source}: the checkpoint holds {has} (appearance) but its run has "
                        f"{lacks}")
    if transforms is None:
        return
    if tuple(array.shape) != tuple(transforms.shape):
        raise DataError(f"{source}: array '{TRANSFORMS}' has shape {tuple(array.shape)}, the run "
                        f"has {transforms.shape[0]} training images")
    transforms.set(np.ascontiguousarray(array, dtype=transforms.dtype))


def restore_grid(grid, state: dict | None, source):
    """Load a checkpoint's grid ``state`` into ``grid`` (an OccupancyGrid or
    None), checking that the two agree."""
    if (grid is None) != (state is None):
        has, lacks = ("an occupancy grid", "none") if state is not None else ("none", "one")
        raise DataError(f"{source}: the checkpoint holds {has} but its model has {lacks}")
    if grid is None:
        return
    try:
        grid.load_state(state["density"], state["bitfield"], state["updates"])
    except ValueError as exc:
        raise DataError(f"{source}: {exc}") from None


def _numbered(arrays: dict, prefix: str, path: Path) -> list:
    """The arrays ``prefix/000``, ``prefix/001``, ... in order, checked to be
    numbered without gaps and to hold finite floating-point numbers."""
    keys = [k for k in arrays if k.startswith(prefix + "/")]
    expected = [f"{prefix}/{k:03d}" for k in range(len(keys))]
    if set(keys) != set(expected):
        raise DataError(f"{path}: arrays {prefix}/NNN are not numbered 000 to "
                        f"{len(keys) - 1:03d}: damaged or from another version")
    for key in expected:
        if arrays[key].dtype.kind != "f":
            raise DataError(f"{path}: array '{key}' holds {arrays[key].dtype}, "
                            "expected floating-point numbers")
        if not np.isfinite(arrays[key]).all():
            raise DataError(f"{path}: array '{key}' holds non-finite values")
    return [arrays[key] for key in expected]

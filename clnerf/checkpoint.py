"""Checkpoints: one ``.npz`` holding everything a run needs to resume.

Layout (all plain arrays, loaded with ``allow_pickle=False``)::

    format        str   "clnerf-checkpoint"
    version       int   CHECKPOINT_VERSION
    run           str   JSON: train config, model config, scene, progress
    param/NNN     real  the field's parameters, in ``field.parameters()`` order
    adam_m/NNN, adam_v/NNN   Adam's moments, same order
    adam_step     int

Writes are atomic: a temporary file in the same folder is written, flushed,
fsynced and renamed over the old checkpoint, so a kill at any moment leaves
either the old or the new checkpoint, never a torn one.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .errors import DataError

FORMAT = "clnerf-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path, run: dict, params: list, adam_state: dict):
    """Write a checkpoint atomically.

    Args:
        path: the ``.npz`` file to (re)place.
        run: JSON-able dict (configs, scene description, step, seconds).
        params: host arrays of the parameters.
        adam_state: ``Adam.state_dict()``.
    """
    path = Path(path)
    arrays = {"format": np.array(FORMAT), "version": np.array(CHECKPOINT_VERSION),
              "run": np.array(json.dumps(run)), "adam_step": np.array(adam_state["step"])}
    for k, p in enumerate(params):
        arrays[f"param/{k:03d}"] = p
    for key in ("m", "v"):
        for k, a in enumerate(adam_state[key]):
            arrays[f"adam_{key}/{k:03d}"] = a
    fd, tmp = tempfile.mkstemp(prefix=".checkpoint-", suffix=".npz.tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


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
    """Read and check a checkpoint.

    Returns ``{"run": dict, "params": [ndarray], "adam": {"step", "m", "v"}}``.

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
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except ValueError as exc:  # object arrays need pickle, which is refused
        raise DataError(f"{path}: holds pickled objects, which clnerf never loads ({exc})")
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise DataError(f"{path}: not a readable .npz file ({exc})") from exc
    if str(arrays.get("format", "")) != FORMAT:
        raise DataError(f"{path}: field 'format' is missing or not {FORMAT!r}: "
                        "not a clnerf checkpoint")
    version = int(arrays.get("version", -1))
    if version != CHECKPOINT_VERSION:
        raise DataError(f"{path}: checkpoint version {version}, this clnerf reads "
                        f"version {CHECKPOINT_VERSION}")
    try:
        run = json.loads(str(arrays["run"]))
    except (KeyError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: field 'run' is missing or not valid JSON") from exc
    return {"run": run, "params": _numbered(arrays, "param"),
            "adam": {"step": int(arrays.get("adam_step", 0)),
                     "m": _numbered(arrays, "adam_m"), "v": _numbered(arrays, "adam_v")}}


def _numbered(arrays: dict, prefix: str) -> list:
    keys = sorted(k for k in arrays if k.startswith(prefix + "/"))
    return [arrays[k] for k in keys]

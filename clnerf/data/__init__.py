"""Datasets: images, cameras and scene bounds for training and evaluation.

:func:`load_dataset` reads any supported format into one :class:`Dataset`
(see :mod:`clnerf.data.dataset` for the conventions):

- a folder with ``transforms_train.json`` (and ``_test``/``_val``), or with
  a test split only: Blender / NeRF-synthetic (:mod:`clnerf.data.blender`);
- a folder with ``transforms.json``, or that file: instant-ngp or nerfstudio
  (:mod:`clnerf.data.ngp`);
- a folder with ``poses_bounds.npy``, or that file: LLFF (:mod:`clnerf.data.llff`);
- a folder with a COLMAP model (``sparse/0/``, ``sparse/`` or the folder
  itself holding ``cameras`` and ``images``, ``.bin`` or ``.txt``) and the
  photos in ``images/``, or the model folder: COLMAP (:mod:`clnerf.data.colmap`);
- a ``.npz`` file: tiny-NeRF (:mod:`clnerf.data.npz`);
- None: the built-in procedural scene (:mod:`clnerf.data.builtin`), so that
  training works with no download.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import DataError, UsageError
from .blender import TEST_FILES, TRAIN_FILE, is_blender_folder, load_blender
from .builtin import load_builtin
from .colmap import find_model, load_colmap
from .dataset import (
    EVERY_8TH_HELD_OUT,
    OWN_TEST_SPLIT,
    SPLITS,
    Dataset,
    Downscale,
    Split,
)
from .llff import POSES_BOUNDS, is_llff_folder, load_llff
from .ngp import TRANSFORMS_FILE, load_ngp
from .npz import load_npz

__all__ = ["Dataset", "Split", "SPLITS", "load_dataset", "OWN_TEST_SPLIT", "EVERY_8TH_HELD_OUT"]

EXPECTED = (
    f"expected a Blender / NeRF-synthetic folder (with {TRAIN_FILE}), an instant-ngp / "
    f"nerfstudio folder or file ({TRANSFORMS_FILE}), an LLFF folder ({POSES_BOUNDS}), a "
    "COLMAP folder (sparse/0/ with cameras and images .bin or .txt, photos in images/), "
    "or a tiny-NeRF .npz file"
)


def load_dataset(
    path: str | os.PathLike | None = None,
    downscale: int = 1,
    background=(1.0, 1.0, 1.0),
    *,
    size: tuple[int, int] | None = None,
    splits=SPLITS,
    allow_outside: bool = False,
    seed: int = 0,
    progress: bool = True,
) -> Dataset:
    """Load the dataset at ``path`` (None: the built-in scene).

    Args:
        path: a dataset folder, a ``transforms.json`` / ``transforms_train.json``
            / ``poses_bounds.npy`` file, a ``.npz`` file, or None for the
            built-in scene.
        downscale: integer factor K; images are area-averaged over K x K
            blocks (premultiplied, then composited) and intrinsics divided by
            K. K must divide the image size. LLFF and COLMAP folders read
            ``images_K/`` where there is one (:mod:`clnerf.data.photos`).
        background: RGB in [0, 1] that transparent pixels are composited onto.
        size: (H, W) to downscale to instead of ``downscale``: the factor is
            read off the images (it must be an integer).
        splits: the splits to decode ("train", "test"); the others are None
            and none of their images is read.
        allow_outside: accept image paths that leave the dataset folder
            (``..`` or absolute paths elsewhere).
        seed: placement and colours of the built-in scene.
        progress: show a progress bar while decoding many images.

    Raises:
        UsageError: ``downscale``, ``size``, ``splits`` or ``background`` out of range.
        DataError: the data cannot be used as given; the message names the
            file and field at fault.
    """
    scale = _checked_scale(downscale, size)
    splits = _checked_splits(splits)
    background = _checked_background(background)
    if path is None:
        return load_builtin(seed, scale, background, splits)
    path = Path(path)
    if path.is_dir():
        return _load_folder(path, scale, background, allow_outside, progress, splits)
    if not path.exists():
        raise DataError(f"{path}: no such file or folder ({EXPECTED})")
    if path.suffix.lower() == ".npz":
        return load_npz(path, scale, background, splits)
    if path.name in (TRAIN_FILE, *TEST_FILES):
        return load_blender(path.parent, scale, background, allow_outside, progress, splits)
    if path.name == POSES_BOUNDS:
        return load_llff(path.parent, scale, background, progress, splits)
    if path.suffix.lower() == ".json":
        return load_ngp(path, scale, background, allow_outside, progress, splits)
    raise DataError(f"{path}: unknown kind of file: {EXPECTED}")


def _load_folder(
    folder: Path, scale: Downscale, background, allow_outside: bool, progress: bool, splits
) -> Dataset:
    if is_blender_folder(folder):
        return load_blender(folder, scale, background, allow_outside, progress, splits)
    if (folder / TRANSFORMS_FILE).is_file():
        return load_ngp(folder / TRANSFORMS_FILE, scale, background, allow_outside, progress,
                        splits)
    if is_llff_folder(folder):
        return load_llff(folder, scale, background, progress, splits)
    model = find_model(folder)
    if model is not None:
        return load_colmap(folder, model, scale, background, progress, splits)
    if not any(folder.iterdir()):
        raise DataError(f"{folder}: the folder is empty: {EXPECTED}")
    raise DataError(f"{folder}: no {TRAIN_FILE}, {TRANSFORMS_FILE}, {POSES_BOUNDS} or COLMAP "
                    f"model in this folder: {EXPECTED}")


def _checked_scale(downscale, size) -> Downscale:
    if isinstance(downscale, bool) or not isinstance(downscale, (int, np.integer)) or downscale < 1:
        raise UsageError(f"downscale must be a positive integer, got {downscale!r}")
    if size is not None:
        if (len(size) != 2 or not all(isinstance(v, (int, np.integer)) and v >= 1
                                      for v in size)):
            raise UsageError(f"size must be two positive integers (H, W), got {size!r}")
        size = (int(size[0]), int(size[1]))
    return Downscale(int(downscale), size)


def _checked_splits(splits) -> tuple[str, ...]:
    chosen = tuple(splits)
    if not chosen or any(split not in SPLITS for split in chosen):
        raise UsageError(f"splits must name some of {', '.join(SPLITS)}, got {splits!r}")
    return chosen


def _checked_background(background) -> np.ndarray:
    message = f"background must be three numbers in [0, 1] (RGB), got {background!r}"
    try:
        colour = np.asarray(background, dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError(message) from None
    if colour.shape != (3,) or not np.all((colour >= 0) & (colour <= 1)):
        raise UsageError(message)
    return colour.astype(np.float32)

"""Blender / NeRF-synthetic folders: ``transforms_{train,val,test}.json``.

The format of the NeRF paper's synthetic scenes: ``camera_angle_x`` at the
top level (focal = W / 2 / tan(angle / 2), principal point at the image
centre), ``frames[].file_path`` without or with ``.png``, RGBA images. The
test split is ``transforms_test.json``, else ``transforms_val.json``, else
every 8th training view. The scene box is NeRF-synthetic's [-1.5, 1.5]^3 and
rays span [2, 6].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError
from .cameras import (
    NERF_SYNTHETIC_FAR,
    NERF_SYNTHETIC_HALF_SIZE,
    NERF_SYNTHETIC_NEAR,
    cube,
)
from .dataset import EVERY_8TH_HELD_OUT, OWN_TEST_SPLIT, Dataset, Downscale
from .transforms import hold_out, load_splits, read_frames, read_json

TRAIN_FILE = "transforms_train.json"
TEST_FILES = ("transforms_test.json", "transforms_val.json")  # first found is the test split


def is_blender_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a Blender / NeRF-synthetic dataset (or only
    its test split)."""
    return any((folder / name).is_file() for name in (TRAIN_FILE, *TEST_FILES))


def load_blender(
    folder: Path, scale: Downscale, background, allow_outside: bool, progress: bool, splits
) -> Dataset:
    """The Blender / NeRF-synthetic dataset in ``folder``, its ``splits``
    decoded (a folder holding only a test split can be evaluated on)."""
    train_file = folder / TRAIN_FILE if (folder / TRAIN_FILE).is_file() else None
    test_file = next((folder / name for name in TEST_FILES if (folder / name).is_file()), None)
    if train_file is None and "train" in splits:
        raise DataError(
            f"{folder}: no {TRAIN_FILE}: this folder holds only a test split "
            f"({test_file.name}), which can be evaluated on but not trained on"
        )
    if test_file is None:
        frames = hold_out(_frames(train_file, allow_outside), str(train_file))
        split_rule = EVERY_8TH_HELD_OUT
    else:
        frames = {"train": _frames(train_file, allow_outside) if "train" in splits else [],
                  "test": _frames(test_file, allow_outside)}
        split_rule = OWN_TEST_SPLIT
    loaded = load_splits(frames, splits, scale, background, folder.name, progress)
    aabb_min, aabb_max = cube(np.zeros(3), NERF_SYNTHETIC_HALF_SIZE)
    return Dataset(
        name=folder.name,
        source=str(folder),
        **loaded,
        split_rule=split_rule,
        aabb_min=aabb_min,
        aabb_max=aabb_max,
        near=NERF_SYNTHETIC_NEAR,
        far=NERF_SYNTHETIC_FAR,
        background=np.asarray(background, np.float32),
    )


def _frames(path: Path, allow_outside: bool):
    return read_frames(path, read_json(path), allow_outside)

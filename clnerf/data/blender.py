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

from .cameras import NERF_SYNTHETIC_FAR, NERF_SYNTHETIC_HALF_SIZE, NERF_SYNTHETIC_NEAR, cube
from .dataset import EVERY_8TH_HELD_OUT, OWN_TEST_SPLIT, Dataset
from .transforms import hold_out, load_train_test, read_frames, read_json

TRAIN_FILE = "transforms_train.json"
TEST_FILES = ("transforms_test.json", "transforms_val.json")  # first found is the test split


def is_blender_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a Blender / NeRF-synthetic dataset."""
    return (folder / TRAIN_FILE).is_file()


def load_blender(
    folder: Path, downscale: int, background, allow_outside: bool, progress: bool
) -> Dataset:
    """The Blender / NeRF-synthetic dataset in ``folder``."""
    train = _frames(folder / TRAIN_FILE, allow_outside)
    test_file = next((folder / name for name in TEST_FILES if (folder / name).is_file()), None)
    if test_file is None:
        train, test = hold_out(train, str(folder / TRAIN_FILE))
        split_rule = EVERY_8TH_HELD_OUT
    else:
        test = _frames(test_file, allow_outside)
        split_rule = OWN_TEST_SPLIT
    train_split, test_split = load_train_test(
        train, test, downscale, background, folder.name, progress
    )
    aabb_min, aabb_max = cube(np.zeros(3), NERF_SYNTHETIC_HALF_SIZE)
    return Dataset(
        name=folder.name,
        source=str(folder),
        train=train_split,
        test=test_split,
        split_rule=split_rule,
        aabb_min=aabb_min,
        aabb_max=aabb_max,
        near=NERF_SYNTHETIC_NEAR,
        far=NERF_SYNTHETIC_FAR,
        background=np.asarray(background, np.float32),
    )


def _frames(path: Path, allow_outside: bool):
    return read_frames(path, read_json(path), allow_outside)

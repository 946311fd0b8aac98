"""tiny-NeRF ``.npz`` files: ``images`` [N, H, W, 3], ``poses`` [N, 4, 4],
``focal`` (a scalar, pixels).

The format of the tiny-NeRF notebook's ``tiny_nerf_data.npz``: colours in
[0, 1] (float) or 0..255 (uint8) with no alpha, camera-to-world poses in the
OpenGL convention, the principal point at the image centre. Every 8th view is
held out; the scene box is derived from the cameras.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import DataError
from .cameras import box_from_cameras, near_far_for_box
from .dataset import (
    EVERY_8TH_HELD_OUT,
    SPLITS,
    Dataset,
    Downscale,
    Split,
    holdout_indices,
)
from .images import block_mean
from .transforms import pose_matrix, positive_number

REQUIRED_ARRAYS = ("images", "poses", "focal")
READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


def load_npz(path: Path, scale: Downscale, background, splits) -> Dataset:
    """The tiny-NeRF dataset in the ``.npz`` file ``path`` (every split is
    in the one archive; those not in ``splits`` are None)."""
    arrays = _read_arrays(path)
    images = _colours(arrays["images"], f"{path}: images")
    num_views, height, width = images.shape[:3]
    poses = _poses(arrays["poses"], num_views, f"{path}: poses")
    focal = _focal(arrays["focal"], f"{path}: focal")
    downscale = scale.factor_for(height, width, f"{path}: images")
    intrinsics = np.float32([focal, focal, width / 2, height / 2]) / downscale
    views = Split(
        images=np.stack([block_mean(image, downscale) for image in images]),
        alpha=None,
        poses=poses,
        intrinsics=np.tile(intrinsics, (num_views, 1)),
        names=[f"view_{index:03d}" for index in range(num_views)],
    )
    aabb_min, aabb_max = box_from_cameras(
        poses, views.intrinsics, views.width, views.height, str(path)
    )
    near, far = near_far_for_box(poses, aabb_min, aabb_max)
    indices = holdout_indices(num_views, str(path))
    return Dataset(
        name=path.stem,
        source=str(path),
        **{split: views.select(indices[split]) if split in splits else None for split in SPLITS},
        split_rule=EVERY_8TH_HELD_OUT,
        aabb_min=aabb_min,
        aabb_max=aabb_max,
        near=near,
        far=far,
        background=np.asarray(background, np.float32),
    )


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as archive:
            missing = [name for name in REQUIRED_ARRAYS if name not in archive.files]
            if missing:
                raise DataError(
                    f"{path}: missing array(s) {', '.join(missing)} "
                    f"(expected {', '.join(REQUIRED_ARRAYS)}; "
                    f"found {', '.join(archive.files) or 'none'})"
                )
            return {name: archive[name] for name in REQUIRED_ARRAYS}
    except READ_ERRORS as exc:
        raise DataError(f"{path}: not a readable .npz archive ({exc})") from None


def _colours(images: np.ndarray, where: str) -> np.ndarray:
    """``images`` as float32 [N, H, W, 3] in [0, 1]."""
    if images.ndim != 4 or images.shape[3] != 3 or 0 in images.shape:
        raise DataError(f"{where}: expected an array [N, H, W, 3], got shape {images.shape}")
    if images.dtype == np.uint8:
        return images.astype(np.float32) / np.float32(255)
    if images.dtype.kind != "f":
        raise DataError(f"{where}: expected uint8 or float colours, got {images.dtype}")
    if not np.isfinite(images).all() or images.min() < 0 or images.max() > 1:
        raise DataError(f"{where}: expected float colours in [0, 1]")
    return images.astype(np.float32)


def _poses(poses: np.ndarray, num_views: int, where: str) -> np.ndarray:
    if poses.ndim != 3 or poses.shape[0] != num_views:
        raise DataError(
            f"{where}: expected an array [{num_views}, 4, 4] (one per image), "
            f"got shape {poses.shape}"
        )
    return np.stack([pose_matrix(pose, f"{where}[{index}]") for index, pose in enumerate(poses)])


def _focal(focal: np.ndarray, where: str) -> float:
    if focal.size != 1 or focal.dtype.kind not in "iuf":
        raise DataError(
            f"{where}: expected one number (pixels), got shape {focal.shape} {focal.dtype}"
        )
    return positive_number(float(focal.reshape(())), where)

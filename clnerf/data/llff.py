"""LLFF captures: ``poses_bounds.npy`` with ``images/`` and/or ``images_K/``.

The format of Local Light Field Fusion (Mildenhall et al. 2019) and of the
NeRF paper's real scenes: ``poses_bounds.npy`` is float [N, 17], per view
(in the order of the sorted image file names) a 3x5 matrix, row-major, then
the near and far depth bounds of what the view sees. The matrix's first
four columns are the camera-to-world pose in LLFF's axes (x down, y right,
z backwards), the fifth (height, width, focal) of the full-size photos, in
pixels, with the principal point at the image centre. clnerf turns the pose
into its OpenGL axes (x right, y up, z backwards), keeping the file's world
frame: (right, up, back) = (y, -x, z) of LLFF.

The photos are read from ``images/`` or ``images_K/`` as
:mod:`clnerf.data.photos` picks them for the downscale. Every 8th view
(0, 8, 16, ...) is held out, the standard protocol. The depth bounds are
kept per view (``Split.depth_bounds``); the scene box is the region every
view sees between its bounds (:func:`clnerf.data.cameras.box_from_depth_bounds`),
rays start at 0.9 of the nearest bound (the bounds are percentiles of the
depths of COLMAP's points, so a few points lie nearer) and end where the
farthest bound is reached at an image corner.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError
from .cameras import box_from_depth_bounds, far_for_depth
from .dataset import EVERY_8TH_HELD_OUT, Dataset, Downscale
from .lens import PINHOLE
from .photos import folder_images, load_photo_splits, pick_image_folder

POSES_BOUNDS = "poses_bounds.npy"
COLUMNS = 17  # 3x5 pose-and-intrinsics matrix + near, far
NEAR_MARGIN = 0.9  # rays start at this fraction of the nearest depth bound


def is_llff_folder(folder: Path) -> bool:
    return (folder / POSES_BOUNDS).is_file()


def load_llff(folder: Path, scale: Downscale, background, progress: bool, splits) -> Dataset:
    """The LLFF capture in ``folder``, its ``splits`` decoded."""
    path = folder / POSES_BOUNDS
    poses, (height, width), focal, bounds = read_poses_bounds(path)
    image_folder = pick_image_folder(folder, (height, width), scale,
                                     lambda candidate: _images(candidate, len(poses), path)[0],
                                     str(path))
    paths = _images(image_folder.path, len(poses), path)
    intrinsics = np.stack([focal, focal, np.full_like(focal, width / 2),
                           np.full_like(focal, height / 2)], axis=1)
    views = {"poses": poses, "intrinsics": intrinsics, "names": [p.name for p in paths],
             "lens": PINHOLE, "distortion": None, "depth_bounds": bounds}
    loaded = load_photo_splits(paths, image_folder, views, splits, background, folder.name,
                               progress, str(path))
    aabb_min, aabb_max = box_from_depth_bounds(poses, intrinsics, width, height, bounds)
    return Dataset(
        name=folder.name,
        source=str(folder),
        **loaded,
        split_rule=EVERY_8TH_HELD_OUT,
        aabb_min=aabb_min,
        aabb_max=aabb_max,
        near=NEAR_MARGIN * float(bounds[:, 0].min()),
        far=far_for_depth(float(bounds[:, 1].max()), intrinsics, width, height),
        background=np.asarray(background, np.float32),
    )


def read_poses_bounds(path: Path):
    """Poses float32 [N, 4, 4] (OpenGL axes), the full-size photos' (H, W),
    focal lengths float64 [N] and depth bounds float32 [N, 2] of ``path``."""
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise DataError(f"{path}: not a readable .npy array ({exc})") from None
    if array.ndim != 2 or array.shape[1] != COLUMNS or array.shape[0] == 0:
        raise DataError(f"{path}: expected an array [N, {COLUMNS}] (a 3x5 pose matrix and "
                        f"near, far per view), got shape {list(array.shape)}")
    if array.dtype.kind not in "fi":
        raise DataError(f"{path}: expected an array of numbers, got {array.dtype}")
    if not np.isfinite(array).all():
        row = int(np.flatnonzero(~np.isfinite(array).all(axis=1))[0])
        raise DataError(f"{path}: view {row} holds non-finite values")
    matrices = array[:, :15].reshape(-1, 3, 5).astype(np.float64)
    hwf = matrices[:, :, 4]
    if (hwf <= 0).any():
        raise DataError(f"{path}: column 4 of the 3x5 matrices (height, width, focal) must be "
                        f"positive, got {hwf[(hwf <= 0).any(axis=1)][0].tolist()}")
    sizes = np.unique(hwf[:, :2], axis=0)
    if len(sizes) > 1:
        raise DataError(f"{path}: the views give photos of {len(sizes)} sizes (height, width "
                        f"{sizes[0].tolist()}, {sizes[1].tolist()}, ...): expected one size")
    height, width = (int(round(v)) for v in sizes[0])
    bounds = array[:, 15:17].astype(np.float32)
    bad = (bounds[:, 0] <= 0) | (bounds[:, 1] <= bounds[:, 0])
    if bad.any():
        view = int(np.flatnonzero(bad)[0])
        raise DataError(f"{path}: view {view}: depth bounds (near, far) = "
                        f"{bounds[view].tolist()}: expected 0 < near < far")
    down, right, back, origin = (matrices[:, :, k] for k in range(4))
    poses = np.zeros((len(array), 4, 4))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = right, -down, back
    poses[:, :3, 3], poses[:, 3, 3] = origin, 1.0
    return poses.astype(np.float32), (height, width), hwf[:, 2], bounds


def _images(folder: Path, count: int, path: Path) -> list[Path]:
    """The ``count`` image files of ``folder``, one per row of ``path``."""
    images = folder_images(folder)
    if len(images) != count:
        raise DataError(f"{path}: {count} views, but {folder} holds {len(images)} images "
                        "(expected one per view, in the order of their sorted names)")
    return images

"""instant-ngp and nerfstudio: one ``transforms.json`` for all views.

Both use the Blender/OpenGL camera convention and the frame layout parsed in
:mod:`clnerf.data.transforms` (intrinsics per frame or at the top level).
Every 8th view is held out for testing.

The scene box: a file written for instant-ngp (one with ``aabb_scale``,
``scale`` or ``offset``) gets the box instant-ngp itself would use, the cube
``0.5 +- aabb_scale / 2`` of its unit space mapped back into the file's world
coordinates, or for ``aabb_scale`` > 1 an unbounded scene with the unit cube
as its foreground; a nerfstudio file gets a box derived from its cameras
(:func:`clnerf.data.cameras.box_from_cameras`), unbounded unless its images
have an alpha channel (a masked object).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError
from .cameras import box_from_cameras, cube, near_far_for_box
from .dataset import EVERY_8TH_HELD_OUT, Dataset, Downscale
from .transforms import (
    camera_arrays,
    hold_out,
    load_splits,
    number,
    positive_number,
    read_frames,
    read_json,
)

TRANSFORMS_FILE = "transforms.json"
NGP_FIELDS = ("aabb_scale", "scale", "offset")
NGP_DEFAULT_SCALE = 0.33  # instant-ngp's defaults for the world-to-unit-cube map
NGP_DEFAULT_OFFSET = (0.5, 0.5, 0.5)


def load_ngp(
    path: Path, scale: Downscale, background, allow_outside: bool, progress: bool, splits
) -> Dataset:
    """The instant-ngp / nerfstudio dataset described by the file ``path``,
    its ``splits`` decoded."""
    document = read_json(path)
    every_frame = read_frames(path, document, allow_outside)
    name = path.parent.name
    loaded = load_splits(hold_out(every_frame, str(path)), splits, scale, background, name,
                         progress)
    poses, intrinsics, (height, width) = camera_arrays(every_frame)
    decoded = next(split for split in loaded.values() if split is not None)
    photos = decoded.alpha is None  # photos of a whole scene, not of a masked object
    if any(field in document for field in NGP_FIELDS):
        aabb_min, aabb_max, unbounded = ngp_box(path, document)
    else:
        aabb_min, aabb_max = box_from_cameras(poses, intrinsics, width, height, str(path))
        unbounded = photos
    near, far = near_far_for_box(poses, aabb_min, aabb_max)
    return Dataset(
        name=name,
        source=str(path),
        exposure_varies=photos,
        **loaded,
        split_rule=EVERY_8TH_HELD_OUT,
        aabb_min=aabb_min,
        aabb_max=aabb_max,
        near=near,
        far=far,
        background=np.asarray(background, np.float32),
        unbounded=unbounded,
    )


def ngp_box(path: Path, document: dict) -> tuple[np.ndarray, np.ndarray, bool]:
    """The scene box (aabb_min, aabb_max, float32 [3]) for ``document``, in
    its world coordinates, and whether the scene is unbounded.

    instant-ngp maps a world point (x, y, z) to (y, z, x) * scale + offset
    and bounds the scene by the cube 0.5 +- aabb_scale / 2 in that space.
    With aabb_scale 1 that cube is the box; a larger aabb_scale says the
    scene reaches beyond the unit cube 0.5 +- 1/2, which becomes the
    foreground of an unbounded scene (contracted beyond it, out to any
    distance rather than to aabb_scale).
    """
    aabb_scale = positive_number(document.get("aabb_scale", 1), f"{path}: aabb_scale")
    scale = positive_number(document.get("scale", NGP_DEFAULT_SCALE), f"{path}: scale")
    offset = _vector3(document.get("offset", NGP_DEFAULT_OFFSET), f"{path}: offset")
    centre = (0.5 - offset[[2, 0, 1]]) / scale  # undo the axis cycle and the offset
    if aabb_scale > 1:
        return (*cube(centre, 0.5 / scale), True)
    return (*cube(centre, 0.5 * aabb_scale / scale), False)


def _vector3(value, where: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise DataError(f"{where}: expected a list of 3 numbers, got {value!r}")
    return np.array([number(item, where) for item in value])

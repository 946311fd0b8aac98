"""Camera paths to render a trained scene along: where the training cameras
stand (recorded in every checkpoint), a circle of views at their mean radius
and elevation, and the frames of a transforms file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.cameras import focus_point, look_at
from ..data.lens import combined_lens
from ..data.transforms import (
    camera_fields,
    has_focal,
    intrinsics_from_fields,
    lens_from_fields,
    pose_matrix,
    read_json,
)
from ..errors import DataError


def orbit_camera(train) -> dict:
    """Where the training cameras stand, for orbit renders: the world up
    (mean camera up axis), the centre they look around, radius, elevation,
    and the intrinsics and lens (model and coefficients) of the first view."""
    up = train.poses[:, :3, 1].mean(0)
    up = up / np.linalg.norm(up)
    eyes = train.poses[:, :3, 3].astype(np.float64)
    centre = focus_point(train.poses)
    centre = eyes.mean(0) if centre is None else centre
    offsets = eyes - centre
    radius = float(np.linalg.norm(offsets, axis=1).mean())
    elevation = float(np.degrees(np.arcsin(np.clip(offsets @ up / np.linalg.norm(offsets, axis=1),
                                                   -1, 1)).mean()))
    return {"up": up.tolist(), "centre": list(map(float, centre)), "radius": radius,
            "elevation_deg": elevation, "intrinsics": train.intrinsics[0].tolist(),
            "height": train.height, "width": train.width, "lens": train.lens,
            "distortion": [] if train.distortion is None else train.distortion[0].tolist()}


def orbit_poses(camera: dict, n_views: int) -> np.ndarray:
    """n_views camera-to-world poses float32 [n, 4, 4] on a circle around the
    scene at the training cameras' mean radius and elevation."""
    up = np.asarray(camera["up"])
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    el = np.radians(camera["elevation_deg"])
    az = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    directions = (np.cos(el) * (np.cos(az)[:, None] * e1 + np.sin(az)[:, None] * e2)
                  + np.sin(el) * up)
    eyes = np.asarray(camera["centre"]) + camera["radius"] * directions
    return look_at(eyes, np.asarray(camera["centre"]), up)


def cameras_from_file(path: Path, camera: dict, downscale: int,
                      size: tuple[int, int] | None = None):
    """The cameras of the frames of the transforms file ``path``, for images
    of ``size`` (H, W; default the model's): poses float32 [N, 4, 4],
    intrinsics float32 [N, 4] (fx, fy, cx, cy) and lenses (model,
    coefficients or None) [N]. A frame's own intrinsics and lens fields (in
    the frame or at the top level; in pixels of the file's ``w`` x ``h``,
    else of the images the run was trained on, ``downscale`` times the
    model's size) are used where the file gives them, the training camera's
    (``camera``, a run record's ``scene.camera``) elsewhere; the intrinsics
    are scaled to ``size`` (x by the widths' ratio, y by the heights'; the
    lens coefficients act on normalised coordinates and stay)."""
    document = read_json(path)
    frames = document.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DataError(f"{path}: field 'frames' must be a non-empty list")
    top_level = camera_fields(document, f"{path}: ")
    height, width = camera["height"], camera["width"]
    out_height, out_width = size or (height, width)
    poses, intrinsics, lenses = [], [], []
    for k, frame in enumerate(frames):
        where = f"{path}: frames[{k}]"
        if not isinstance(frame, dict):
            raise DataError(f"{where}: expected an object, got {type(frame).__name__}")
        poses.append(pose_matrix(frame.get("transform_matrix"), f"{where}.transform_matrix"))
        fields = {**top_level, **camera_fields(frame, f"{where}.")}
        if not has_focal(fields, "x"):
            full, full_width, full_height = camera["intrinsics"], width, height
            lenses.append((camera["lens"], tuple(camera["distortion"])))
        else:
            full_width = fields.get("w", width * downscale)
            full_height = fields.get("h", height * downscale)
            full = intrinsics_from_fields(fields, full_width, full_height, where, str(path))
            lenses.append(lens_from_fields(fields, where))
        scale_x, scale_y = out_width / full_width, out_height / full_height
        intrinsics.append(np.multiply(full, [scale_x, scale_y, scale_x, scale_y]))
    lenses = [_one_view(lens, str(path)) for lens in lenses]
    return np.stack(poses), np.asarray(intrinsics, np.float32), lenses


def _one_view(lens, where: str):
    """(model, coefficients [C] or None) of one view's (model, coefficients)."""
    model, rows = combined_lens([lens], where)
    return model, None if rows is None else rows[0]

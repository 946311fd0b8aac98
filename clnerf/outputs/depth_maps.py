"""Depth and opacity of rendered views, as images (``clnerf render``) and as
points (``clnerf export points``).

A ray's rendered depth is ``sum_i w_i t_i`` (t along the unit direction,
:mod:`clnerf.stages.composite`) and its opacity ``a = sum_i w_i``; where the
ray is opaque (a > MIN_OPACITY), the surface it sees lies at the expected
termination distance ``t = depth / a`` from the camera, the point
``o + t d``. A depth map holds the z-depth ``t (d . forward)``, the distance
from the camera's image plane (what back-projection with fx, fy, cx, cy
expects).
"""

from __future__ import annotations

import numpy as np

MIN_OPACITY = 0.5  # rays at most this opaque see no surface: no depth, no point
DEPTH_SCALE = 1000.0  # 16-bit depth map counts per scene unit (millimetres for metres)
UINT16_MAX = 65535


def ray_distance(image: dict) -> np.ndarray:
    """Expected termination distance t = depth / opacity along each ray of a
    rendered view (``render_image``'s dict), float [H, W]; NaN where the
    opacity is at most MIN_OPACITY."""
    opacity = image["opacity"].astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(opacity > MIN_OPACITY, image["depth"] / opacity, np.nan)


def z_depth(image: dict, cam_to_world) -> np.ndarray:
    """Distance of each pixel's surface from the camera's image plane, float
    [H, W] (NaN where no surface): t (d . forward), forward the camera's -z
    axis."""
    forward = -np.asarray(cam_to_world, float)[:3, 2]
    return ray_distance(image) * (image["directions"] @ forward)


def view_points(image: dict, cam_to_world, background):
    """The surface point of each opaque pixel of a rendered view: positions
    float [P, 3] (camera centre + t d) and colours float [P, 3], the
    rendered colour with the background taken out, (c - (1 - a) bg) / a."""
    t = ray_distance(image)
    opaque = np.isfinite(t)
    origin = np.asarray(cam_to_world, float)[:3, 3]
    points = origin + t[opaque][:, None] * image["directions"][opaque]
    a = image["opacity"][opaque][:, None]
    colours = (image["color"][opaque] - (1 - a) * np.asarray(background)) / a
    return points, np.clip(colours, 0, 1)


def seen_points(points: np.ndarray, depth: np.ndarray, cam_to_world, intrinsics,
                tolerance: float) -> np.ndarray:
    """Whether a view sees each of ``points`` float [P, 3]: the point
    projects into the image onto a pixel whose z-depth map ``depth`` [H, W]
    has a surface, and lies at most ``tolerance`` behind it. bool [P].

    The projection inverts kernels/rays.cl: camera coordinates c = R^T (p -
    t), z = -c_z, u = cx + fx c_x / z, v = cy - fy c_y / z; the pixel is
    (floor u, floor v).
    """
    pose = np.asarray(cam_to_world, float)
    fx, fy, cx, cy = (float(k) for k in intrinsics)
    camera = (points - pose[:3, 3]) @ pose[:3, :3]
    z = -camera[:, 2]
    height, width = depth.shape
    seen = np.zeros(len(points), bool)
    ahead = np.flatnonzero(z > 0)
    u = np.floor(cx + fx * camera[ahead, 0] / z[ahead])
    v = np.floor(cy - fy * camera[ahead, 1] / z[ahead])
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    ahead, u, v = ahead[inside], u[inside].astype(int), v[inside].astype(int)
    surface = depth[v, u]
    with np.errstate(invalid="ignore"):
        seen[ahead] = z[ahead] <= surface + tolerance  # False where surface is NaN
    return seen


def depth_png(depth: np.ndarray, scale: float = DEPTH_SCALE) -> tuple[np.ndarray, int]:
    """A 16-bit depth image: round(depth * scale), 0 where there is no
    surface (NaN); depths beyond 65535 / scale saturate. Returns (uint16
    [H, W], number of saturated pixels)."""
    counts = np.round(np.nan_to_num(depth, nan=0.0) * scale)
    saturated = int((counts > UINT16_MAX).sum())
    return np.clip(counts, 0, UINT16_MAX).astype(np.uint16), saturated


def depth_preview(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """The depth colour-mapped from red (``near``) to blue (``far``) by
    matplotlib's turbo, uint8 [H, W, 3]; white where there is no surface."""
    from matplotlib import colormaps

    span = max(far - near, 1e-12)
    level = np.clip((np.nan_to_num(depth, nan=far) - near) / span, 0, 1)
    rgb = colormaps["turbo"](1 - level)[..., :3]
    rgb[~np.isfinite(depth)] = 1.0
    return np.round(rgb * 255).astype(np.uint8)


def opacity_png(opacity: np.ndarray) -> np.ndarray:
    """The opacity as an 8-bit mask, uint8 [H, W] (255: opaque)."""
    return np.round(np.clip(opacity, 0, 1) * 255).astype(np.uint8)

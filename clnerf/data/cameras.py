"""Camera geometry: focal lengths, look-at poses, and scene boxes from cameras.

Poses are camera-to-world float [N, 4, 4] in the OpenGL convention (the camera
looks down -z); see :mod:`clnerf.data.dataset`.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import DataError

NERF_SYNTHETIC_HALF_SIZE = 1.5  # the scene box of NeRF-synthetic is [-1.5, 1.5]^3
NERF_SYNTHETIC_NEAR = 2.0  # and its rays are sampled over [2, 6]
NERF_SYNTHETIC_FAR = 6.0
NEAR_FLOOR = 0.01  # near is at least this fraction of the box diagonal
# A real capture's foreground box ends at this multiple of each view's near
# depth bound (or at its far bound, if nearer): for fern (bounds 17-19 to
# 65-80) the leaves lie in it and the wall behind them in the contracted space
# beyond.
FOREGROUND_DEPTH = 2.5
NEAR_MARGIN = 0.9  # rays start at this fraction of the nearest depth bound
# Depth bounds from structure-from-motion points: these percentiles of the
# depths of the points a view sees (as LLFF's imgs2poses takes 0.1 and 99.9).
POINT_DEPTH_PERCENTILES = (0.1, 99.9)
MIN_POINTS_PER_VIEW = 20
# A real capture's world is rescaled so that its nearest depth bound lies at
# 1 / NEAR_UNIT (NeRF's LLFF loader, bd_factor 0.75): densities are per world
# unit, and a field starts out equally dense in every scene's own units only if
# the scenes are of one size (fern's raw bounds are 17-80 units, lego's box 3).
NEAR_UNIT = 0.75


def focal_from_angle(angle: float, size: float) -> float:
    """Focal length in pixels of a pinhole camera whose field of view spans
    ``angle`` radians over ``size`` pixels."""
    return 0.5 * size / math.tan(0.5 * angle)


def look_at(eyes: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world poses float32 [N, 4, 4] for cameras at ``eyes`` [N, 3]
    looking at ``target`` [3], rolled so that world ``up`` is up in the image.
    No eye may sit straight above or below the target."""
    forward = _normalise(np.asarray(target) - eyes)
    right = _normalise(np.cross(forward, np.asarray(up, dtype=float)))
    camera_up = np.cross(right, forward)
    poses = np.zeros((len(eyes), 4, 4), np.float32)
    poses[:, :3, 0] = right
    poses[:, :3, 1] = camera_up
    poses[:, :3, 2] = -forward
    poses[:, :3, 3] = eyes
    poses[:, 3, 3] = 1.0
    return poses


def cube(centre, half_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Corners (float32 [3] each) of the axis-aligned cube ``centre +- half_size``."""
    centre = np.asarray(centre, np.float32)
    return centre - np.float32(half_size), centre + np.float32(half_size)


def box_from_cameras(
    poses: np.ndarray, intrinsics: np.ndarray, width: int, height: int, where: str
):
    """A scene box (aabb_min, aabb_max, float32 [3]) for data that gives none.

    When the cameras look at a common point in front of all of them (an
    object-centric capture), the box is the cube around that point as wide as
    the median view is at that point's distance (for NeRF-synthetic's
    cameras: about [-1.45, 1.45]^3). Otherwise the cameras are taken to stand
    inside the scene, and the box is the cube around their mean position that
    holds all of them, as nerfstudio's default auto-scaled box does.
    ``where`` names the data in the error raised when neither works (all
    cameras at one spot).
    """
    focus = focus_point(poses)
    if focus is None:
        return _cube_around_cameras(poses[:, :3, 3], where)
    distance = np.linalg.norm(poses[:, :3, 3] - focus, axis=1)
    return cube(focus, float(np.median(distance * _tan_half_fov(intrinsics, width, height))))


def focus_point(poses: np.ndarray) -> np.ndarray | None:
    """The point nearest (in least squares) to every camera's optical axis, or
    None when that point is ill-defined (parallel axes) or not in front of
    every camera."""
    origins = poses[:, :3, 3].astype(np.float64)
    axes = _normalise(-poses[:, :3, 2].astype(np.float64))
    # [N, 3, 3]: each projects onto the plane normal to one camera's axis
    projectors = np.eye(3) - axes[:, :, None] * axes[:, None, :]
    normal_matrix = projectors.sum(axis=0)
    if np.linalg.cond(normal_matrix) > 1e6:
        return None
    point = np.linalg.solve(normal_matrix, np.einsum("nij,nj->i", projectors, origins))
    in_front = np.einsum("ni,ni->n", point - origins, axes) > 0
    return point if in_front.all() else None


def near_far_for_box(poses: np.ndarray, aabb_min: np.ndarray, aabb_max: np.ndarray):
    """(near, far): the nearest any camera is to the box (at least 1% of the
    box diagonal, for cameras inside it) and the farthest any box corner is
    from a camera."""
    origins = poses[:, :3, 3]
    to_box = np.maximum(np.maximum(aabb_min - origins, origins - aabb_max), 0.0)
    to_far_corner = np.maximum(np.abs(origins - aabb_min), np.abs(origins - aabb_max))
    floor = NEAR_FLOOR * float(np.linalg.norm(aabb_max - aabb_min))
    near = max(float(np.linalg.norm(to_box, axis=1).min()), floor)
    return near, float(np.linalg.norm(to_far_corner, axis=1).max())


def _cube_around_cameras(origins: np.ndarray, where: str):
    centre = origins.mean(axis=0)
    half_size = float(np.linalg.norm(origins - centre, axis=1).max())
    if half_size == 0.0:
        raise DataError(
            f"{where}: every camera is at the same position and none look at a "
            "common point: cannot derive a scene box"
        )
    return cube(centre, half_size)


def _tan_half_fov(intrinsics: np.ndarray, width: int, height: int) -> np.ndarray:
    """Per camera: tangent of the half-angle from the principal point to the
    nearest image edge (the narrowest half field of view), float [N]."""
    fx, fy, cx, cy = intrinsics.T
    return np.minimum(np.minimum(cx, width - cx) / fx, np.minimum(cy, height - cy) / fy)


def _normalise(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def box_from_depth_bounds(poses: np.ndarray, intrinsics: np.ndarray, width: int, height: int,
                          depth_bounds: np.ndarray):
    """The scene box (aabb_min, aabb_max, float32 [3]) of views whose
    content lies between known depths: the smallest box holding every
    view's frustum between its near and far depth (``depth_bounds`` float
    [N, 2], along the camera's -z axis), i.e. the 8 points where the rays
    through the image corners reach those depths."""
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64).T
    corners = []
    for u, v in ((0, 0), (width, 0), (0, height), (width, height)):
        # camera-frame direction of the corner, scaled to depth 1: [N, 3]
        corners.append(np.stack([(u - cx) / fx, -(v - cy) / fy, -np.ones_like(fx)], axis=1))
    rays = np.stack(corners, axis=1)  # [N, 4, 3]
    depths = np.asarray(depth_bounds, np.float64)[:, None, :, None]  # [N, 1, 2, 1]
    points = rays[:, :, None, :] * depths  # [N, 4, 2, 3] in camera frames
    rotation, origin = poses[:, None, None, :3, :3].astype(np.float64), poses[:, :3, 3]
    world = (rotation @ points[..., None])[..., 0] + origin[:, None, None, :]
    world = world.reshape(-1, 3)
    return world.min(axis=0).astype(np.float32), world.max(axis=0).astype(np.float32)


def far_for_depth(depth: float, intrinsics: np.ndarray, width: int, height: int) -> float:
    """The ray distance at which the ray through the farthest image corner
    (of any view) reaches ``depth`` along its camera's axis."""
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64).T
    across = np.maximum(np.abs(cx), np.abs(width - cx)) / fx
    down = np.maximum(np.abs(cy), np.abs(height - cy)) / fy
    return float(depth * np.sqrt(1 + across**2 + down**2).max())


def foreground_box(poses: np.ndarray, intrinsics: np.ndarray, width: int, height: int,
                   depth_bounds: np.ndarray):
    """The foreground box (aabb_min, aabb_max, float32 [3]) and the rays'
    (near, far) of a real capture whose views see content between known
    depths (``depth_bounds`` float [N, 2]): the box holds every view's frustum
    from its near bound to FOREGROUND_DEPTH times it; rays start at
    NEAR_MARGIN of the nearest bound (the bounds are percentiles, so a few
    points lie nearer) and reach the farthest bound at any image corner."""
    bounds = np.asarray(depth_bounds, np.float64)
    foreground = np.stack([bounds[:, 0], np.minimum(bounds[:, 1], FOREGROUND_DEPTH * bounds[:, 0])],
                          axis=1)
    aabb_min, aabb_max = box_from_depth_bounds(poses, intrinsics, width, height, foreground)
    near = NEAR_MARGIN * float(bounds[:, 0].min())
    return aabb_min, aabb_max, near, far_for_depth(float(bounds[:, 1].max()), intrinsics, width,
                                                  height)


def depth_bounds_from_points(poses: np.ndarray, intrinsics: np.ndarray, width: int, height: int,
                             points: np.ndarray) -> np.ndarray | None:
    """Per view (near, far) float32 [N, 2]: the POINT_DEPTH_PERCENTILES of the
    depths (along the camera's -z axis) of the ``points`` float [P, 3] in
    front of it that project into its image (through a pinhole: a bound
    needs no lens); None when a view sees fewer
    than MIN_POINTS_PER_VIEW of them."""
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64).T
    bounds = []
    for k, pose in enumerate(np.asarray(poses, np.float64)):
        local = (np.asarray(points, np.float64) - pose[:3, 3]) @ pose[:3, :3]  # camera frame
        depth = -local[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cx[k] + fx[k] * local[:, 0] / depth
            v = cy[k] - fy[k] * local[:, 1] / depth
        seen = (depth > 0) & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
        if seen.sum() < MIN_POINTS_PER_VIEW:
            return None
        bounds.append(np.percentile(depth[seen], POINT_DEPTH_PERCENTILES))
    return np.asarray(bounds, np.float32)


def rescaled_to_near(poses: np.ndarray, depth_bounds: np.ndarray, points=None):
    """(poses, depth_bounds, points, scale): a real capture in the world
    scaled by ``scale = 1 / (NEAR_UNIT * nearest bound)`` about the origin
    (camera positions, bounds and points float32 multiplied by it)."""
    scale = 1.0 / (NEAR_UNIT * float(np.min(depth_bounds[:, 0])))
    poses = poses.copy()
    poses[:, :3, 3] *= scale
    points = None if points is None else (points * scale).astype(np.float32)
    return poses, (depth_bounds * scale).astype(np.float32), points, scale

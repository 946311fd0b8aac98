"""Cameras of the viewer: the browser's camera as clnerf renders it, the
training cameras kept beside a run for drawing as frustums, and where the
page's camera starts.

viser reports a client's camera as ``P_world = R p_camera + t`` with R the
unit quaternion ``wxyz`` in the OpenCV convention (the camera looks down +z,
+y down in the image), its vertical field of view and the canvas size in
device pixels. clnerf's poses are camera-to-world in the OpenGL convention
(looking down -z, +y up; :mod:`clnerf.data.dataset`), so::

    pose = [[R diag(1, -1, -1), t], [0, 0, 0, 1]]

and a frame of w x h pixels for a canvas of W x H, with
``f = (H / 2) / tan(fov / 2)``, has intrinsics
``(f w / W, f h / H, w / 2, h / 2)``: it covers the canvas exactly, which
stretches it over the canvas when it is smaller.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError

OPENCV_FROM_OPENGL = np.diag([1.0, -1.0, -1.0])  # flips the camera's y and z axes
CAMERAS_FILE = "cameras.json"  # beside a run's checkpoint: its training cameras
INITIAL_DISTANCE = 1.3  # the page's camera starts this much farther out than the training ones


@dataclass(frozen=True)
class ViewCamera:
    """A client's camera: where it is and the canvas it fills."""

    pose: np.ndarray  # float64 [4, 4] camera-to-world, OpenGL convention
    fov_y: float  # vertical field of view, radians
    width: int  # canvas size in device pixels
    height: int

    @classmethod
    def from_viser(cls, wxyz, position, fov_y: float, width: int, height: int) -> "ViewCamera":
        from viser.transforms import SO3

        pose = np.eye(4)
        pose[:3, :3] = SO3(np.asarray(wxyz, np.float64)).as_matrix() @ OPENCV_FROM_OPENGL
        pose[:3, 3] = position
        return cls(pose, float(fov_y), int(width), int(height))

    def frame_size(self, scale: float) -> tuple[int, int]:
        """(width, height) of a frame ``scale`` times the canvas (at least 1 x 1)."""
        return (max(1, round(self.width * scale)), max(1, round(self.height * scale)))

    def intrinsics(self, width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) of a ``width`` x ``height`` frame covering the canvas."""
        focal = 0.5 * self.height / math.tan(0.5 * self.fov_y)
        return (focal * width / self.width, focal * height / self.height, 0.5 * width,
                0.5 * height)

    def transforms_frame(self, width: int, height: int) -> dict:
        """This camera as a frame of a transforms file (``clnerf render
        --poses FILE --size WxH`` renders it)."""
        fx, fy, cx, cy = self.intrinsics(width, height)
        return {"transform_matrix": np.round(self.pose, 6).tolist(), "fl_x": round(fx, 4),
                "fl_y": round(fy, 4), "cx": cx, "cy": cy, "w": width, "h": height}


def viser_pose(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz [4], position [3]) of a camera-to-world OpenGL ``pose`` [4, 4] in
    viser's OpenCV convention (for drawing a frustum)."""
    from viser.transforms import SO3

    pose = np.asarray(pose, np.float64)
    return SO3.from_matrix(pose[:3, :3] @ OPENCV_FROM_OPENGL).wxyz, pose[:3, 3].copy()


@dataclass(frozen=True)
class TrainingCameras:
    """The cameras of a training split, for frustums."""

    poses: np.ndarray  # float [N, 4, 4] camera-to-world, OpenGL convention
    intrinsics: np.ndarray  # float [N, 4] (fx, fy, cx, cy) in pixels
    width: int
    height: int

    @classmethod
    def of_split(cls, split) -> "TrainingCameras":
        return cls(split.poses, split.intrinsics, split.width, split.height)

    def write(self, path: Path):
        """Write them as JSON (``CAMERAS_FILE`` of a run)."""
        Path(path).write_text(json.dumps(
            {"width": self.width, "height": self.height,
             "poses": np.round(self.poses.astype(np.float64), 6).tolist(),
             "intrinsics": np.round(self.intrinsics.astype(np.float64), 4).tolist()}) + "\n")

    @classmethod
    def read(cls, path: Path) -> "TrainingCameras":
        """The cameras written by :meth:`write`; DataError naming the file and
        the field when it is not such a file."""
        from ..data.transforms import read_json

        document = read_json(Path(path))
        sizes = {}
        for key in ("width", "height"):
            value = document.get(key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise DataError(f"{path}: {key}: expected an integer >= 1, got {value!r}")
            sizes[key] = value
        poses = _finite_array(document, "poses", (4, 4), path)
        intrinsics = _finite_array(document, "intrinsics", (4,), path)
        if len(intrinsics) != len(poses):
            raise DataError(f"{path}: intrinsics: expected one per pose ({len(poses)}), got "
                            f"{len(intrinsics)}")
        if not (intrinsics[:, :2] > 0).all():
            raise DataError(f"{path}: intrinsics: expected focal lengths > 0")
        return cls(poses, intrinsics, sizes["width"], sizes["height"])

    def frustum_fov(self, k: int) -> float:
        """Vertical field of view (radians) of camera ``k``."""
        return 2 * math.atan(0.5 * self.height / float(self.intrinsics[k][1]))


def _finite_array(document: dict, key: str, shape: tuple, path) -> np.ndarray:
    try:
        array = np.asarray(document.get(key), np.float64)
    except (TypeError, ValueError):
        array = np.empty(0)
    if array.ndim != 1 + len(shape) or array.shape[1:] != shape or not np.isfinite(array).all():
        raise DataError(f"{path}: {key}: expected a list of finite {'x'.join(map(str, shape))} "
                        "numbers")
    return array


def initial_view(camera: dict) -> dict:
    """Where the page's camera starts: the first view of an orbit at
    INITIAL_DISTANCE times the training cameras' radius and at their
    elevation (``camera``: a run record's ``scene.camera``), with their
    vertical field of view; the orbit's centre is what the mouse orbits
    around, the cameras' up the scene's up."""
    from ..outputs.camera_paths import orbit_poses

    pose = orbit_poses({**camera, "radius": INITIAL_DISTANCE * camera["radius"]}, 1)[0]
    return {"position": pose[:3, 3].astype(np.float64), "look_at": np.asarray(camera["centre"]),
            "up": np.asarray(camera["up"]),
            "fov": 2 * math.atan(0.5 * camera["height"] / camera["intrinsics"][1])}

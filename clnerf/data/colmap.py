"""COLMAP sparse models: ``cameras``, ``images`` and ``points3D``, binary
(``.bin``) or text (``.txt``), with the photos in ``images/`` beside them.

The layout every photogrammetry pipeline writes: a dataset folder holding
``sparse/0/`` (or ``sparse/``, or the model files themselves) and
``images/`` (plus ``images_K/`` copies shrunk by K, read as
:mod:`clnerf.data.photos` picks them). The files are read by this module
(tests/test_colmap.py checks it against pycolmap's reader); the formats are
COLMAP's (``colmap/scene/reconstruction_io.cc``):

- cameras: id, model, width, height, parameters. Models SIMPLE_PINHOLE
  (f, cx, cy), PINHOLE (fx, fy, cx, cy), SIMPLE_RADIAL (f, cx, cy, k),
  RADIAL (f, cx, cy, k1, k2), OPENCV (fx, fy, cx, cy, k1, k2, p1, p2) and
  OPENCV_FISHEYE (fx, fy, cx, cy, k1, k2, k3, k4); the radial ones are
  OpenCV's model with the missing coefficients 0 (:mod:`clnerf.data.lens`).
- images: id, the world-to-camera rotation as a quaternion (qw, qx, qy, qz)
  and translation, the camera id, the file name, and the image's 2D points.
- points3D (optional): id, position, colour, error, track. Their positions
  are kept as ``Dataset.points``.

COLMAP's camera frame is OpenCV's (x right, y down, z forward); clnerf's
camera-to-world pose is the inverse of [R | t] with its y and z axes
negated, in COLMAP's world frame. The registered images are sorted by name
and every 8th is held out (the protocol of mip-NeRF 360). A COLMAP model is
a real capture, so the scene is unbounded: where its points give each view
depth bounds (:func:`clnerf.data.cameras.depth_bounds_from_points`), the box
is the foreground they imply and the world is rescaled, as for LLFF data
(:func:`clnerf.data.cameras.foreground_box`); without points it comes from
the cameras (:func:`clnerf.data.cameras.box_from_cameras`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from .cameras import (
    box_from_cameras,
    depth_bounds_from_points,
    foreground_box,
    near_far_for_box,
    rescaled_to_near,
)
from .dataset import EVERY_8TH_HELD_OUT, Dataset, Downscale
from .lens import FISHEYE, OPENCV, PINHOLE, combined_lens
from .photos import image_folders, load_photo_splits, pick_image_folder

MODEL_FOLDERS = ("sparse/0", "sparse", ".")  # where a dataset folder keeps its model
MODEL_FILES = ("cameras", "images")  # required; points3D is optional
# model id: (name, parameter names); the ids and orders are COLMAP's
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", ("f", "cx", "cy")),
    1: ("PINHOLE", ("fx", "fy", "cx", "cy")),
    2: ("SIMPLE_RADIAL", ("f", "cx", "cy", "k")),
    3: ("RADIAL", ("f", "cx", "cy", "k1", "k2")),
    4: ("OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    5: ("OPENCV_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
}
# the models COLMAP has besides those, with their parameter counts
OTHER_CAMERA_MODELS = {6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
                       9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
                       11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16)}
MODEL_IDS = {name: model_id for model_id, (name, _) in CAMERA_MODELS.items()}
SUPPORTED = ", ".join(name for name, _ in CAMERA_MODELS.values())


@dataclass
class Camera:
    model: str  # a name in CAMERA_MODELS
    width: int
    height: int
    params: tuple[float, ...]  # in the model's order

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels."""
        p = dict(zip(CAMERA_MODELS[MODEL_IDS[self.model]][1], self.params))
        return p.get("fx", p.get("f")), p.get("fy", p.get("f")), p["cx"], p["cy"]

    def lens(self) -> tuple[str, tuple[float, ...]]:
        """(lens model, coefficients) in clnerf.data.lens's terms."""
        p = dict(zip(CAMERA_MODELS[MODEL_IDS[self.model]][1], self.params))
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            return PINHOLE, ()
        if self.model == "OPENCV_FISHEYE":
            return FISHEYE, (p["k1"], p["k2"], p["k3"], p["k4"])
        return OPENCV, (p.get("k1", p.get("k", 0.0)), p.get("k2", 0.0), p.get("p1", 0.0),
                        p.get("p2", 0.0), 0.0)


@dataclass
class Image:
    camera_id: int
    name: str  # the file, relative to the photo folder
    rotation: np.ndarray  # float64 [4] (qw, qx, qy, qz), world to camera
    translation: np.ndarray  # float64 [3], world to camera

    def cam_to_world(self) -> np.ndarray:
        """Camera-to-world float64 [4, 4] in clnerf's OpenGL camera axes."""
        world_to_camera = np.eye(4)
        world_to_camera[:3, :3] = quaternion_matrix(self.rotation)
        world_to_camera[:3, 3] = self.translation
        return np.linalg.inv(world_to_camera) @ np.diag([1.0, -1.0, -1.0, 1.0])


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """The rotation float64 [3, 3] of the quaternion (w, x, y, z), normalised."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# ------------------------------------------------------------------ finding


def find_model(folder: Path) -> Path | None:
    """The folder holding a COLMAP model (cameras and images, .bin or .txt)
    in or under ``folder`` (MODEL_FOLDERS), or None."""
    for sub in MODEL_FOLDERS:
        model = folder / sub
        if all(_model_file(model, name) is not None for name in MODEL_FILES):
            return model
    return None


def _model_file(model: Path, name: str) -> Path | None:
    """``model/<name>.bin``, else ``.txt`` (COLMAP prefers binary), or None."""
    for suffix in (".bin", ".txt"):
        if (model / f"{name}{suffix}").is_file():
            return model / f"{name}{suffix}"
    return None


def photo_root(folder: Path, model: Path) -> Path:
    """The folder whose images/ (or images_K/) holds the photos: ``folder``,
    or for a model folder given itself, the one above it (``sparse/``) or
    two above (``sparse/0``)."""
    for candidate in (folder, model.parent, model.parent.parent):
        if image_folders(candidate):
            return candidate
    return folder


# ------------------------------------------------------------------ reading


def read_model(model: Path) -> tuple[dict[int, Camera], dict[int, Image], np.ndarray | None]:
    """The cameras, images and point positions (float32 [P, 3], or None
    without a points3D file) of the COLMAP model in the folder ``model``."""
    cameras_file, images_file = (_model_file(model, name) for name in MODEL_FILES)
    points_file = _model_file(model, "points3D")
    cameras = (_read_cameras_bin if cameras_file.suffix == ".bin" else _read_cameras_txt)(
        cameras_file)
    images = (_read_images_bin if images_file.suffix == ".bin" else _read_images_txt)(
        images_file)
    points = None
    if points_file is not None:
        points = (_read_points_bin if points_file.suffix == ".bin" else _read_points_txt)(
            points_file)
    for image_id, image in images.items():
        if image.camera_id not in cameras:
            raise DataError(f"{images_file}: image {image_id} ({image.name}): camera_id "
                            f"{image.camera_id} is not in {cameras_file}")
    return cameras, images, points


class _Binary:
    """Little-endian fields read in order from a file's bytes; a short read
    is a DataError saying what was being read."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as exc:
            raise DataError(f"{path}: cannot read ({exc.strerror})") from None
        self.offset = 0

    def take(self, layout: str, what: str) -> tuple:
        size = struct.calcsize("<" + layout)
        if self.offset + size > len(self.data):
            raise DataError(f"{self.path}: truncated: the file ends at byte {len(self.data)} "
                            f"while reading {what}")
        values = struct.unpack_from("<" + layout, self.data, self.offset)
        self.offset += size
        return values

    def name(self, what: str) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise DataError(f"{self.path}: truncated: no end to {what}")
        raw, self.offset = self.data[self.offset:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise DataError(f"{self.path}: {what} is not UTF-8 text") from None

    def skip(self, count: int, size: int, what: str):
        if self.offset + count * size > len(self.data):
            raise DataError(f"{self.path}: truncated: the file ends at byte {len(self.data)} "
                            f"while reading {what}")
        self.offset += count * size

    def finish(self):
        if self.offset != len(self.data):
            raise DataError(f"{self.path}: {len(self.data) - self.offset} bytes after the "
                            "last record: not a COLMAP model file of this kind")


def _camera(model, width, height, params, where: str) -> Camera:
    """A checked camera of ``model`` (a name in text files, an id in
    binary ones); ``where`` names the file and camera."""
    model_id = MODEL_IDS.get(model) if isinstance(model, str) else model
    if model_id not in CAMERA_MODELS:
        others = {model_id: name for model_id, (name, _) in OTHER_CAMERA_MODELS.items()}
        name = model if isinstance(model, str) else others.get(model)
        what = (f"camera model {name} is not supported" if name in others.values()
                else f"unknown camera model {model!r}")
        raise DataError(f"{where}: model: {what}: expected one of {SUPPORTED}")
    name = CAMERA_MODELS[model_id][0]
    names = CAMERA_MODELS[model_id][1]
    if len(params) != len(names):
        raise DataError(f"{where}: params: {name} has {len(names)} parameters "
                        f"({', '.join(names)}), got {len(params)}")
    if width < 1 or height < 1:
        raise DataError(f"{where}: width, height: expected positive sizes, got {width}x{height}")
    if not np.isfinite(params).all():
        raise DataError(f"{where}: params: expected finite numbers, got {list(params)}")
    camera = Camera(name, int(width), int(height), tuple(float(p) for p in params))
    if min(camera.intrinsics()[:2]) <= 0:
        raise DataError(f"{where}: params: expected positive focal lengths, got {list(params)}")
    return camera


def _read_cameras_bin(path: Path) -> dict[int, Camera]:
    reader = _Binary(path)
    (count,) = reader.take("Q", "the number of cameras")
    cameras = {}
    for index in range(count):
        camera_id, model_id, width, height = reader.take("IiQQ", f"camera {index}")
        where = f"{path}: camera {camera_id}"
        if model_id not in CAMERA_MODELS:
            _camera(model_id, width, height, (), where)  # raises, naming the model
        n_params = len(CAMERA_MODELS[model_id][1])
        params = reader.take("d" * n_params, f"the params of camera {camera_id}")
        cameras[camera_id] = _camera(model_id, width, height, params, where)
    reader.finish()
    return cameras


def _read_images_bin(path: Path) -> dict[int, Image]:
    reader = _Binary(path)
    (count,) = reader.take("Q", "the number of images")
    images = {}
    for index in range(count):
        image_id, *pose, camera_id = reader.take("I7dI", f"image {index}")
        name = reader.name(f"the name of image {image_id}")
        (n_points,) = reader.take("Q", f"the 2D point count of image {image_id}")
        reader.skip(n_points, 24, f"the 2D points of image {image_id}")
        images[image_id] = _image(image_id, pose, camera_id, name, f"{path}: image {image_id}")
    reader.finish()
    return images


def _read_points_bin(path: Path) -> np.ndarray:
    reader = _Binary(path)
    (count,) = reader.take("Q", "the number of points")
    points = np.empty((count, 3))
    for index in range(count):
        point_id, *xyz = reader.take("Q3d3Bd", f"point {index}")[:4]
        (track,) = reader.take("Q", f"the track length of point {point_id}")
        reader.skip(track, 8, f"the track of point {point_id}")
        points[index] = xyz
    reader.finish()
    return _checked_points(points, path)


def _image(image_id, pose, camera_id, name, where: str) -> Image:
    pose = np.asarray(pose, np.float64)
    if not np.isfinite(pose).all() or np.linalg.norm(pose[:4]) == 0:
        raise DataError(f"{where}: qw, qx, qy, qz, tx, ty, tz: expected finite numbers and a "
                        f"non-zero quaternion, got {pose.tolist()}")
    if not name:
        raise DataError(f"{where}: name: expected an image file name, got an empty one")
    return Image(int(camera_id), name, pose[:4], pose[4:])


def _checked_points(points: np.ndarray, path: Path) -> np.ndarray:
    if not np.isfinite(points).all():
        raise DataError(f"{path}: point positions must be finite numbers")
    return points.astype(np.float32)


def _text_records(path: Path):
    """(line number, fields) of each line of a COLMAP text file that is not
    a comment; empty lines are kept (an image without 2D points has one)."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read as text ({exc})") from None
    return [(number, line.split()) for number, line in enumerate(lines, 1)
            if not line.startswith("#")]


def _numbers(fields: list[str], kind, where: str, what: str) -> list:
    try:
        return [kind(field) for field in fields]
    except ValueError:
        raise DataError(f"{where}: {what}: expected {'integers' if kind is int else 'numbers'}, "
                        f"got {' '.join(fields)!r}") from None


def _read_cameras_txt(path: Path) -> dict[int, Camera]:
    cameras = {}
    for number, fields in _text_records(path):
        if not fields:
            continue
        where = f"{path}: line {number}"
        if len(fields) < 4:
            raise DataError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got "
                            f"{' '.join(fields)!r}")
        camera_id, width, height = _numbers([fields[0], *fields[2:4]], int, where,
                                             "CAMERA_ID, WIDTH, HEIGHT")
        params = _numbers(fields[4:], float, where, "PARAMS")
        cameras[camera_id] = _camera(fields[1], width, height, params,
                                     f"{where} (camera {camera_id})")
    return cameras


def _read_images_txt(path: Path) -> dict[int, Image]:
    records = _text_records(path)
    while records and not records[-1][1]:
        records.pop()  # trailing empty lines
    if len(records) % 2:
        records.append((records[-1][0] + 1, []))  # the last image's 2D points line
    images = {}
    for (number, fields), _ in zip(records[::2], records[1::2]):
        where = f"{path}: line {number}"
        if len(fields) < 10:
            raise DataError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                            f"got {' '.join(fields)!r}")
        (image_id,) = _numbers(fields[:1], int, where, "IMAGE_ID")
        pose = _numbers(fields[1:8], float, where, "QW QX QY QZ TX TY TZ")
        (camera_id,) = _numbers(fields[8:9], int, where, "CAMERA_ID")
        images[image_id] = _image(image_id, pose, camera_id, " ".join(fields[9:]),
                                  f"{where} (image {image_id})")
    return images


def _read_points_txt(path: Path) -> np.ndarray:
    rows = []
    for number, fields in _text_records(path):
        if fields:
            if len(fields) < 8:
                raise DataError(f"{path}: line {number}: expected POINT3D_ID X Y Z R G B "
                                f"ERROR TRACK[], got {' '.join(fields)!r}")
            rows.append(_numbers(fields[1:4], float, f"{path}: line {number}", "X Y Z"))
    return _checked_points(np.asarray(rows, np.float64).reshape(-1, 3), path)


# ------------------------------------------------------------------ loading


def load_colmap(folder: Path, model: Path, scale: Downscale, background, progress: bool,
                splits) -> Dataset:
    """The COLMAP dataset in ``folder`` whose model is in ``model``."""
    cameras, images, points = read_model(model)
    where = str(_model_file(model, "images"))
    if not images:
        raise DataError(f"{where}: no registered images")
    ordered = sorted(images.values(), key=lambda image: image.name)
    sizes = {(cameras[image.camera_id].height, cameras[image.camera_id].width)
             for image in ordered}
    if len(sizes) > 1:
        raise DataError(f"{_model_file(model, 'cameras')}: cameras of {len(sizes)} image sizes "
                        f"({', '.join(f'{w}x{h}' for h, w in sorted(sizes))}): expected one size")
    full_size = sizes.pop()
    root = photo_root(folder, model)
    image_folder = pick_image_folder(
        root, full_size, scale, lambda candidate: _photo(candidate, ordered[0].name, where),
        where)
    paths = [_photo(image_folder.path, image.name, where) for image in ordered]
    lens, distortion = combined_lens([cameras[image.camera_id].lens() for image in ordered], where)
    poses = np.stack([image.cam_to_world() for image in ordered]).astype(np.float32)
    intrinsics = np.array([cameras[image.camera_id].intrinsics() for image in ordered])
    height, width = full_size
    depth_bounds = (None if points is None
                    else depth_bounds_from_points(poses, intrinsics, width, height, points))
    if depth_bounds is not None:
        poses, depth_bounds, points, _ = rescaled_to_near(poses, depth_bounds, points)
    views = {"poses": poses, "intrinsics": intrinsics, "names": [i.name for i in ordered],
             "lens": lens, "distortion": distortion, "depth_bounds": depth_bounds}
    loaded = load_photo_splits(paths, image_folder, views, splits, background, folder.name,
                               progress, where)
    if depth_bounds is None:
        aabb_min, aabb_max = box_from_cameras(poses, intrinsics, width, height, where)
        near, far = near_far_for_box(poses, aabb_min, aabb_max)
    else:
        aabb_min, aabb_max, near, far = foreground_box(poses, intrinsics, width, height,
                                                       depth_bounds)
    return Dataset(
        name=folder.name,
        source=str(folder),
        exposure_varies=True,
        **loaded,
        split_rule=EVERY_8TH_HELD_OUT,
        aabb_min=aabb_min,
        aabb_max=aabb_max,
        near=near,
        far=far,
        background=np.asarray(background, np.float32),
        unbounded=True,
        points=points,
    )


def _photo(folder: Path, name: str, where: str) -> Path:
    """The photo ``name`` in ``folder``: as named, or with the same stem and
    another image suffix (images_K/ copies are often PNGs of JPEGs)."""
    path = folder / name
    if path.is_file():
        return path
    stem = str(path.with_suffix(""))
    for suffix in (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG"):
        if Path(stem + suffix).is_file():
            return Path(stem + suffix)
    raise DataError(f"{where}: image {name!r} not found in {folder}")

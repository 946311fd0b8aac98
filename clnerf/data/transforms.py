"""Reading ``transforms*.json`` files: Blender / NeRF-synthetic, instant-ngp
and nerfstudio share one layout, parsed here.

A file holds a ``frames`` list; each frame has a ``file_path`` (relative to
the file's folder, ``.png`` implied when it has no such file as written) and
a camera-to-world ``transform_matrix`` in the OpenGL convention. Intrinsics
come from the fields below, per frame or at the top level (a frame's own
value wins): ``fl_x``/``fl_y`` in pixels or ``camera_angle_x``/``_y`` in
radians, ``cx``/``cy`` (default: the image centre) and ``w``/``h`` (checked
against the image when given).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from .cameras import focal_from_angle
from .dataset import Split, holdout_indices
from .images import load_views

POSITIVE_FIELDS = ("fl_x", "fl_y", "w", "h")
ANGLE_FIELDS = ("camera_angle_x", "camera_angle_y")
FINITE_FIELDS = ("cx", "cy")
CAMERA_FIELDS = POSITIVE_FIELDS + ANGLE_FIELDS + FINITE_FIELDS
DISTORTION_FIELDS = ("k1", "k2", "k3", "k4", "p1", "p2")
UNSUPPORTED_CAMERA_MODELS = ("OPENCV_FISHEYE", "FISHEYE624", "EQUIRECTANGULAR")
BOTTOM_ROW = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass
class Frame:
    """One frame of a transforms file, its image not yet decoded."""

    image: Path  # the image file, resolved
    name: str  # file_path as the transforms file writes it
    pose: np.ndarray  # float32 [4, 4] camera-to-world
    camera: dict[str, float]  # its intrinsics fields, top-level ones merged in
    where: str  # "<file>: frames[i]", for messages


def read_json(path: Path) -> dict:
    """The JSON object in ``path``; DataError (with the line) when it is not one."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise DataError(f"{path}: not UTF-8 text, expected JSON") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataError(
            f"{path}: malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"
        ) from None
    if not isinstance(document, dict):
        raise DataError(f"{path}: expected a JSON object at the top level, got {_kind(document)}")
    return document


def read_frames(path: Path, document: dict, allow_outside: bool) -> list[Frame]:
    """The frames of the transforms ``document`` read from ``path``, each
    with its image located and its pose and intrinsics fields checked."""
    _check_camera_model(path, document)
    top_level = _camera_fields(document, f"{path}: ")
    frames = document.get("frames")
    if frames is None:
        raise DataError(f"{path}: missing key 'frames' (expected a list of frames)")
    if not isinstance(frames, list):
        raise DataError(f"{path}: frames: expected a list, got {_kind(frames)}")
    if not frames:
        raise DataError(f"{path}: frames is empty: expected at least one frame")
    return [
        _read_frame(path, index, entry, top_level, allow_outside)
        for index, entry in enumerate(frames)
    ]


def hold_out(frames: list[Frame], where: str) -> tuple[list[Frame], list[Frame]]:
    """(training frames, test frames), every 8th frame held out for testing."""
    train, test = holdout_indices(len(frames), where)
    return [frames[i] for i in train], [frames[i] for i in test]


def load_train_test(
    train: list[Frame], test: list[Frame], factor: int, background, name: str, progress: bool
) -> tuple[Split, Split]:
    """The training and test splits of ``train`` and ``test`` frames (see
    :func:`load_split`), checked to share one image size."""
    train_split = load_split(train, factor, background, f"{name} train", progress)
    test_split = load_split(test, factor, background, f"{name} test", progress)
    train_size = (train_split.width, train_split.height)
    test_size = (test_split.width, test_split.height)
    if test_size != train_size:
        raise DataError(
            f"{test[0].image}: image is {test_size[0] * factor}x{test_size[1] * factor} but "
            f"{train[0].image} is {train_size[0] * factor}x{train_size[1] * factor} (W x H): "
            "all images must have one size"
        )
    return train_split, test_split


def load_split(
    frames: list[Frame], factor: int, background, description: str, progress: bool
) -> Split:
    """Decode the images of ``frames``, downscaled by ``factor`` and
    composited onto ``background``, with intrinsics scaled to match."""
    images, alpha, (height, width) = load_views(
        [frame.image for frame in frames], factor, background, description, progress
    )
    intrinsics = np.array([intrinsics_of(frame, width, height) for frame in frames]) / factor
    return Split(
        images=images,
        alpha=alpha,
        poses=np.stack([frame.pose for frame in frames]),
        intrinsics=intrinsics.astype(np.float32),
        names=[frame.name for frame in frames],
    )


def intrinsics_of(frame: Frame, width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels of ``frame``'s full-resolution image of
    size ``width`` x ``height``."""
    camera = frame.camera
    for field, actual in (("w", width), ("h", height)):
        if field in camera and camera[field] != actual:
            raise DataError(
                f"{frame.where}: {field} is {camera[field]:g} but {frame.image} is "
                f"{width}x{height} (W x H)"
            )
    fx = _focal(camera, "x", width)
    fy = _focal(camera, "y", height) if _has_focal(camera, "y") else fx
    return fx, fy, camera.get("cx", 0.5 * width), camera.get("cy", 0.5 * height)


def pose_matrix(value, where: str) -> np.ndarray:
    """``value`` as a camera-to-world float32 [4, 4] with bottom row (0, 0, 0, 1)."""
    try:
        matrix = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: expected a 4x4 matrix of numbers") from None
    if matrix.shape != (4, 4):
        raise DataError(f"{where}: expected a 4x4 matrix, got shape {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise DataError(f"{where}: expected finite numbers, got {matrix[~np.isfinite(matrix)][0]}")
    if not np.allclose(matrix[3], BOTTOM_ROW, atol=1e-6):
        raise DataError(f"{where}: expected bottom row (0, 0, 0, 1), got {tuple(matrix[3])}")
    return matrix.astype(np.float32)


def number(value, where: str) -> float:
    """``value`` as a finite float; DataError naming ``where`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DataError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def positive_number(value, where: str) -> float:
    """``value`` as a finite float > 0."""
    result = number(value, where)
    if result <= 0:
        raise DataError(f"{where}: expected a positive number, got {value!r}")
    return result


def _read_frame(path: Path, index: int, entry, top_level: dict, allow_outside: bool) -> Frame:
    where = f"{path}: frames[{index}]"
    if not isinstance(entry, dict):
        raise DataError(f"{where}: expected an object, got {_kind(entry)}")
    for key in ("file_path", "transform_matrix"):
        if key not in entry:
            raise DataError(f"{where}: missing key '{key}'")
    file_path = entry["file_path"]
    if not isinstance(file_path, str) or not file_path:
        raise DataError(f"{where}.file_path: expected a file name, got {file_path!r}")
    camera = {**top_level, **_camera_fields(entry, f"{where}.")}
    if not _has_focal(camera, "x"):
        raise DataError(f"{where}: no camera_angle_x or fl_x, at the top level or in the frame")
    return Frame(
        image=_image_path(path.parent, file_path, f"{where}.file_path", allow_outside),
        name=file_path,
        pose=pose_matrix(entry["transform_matrix"], f"{where}.transform_matrix"),
        camera=camera,
        where=where,
    )


def _camera_fields(entry: dict, prefix: str) -> dict[str, float]:
    """The intrinsics fields present in ``entry``, each checked; ``prefix``
    + field name says where a bad one is."""
    fields = {}
    for field in CAMERA_FIELDS:
        if field not in entry:
            continue
        location = prefix + field
        if field in ANGLE_FIELDS:
            fields[field] = _angle(entry[field], location)
        elif field in POSITIVE_FIELDS:
            fields[field] = positive_number(entry[field], location)
        else:
            fields[field] = number(entry[field], location)
    return fields


def _angle(value, where: str) -> float:
    angle = positive_number(value, where)
    if angle >= math.pi:
        raise DataError(f"{where}: expected a field of view in radians below pi, got {value!r}")
    return angle


def _has_focal(camera: dict, axis: str) -> bool:
    return f"fl_{axis}" in camera or f"camera_angle_{axis}" in camera


def _focal(camera: dict, axis: str, size: int) -> float:
    """Focal length along ``axis`` ("x" or "y") of an image ``size`` pixels
    long on that axis: ``fl_<axis>``, else from ``camera_angle_<axis>``."""
    if f"fl_{axis}" in camera:
        return camera[f"fl_{axis}"]
    return focal_from_angle(camera[f"camera_angle_{axis}"], size)


def _image_path(folder: Path, file_path: str, where: str, allow_outside: bool) -> Path:
    """The image ``file_path`` names, relative to ``folder``: as written, or
    with ``.png`` appended. Paths leaving ``folder`` (by ``..`` or absolute)
    are refused unless ``allow_outside``; symbolic links are not followed for
    this check, so a linked image folder is fine."""
    root = os.path.abspath(folder)
    candidate = Path(os.path.abspath(os.path.join(root, file_path)))
    if not allow_outside and os.path.commonpath([root, candidate]) != root:
        raise DataError(
            f"{where}: {file_path!r} is outside the dataset folder {root} "
            "(pass --allow-outside, or allow_outside=True in Python, to accept it)"
        )
    options = (
        [candidate] if candidate.suffix.lower() == ".png" else [candidate, Path(f"{candidate}.png")]
    )
    for option in options:
        if option.is_file():
            return option
    tried = " or ".join(str(option) for option in options)
    raise DataError(f"{where}: image {file_path!r} not found (no file {tried})")


def _check_camera_model(path: Path, document: dict) -> None:
    """Refuse the non-pinhole camera models of nerfstudio; warn that lens
    distortion coefficients are ignored."""
    model = document.get("camera_model")
    if model in UNSUPPORTED_CAMERA_MODELS:
        raise DataError(
            f"{path}: camera_model {model} is not supported: expected a pinhole "
            "(perspective) camera such as PINHOLE or OPENCV"
        )
    distorted = [field for field in DISTORTION_FIELDS if document.get(field)]
    if distorted:
        warnings.warn(
            f"{path}: lens distortion ({', '.join(distorted)}) is ignored; "
            "undistort the images for a sharper result"
        )


def _kind(value) -> str:
    return type(value).__name__

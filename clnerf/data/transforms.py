"""Reading ``transforms*.json`` files: Blender / NeRF-synthetic, instant-ngp
and nerfstudio share one layout, parsed here.

A file holds a ``frames`` list; each frame has a ``file_path`` (relative to
the file's folder, ``.png`` implied when it has no such file as written) and
a camera-to-world ``transform_matrix`` in the OpenGL convention. Intrinsics
come from the fields below, per frame or at the top level (a frame's own
value wins): ``fl_x``/``fl_y`` in pixels or ``camera_angle_x``/``_y`` in
radians, ``cx``/``cy`` (default: the image centre) and ``w``/``h`` (checked
against the image when given).

Lens distortion, as instant-ngp and nerfstudio write it (same places, same
precedence): ``k1, k2, k3, p1, p2`` of OpenCV's radial-tangential model, or
``k1..k4`` of its fisheye model when ``camera_model`` is ``OPENCV_FISHEYE``
or ``is_fisheye`` is true (absent coefficients are 0). The rays go through
the lens (:mod:`clnerf.data.lens`); a lens that cannot be inverted over the
image is refused.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from .cameras import focal_from_angle
from .dataset import SPLITS, Downscale, Split, holdout_indices
from .images import image_size, load_views
from .lens import COEFFICIENTS, FISHEYE, OPENCV, check_lens, combined_lens

POSITIVE_FIELDS = ("fl_x", "fl_y", "w", "h")
ANGLE_FIELDS = ("camera_angle_x", "camera_angle_y")
DISTORTION_FIELDS = ("k1", "k2", "k3", "k4", "p1", "p2")
FINITE_FIELDS = ("cx", "cy") + DISTORTION_FIELDS
CAMERA_FIELDS = POSITIVE_FIELDS + ANGLE_FIELDS + FINITE_FIELDS
# nerfstudio's camera_model values of the lenses clnerf models
PERSPECTIVE_CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
FISHEYE_CAMERA_MODELS = ("OPENCV_FISHEYE",)
CAMERA_MODELS = PERSPECTIVE_CAMERA_MODELS + FISHEYE_CAMERA_MODELS
BOTTOM_ROW = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass
class Frame:
    """One frame of a transforms file, its image not yet decoded."""

    image: Path  # the image file, resolved
    name: str  # file_path as the transforms file writes it
    pose: np.ndarray  # float32 [4, 4] camera-to-world
    camera: dict  # its intrinsics and lens fields, top-level ones merged in
    where: str  # "<file>: frames[i]", for messages
    source: Path  # the transforms file
    lens: tuple[str, tuple[float, ...]]  # (lens model, coefficients): see lens_from_fields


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
    top_level = camera_fields(document, f"{path}: ")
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


def hold_out(frames: list[Frame], where: str) -> dict[str, list[Frame]]:
    """The frames of each split, every 8th frame held out for "test"."""
    return {name: [frames[i] for i in indices]
            for name, indices in holdout_indices(len(frames), where).items()}


def load_splits(
    frames: dict[str, list[Frame]],
    splits,
    scale: Downscale,
    background,
    name: str,
    progress: bool,
) -> dict[str, Split | None]:
    """The splits named in ``splits`` (see :func:`load_split`), None for the
    others (their images are not read), checked to share one image size. The
    downscale factor comes from the size of the first image."""
    wanted = [split for split in SPLITS if split in splits]
    first = frames[wanted[0]][0].image
    factor = scale.factor_for(*image_size(first), str(first))
    loaded = {
        split: load_split(frames[split], factor, background, f"{name} {split}", progress)
        if split in wanted else None
        for split in SPLITS
    }
    sizes = {split: (loaded[split].width, loaded[split].height) for split in wanted}
    for split in wanted[1:]:
        if sizes[split] != sizes[wanted[0]]:
            (w, h), (w0, h0) = sizes[split], sizes[wanted[0]]
            raise DataError(
                f"{frames[split][0].image}: image is {w * factor}x{h * factor} but {first} is "
                f"{w0 * factor}x{h0 * factor} (W x H): all images must have one size"
            )
    return loaded


def load_split(
    frames: list[Frame], factor: int, background, description: str, progress: bool
) -> Split:
    """Decode the images of ``frames``, downscaled by ``factor`` and
    composited onto ``background``, with intrinsics scaled to match."""
    images, alpha, (height, width) = load_views(
        [frame.image for frame in frames], factor, background, description, progress
    )
    intrinsics = (np.array([intrinsics_of(frame, width, height) for frame in frames])
                  / factor).astype(np.float32)
    source = str(frames[0].source)
    lens, distortion = combined_lens([frame.lens for frame in frames], source)
    check_lens(lens, distortion, intrinsics, images.shape[2], images.shape[1], source)
    return Split(
        images=images,
        alpha=alpha,
        poses=np.stack([frame.pose for frame in frames]),
        intrinsics=intrinsics,
        names=[frame.name for frame in frames],
        lens=lens,
        distortion=distortion,
    )


def camera_arrays(frames: list[Frame]) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Poses float32 [N, 4, 4] and full-resolution intrinsics float64 [N, 4]
    of ``frames``, and the (H, W) they hold for, read from the first image's
    header (no image is decoded)."""
    height, width = image_size(frames[0].image)
    intrinsics = np.array([intrinsics_of(frame, width, height) for frame in frames])
    return np.stack([frame.pose for frame in frames]), intrinsics, (height, width)


def intrinsics_of(frame: Frame, width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels of ``frame``'s full-resolution image of
    size ``width`` x ``height``."""
    return intrinsics_from_fields(frame.camera, width, height, frame.where, str(frame.image))


def intrinsics_from_fields(
    camera: dict, width: int, height: int, where: str, image: str
) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels from the checked intrinsics ``camera``
    fields (:func:`camera_fields`) of an image ``image`` of ``width`` x
    ``height`` pixels; DataError naming ``where`` when its w or h disagree."""
    for field, actual in (("w", width), ("h", height)):
        if field in camera and camera[field] != actual:
            raise DataError(
                f"{where}: {field} is {camera[field]:g} but {image} is "
                f"{width}x{height} (W x H)"
            )
    fx = _focal(camera, "x", width)
    fy = _focal(camera, "y", height) if has_focal(camera, "y") else fx
    return fx, fy, camera.get("cx", 0.5 * width), camera.get("cy", 0.5 * height)


def lens_from_fields(camera: dict, where: str) -> tuple[str, tuple[float, ...]]:
    """(lens model, coefficients) from checked fields (:func:`camera_fields`),
    see the module docstring; DataError for coefficients its model does not have."""
    fisheye = camera.get("camera_model") in FISHEYE_CAMERA_MODELS or camera.get("is_fisheye")
    model = FISHEYE if fisheye else OPENCV
    for field in DISTORTION_FIELDS:
        if camera.get(field) and field not in COEFFICIENTS[model]:
            has = ("the fisheye model (camera_model OPENCV_FISHEYE or is_fisheye) has k1..k4"
                   if fisheye else "the perspective model has k1, k2, k3, p1, p2; k4 belongs "
                   "to the fisheye model (camera_model OPENCV_FISHEYE or is_fisheye)")
            raise DataError(f"{where}: {field} is {camera[field]:g}, but {has}")
    return model, tuple(float(camera.get(name, 0.0)) for name in COEFFICIENTS[model])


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
    camera = {**top_level, **camera_fields(entry, f"{where}.")}
    if not has_focal(camera, "x"):
        raise DataError(f"{where}: no camera_angle_x or fl_x, at the top level or in the frame")
    return Frame(
        image=_image_path(path.parent, file_path, f"{where}.file_path", allow_outside),
        name=file_path,
        pose=pose_matrix(entry["transform_matrix"], f"{where}.transform_matrix"),
        camera=camera,
        where=where,
        source=path,
        lens=lens_from_fields(camera, where),
    )


def camera_fields(entry: dict, prefix: str) -> dict:
    """The intrinsics and lens fields present in ``entry``, each checked;
    ``prefix`` + field name says where a bad one is."""
    fields = {}
    if "camera_model" in entry:
        fields["camera_model"] = _camera_model(entry["camera_model"], prefix + "camera_model")
    if "is_fisheye" in entry:
        if not isinstance(entry["is_fisheye"], bool):
            raise DataError(f"{prefix}is_fisheye: expected true or false, "
                            f"got {entry['is_fisheye']!r}")
        fields["is_fisheye"] = entry["is_fisheye"]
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


def has_focal(camera: dict, axis: str) -> bool:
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


def _camera_model(value, where: str) -> str:
    """nerfstudio's ``camera_model``: one of the lenses clnerf models."""
    if value not in CAMERA_MODELS:
        raise DataError(f"{where}: camera_model {value!r} is not supported: expected one of "
                        f"{', '.join(CAMERA_MODELS)}")
    return value


def _kind(value) -> str:
    return type(value).__name__

"""``clnerf poses``: camera poses of a folder of photos by structure from
motion (COLMAP's, through pycolmap, on the CPU), written as a
``transforms.json`` that clnerf and instant-ngp both read.

Steps (each with a progress bar): SIFT features of every photo, matching of
every pair (``exhaustive``; ``sequential`` for video frames in order), and
incremental mapping, which registers the photos one by one. The largest
reconstruction is kept; fewer than MIN_REGISTERED photos, or less than
MIN_REGISTERED_SHARE of them, registered is an error that says how many did.

All photos share one camera (they must have one size), of the model asked
for (OPENCV by default: focal lengths, principal point, k1, k2, p1, p2),
refined by bundle adjustment. The output folder holds:

- ``transforms.json``: the camera at the top level (``camera_model``,
  ``fl_x, fl_y, cx, cy, w, h`` and the lens's ``k1, k2, p1, p2`` or
  ``k1..k4``, as instant-ngp and nerfstudio name them), one frame per
  registered photo (``file_path`` ``images/<name>``, ``transform_matrix``
  camera-to-world in the OpenGL convention, in COLMAP's world frame), and
  instant-ngp's ``aabb_scale``, ``scale`` and ``offset``: the unit cube
  around the scene the cameras look at (:func:`clnerf.data.cameras.box_from_cameras`),
  scaled up by the smallest power of two that holds 99% of the sparse points;
- ``images``: a link to the photo folder (so that the paths stay inside the
  dataset folder), unless the photos are inside it already;
- ``colmap/``: COLMAP's database and model (``colmap/sparse/0``), readable
  by COLMAP and by clnerf.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..errors import DataError, UsageError
from .cameras import box_from_cameras
from .colmap import Camera, Image, read_model
from .images import image_size
from .lens import FISHEYE, OPENCV, PINHOLE
from .ngp import TRANSFORMS_FILE
from .photos import folder_images

CAMERA_MODELS = ("OPENCV", "OPENCV_FISHEYE", "SIMPLE_RADIAL", "PINHOLE")  # --camera-model
MATCHERS = ("exhaustive", "sequential")
MIN_PHOTOS = 3
MIN_REGISTERED = 3
MIN_REGISTERED_SHARE = 0.5
POINTS_SHARE = 0.99  # aabb_scale: the cube holds this share of the sparse points
MAX_AABB_SCALE = 128  # instant-ngp's largest
WORK_FOLDER = "colmap"
PHOTOS_LINK = "images"
# transforms.json lens fields of each lens model, in the order of its coefficients
LENS_FIELDS = {OPENCV: ("k1", "k2", "p1", "p2", "k3"), FISHEYE: ("k1", "k2", "k3", "k4")}
NERFSTUDIO_CAMERA_MODELS = {PINHOLE: "PINHOLE", OPENCV: "OPENCV", FISHEYE: "OPENCV_FISHEYE"}


def estimate_poses(photos: Path, out: Path, camera_model: str = "OPENCV",
                   matcher: str = "exhaustive", progress: bool = True, log=print) -> dict:
    """Run structure from motion on the photos in ``photos`` and write
    ``out/transforms.json`` (see the module docstring). Returns a summary:
    photos, registered, seconds per step, the transforms file."""
    pycolmap = _pycolmap()
    names = _photo_names(photos)
    out.mkdir(parents=True, exist_ok=True)
    work = out / WORK_FOLDER
    if work.exists():
        shutil.rmtree(work)
    (work / "sparse").mkdir(parents=True)
    database = work / "database.db"
    pycolmap.set_random_seed(0)
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR  # its log lines bury the bars
    seconds = {}

    start = time.monotonic()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    for name in tqdm(names, desc="poses: features", unit="photo", disable=not progress):
        pycolmap.extract_features(database, photos, image_names=[name],
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  device=pycolmap.Device.cpu)
        reader.existing_camera_id = 1  # the first photo's camera (in a new database) for all
    seconds["features"] = time.monotonic() - start

    start = time.monotonic()
    with tqdm(total=1, desc=f"poses: {matcher} matching", disable=not progress) as bar:
        match = pycolmap.match_exhaustive if matcher == "exhaustive" else pycolmap.match_sequential
        match(database, device=pycolmap.Device.cpu)
        bar.update(1)
    seconds["matching"] = time.monotonic() - start

    start = time.monotonic()
    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = MIN_REGISTERED
    with tqdm(total=len(names), desc="poses: mapping", unit="photo",
              disable=not progress) as bar:
        reconstructions = pycolmap.incremental_mapping(
            database, photos, work / "sparse", options,
            initial_image_pair_callback=lambda: bar.update(2),
            next_image_callback=lambda: bar.update(1))
    seconds["mapping"] = time.monotonic() - start

    model = _largest(reconstructions, work / "sparse", names, photos)
    document = transforms_document(*read_model(model), _photo_link(photos, out))
    (out / TRANSFORMS_FILE).write_text(json.dumps(document, indent=2) + "\n")
    summary = {"photos": len(names), "registered": len(document["frames"]),
               "seconds": {step: round(s, 2) for step, s in seconds.items()},
               "transforms": str(out / TRANSFORMS_FILE), "model": str(model)}
    unregistered = sorted(set(names) - {Path(f["file_path"]).name for f in document["frames"]})
    if unregistered:
        log(f"clnerf poses: {len(unregistered)} photo(s) did not register and are left out: "
            f"{', '.join(unregistered[:10])}{' ...' if len(unregistered) > 10 else ''}")
    return summary


def _pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise UsageError("clnerf poses needs pycolmap: pip install 'clnerf[poses]' "
                         "(or pip install pycolmap)") from None
    return pycolmap


def _photo_names(photos: Path) -> list[str]:
    """The photo file names in ``photos``, checked to be enough and of one size."""
    if not photos.is_dir():
        raise DataError(f"{photos}: not a folder (expected a folder of photos)")
    paths = folder_images(photos)
    if len(paths) < MIN_PHOTOS:
        raise DataError(f"{photos}: {len(paths)} photo(s) (.png, .jpg, .jpeg): structure from "
                        f"motion needs at least {MIN_PHOTOS}, and many more to pose a scene well")
    first = image_size(paths[0])
    for path in paths[1:]:
        if image_size(path) != first:
            (h, w), (h0, w0) = image_size(path), first
            raise DataError(f"{path}: photo is {w}x{h} but {paths[0].name} is {w0}x{h0} "
                            "(W x H): all photos must have one size")
    return [path.name for path in paths]


def _largest(reconstructions: dict, sparse: Path, names: list[str], photos: Path) -> Path:
    """The model folder of the reconstruction that registered the most
    photos; DataError when too few registered."""
    counts = {index: rec.num_reg_images() for index, rec in reconstructions.items()}
    best = max(counts, key=counts.get) if counts else None
    registered = counts.get(best, 0)
    needed = max(MIN_REGISTERED, math.ceil(MIN_REGISTERED_SHARE * len(names)))
    if registered < needed:
        raise DataError(f"{photos}: structure from motion registered {registered} of "
                        f"{len(names)} photos, expected at least {needed}: take more photos "
                        "with more overlap between neighbours (a step of 10-20 degrees "
                        "around the scene), sharp and evenly lit")
    return sparse / str(best)


def _photo_link(photos: Path, out: Path) -> str:
    """The folder name, relative to ``out``, under which the photos are
    read: their own folder if it is inside ``out``, else a link ``images``."""
    photos, out = photos.resolve(), out.resolve()
    if os.path.commonpath([photos, out]) == str(out):
        return photos.relative_to(out).as_posix()
    link = out / PHOTOS_LINK
    if link.is_symlink() and link.resolve() == photos:
        return PHOTOS_LINK
    if link.exists() or link.is_symlink():
        raise UsageError(f"{link} exists and is not a link to {photos}: remove it, or give "
                         "another --out")
    link.symlink_to(photos, target_is_directory=True)
    return PHOTOS_LINK


def transforms_document(cameras: dict[int, Camera], images: dict[int, Image], points,
                        folder: str) -> dict:
    """The transforms.json of a COLMAP model with one camera, its photos
    read from ``folder`` (relative to the file)."""
    (camera,) = cameras.values()
    fx, fy, cx, cy = camera.intrinsics()
    lens, coefficients = camera.lens()
    ordered = sorted(images.values(), key=lambda image: image.name)
    poses = np.stack([image.cam_to_world() for image in ordered])
    document = {"camera_model": NERFSTUDIO_CAMERA_MODELS[lens],
                "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": camera.width,
                "h": camera.height}
    if lens == FISHEYE:
        document["is_fisheye"] = True
    document.update({name: value for name, value in zip(LENS_FIELDS.get(lens, ()), coefficients)
                     if name != "k3" or value})
    document.update(ngp_unit_cube(poses, np.array([fx, fy, cx, cy]), camera.width,
                                  camera.height, points))
    document["frames"] = [{"file_path": f"{folder}/{image.name}",
                           "transform_matrix": pose.tolist()}
                          for image, pose in zip(ordered, poses)]
    return document


def ngp_unit_cube(poses: np.ndarray, intrinsics: np.ndarray, width: int, height: int,
                  points) -> dict:
    """instant-ngp's ``scale``, ``offset`` and ``aabb_scale`` putting the
    box the cameras look at (box_from_cameras) in its unit cube, and
    aabb_scale times that cube around POINTS_SHARE of the points.

    instant-ngp maps a world point p to ``scale * (p_y, p_z, p_x) + offset``
    (clnerf.data.ngp.ngp_box inverts it), so the box centre c lands on
    (0.5, 0.5, 0.5) for ``offset = 0.5 - scale * (c_y, c_z, c_x)``."""
    low, high = box_from_cameras(poses.astype(np.float32), np.tile(intrinsics, (len(poses), 1)),
                                 width, height, TRANSFORMS_FILE)
    centre, side = (low + high) / 2.0, float(np.max(high - low))
    aabb_scale = 1
    if points is not None and len(points):
        reach = np.quantile(np.abs(np.asarray(points) - centre).max(axis=1), POINTS_SHARE)
        while aabb_scale < MAX_AABB_SCALE and aabb_scale * side / 2 < reach:
            aabb_scale *= 2
    scale = 1.0 / side
    offset = 0.5 - scale * centre[[1, 2, 0]]
    return {"aabb_scale": aabb_scale, "scale": scale, "offset": [float(v) for v in offset]}

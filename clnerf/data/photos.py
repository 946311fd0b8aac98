"""Photo folders of real captures (LLFF, COLMAP): the full-size photos in
``images/`` and copies shrunk by K in ``images_K/`` (as LLFF's and
mip-NeRF 360's scripts write them), read at the wanted downscale.

A downscale factor K (``--downscale``) counts against the full-size photos:
it reads ``images_K/`` if there is one, else area-averages the folder of the
largest factor that divides K (``images/`` counts as factor 1). A target
size (``clnerf eval``) reads the folder of the smallest images that are an
integer multiple of it. Intrinsics given for the full-size photos are scaled
by the chosen folder's image size over the full size (on each axis) and then
divided by the remaining factor.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError
from .dataset import SPLITS, Downscale, Split, holdout_indices
from .images import image_size, load_views
from .lens import check_lens

FULL_SIZE_FOLDER = "images"
FOLDER_PATTERN = re.compile(r"images(?:_(\d+))?")  # images, images_4, ...
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass
class ImageFolder:
    """The photo folder a loader reads, and how its images relate to the full size."""

    path: Path
    factor: int  # area downscale still to apply to its images
    scale: tuple[float, float]  # (x, y): its image size over the full size


def image_folders(root: Path) -> dict[int, Path]:
    """The photo folders in ``root`` by their factor: images/ is 1, images_K/ is K."""
    found = {}
    for entry in root.iterdir() if root.is_dir() else ():
        match = FOLDER_PATTERN.fullmatch(entry.name)
        if match and entry.is_dir():
            factor = int(match.group(1) or 1)
            if factor >= 1:
                found[factor] = entry
    return dict(sorted(found.items()))


def folder_images(folder: Path) -> list[Path]:
    """The image files of ``folder`` (png, jpg, jpeg in any case), sorted by name."""
    return sorted(path for path in folder.iterdir()
                  if path.suffix.lower() in IMAGE_SUFFIXES and path.is_file())


def pick_image_folder(root: Path, full_size: tuple[int, int], scale: Downscale,
                      first_image, where: str) -> ImageFolder:
    """The folder under ``root`` to read for ``scale``, given the full-size
    photos' (H, W) ``full_size``; ``first_image(folder)`` is the path of the
    folder's first view (whose header gives the folder's image size).
    DataError naming ``where`` when no folder serves."""
    folders = image_folders(root)
    if not folders:
        raise DataError(f"{where}: no photo folder beside it (expected {root / FULL_SIZE_FOLDER} "
                        "or images_K/ with the photos shrunk by K)")
    listed = ", ".join(f"{path.name}/" for path in folders.values())
    if scale.size is None:
        usable = [factor for factor in folders if scale.factor % factor == 0]
        if not usable:
            choices = " or ".join(str(factor) for factor in folders)
            raise DataError(f"{where}: --downscale {scale.factor} needs {FULL_SIZE_FOLDER}/ or "
                            f"images_K/ for a K dividing {scale.factor}; there is {listed}: "
                            f"pass --downscale {choices} (or a multiple)")
        chosen = max(usable)
        return _folder(folders[chosen], scale.factor // chosen, full_size, first_image, where)
    for factor in sorted(folders, reverse=True):  # the smallest images first
        height, width = image_size(first_image(folders[factor]))
        target_h, target_w = scale.size
        if height % target_h == 0 and width == (height // target_h) * target_w:
            return _folder(folders[factor], height // target_h, full_size, first_image, where)
    raise DataError(f"{where}: no photo folder ({listed}) holds images that an integer "
                    f"downscale brings to {scale.size[1]}x{scale.size[0]} (W x H)")


def _folder(path: Path, factor: int, full_size, first_image, where: str) -> ImageFolder:
    image = first_image(path)
    height, width = image_size(image)
    full_h, full_w = full_size
    if abs(width * full_h / full_w - height) > 1:
        raise DataError(f"{image}: image is {width}x{height} but {where} describes photos of "
                        f"{full_w}x{full_h} (W x H): not the same shape")
    Downscale(factor).factor_for(height, width, str(image))
    return ImageFolder(path, factor, (width / full_w, height / full_h))


def load_photo_splits(paths: list[Path], folder: ImageFolder, views: dict, splits, background,
                      name: str, progress: bool, where: str) -> dict[str, Split | None]:
    """Split the views (every 8th held out) and decode the ``splits`` asked for.

    Args:
        paths: the image file of each view, in ``folder``.
        folder: the folder chosen by :func:`pick_image_folder`.
        views: per-view arrays over all views: ``poses`` [N, 4, 4],
            ``intrinsics`` [N, 4] of the full-size photos, ``names``, and
            ``lens`` (a model name) with ``distortion`` ([N, C] or None), and
            ``depth_bounds`` ([N, 2] or None).
        where: the file describing the views, for messages.
    """
    indices = holdout_indices(len(paths), where)
    scale_x, scale_y = folder.scale
    full_intrinsics = np.asarray(views["intrinsics"], np.float64)
    intrinsics = full_intrinsics * np.array([scale_x, scale_y, scale_x, scale_y]) / folder.factor
    loaded = {}
    for split in SPLITS:
        if split not in splits:
            loaded[split] = None
            continue
        chosen = indices[split]
        images, alpha, _ = load_views([paths[i] for i in chosen], folder.factor, background,
                                      f"{name} {split}", progress)
        loaded[split] = Split(
            images=images, alpha=alpha, poses=np.asarray(views["poses"], np.float32)[chosen],
            intrinsics=intrinsics[chosen].astype(np.float32),
            names=[views["names"][i] for i in chosen], lens=views["lens"],
            distortion=_rows(views["distortion"], chosen),
            depth_bounds=_rows(views["depth_bounds"], chosen))
        check_lens(views["lens"], loaded[split].distortion, loaded[split].intrinsics,
                   images.shape[2], images.shape[1], where)
    return loaded


def _rows(array, chosen):
    return None if array is None else np.asarray(array, np.float32)[chosen]

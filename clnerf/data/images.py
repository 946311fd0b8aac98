"""Image files to float arrays: decoding, area downscaling, compositing, and
loading many views on a thread pool."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from itertools import chain
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from PIL import Image
from tqdm import tqdm

from ..errors import DataError
from .dataset import Downscale

PROGRESS_MIN_VIEWS = 16  # loads of fewer images show no progress bar
MAX_DECODE_THREADS = 8
FULL_SCALE = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}


def read_image(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Decode ``path`` to straight (not premultiplied) colour float32
    [H, W, 3] in [0, 1] and alpha float32 [H, W], or None for an image without
    an alpha channel. Grey images are spread to three channels."""
    try:
        pixels = iio.imread(path, plugin="pillow")
    except Exception as exc:  # Pillow fails in many ways (OSError, SyntaxError, ...)
        raise DataError(f"{path}: not a readable image ({exc})") from None
    scale = FULL_SCALE.get(pixels.dtype)
    if scale is None:
        raise DataError(f"{path}: expected 8- or 16-bit pixels, got {pixels.dtype}")
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.ndim != 3 or pixels.shape[2] not in (1, 2, 3, 4):
        raise DataError(
            f"{path}: expected a grey, grey+alpha, RGB or RGBA image, got shape {pixels.shape}"
        )
    values = pixels.astype(np.float32) / np.float32(scale)
    colour_channels = 1 if values.shape[2] <= 2 else 3
    colour = np.broadcast_to(values[:, :, :colour_channels], values.shape[:2] + (3,))
    alpha = values[:, :, colour_channels] if values.shape[2] in (2, 4) else None
    return colour, alpha


def image_size(path: Path) -> tuple[int, int]:
    """(H, W) of the image file ``path``, read from its header (nothing is decoded)."""
    try:
        with Image.open(path) as image:
            width, height = image.size
    except Exception as exc:  # Pillow fails in many ways (OSError, SyntaxError, ...)
        raise DataError(f"{path}: not a readable image ({exc})") from None
    return height, width


def block_mean(array: np.ndarray, factor: int) -> np.ndarray:
    """Average ``array`` [H, W, ...] over ``factor`` x ``factor`` pixel blocks
    -> float32 [H / factor, W / factor, ...]; ``factor`` must divide H and W.
    Sums rows of blocks, then columns: numpy reduces one axis at a time much
    faster than two at once."""
    if factor == 1:
        return array
    height, width = array.shape[:2]
    rest = array.shape[2:]
    rows = array.reshape(height // factor, factor, width, *rest).sum(axis=1, dtype=np.float32)
    blocks = rows.reshape(height // factor, width // factor, factor, *rest).sum(axis=2)
    return blocks / np.float32(factor * factor)


def composite(premultiplied: np.ndarray, alpha: np.ndarray | None, background) -> np.ndarray:
    """Colour float32 [H, W, 3] of premultiplied colour [H, W, 3] with
    coverage ``alpha`` [H, W] over a ``background`` colour [3]."""
    if alpha is None:
        return np.ascontiguousarray(premultiplied, dtype=np.float32)
    background = np.asarray(background, np.float32)
    result = premultiplied + (1.0 - alpha)[:, :, None] * background
    return np.minimum(result, 1.0, out=result)  # rounding may overshoot 1 by an ulp


def downscaled_view(colour: np.ndarray, alpha: np.ndarray | None, factor: int, background):
    """Area-downscale straight ``colour`` [H, W, 3] and ``alpha`` [H, W] (or
    None) by ``factor`` and composite -> (rgb float32 [h, w, 3], alpha float32
    [h, w] or None). Colour is averaged premultiplied, so that whatever colour
    a file stores under transparent pixels (often black) cannot bleed into
    the edges of objects."""
    premultiplied = colour if alpha is None else colour * alpha[:, :, None]
    premultiplied = block_mean(premultiplied, factor)
    alpha = None if alpha is None else block_mean(alpha, factor)
    return composite(premultiplied, alpha, background), alpha


def load_view(path: Path, factor: int, background):
    """One image file, downscaled and composited: (rgb float32 [h, w, 3],
    alpha float32 [h, w] or None, full-resolution size (H, W))."""
    colour, alpha = read_image(path)
    height, width = colour.shape[:2]
    Downscale(factor).factor_for(height, width, str(path))  # it divides this image too
    rgb, alpha = downscaled_view(colour, alpha, factor, background)
    return rgb, alpha, (height, width)


def load_views(paths: list[Path], factor: int, background, description: str, progress: bool):
    """Decode ``paths`` in parallel, each downscaled by ``factor`` and
    composited onto ``background``.

    Returns (images float32 [N, h, w, 3], alpha float32 [N, h, w] or None when
    no image has an alpha channel (images without one count as opaque), and
    the full-resolution size (H, W) shared by all of them).
    """
    load = partial(load_view, factor=factor, background=background)
    first = load(paths[0])  # its size sets the size of the arrays
    threads = min(MAX_DECODE_THREADS, os.cpu_count() or 1, len(paths))
    executor = ThreadPoolExecutor(max_workers=threads)
    try:
        views = chain([first], executor.map(load, paths[1:]))
        show = progress and len(paths) >= PROGRESS_MIN_VIEWS
        views = tqdm(views, total=len(paths), desc=description, unit="image", disable=not show)
        return _stack_views(views, paths, first)
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


def _stack_views(views, paths: list[Path], first):
    """Copy the (rgb, alpha, size) of each view into arrays for all of them,
    checking that every image has the size of the first."""
    rgb, _, size = first
    images = np.empty((len(paths),) + rgb.shape, np.float32)
    alphas = np.ones((len(paths),) + rgb.shape[:2], np.float32)
    has_alpha = np.zeros(len(paths), bool)
    for index, (rgb, alpha, view_size) in enumerate(views):
        if view_size != size:
            raise DataError(
                f"{paths[index]}: image is {view_size[1]}x{view_size[0]} but {paths[0]} is "
                f"{size[1]}x{size[0]} (W x H): all images must have one size"
            )
        images[index] = rgb
        if alpha is not None:
            alphas[index] = alpha
            has_alpha[index] = True
    return images, (alphas if has_alpha.any() else None), size

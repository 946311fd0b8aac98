"""The loaded form of every dataset: a :class:`Dataset` of two :class:`Split` s.

Conventions shared by every loader:

- Poses are camera-to-world 4x4 matrices in the Blender/OpenGL convention:
  the camera looks down its -z axis, +y is up in the image, +x is right.
- Pixel (row i, column j) covers the square [j, j+1) x [i, i+1) of the image
  plane; its centre is (j + 0.5, i + 0.5). The camera-frame direction through
  image point (u, v) is ((u - cx) / fx, -(v - cy) / fy, -1). Under this
  convention an area downscale by K divides fx, fy, cx and cy by exactly K.
  A lens with distortion (:mod:`clnerf.data.lens`) maps the undistorted
  point to the distorted one in normalized coordinates, so its coefficients
  hold at every downscale.
- Colours are display (sRGB-encoded) values in [0, 1], already composited
  onto :attr:`Dataset.background`; ``alpha`` keeps the coverage so that a
  trainer can composite onto another colour (``rgb + (1 - alpha) * (new -
  background)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from .lens import PINHOLE

SPLITS = ("train", "test")  # the splits of a Dataset, in the order loaders read them
OWN_TEST_SPLIT = "own test split"
EVERY_8TH_HELD_OUT = "every 8th view held out"
HOLDOUT_STRIDE = 8


@dataclass
class Split:
    """The views of one split, all of the same size and lens model."""

    images: np.ndarray  # float32 [N, H, W, 3] in [0, 1], composited onto the background
    alpha: np.ndarray | None  # float32 [N, H, W] in [0, 1]; None when no image had alpha
    poses: np.ndarray  # float32 [N, 4, 4] camera-to-world, OpenGL convention
    intrinsics: np.ndarray  # float32 [N, 4] (fx, fy, cx, cy) in pixels
    names: list[str]  # one per view: the image file as the dataset names it, or "view_007"
    lens: str = PINHOLE  # the lens model of every view: pinhole, opencv or fisheye
    # float32 [N, C]: each view's lens coefficients (clnerf.data.lens.COEFFICIENTS
    # [lens]: opencv k1, k2, p1, p2, k3; fisheye k1..k4); None for a pinhole
    distortion: np.ndarray | None = None
    # float32 [N, 2]: (near, far) depth along each camera's axis (-z) that the
    # view's content spans, where the data gives it (LLFF's poses_bounds.npy); else None
    depth_bounds: np.ndarray | None = None

    @property
    def num_views(self) -> int:
        return self.images.shape[0]

    @property
    def height(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]

    def select(self, indices: np.ndarray) -> Split:
        """The views at ``indices`` (int [M]), in that order."""
        return Split(
            images=self.images[indices],
            alpha=None if self.alpha is None else self.alpha[indices],
            poses=self.poses[indices],
            intrinsics=self.intrinsics[indices],
            names=[self.names[i] for i in indices],
            lens=self.lens,
            distortion=None if self.distortion is None else self.distortion[indices],
            depth_bounds=None if self.depth_bounds is None else self.depth_bounds[indices],
        )


@dataclass
class Dataset:
    """A scene ready for training: its splits, its box and its camera range.

    A loader asked for some of the splits only (``load_dataset(...,
    splits=("test",))``, as ``clnerf eval`` does) decodes no image of the
    others: they are None.
    """

    name: str  # e.g. "lego", "builtin"
    source: str  # the path it was loaded from, or "built-in scene (seed 0)"
    train: Split | None
    test: Split | None
    split_rule: str  # OWN_TEST_SPLIT or EVERY_8TH_HELD_OUT, for the training log
    aabb_min: np.ndarray  # float32 [3], scene box corner in world units
    aabb_max: np.ndarray  # float32 [3]
    near: float  # no ray needs samples closer to its camera than this
    far: float  # nor farther than this (in a bounded scene)
    background: np.ndarray  # float32 [3], the colour the images were composited onto
    # Whether the scene goes on beyond the box (a real capture's background):
    # the box is then its foreground, and training contracts what lies beyond.
    unbounded: bool = False
    # Whether the photos' exposure and white balance may drift from shot to
    # shot: True for COLMAP models and instant-ngp / nerfstudio photos without
    # alpha (casual captures); False for renders (Blender, tiny-NeRF, the
    # built-in scene) and LLFF captures (on fern, colour transforms cost 0.1 to
    # 0.2 dB). It turns per-image appearance on by default (clnerf.stages.appearance).
    exposure_varies: bool = False
    # float32 [P, 3]: world positions of the scene points structure from motion
    # found (a COLMAP model's points3D), where the data has them; else None
    points: np.ndarray | None = None

    def split(self, name: str) -> Split:
        """The split ``name`` ("train" or "test"); it must have been loaded."""
        split = getattr(self, name) if name in SPLITS else None
        if split is None:
            raise ValueError(f"split {name!r} was not loaded (have: {self.loaded_splits})")
        return split

    @property
    def loaded_splits(self) -> list[str]:
        return [name for name in SPLITS if getattr(self, name) is not None]

    @property
    def height(self) -> int:
        """H of every image, in every loaded split (the loaders check this)."""
        return self.split(self.loaded_splits[0]).height

    @property
    def width(self) -> int:
        """W of every image, in every loaded split."""
        return self.split(self.loaded_splits[0]).width


@dataclass(frozen=True)
class Downscale:
    """How a loader shrinks the images: area-averaged by ``factor``, or to
    ``size`` (H, W), the factor then read off the images' own size (so that
    data at any resolution can be evaluated at a model's)."""

    factor: int = 1
    size: tuple[int, int] | None = None

    def factor_for(self, height: int, width: int, where: str) -> int:
        """The factor for images of ``height`` x ``width`` pixels; DataError
        naming ``where`` when it does not divide them (or does not reach
        ``size``)."""
        if self.size is None:
            factor = self.factor
        else:
            target_h, target_w = self.size
            factor = height // target_h if height % target_h == 0 else 0
            if factor < 1 or width != factor * target_w:
                raise DataError(
                    f"{where}: images are {width}x{height} (W x H); no integer downscale "
                    f"gives {target_w}x{target_h}"
                )
        if height % factor or width % factor:
            raise DataError(
                f"{where}: downscale {factor} does not divide the image size "
                f"{width}x{height} (W x H)"
            )
        return factor


def holdout_indices(num_views: int, where: str) -> dict[str, np.ndarray]:
    """The view indices (int64 [M]) of each split when a dataset has no test
    split of its own: every 8th view (0, 8, 16, ...) is held out for "test",
    the rest is "train". ``where`` names the data in the error raised for
    fewer than two views."""
    if num_views < 2:
        raise DataError(
            f"{where}: {num_views} view(s): at least 2 are needed to hold one out for testing"
        )
    index = np.arange(num_views)
    held_out = index % HOLDOUT_STRIDE == 0
    return {"train": index[~held_out], "test": index[held_out]}

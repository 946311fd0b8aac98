"""Per-image appearance: an affine colour transform of each training image's
rendered colours (kernels/appearance.cl).

Photos of one scene differ in exposure and white balance from shot to shot;
a field that must reproduce every photo exactly learns those differences as
floaters or view-dependent colour. Ray ``r`` of training image ``i`` is
given the colour::

    c' = A_i c + b_i,    A_i = I + D_i     (c: the composited colour, real [3])

with a trainable ``A_i`` (real [3, 3]) and ``b_i`` (real [3]) per image, held
as ``transforms: real [N, 12]``, row ``i`` = (``D_i`` row-major, ``b_i``) and
starting at zero (the identity). A diagonal ``A_i`` is an exposure and
white-balance gain, the rest mixes channels (a tint), ``b_i`` a black level.
Held-out views, which belong to no training image, are rendered with the
mean transform (the mean of the ``A_i`` and of the ``b_i``,
:func:`held_out_transform`), as nerfacto renders with the mean code.

How it relates to nerfacto's appearance code: nerfacto gives each image a
learnt latent vector (32 numbers) that is fed, with the view direction and
the density features, into the colour MLP, so the code can change any
sample's colour in any way the MLP can express. The transform here acts
after compositing, on the pixel, exactly as a camera's exposure, white
balance and a colour matrix do: it models a change of the whole photo's
colours that is the same everywhere in the image and linear (affine) in the
scene's colour, and nothing else. It cannot model what differs between the
photos in the scene itself (moving shadows, lights switched on, changing
sky, transient objects), a non-linear tone curve (a gamma or an S-curve that
differs from photo to photo, or clipped highlights), or vignetting and other
changes across the image. In exchange it adds 12 numbers per image, three
small kernels per step and no cost to the field.

The gradients (``g = dL/dc'`` of each ray)::

    dL/dc   = A_i^T g                                per ray
    dL/dD_i = sum over the rays of image i of g c^T  per image
    dL/db_i = sum over the rays of image i of g

The per-image sums run one work-item per image over the batch in order (the
batch picks ~1-32k rays of ~20-300 images: a few microseconds to a
millisecond), deterministic and free of atomics.
"""

from __future__ import annotations

import numpy as np

from .buffers import output
from .stage import Stage

LOCAL_SIZE = 32  # per-ray kernels
CHUNK_RAYS = 256  # rays per partial sum of the per-image gradient
TRANSFORM_SIZE = 12  # D row-major [9], then b [3]


def identity_transforms(n_images: int, dtype) -> np.ndarray:
    """``n_images`` identity transforms, real [N, 12] (zeros: A = I, b = 0)."""
    return np.zeros((n_images, TRANSFORM_SIZE), dtype)


def held_out_transform(transforms: np.ndarray) -> np.ndarray:
    """The transform of a view that is no training image, real [1, 12]: the
    mean over the images of A_i and of b_i (the rows of ``transforms``, real
    [N, 12]), summed in float64 and rounded once to their dtype."""
    transforms = np.asarray(transforms)
    return transforms.astype(np.float64).mean(axis=0, keepdims=True).astype(transforms.dtype)


def matrices(transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A [N, 3, 3], b [N, 3])`` of the rows of ``transforms`` (real [N, 12])."""
    transforms = np.asarray(transforms)
    return (np.eye(3) + transforms[:, :9].reshape(-1, 3, 3), transforms[:, 9:].copy())


class Appearance(Stage):
    """The colour transforms, forward and backward; the parameters are the
    caller's (a ``transforms`` buffer real [N, 12]).

    Args:
        rt: the runtime (default: the process-wide one).
        dtype: float32 or float64.
        source: replacement text of ``kernels/appearance.cl`` (mutation tests).
    """

    kernel_file = "appearance.cl"

    def __init__(self, rt=None, dtype="float", source: str | None = None):
        super().__init__(rt, dtype, source, CHUNK_RAYS=CHUNK_RAYS)
        self._forward = self.kernel("appearance_forward")
        self._backward_color = self.kernel("appearance_backward_color")
        self._backward_transforms = self.kernel("appearance_backward_transforms")

    def forward(self, transforms, color, image_index, out=None):
        """Enqueue ``out[r] = A_i color[r] + b_i``, ``i = image_index[r]``.

        Args:
            transforms: real [N, 12], rows (D_i row-major, b_i), A_i = I + D_i.
            color: real [R, 3], the composited colours.
            image_index: int32 [R], each ray's row of ``transforms`` (in [0, N)).
            out: optional output buffer real [R, 3] (not ``color`` itself).

        Returns:
            ``out`` real [R, 3].
        """
        self._check(transforms, color, image_index)
        out = output(self.rt, out, color.shape, self.dtype, "out")
        if color.shape[0]:
            # transforms: real [N, 12]; image_index: int32 [R]; color, out: real [R, 3]
            self.rt.launch(self._forward, color.shape[0], LOCAL_SIZE, color.shape[0],
                           transforms, image_index, color, out)
        return out

    def backward(self, transforms, color, image_index, dout, dtransforms, dcolor=None):
        """Enqueue the gradients through :meth:`forward`.

        Args:
            transforms, color, image_index: the forward's inputs.
            dout: real [R, 3], the loss gradient of the forward's output.
            dtransforms: real [N, 12], overwritten with the transforms' gradient.
            dcolor: optional output buffer real [R, 3] (not ``dout`` itself).

        Returns:
            ``dcolor`` real [R, 3], the loss gradient of ``color``.
        """
        self._check(transforms, color, image_index)
        self.check_dtype(dout=dout, dtransforms=dtransforms)
        if dout.shape != color.shape or dtransforms.shape != transforms.shape:
            raise ValueError(f"dout must be {list(color.shape)} and dtransforms "
                             f"{list(transforms.shape)}, got {list(dout.shape)} and "
                             f"{list(dtransforms.shape)}")
        dcolor = output(self.rt, dcolor, color.shape, self.dtype, "dcolor")
        n_rays, n_images = color.shape[0], transforms.shape[0]
        if n_rays:
            # transforms: real [N, 12]; image_index: int32 [R]; dout, dcolor: real [R, 3]
            self.rt.launch(self._backward_color, n_rays, LOCAL_SIZE, n_rays, transforms,
                           image_index, dout, dcolor)
        # image_index: int32 [R]; color, dout: real [R, 3] -> dtransforms: real [N, 12];
        # one work-item per image
        self.rt.launch(self._backward_transforms, n_images, 1, n_rays, n_images, image_index,
                       color, dout, dtransforms)
        return dcolor

    def _check(self, transforms, color, image_index):
        self.check_dtype(transforms=transforms, color=color)
        n_rays = color.shape[0]
        if transforms.ndim != 2 or transforms.shape[1] != TRANSFORM_SIZE:
            raise ValueError(f"transforms must be [N, {TRANSFORM_SIZE}], "
                             f"got {list(transforms.shape)}")
        if color.shape != (n_rays, 3) or image_index.shape != (n_rays,) \
                or image_index.dtype != np.int32:
            raise ValueError(f"color must be [R, 3] and image_index int32 [R], got "
                             f"{list(color.shape)} and {image_index.dtype} "
                             f"{list(image_index.shape)}")

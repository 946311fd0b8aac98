"""Rays stage: training pixel picks, their target colours, camera rays, and
clipping to the scene box (``kernels/rays.cl``).

Cameras follow the Blender/OpenGL convention (looking down -z, x right, y up,
image rows downward). A pixel is addressed by an image index and a pixel index
``v * width + u`` within that image; the ray of pixel (u, v) passes through its
centre::

    d_cam = ((u + 1/2 - cx) / fx, -(v + 1/2 - cy) / fy, -1)
    d = R d_cam / |R d_cam|,  o = t,   cam_to_world = [[R, t], [0, 1]]

A stage built for a distorting lens (``Rays(rt, dtype, lens="opencv")`` or
``"fisheye"``) takes each image's distortion coefficients and makes d_cam by
inverting the lens per pixel (:mod:`clnerf.data.lens`: the models, the
float64 twin of the kernel's Newton iterations and their convergence bound).

Every method only enqueues work and accepts preallocated outputs (``out=``).
"""

from __future__ import annotations

import numpy as np

from ..data.lens import COEFFICIENTS, LENS_ITERATIONS, LENS_MODELS, PINHOLE
from .buffers import output
from .stage import Stage, vector_argument

LOCAL_SIZE = 64  # work-group size of every kernel here (fixed: no recompiles)


def philox_key(seed: int):
    """The Philox key (two 32-bit words, low word first) of a 64-bit seed."""
    seed = int(seed) & 0xFFFF_FFFF_FFFF_FFFF
    return vector_argument("uint2", (seed & 0xFFFF_FFFF, seed >> 32))


def real3(values, real: str):
    """A ``real3`` kernel argument from three numbers."""
    return vector_argument(f"{real}3", (float(v) for v in values))


def check_int32(**arrays):
    """Raise TypeError unless every named index array is int32."""
    for name, arr in arrays.items():
        if arr.dtype != np.int32:
            raise TypeError(f"{name} has dtype {arr.dtype}, expected int32")


def lens_defines(lens: str) -> dict:
    """The build defines of the ray kernel for a lens model: none for a
    pinhole (the kernel builds as it always has), else LENS_OPENCV or
    LENS_FISHEYE and the Newton step count."""
    if lens not in LENS_MODELS:
        raise ValueError(f"unknown lens model {lens!r}: choose from {', '.join(LENS_MODELS)}")
    if lens == PINHOLE:
        return {}
    return {f"LENS_{lens.upper()}": True, "LENS_ITERATIONS": LENS_ITERATIONS}


class Rays(Stage):
    """Kernels of ``rays.cl``; see the module docstring for the camera model.

    Args:
        lens: the camera's lens model (pinhole, opencv or fisheye): which
            ray kernel :meth:`from_pixels` runs.
        other arguments: as :class:`Stage`.
    """

    kernel_file = "rays.cl"

    def __init__(self, rt=None, dtype=np.float32, source=None, lens: str = PINHOLE, **defines):
        super().__init__(rt, dtype, source, **lens_defines(lens), **defines)
        self.lens = lens

    def pick_pixels(self, n_rays: int, n_images: int, pixels_per_image: int,
                    seed: int, step: int, out=None):
        """Uniform random training pixels for one step, drawn on the device.

        Ray r reads Philox4x32-10 keyed by ``seed`` at counter
        (r, 0, step, stream): the same (seed, step) always gives the same
        picks. The flat index ``image * pixels_per_image + pixel`` is uniform
        over all pixels (at most 2^31 - 1 of them).

        Returns (image_index, pixel_index), int32 [R] each.
        """
        if n_images * pixels_per_image >= 2**31:
            raise ValueError("pick_pixels: more than 2^31 - 1 pixels in all")
        image_index, pixel_index = out or (None, None)
        # image_index, pixel_index: int32 [R]
        image_index = output(self.rt, image_index, (n_rays,), np.int32, "image_index")
        pixel_index = output(self.rt, pixel_index, (n_rays,), np.int32, "pixel_index")
        self.rt.launch(self.kernel("pick_pixels"), n_rays, LOCAL_SIZE,
                       np.int32(n_rays), np.uint32(n_images),
                       np.uint32(pixels_per_image), philox_key(seed),
                       np.uint32(step), image_index, pixel_index)
        return image_index, pixel_index

    def gather_rgb(self, images, image_index, pixel_index, out=None):
        """rgb[r] = images[image_index[r], pixel_index[r]].

        images: real [N_img, H, W, 3]; image_index, pixel_index: int32 [R].
        Returns rgb: real [R, 3].
        """
        self.check_dtype(images=images)
        check_int32(image_index=image_index, pixel_index=pixel_index)
        n_rays = image_index.shape[0]
        pixels_per_image = images.shape[1] * images.shape[2]
        # rgb: real [R, 3]
        rgb = output(self.rt, out, (n_rays, 3), self.dtype, "rgb")
        self.rt.launch(self.kernel("gather_rgb"), n_rays, LOCAL_SIZE,
                       np.int32(n_rays), np.int32(pixels_per_image),
                       image_index, pixel_index, images, rgb)
        return rgb

    def gather_rgb_on_random_background(self, images, alpha, background, image_index,
                                        pixel_index, seed: int, step: int, out=None):
        """Training colours re-composited onto a random background per ray.

        Ray r draws b_r uniform in [0, 1)^3 (Philox4x32-10 keyed by ``seed``
        at counter (r, 0, step, stream)) and takes
        ``rgb[r] = c + (1 - a) (b_r - background)``, c and a its pixel's
        colour (composited onto ``background``) and coverage: the pixel
        seen in front of b_r.

        images: real [N_img, H, W, 3]; alpha: real [N_img, H, W];
        background: real [3]; image_index, pixel_index: int32 [R].
        Returns (rgb, ray_background): real [R, 3] each.
        """
        self.check_dtype(images=images, alpha=alpha, background=background)
        check_int32(image_index=image_index, pixel_index=pixel_index)
        if alpha.shape != images.shape[:3] or background.shape != (3,):
            raise ValueError(f"alpha has shape {alpha.shape} and background "
                             f"{background.shape}: expected {images.shape[:3]} and (3,)")
        n_rays = image_index.shape[0]
        rgb, ray_background = out or (None, None)
        # rgb, ray_background: real [R, 3]
        rgb = output(self.rt, rgb, (n_rays, 3), self.dtype, "rgb")
        ray_background = output(self.rt, ray_background, (n_rays, 3), self.dtype,
                                "ray_background")
        self.rt.launch(self.kernel("gather_rgb_on_random_background"), n_rays, LOCAL_SIZE,
                       np.int32(n_rays), np.int32(images.shape[1] * images.shape[2]),
                       philox_key(seed), np.uint32(step), image_index, pixel_index,
                       images, alpha, background, rgb, ray_background)
        return rgb, ray_background

    def from_pixels(self, image_index, pixel_index, cam_to_world, intrinsics,
                    width: int, distortion=None, out=None):
        """Origins and unit directions of the rays through the given pixels.

        image_index, pixel_index: int32 [R]; cam_to_world: real [N_img, 4, 4];
        intrinsics: real [N_img, 4] (fx, fy, cx, cy); distortion: real
        [N_img, C], the lens's C coefficients per image (see
        :mod:`clnerf.data.lens`), exactly when the stage has a distorting lens.
        Returns (origins, directions), real [R, 3] each.
        """
        self.check_dtype(cam_to_world=cam_to_world, intrinsics=intrinsics)
        check_int32(image_index=image_index, pixel_index=pixel_index)
        lens_arguments = self._distortion_arguments(distortion, cam_to_world.shape[0])
        n_rays = image_index.shape[0]
        origins, directions = out or (None, None)
        # origins, directions: real [R, 3]
        origins = output(self.rt, origins, (n_rays, 3), self.dtype, "origins")
        directions = output(self.rt, directions, (n_rays, 3), self.dtype, "directions")
        self.rt.launch(self.kernel("rays_from_pixels"), n_rays, LOCAL_SIZE,
                       np.int32(n_rays), np.int32(width), image_index,
                       pixel_index, cam_to_world, intrinsics, *lens_arguments,
                       origins, directions)
        return origins, directions

    def _distortion_arguments(self, distortion, n_images: int) -> tuple:
        """The kernel's distortion argument (none for a pinhole), checked."""
        width = len(COEFFICIENTS[self.lens])
        if self.lens == PINHOLE:
            if distortion is not None:
                raise ValueError("from_pixels: distortion given to a pinhole ray stage "
                                 "(build it with lens='opencv' or 'fisheye')")
            return ()
        if distortion is None:
            raise ValueError(f"from_pixels: the {self.lens} lens needs distortion "
                             f"[{n_images}, {width}]")
        self.check_dtype(distortion=distortion)
        if tuple(distortion.shape) != (n_images, width):
            raise ValueError(f"from_pixels: distortion has shape {tuple(distortion.shape)}, "
                             f"expected [{n_images}, {width}] for the {self.lens} lens")
        return (distortion,)

    def clip_to_box(self, origins, directions, aabb, near: float, far: float,
                    out=None):
        """Parameter interval of each ray inside the box, within [near, far].

        Slab method, per axis a: the ray is in the slab for t between
        (lo_a - o_a) / d_a and (hi_a - o_a) / d_a (all t, or none, when
        d_a = 0). With entry the largest lower and exit the smallest upper
        bound::

            t_near = clamp(entry, near, far)
            t_far  = max(t_near, clamp(exit, near, far))

        so t_near == t_far exactly when the ray misses the box in [near, far];
        a ray starting inside the box gets t_near = near.

        origins, directions: real [R, 3]; aabb: (xmin, ymin, zmin, xmax, ymax,
        zmax). Returns (t_near, t_far), real [R] each.
        """
        self.check_dtype(origins=origins, directions=directions)
        n_rays = origins.shape[0]
        t_near, t_far = out or (None, None)
        # t_near, t_far: real [R]
        t_near = output(self.rt, t_near, (n_rays,), self.dtype, "t_near")
        t_far = output(self.rt, t_far, (n_rays,), self.dtype, "t_far")
        self.rt.launch(self.kernel("clip_to_box"), n_rays, LOCAL_SIZE,
                       np.int32(n_rays), origins, directions,
                       real3(aabb[:3], self.real), real3(aabb[3:], self.real),
                       self.dtype.type(near), self.dtype.type(far), t_near, t_far)
        return t_near, t_far

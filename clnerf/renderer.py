"""Volume rendering of ray batches through a field, forward and backward.

    origins, directions --clip to box--> [t_near, t_far]
        --stratified samples--> packed intervals --midpoints--> positions
        --field--> (sigma, rgb) --composite--> (color, opacity, depth)

Every stage runs on the device; nothing is read back. The network runs over
the sampler's whole capacity (R * n_samples slots): slots past the packed
total hold zero positions and are never composited, so no count needs to come
back to the host before the network is launched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .composite import Composite
from .rays import Rays
from .sampling import PackedSamples, Sampler


@dataclass(frozen=True)
class SceneBounds:
    """Where the scene is: a box in world units and a ray parameter range."""

    aabb: tuple  # (xmin, ymin, zmin, xmax, ymax, zmax)
    near: float
    far: float


class Renderer:
    """Renders ray batches through ``field`` with ``n_samples`` per ray.

    Buffers are sized on the first batch and reused while the batch size
    stays the same (a training loop allocates nothing per step).
    """

    def __init__(self, rt, dtype, field, bounds: SceneBounds, n_samples: int):
        self.rt, self.field, self.bounds, self.n_samples = rt, field, bounds, n_samples
        self.rays = Rays(rt, dtype)
        self.sampler = Sampler(rt, dtype)
        self.composite = Composite(rt, dtype)
        self.dtype = self.composite.dtype
        self._n_rays = -1

    def _buffers(self, n_rays: int):
        if n_rays == self._n_rays:
            return
        capacity = n_rays * self.n_samples
        empty, zeros = self.rt.empty, self.rt.zeros
        self._samples = PackedSamples.empty(self.rt, n_rays, capacity, self.dtype)
        self._bounds = (empty(n_rays, self.dtype), empty(n_rays, self.dtype))
        self._outputs = (empty((n_rays, 3), self.dtype), empty(n_rays, self.dtype),
                         empty(n_rays, self.dtype))
        # dsigma: real [C]; drgb: real [C, 3]; unused output gradients: real [R]
        self._dsigma, self._drgb = empty(capacity, self.dtype), empty((capacity, 3), self.dtype)
        self._no_grad = zeros(n_rays, self.dtype)
        self._points = None
        self._n_rays = n_rays

    def forward(self, origins, directions, background, seed: int = 0, step: int = 0,
                jitter: bool = False):
        """Colour, opacity and depth of R rays.

        Args:
            origins, directions: real [R, 3] (unit directions, world units).
            background: real [3] or [R, 3].
            seed, step: key of the sample jitter (training); jitter False
                samples the midpoints of n_samples equal strata.
        Returns:
            (color real [R, 3], opacity real [R], depth real [R]), owned by
            the renderer (overwritten by the next forward).
        """
        n_rays = origins.shape[0]
        self._buffers(n_rays)
        b = self.bounds
        t_near, t_far = self.rays.clip_to_box(origins, directions, b.aabb, b.near, b.far,
                                              out=self._bounds)
        samples = self.sampler.stratified(t_near, t_far, self.n_samples, seed, step, jitter,
                                          out=self._samples)
        self._points = self.sampler.points(samples, origins, directions, b.aabb,
                                           out=self._points)
        capacity = n_rays * self.n_samples
        sigma, rgb = self.field.forward(*self._points, capacity)
        self._saved = (sigma, rgb, samples.t_starts, samples.t_ends, samples.packed_info,
                       background)
        return self.composite.forward(*self._saved, out=self._outputs)

    def backward(self, dcolor):
        """Field parameter gradients from dcolor real [R, 3] of the last forward."""
        capacity = self._n_rays * self.n_samples
        # Slots no ray covers receive no gradient from compositing: clear them.
        self._dsigma.fill(0)
        self._drgb.fill(0)
        dsigma, drgb, _ = self.composite.backward(*self._saved, dcolor, self._no_grad,
                                                  self._no_grad, out=(self._dsigma, self._drgb))
        self.field.backward(dsigma, drgb, capacity)


def chunked(n: int, chunk: int):
    """(start, stop) pairs covering range(n) in pieces of at most chunk."""
    return [(s, min(n, s + chunk)) for s in range(0, n, chunk)]


def render_image(renderer: Renderer, cam_to_world, intrinsics, height: int, width: int,
                 background, chunk: int = 8192) -> dict:
    """Render one view; returns host arrays color [H, W, 3], opacity and depth [H, W].

    cam_to_world: real [4, 4]; intrinsics: (fx, fy, cx, cy); background: real [3].
    """
    rt, dtype = renderer.rt, renderer.dtype
    poses = rt.to_device(np.asarray(cam_to_world, dtype)[None])
    intr = rt.to_device(np.asarray(intrinsics, dtype)[None])
    bg = rt.to_device(np.asarray(background, dtype))
    n = height * width
    color = np.empty((n, 3), dtype)
    opacity = np.empty(n, dtype)
    depth = np.empty(n, dtype)
    for start, stop in chunked(n, chunk):
        pixels = np.arange(start, start + chunk, dtype=np.int32) % n  # fixed batch size
        o, d = renderer.rays.from_pixels(rt.to_device(np.zeros(chunk, np.int32)),
                                         rt.to_device(pixels), poses, intr, width)
        c, a, z = renderer.forward(o, d, bg)
        m = stop - start
        color[start:stop] = c.get()[:m]
        opacity[start:stop] = a.get()[:m]
        depth[start:stop] = z.get()[:m]
    return {"color": color.reshape(height, width, 3), "opacity": opacity.reshape(height, width),
            "depth": depth.reshape(height, width)}

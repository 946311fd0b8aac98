"""Frames for the viewer: rendered batch by batch, so that the work can stop
between any two batches (a training step, another client, a newer camera),
within a budget of wall-clock time, and shown as RGB, depth or opacity.
"""

from __future__ import annotations

import time

import numpy as np

from ..models.renderer import pixel_rays, render_ray_batches
from ..run.evaluation import EVAL_CHUNK, to_uint8
from .cameras import ViewCamera

MODES = ("RGB", "depth", "opacity")
OPAQUE = 0.5  # depth's colour range is taken over pixels at least this opaque


class RenderBudget:
    """The share of wall-clock time that rendering may take: a leaky bucket
    that fills at ``share`` seconds per second up to ``burst_s`` and from
    which each render batch takes the time it took. Over any span of T
    seconds, rendering takes at most ``share T + burst_s + one batch``.
    ``share`` None: no limit."""

    def __init__(self, share: float | None, burst_s: float = 0.5, clock=time.monotonic):
        self.share, self.burst_s, self._clock = share, burst_s, clock
        self._credit = burst_s
        self._last = clock()

    def available(self) -> bool:
        if self.share is None:
            return True
        now = self._clock()
        self._credit = min(self.burst_s, self._credit + self.share * (now - self._last))
        self._last = now
        return self._credit > 0

    def spend(self, seconds: float):
        self._credit -= seconds


class FrameJob:
    """One frame of ``camera`` at ``scale`` times its canvas, in ``mode``,
    rendered one batch of rays per :meth:`advance`.

    ``key`` says what the frame shows (the caller's own record); ``image``
    is the uint8 [h, w, 3] picture once ``done``.
    """

    def __init__(self, renderer, camera: ViewCamera, scale: float, mode: str, background,
                 key: tuple):
        self.camera, self.scale, self.mode, self.key = camera, scale, mode, key
        self.width, self.height = camera.frame_size(scale)
        n = self.width * self.height
        self._color = np.empty((n, 3), np.float32)
        self._opacity = np.empty(n, np.float32)
        self._depth = np.empty(n, np.float32)
        origins, directions = pixel_rays(renderer, camera.pose,
                                         camera.intrinsics(self.width, self.height),
                                         self.height, self.width)
        self._batches = render_ray_batches(renderer, origins, directions, background,
                                           EVAL_CHUNK)
        self.done = False
        self.seconds = 0.0  # rendering time so far

    def advance(self) -> tuple[float, int]:
        """Render the next batch; returns the seconds it took and its rays."""
        start = time.monotonic()
        first, stop, color, opacity, depth = next(self._batches)
        self._color[first:stop], self._opacity[first:stop] = color, opacity
        self._depth[first:stop] = depth
        self.done = stop == self.width * self.height
        took = time.monotonic() - start
        self.seconds += took
        return took, stop - first

    def image(self) -> np.ndarray:
        """The finished frame as uint8 [h, w, 3]."""
        shape = (self.height, self.width)
        return display_image(self.mode, self._color.reshape(*shape, 3),
                             self._opacity.reshape(shape), self._depth.reshape(shape))


def display_image(mode: str, color: np.ndarray, opacity: np.ndarray,
                  depth: np.ndarray) -> np.ndarray:
    """What a frame shows, uint8 [H, W, 3]: the colour (RGB); the opacity as
    grey (black empty, white opaque); or the depth (distance along the ray
    of the expected termination, ``depth / opacity``) in the turbo colour
    map from the nearest to the farthest of the pixels at least OPAQUE
    opaque, laid over white by the opacity."""
    if mode == "RGB":
        return to_uint8(color)
    if mode == "opacity":
        return to_uint8(np.repeat(opacity[..., None], 3, axis=2))
    import matplotlib

    distance = depth / np.maximum(opacity, 1e-6)
    solid = distance[opacity >= OPAQUE]
    low, high = (solid.min(), solid.max()) if solid.size else (0.0, 1.0)
    shade = matplotlib.colormaps["turbo"](np.clip((distance - low) / max(high - low, 1e-6),
                                                  0, 1))[..., :3]
    alpha = np.clip(opacity, 0, 1)[..., None]
    return to_uint8(alpha * shade + (1 - alpha))

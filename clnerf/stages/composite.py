"""Volume compositing of packed rays (kernels/composite.cl).

For the samples ``i`` of one ray, with ``dt_i = t_end_i - t_start_i``::

    T_i   = exp(-sum_{j<i} sigma_j dt_j)          (log-space transmittance)
    w_i   = T_i * (1 - exp(-sigma_i dt_i))         (computed with expm1)
    color = sum_i w_i rgb_i + T_N * background,    T_N = 1 - opacity
    opacity = sum_i w_i,   depth = sum_i w_i (t_start_i + t_end_i) / 2

The backward uses the division-free form
``dL/dsigma_k = dt_k (T_{k+1} g_k - S_k)`` with ``S_k`` a suffix sum taken in a
reverse sweep (see the kernel file for the derivation).

Early ray termination: ``Composite(rt, dtype, TRANSMITTANCE_STOP=1e-4)``
builds a variant in which a ray stops before its first sample with
``T_i < T_stop``, treating the rest as empty: each colour channel is then off
by less than ``T_stop * max(max_i rgb_i, background)``, the opacity by less
than ``T_stop``; its backward is the exact gradient of that stopped forward.
The default build stops nowhere.

Distortion loss: ``Composite(rt, dtype, **distortion_defines(weight, near,
far, disparity))`` builds a backward that also adds the gradient of
``weight / R * sum_r L_dist(r)``, mip-NeRF 360's distortion loss of each ray
(the kernel file has its definition and gradient; ``clnerf.oracle.reference.
distortion`` the double sum it is checked against). It draws a ray's weight
together into few short intervals, so that the fog an under-constrained
capture grows along its rays (and the samples the occupancy grid keeps for
it) goes away. The forward is unchanged: the loss is a gradient term only.
"""

from __future__ import annotations

import math

from .stage import Stage

LOCAL_SIZE = 32


def distortion_defines(weight: float, near: float, far: float, disparity: bool) -> dict:
    """Build defines of a backward with the distortion loss ``weight / R sum_r
    L_dist(r)`` in the normalised distance of the ray range [near, far]:
    linear in t, or in disparity 1/t for an unbounded scene (``disparity``)."""
    if not (weight > 0 and 0 < near < far and math.isfinite(far)):
        raise ValueError(f"distortion loss: need weight > 0 and 0 < near < far < inf, "
                         f"got weight={weight}, near={near}, far={far}")
    return {"DISTORTION": float(weight), "DISTORTION_NEAR": float(near),
            "DISTORTION_FAR": float(far), "DISTORTION_DISPARITY": int(bool(disparity))}


class Composite(Stage):
    """Front-to-back compositing, forward and backward, one work-item per ray."""

    kernel_file = "composite.cl"

    def __init__(self, rt=None, dtype="float", source=None, **defines):
        super().__init__(rt, dtype, source, **defines)
        self._forward = self.kernel("composite_forward")
        self._backward = self.kernel("composite_backward")

    @staticmethod
    def _bg_stride(background, n_rays: int) -> int:
        if background.shape == (3,) or background.shape == (1, 3):
            return 0
        if background.shape == (n_rays, 3):
            return 3
        raise ValueError(
            f"background has shape {background.shape}, expected (3,) or ({n_rays}, 3)"
        )

    def forward(self, sigma, rgb, t_start, t_end, packed_info, background, out=None):
        """Composite R packed rays.

        Args:
            sigma, t_start, t_end: real [S]; rgb: real [S, 3].
            packed_info: int32 [R, 2] (start, count).
            background: real [3] (shared) or [R, 3] (per ray).
            out: optional preallocated (color [R, 3], opacity [R], depth [R]).

        Returns:
            (color real [R, 3], opacity real [R], depth real [R]).
        """
        self.check_dtype(sigma=sigma, rgb=rgb, t_start=t_start, t_end=t_end,
                         background=background)
        n_rays = packed_info.shape[0]
        if out is None:
            out = (self.rt.empty((n_rays, 3), self.dtype),
                   self.rt.empty(n_rays, self.dtype),
                   self.rt.empty(n_rays, self.dtype))
        color, opacity, depth = out
        if n_rays:
            self.rt.launch(self._forward, n_rays, LOCAL_SIZE, int(n_rays),
                           packed_info, sigma, rgb, t_start, t_end, background,
                           self._bg_stride(background, n_rays), color, opacity, depth)
        return color, opacity, depth

    def backward(self, sigma, rgb, t_start, t_end, packed_info, background,
                 dcolor, dopacity, ddepth, need_dbackground=False, out=None):
        """Gradients of a loss through :meth:`forward`.

        Args:
            dcolor: real [R, 3]; dopacity, ddepth: real [R] (the loss gradient
                with respect to each output; pass zeros for unused outputs).
            need_dbackground: also return the per-ray background gradient.
            out: optional preallocated (dsigma [S], drgb [S, 3]).

        Returns:
            (dsigma real [S], drgb real [S, 3], dbackground real [R, 3] or None).
            dbackground is per ray; sum it over rays for a shared background.
        """
        self.check_dtype(dcolor=dcolor, dopacity=dopacity, ddepth=ddepth)
        n_rays = packed_info.shape[0]
        n_samples = sigma.shape[0]
        if out is None:
            out = (self.rt.zeros(n_samples, self.dtype),
                   self.rt.zeros((n_samples, 3), self.dtype))
        dsigma, drgb = out
        dbackground = self.rt.empty((n_rays, 3), self.dtype) if need_dbackground else None
        if n_rays:
            self.rt.launch(self._backward, n_rays, LOCAL_SIZE, int(n_rays),
                           packed_info, sigma, rgb, t_start, t_end, background,
                           self._bg_stride(background, n_rays), dcolor, dopacity,
                           ddepth, dsigma, drgb, int(need_dbackground),
                           dbackground if need_dbackground else dsigma)
        return dsigma, drgb, dbackground

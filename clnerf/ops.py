"""torch.autograd.Function wrappers that run the OpenCL kernels.

For tests and for torch users: tensors are copied through host memory to the
device and back, which is fine here and never done inside a training step. The
dtype (float32 or float64) follows the inputs. ``composite``,
``frequency_encode`` and ``mlp_layer`` are a stable public contract.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from .runtime import get_runtime


@functools.lru_cache(maxsize=None)
def stage(cls, dtype: str, **kwargs):
    """One cached stage instance per (class, dtype, options)."""
    return cls(get_runtime(), dtype, **kwargs)


def to_cl(t: torch.Tensor):
    """torch tensor -> pyopencl array on the default runtime's queue."""
    return get_runtime().to_device(t.detach().cpu().contiguous().numpy())


def to_torch(a) -> torch.Tensor:
    """pyopencl array -> torch tensor (waits for the queue)."""
    return torch.from_numpy(np.ascontiguousarray(a.get()))


def real_of(t: torch.Tensor) -> str:
    if t.dtype == torch.float64:
        return "double"
    if t.dtype == torch.float32:
        return "float"
    raise TypeError(f"expected a float32 or float64 tensor, got {t.dtype}")


# -- compositing --------------------------------------------------------------


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigma, rgb, t_start, t_end, packed_info, background):
        from .composite import Composite

        st = stage(Composite, real_of(sigma))
        args = [to_cl(t) for t in (sigma, rgb, t_start, t_end)]
        args.append(to_cl(packed_info.to(torch.int32)))
        args.append(to_cl(background))
        color, opacity, depth = st.forward(*args)
        ctx.save_for_backward(background)
        ctx.cl_args = args
        return to_torch(color), to_torch(opacity), to_torch(depth)

    @staticmethod
    def backward(ctx, dcolor, dopacity, ddepth):
        from .composite import Composite

        (background,) = ctx.saved_tensors
        st = stage(Composite, real_of(dcolor))
        need_dbg = ctx.needs_input_grad[5]
        dsigma, drgb, dbg = st.backward(*ctx.cl_args, to_cl(dcolor), to_cl(dopacity),
                                        to_cl(ddepth), need_dbackground=need_dbg)
        dbackground = None
        if need_dbg:
            dbackground = to_torch(dbg)
            if background.shape != dbackground.shape:
                dbackground = dbackground.sum(0).reshape(background.shape)
        return to_torch(dsigma), to_torch(drgb), None, None, None, dbackground


def composite(sigma, rgb, t_start, t_end, packed_info, background):
    """Composite packed rays with the OpenCL kernel.

    Args:
        sigma: [S] densities; rgb: [S, 3] colours; t_start, t_end: [S].
        packed_info: int32 [R, 2] (start, count) per ray; count may be 0.
        background: [3] or [R, 3].

    Returns:
        (color [R, 3], opacity [R], depth [R]); differentiable in sigma, rgb
        and background. See :mod:`clnerf.composite` for the formulas.
    """
    return _Composite.apply(sigma, rgb, t_start, t_end, packed_info, background)

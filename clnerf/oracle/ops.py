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

from ..runtime import get_runtime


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
        from ..stages.composite import Composite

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
        from ..stages.composite import Composite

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
        and background. See :mod:`clnerf.stages.composite` for the formulas.
    """
    return _Composite.apply(sigma, rgb, t_start, t_end, packed_info, background)


# -- frequency encoding ---------------------------------------------------------


def to_cl_blocked(t: torch.Tensor):
    """torch [N, F] -> pyopencl real [NB, F, 16] in the blocked layout."""
    from ..stages.blocked import to_blocked

    return to_cl(torch.from_numpy(to_blocked(t.detach().cpu().numpy())))


def to_torch_blocked(a, n: int) -> torch.Tensor:
    """pyopencl [NB, F, 16] blocked -> torch [N, F] (waits for the queue)."""
    from ..stages.blocked import from_blocked

    return torch.from_numpy(from_blocked(a.get(), n))


class _FrequencyEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, n_freqs, include_input):
        from ..stages.encoding_frequency import FrequencyEncoding

        st = stage(FrequencyEncoding, real_of(x), n_freqs=n_freqs,
                   include_input=include_input)
        xb = to_cl_blocked(x)  # x: real [NB, D, 16]
        ctx.stage, ctx.xb = st, xb
        return to_torch_blocked(st.forward(xb, x.shape[0]), x.shape[0])

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, dy):
        dyb = to_cl_blocked(dy)  # dy: real [NB, F, 16]
        dxb = ctx.stage.backward(ctx.xb, dyb, dy.shape[0])
        return to_torch_blocked(dxb, dy.shape[0]), None, None


def frequency_encode(x, n_freqs, include_input=True):
    """NeRF frequency encoding with the OpenCL kernel.

    Args:
        x: [N, D] float32 or float64 (scale positions into [-1, 1] first).
        n_freqs: L, the number of octaves.
        include_input: put x itself first.

    Returns:
        [N, D (include_input + 2 L)]: ``[x,] sin(2^0 x), cos(2^0 x), ...,
        sin(2^(L-1) x), cos(2^(L-1) x)``, each block D wide (no factor of pi);
        differentiable in x. See :mod:`clnerf.stages.encoding_frequency`.
    """
    return _FrequencyEncode.apply(x, int(n_freqs), bool(include_input))


# -- dense layers -----------------------------------------------------------------


class _MLPLayer(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, activation):
        from ..stages.mlp import DenseLayer

        n, n_in = x.shape
        st = stage(DenseLayer, real_of(x), n_in=n_in, n_out=weight.shape[0],
                   activation=activation)
        xb, wcl = to_cl_blocked(x), to_cl(weight)  # x: real [NB, I, 16]; weight: real [O, I]
        yb = st.forward(xb, wcl, to_cl(bias), n)  # y: real [NB, O, 16]
        ctx.stage, ctx.cl_args = st, (yb, xb, wcl)
        return to_torch_blocked(yb, n)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, dy):
        yb, xb, wcl = ctx.cl_args
        grads = ctx.stage.backward(to_cl_blocked(dy), yb, xb, wcl, dy.shape[0],
                                   need_dx=ctx.needs_input_grad[0])
        dx = None if grads.dx is None else to_torch_blocked(grads.dx, dy.shape[0])
        return dx, to_torch(grads.dweight), to_torch(grads.dbias), None


def mlp_layer(x, weight, bias, activation="none"):
    """One dense layer with the OpenCL kernels.

    Args:
        x: [N, I] float32 or float64; weight: [O, I] (torch's Linear layout);
            bias: [O]; all of one dtype.
        activation: "none", "relu" or "sigmoid".

    Returns:
        act(x @ weight.T + bias) [N, O], differentiable in x, weight and bias.
        See :mod:`clnerf.stages.mlp` for the kernels.
    """
    return _MLPLayer.apply(x, weight, bias, activation)


# -- multiresolution hash encoding -------------------------------------------------


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, config):
        from ..stages.encoding_hash import HashEncoding

        st = stage(HashEncoding, real_of(table), config=config)
        xb = to_cl_blocked(x.to(table.dtype))  # x: real [NB, 3, 16]
        yb = st.forward(xb, to_cl(table), x.shape[0])  # table: real [rows, F]
        ctx.stage, ctx.xb = st, xb
        return to_torch_blocked(yb, x.shape[0])  # y: real [NB, L F, 16]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, dy):
        dyb = to_cl_blocked(dy)  # dy: real [NB, L F, 16]
        grad_table = ctx.stage.backward(ctx.xb, dyb, dy.shape[0])  # real [rows, F]
        return None, to_torch(grad_table), None


def hash_encode(x, table, config):
    """Multiresolution hash encoding with the OpenCL kernels.

    Args:
        x: [N, 3] positions in [-1, 1] (clamped into the box).
        table: [rows, F] float32 or float64, ``rows = config.n_rows``; x is
            converted to its dtype.
        config: a :class:`clnerf.stages.encoding_hash.HashEncodingConfig`.

    Returns:
        [N, L F] trilinearly interpolated level features, level-major;
        differentiable in the table only (no gradient into x). See
        :mod:`clnerf.stages.encoding_hash`.
    """
    return _HashEncode.apply(x, table, config)


# -- spherical harmonics ------------------------------------------------------------


def sh_encode(d):
    """Degree-4 spherical harmonics (16 values) of unit directions d [N, 3]
    (float32 or float64) with the OpenCL kernel -> [N, 16]. Not
    differentiable: no parameter lies upstream of a direction. See
    :mod:`clnerf.stages.encoding_sh`."""
    from ..stages.encoding_sh import SphericalHarmonicsEncoding

    st = stage(SphericalHarmonicsEncoding, real_of(d))
    db = to_cl_blocked(d)  # d: real [NB, 3, 16]
    return to_torch_blocked(st.forward(db, d.shape[0]), d.shape[0])  # y: real [NB, 16, 16]

"""Field-head activations against the torch reference and torch autograd."""

import numpy as np
import pytest
import torch
from mutation import mutated_source
from numerics import elementwise_rel_err

from clnerf.oracle import reference
from clnerf.runtime import real_name
from clnerf.stages.blocked import from_blocked, to_blocked
from clnerf.stages.field_head import FieldHead

DENSITIES = ["trunc_exp", "softplus", "relu"]
F64_TOL = 1e-10
# float32, elementwise (absolute below the smallest normal float): exp, log1p
# and the divisions are a few ulp each, and the rounding of raw + bias
# (2^-24 |x|) is amplified by exp's condition number |x| <= EXP_MAX = 88:
# 88 * 2^-24 = 5.2e-6 in the worst case (7e-7 measured).
F32_TOL = 1e-5
EXTREMES = np.array([-1e4, -1e3, -100, -88.7, -20, -15.5, -1, -1e-7, 0, 1e-7, 1, 14.9,
                     15, 15.1, 20, 87.9, 88, 88.1, 88.7, 100, 1e3, 1e4])


def run_kernel(stage, raw_rows, dsigma, drgb):
    """sigma [S], rgb [S, 3] and draw [NB, 4, 16] from the stage. The padding
    lanes of raw hold NaN, which must not leak into any result, and draw
    starts as NaN, so that every lane must be written."""
    rt = stage.rt
    blocked = to_blocked(raw_rows)
    tail = raw_rows.shape[0] % 16
    if tail:
        blocked[-1, :, tail:] = np.nan
    raw = rt.to_device(blocked)
    sigma, rgb = stage.forward(raw, raw_rows.shape[0])
    draw = rt.to_device(np.full(raw.shape, np.nan, stage.dtype))
    stage.backward(raw, rt.to_device(dsigma), rt.to_device(drgb), draw=draw)
    return sigma.get(), rgb.get(), draw.get()


def run_reference(stage, raw_rows, dsigma, drgb):
    """sigma, rgb and draw rows [S, 4] from the float64 reference and autograd."""
    raw = torch.tensor(raw_rows, dtype=torch.float64, requires_grad=True)
    sigma, rgb = reference.field_head(raw, stage.density, float(stage.density_bias))
    upstream = [torch.tensor(u, dtype=torch.float64) for u in (dsigma, drgb)]
    ((sigma * upstream[0]).sum() + (rgb * upstream[1]).sum()).backward()
    return sigma.detach().numpy(), rgb.detach().numpy(), raw.grad.numpy()


ERROR_NAMES = ("sigma", "rgb", "draw", "draw padding")


def head_errors(stage, raw_rows, rng):
    """Elementwise relative errors of sigma, rgb and draw, and the largest
    magnitude in draw's padding lanes (which must be zero). A NaN or infinite
    result against a finite reference is an infinite error."""
    n = raw_rows.shape[0]
    dsigma = rng.normal(size=n).astype(stage.dtype)
    drgb = rng.normal(size=(n, 3)).astype(stage.dtype)
    sigma, rgb, draw = run_kernel(stage, raw_rows, dsigma, drgb)
    want = run_reference(stage, raw_rows, dsigma, drgb)
    # float32 kernels flush denormals to zero (clnerf.runtime, FLUSH_DENORMALS):
    # a value whose true size is below the smallest normal float `tiny` may
    # come out as 0, and such a flushed factor times an upstream gradient g is
    # off by up to |g| tiny. The floor admits exactly that absolute error.
    upstream = max(1.0, float(np.abs(dsigma).max(initial=0)), float(np.abs(drgb).max(initial=0)))
    floor = upstream * np.finfo(stage.dtype).tiny / tolerance(stage.dtype)
    errors = [elementwise_rel_err(g, w, floor)
              for g, w in zip((sigma, rgb, from_blocked(draw, n)), want)]
    padding = draw.transpose(0, 2, 1).reshape(-1, 4)[n:]
    errors.append(elementwise_rel_err(padding, np.zeros_like(padding), 1.0))
    return dict(zip(ERROR_NAMES, errors))


def extreme_rows(dtype):
    """Every pair of EXTREMES as (raw density, raw colour), in all three channels."""
    x, y = np.meshgrid(EXTREMES, EXTREMES)
    return np.stack([x.ravel(), y.ravel(), -y.ravel(), y.ravel() / 2], 1).astype(dtype)


def tolerance(dtype):
    return F64_TOL if dtype == np.float64 else F32_TOL


@pytest.mark.parametrize("n_samples", [1, 17, 100003])
@pytest.mark.parametrize("density_bias", [0.0, -1.5])
@pytest.mark.parametrize("density", DENSITIES)
def test_field_head_matches_reference(rt, dtype, rng, density, density_bias, n_samples):
    stage = FieldHead(rt, real_name(dtype), density=density, density_bias=density_bias)
    raw_rows = rng.normal(0, 3, size=(n_samples, 4)).astype(dtype)
    errors = head_errors(stage, raw_rows, rng)
    assert max(errors.values()) <= tolerance(dtype), errors


@pytest.mark.parametrize("density", DENSITIES)
def test_extreme_raw_values_stay_finite_and_accurate(rt, dtype, rng, density):
    stage = FieldHead(rt, real_name(dtype), density=density, density_bias=0.5)
    errors = head_errors(stage, extreme_rows(dtype), rng)
    # the reference is finite throughout, so a finite error means finite results
    assert max(errors.values()) <= tolerance(dtype), errors


def test_trunc_exp_clamps(rt):
    """Forward exp(min(x, 88)), gradient exp(min(x, 15)), from the definition."""
    stage = FieldHead(rt, "double")
    raw_rows = np.zeros((4, 4))
    raw_rows[:, 0] = [-1e4, 10, 20, 100]
    sigma, _, draw = run_kernel(stage, raw_rows, np.ones(4), np.zeros((4, 3)))
    np.testing.assert_allclose(sigma, [0, np.exp(10), np.exp(20), np.exp(88)], rtol=1e-14)
    np.testing.assert_allclose(from_blocked(draw, 4)[:, 0],
                               [0, np.exp(10), np.exp(15), np.exp(15)], rtol=1e-14)


def test_no_samples(rt):
    stage = FieldHead(rt, "float")
    sigma, rgb, draw = run_kernel(stage, np.zeros((0, 4), np.float32), np.zeros(0, np.float32),
                                  np.zeros((0, 3), np.float32))
    assert sigma.shape == (0,) and rgb.shape == (0, 3) and draw.shape == (0, 4, 16)


def test_bad_input_is_refused(rt):
    with pytest.raises(ValueError, match="not supported"):
        FieldHead(rt, "float", density="exp")
    stage = FieldHead(rt, "float")
    raw = rt.zeros((2, 4, 16), np.float32)
    with pytest.raises(ValueError, match="blocked"):
        stage.forward(raw, 40)
    with pytest.raises(ValueError, match="rgb"):
        stage.forward(raw, 20, rgb=rt.zeros((20, 4), np.float32))
    with pytest.raises(ValueError, match="drgb"):
        stage.backward(raw, rt.zeros(20, np.float32), rt.zeros((19, 3), np.float32))
    with pytest.raises(TypeError, match="dtype"):
        stage.forward(rt.zeros((2, 4, 16), np.float64), 20)


@pytest.mark.parametrize("density,old,new", [
    ("relu", "rgb + 3 * first + c, 3", "rgb + 3 * first, 3"),  # wrong colour index
    ("relu", "e / ((1 + e) * (1 + e))", "e / (1 + e)"),  # wrong sigmoid gradient
    ("trunc_exp", "exp(clamp_above(x, (real)EXP_GRAD_MAX))", "exp(x)"),  # gradient unclamped
    ("trunc_exp", "exp(clamp_above(x, (real)EXP_MAX))",
     "exp(clamp_above(x, (real)EXP_GRAD_MAX))"),
    ("softplus", "log1p(exp(-magnitude(x))) + clamp_below_zero(x)",
     "log1p(exp(-magnitude(x)))"),
    ("relu", "x > 0 ? (real16)(1) : (real16)(0)", "(real16)(1)"),  # relu gradient
    ("relu", "density_grad(x + density_bias)", "density_grad(x)"),  # bias dropped
    ("relu", "d_raw_colour[at] = lane < count ? dy : (real16)(0);",
     "d_raw_colour[at] = dy;"),  # padding unmasked
    ("relu", "in[14 * stride], in[15 * stride]);", "in[14 * stride], in[14 * stride]);"),
    ("relu", "lanes[l] = in[stride * l];", "lanes[l] = in[0];"),  # a partial block's lanes
], ids=["colour-index", "sigmoid-grad", "grad-clamp", "forward-clamp", "softplus",
        "relu-grad", "backward-bias", "padding", "whole-block-lanes", "partial-block-lanes"])
def test_broken_kernel_is_caught(rt, rng, density, old, new):
    source = mutated_source("field_head.cl", old, new)
    broken = FieldHead(rt, "double", density=density, density_bias=0.5, source=source)
    raw_rows = np.concatenate([rng.normal(0, 3, size=(1000, 4)), extreme_rows(np.float64)])
    with np.errstate(all="ignore"):
        errors = head_errors(broken, raw_rows, rng)
    assert not max(errors.values()) <= 1e-3, "the broken kernel went unnoticed"


def padding_gradients_are_zero(stage, rt, rng) -> bool:
    """Whether both backwards write exact zeros into the padding lanes of
    the last block (and nothing else there) when the raw outputs hold NaN
    in them, as lanes past a device bound may (common.h, "Bounded kernels")."""
    n = 37
    raw = to_blocked(rng.normal(size=(n, 4)))
    raw[-1, :, n % 16:] = np.nan
    dsigma = rt.to_device(rng.normal(size=n))
    drgb = rt.to_device(rng.normal(size=(n, 3)))
    d_raw = rt.to_device(np.full_like(raw, 7.0))
    raw = rt.to_device(raw)
    stage.backward_colour(raw, drgb, d_raw)
    stage.backward_density(raw, dsigma, d_raw)
    padding = d_raw.get()[-1, :, n % 16:]
    return bool(np.all(padding == 0))


@pytest.mark.parametrize("old,new", [
    ("dx = lane < count ? dx : (real16)(0);", ""),
    ("d_raw_colour[at] = lane < count ? dy : (real16)(0);", "d_raw_colour[at] = dy;"),
])
def test_padding_lanes_get_zero_gradients_whatever_they_hold(rt, rng, old, new):
    assert padding_gradients_are_zero(FieldHead(rt, "double", density="softplus"), rt, rng)
    broken = FieldHead(rt, "double", density="softplus",
                       source=mutated_source("field_head.cl", old, new))
    with np.errstate(all="ignore"):
        assert not padding_gradients_are_zero(broken, rt, rng)


def test_separate_density_and_colour_buffers_match_the_packed_layout(rt, dtype, rng):
    """The ngp layout (density = feature 0 of a wider buffer, colour in its own
    [NB, 3, 16]) gives the same values, and the density backward adds into
    feature 0 only, leaving the other features as they were."""
    n = 37
    stage = FieldHead(rt, dtype, density="softplus", density_bias=0.25)
    packed = rng.normal(0, 2, size=(n, 4)).astype(dtype)
    wide = np.concatenate([packed[:, :1], rng.normal(size=(n, 5)).astype(dtype)], axis=1)
    raw, density, colour = (rt.to_device(to_blocked(a)) for a in (packed, wide, packed[:, 1:]))
    dsigma = rt.to_device(rng.normal(size=n).astype(dtype))
    drgb = rt.to_device(rng.normal(size=(n, 3)).astype(dtype))
    want_sigma, want_rgb = (a.get() for a in stage.forward(raw, n))
    got_sigma, got_rgb = (a.get() for a in stage.forward(density, n, raw_colour=colour))
    np.testing.assert_array_equal(got_sigma, want_sigma)
    np.testing.assert_array_equal(got_rgb, want_rgb)
    want = stage.backward(raw, dsigma, drgb).get()
    d_colour = stage.backward_colour(colour, drgb, rt.empty(colour.shape, dtype)).get()
    np.testing.assert_array_equal(d_colour, want[:, 1:])
    previous = rng.normal(size=density.shape).astype(dtype)
    d_density = stage.backward_density(density, dsigma, rt.to_device(previous),
                                       accumulate=True).get()
    np.testing.assert_allclose(d_density[:, 0], previous[:, 0] + want[:, 0],
                               rtol=4 * np.finfo(dtype).eps, atol=0)
    np.testing.assert_array_equal(d_density[:, 1:], previous[:, 1:])

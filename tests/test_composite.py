"""Compositing kernel against the torch reference and torch autograd."""

import numpy as np
import pytest
import torch
from mutation import mutated_source

from clnerf.oracle import ops, reference
from clnerf.stages.composite import Composite

# float32 tolerance (relative to the largest reference magnitude): each
# sample's weight carries the rounding of exp, expm1 and a prefix sum of up to
# `count` optical depths, ~count * tau * eps32 relative in T; with <= 40
# samples and tau <= ~20 that is ~5e-5. 2e-4 leaves a factor of ~4.
F32_TOL = 2e-4
F64_TOL = 1e-10


def random_rays(rng, dtype, n_rays, max_count, per_ray_bg=False, gap=False):
    """Ragged packed rays (some empty), optionally with unused gaps between."""
    counts = rng.integers(0, max_count + 1, n_rays)
    counts[rng.random(n_rays) < 0.2] = 0
    pad = rng.integers(0, 3, n_rays) if gap else np.zeros(n_rays, int)
    starts = np.cumsum(counts + pad) - counts  # ray r starts after pad[r] unused slots
    n_samples = int(starts[-1] + counts[-1]) if n_rays else 0
    packed = np.stack([starts, counts], 1).astype(np.int32)
    t = torch.tensor
    t_start = t(rng.uniform(0, 4, n_samples), dtype=dtype)
    t_end = t_start + t(rng.uniform(0, 0.5, n_samples), dtype=dtype)
    sigma = t(rng.exponential(2.0, n_samples), dtype=dtype)
    rgb = t(rng.random((n_samples, 3)), dtype=dtype)
    bg = t(rng.random((n_rays, 3) if per_ray_bg else 3), dtype=dtype)
    return sigma, rgb, t_start, t_end, torch.from_numpy(packed), bg


def rel_err(a, b):
    """Largest deviation relative to the largest reference magnitude."""
    if b.numel() == 0:
        return 0.0
    return float((a - b).abs().max() / b.abs().max().clamp_min(torch.finfo(b.dtype).tiny))


def outputs_and_grads(fn, sigma, rgb, t_start, t_end, packed, bg, upstream):
    leaves = [x.detach().clone().requires_grad_() for x in (sigma, rgb, bg)]
    outs = fn(leaves[0], leaves[1], t_start, t_end, packed, leaves[2])
    loss = sum((o * u).sum() for o, u in zip(outs, upstream))
    grads = torch.autograd.grad(loss, leaves, allow_unused=True)
    grads = [torch.zeros_like(l) if g is None else g for g, l in zip(grads, leaves)]
    return [o.detach() for o in outs], grads


@pytest.mark.parametrize("n_rays,max_count", [(1, 1), (7, 5), (64, 40), (33, 0)])
@pytest.mark.parametrize("per_ray_bg", [False, True])
@pytest.mark.parametrize("gap", [False, True])
def test_composite_matches_reference(dtype, rng, n_rays, max_count, per_ray_bg, gap):
    tdtype = getattr(torch, dtype.name)
    data = random_rays(rng, tdtype, n_rays, max_count, per_ray_bg, gap)
    n_samples = data[0].shape[0]
    upstream = [torch.tensor(rng.normal(size=s), dtype=tdtype)
                for s in ((n_rays, 3), n_rays, n_rays)]
    got, got_grads = outputs_and_grads(ops.composite, *data, upstream)
    want, want_grads = outputs_and_grads(reference.composite, *data, upstream)
    tol = F64_TOL if dtype == np.float64 else F32_TOL
    for name, a, b in zip(("color", "opacity", "depth"), got, want):
        assert rel_err(a, b) <= tol, name
    for name, a, b in zip(("dsigma", "drgb", "dbackground"), got_grads, want_grads):
        assert a.shape == b.shape
        assert rel_err(a, b) <= tol, name
    assert n_samples == 0 or torch.isfinite(got_grads[0]).all()


def test_composite_gradcheck(rng):
    sigma, rgb, t_start, t_end, packed, bg = random_rays(rng, torch.float64, 6, 6)
    sigma.requires_grad_(), rgb.requires_grad_(), bg.requires_grad_()
    assert torch.autograd.gradcheck(
        lambda s, c, b: ops.composite(s, c, t_start, t_end, packed, b),
        (sigma, rgb, bg))


def test_composite_no_rays_and_no_samples(rt):
    st = Composite(rt, "double")
    packed = rt.to_device(np.zeros((0, 2), np.int32))
    empty = rt.to_device(np.zeros(0))
    color, opacity, depth = st.forward(empty, rt.to_device(np.zeros((0, 3))), empty,
                                       empty, packed, rt.to_device(np.ones(3)))
    assert color.shape == (0, 3) and opacity.shape == (0,) and depth.shape == (0,)
    packed = rt.to_device(np.zeros((2, 2), np.int32))
    color, opacity, _ = st.forward(empty, rt.to_device(np.zeros((0, 3))), empty, empty,
                                   packed, rt.to_device(np.array([0.25, 0.5, 1.0])))
    np.testing.assert_array_equal(color.get(), [[0.25, 0.5, 1.0]] * 2)
    np.testing.assert_array_equal(opacity.get(), [0, 0])


def test_float32_gradient_of_nearly_opaque_ray_keeps_its_precision(rng):
    """The suffix-sum backward keeps float32 gradients accurate behind a nearly
    opaque prefix, where `color - prefix` would cancel to noise."""
    n = 64
    sigma = torch.full((n,), 50.0, dtype=torch.float64)
    t_start = torch.linspace(0, 1, n + 1, dtype=torch.float64)[:-1]
    t_end = t_start + 1.0 / n
    rgb = torch.tensor(rng.random((n, 3)), dtype=torch.float64)
    packed = torch.tensor([[0, n]], dtype=torch.int32)
    bg = torch.ones(3, dtype=torch.float64)
    upstream = [torch.ones(1, 3, dtype=torch.float64), torch.zeros(1, dtype=torch.float64),
                torch.zeros(1, dtype=torch.float64)]
    _, (want, _, _) = outputs_and_grads(reference.composite, sigma, rgb, t_start, t_end,
                                        packed, bg, upstream)
    data32 = [x.float() for x in (sigma, rgb, t_start, t_end)]
    _, (got, _, _) = outputs_and_grads(ops.composite, *data32, packed, bg.float(),
                                       [u.float() for u in upstream])
    # Per-sample relative error, down to gradients ~1e-20 of the largest.
    significant = want.abs() > 1e-30
    rel = ((got.double() - want).abs() / want.abs())[significant]
    assert significant.sum() > n // 2
    assert float(rel.max()) < 1e-3


@pytest.mark.parametrize("old,new", [
    ("c1 += w[l] * rgb[3 * i + 1];", "c1 += w[l] * rgb[3 * i];"),  # wrong index
    ("dt * (t_next[l] * g - suffix)", "dt * (t_next[l] * g)"),  # missing term
    ("suffix += w[l] * g;", "suffix += g;"),  # wrong suffix weight
    ("tau[l] = i < last ? dsigma[i]", "tau[l] = i < last - 1 ? dsigma[i]"),  # chunk's lanes
])
def test_broken_kernel_is_caught(rt, rng, old, new):
    broken = Composite(rt, "double", source=mutated_source("composite.cl", old, new))
    data = random_rays(rng, torch.float64, 16, 8)
    sigma, rgb, t_start, t_end, packed, bg = [ops.to_cl(x) for x in data]
    upstream = [rt.to_device(rng.normal(size=s)) for s in ((16, 3), 16, 16)]
    outs = broken.forward(sigma, rgb, t_start, t_end, packed, bg)
    grads = broken.backward(sigma, rgb, t_start, t_end, packed, bg, *upstream)[:2]
    _, want_grads = outputs_and_grads(reference.composite, *data,
                                      [torch.from_numpy(u.get()) for u in upstream])
    want_outs = reference.composite(*data)
    errors = [rel_err(torch.from_numpy(a.get()), b) for a, b in zip(outs, want_outs)]
    errors += [rel_err(torch.from_numpy(a.get()), b) for a, b in zip(grads, want_grads)]
    assert max(errors) > 1e-3, "the broken kernel went unnoticed"


# -- early ray termination (-DTRANSMITTANCE_STOP) -------------------------------------

T_STOP = 1e-4


def opaque_rays(rng, dtype, n_rays=40, max_count=40):
    """Dense rays: most pass T < T_STOP well before their last sample."""
    sigma, rgb, t_start, t_end, packed, bg = random_rays(rng, dtype, n_rays, max_count)
    return sigma * 20, rgb, t_start, t_end, packed, bg


def stopped_counts(sigma, t_start, t_end, packed):
    """Per ray, the samples before the first one with tau_i > -log(T_STOP)."""
    counts = packed[:, 1].clone()
    for r, (start, count) in enumerate(packed.tolist()):
        s = slice(start, start + count)
        dt = t_end[s] - t_start[s]
        x = torch.where(dt > 0, sigma[s] * dt, torch.zeros_like(dt))
        tau = torch.cumsum(x, 0) - x  # exclusive prefix sum
        counts[r] = int((tau <= -np.log(T_STOP)).sum())
    return counts


def stop_variant(rt, source=None):
    return Composite(rt, "double", source=source, TRANSMITTANCE_STOP=T_STOP)


def run_stage(stage, data, upstream):
    """Outputs and (dsigma, drgb) of a Composite stage, as torch tensors."""
    args = [ops.to_cl(x) for x in data]
    outs = stage.forward(*args)
    grads = stage.backward(*args, *[ops.to_cl(u) for u in upstream])[:2]
    return [torch.from_numpy(a.get()) for a in outs], [torch.from_numpy(a.get()) for a in grads]


def test_early_stop_is_the_exact_composite_of_the_kept_samples(rt, rng):
    """Values and gradients of the stop variant = the reference on the rays
    cut before their stop sample; the dropped samples get zero gradients."""
    data = opaque_rays(rng, torch.float64)
    sigma, rgb, t_start, t_end, packed, bg = data
    kept = stopped_counts(sigma, t_start, t_end, packed)
    assert (kept < packed[:, 1]).sum() > 10
    upstream = [torch.tensor(rng.normal(size=s)) for s in ((40, 3), 40, 40)]
    got, got_grads = run_stage(stop_variant(rt), data, upstream)
    cut = torch.stack([packed[:, 0], kept], 1).to(torch.int32)
    want, want_grads = outputs_and_grads(reference.composite, sigma, rgb, t_start, t_end,
                                         cut, bg, upstream)
    for a, b in zip(got, want):
        assert rel_err(a, b) <= F64_TOL
    dropped = torch.ones(len(sigma), dtype=torch.bool)
    for start, count in cut.tolist():
        dropped[start:start + count] = False
    for a, b in zip(got_grads, want_grads[:2]):
        assert rel_err(a[~dropped], b[~dropped]) <= F64_TOL
        assert not a[dropped].any()


def test_early_stop_error_is_within_its_bound(rt, dtype, rng):
    """|color - exact| <= T_STOP max(rgb, bg) per channel, |opacity - exact| <=
    T_STOP, against the default build, in both precisions."""
    tdtype = getattr(torch, dtype.name)
    data = opaque_rays(rng, tdtype)
    args = [ops.to_cl(x) for x in data]
    exact = [a.get() for a in Composite(rt, dtype).forward(*args)]
    stopped = [a.get() for a in Composite(rt, dtype, TRANSMITTANCE_STOP=T_STOP).forward(*args)]
    brightest = max(float(data[1].max()), float(data[5].max()))
    rounding = 1e-12 if dtype == np.float64 else 1e-5
    color_err = np.abs(stopped[0] - exact[0]).max()
    assert 0 < color_err <= T_STOP * brightest + rounding
    assert np.abs(stopped[1] - exact[1]).max() <= T_STOP + rounding


@pytest.mark.parametrize("old,new", [
    ("return tau > -log((real)TRANSMITTANCE_STOP);",
     "return tau > -log((real)TRANSMITTANCE_STOP) + 1;"),           # stops late
    ("for (int last = stop; last > start; last -= CHUNK)",
     "for (int last = end; last > start; last -= CHUNK)"),          # backward ignores the stop
])
def test_broken_early_stop_is_caught(rt, rng, old, new):
    data = opaque_rays(rng, torch.float64)
    upstream = [torch.tensor(rng.normal(size=s)) for s in ((40, 3), 40, 40)]
    want, want_grads = run_stage(stop_variant(rt), data, upstream)
    got, got_grads = run_stage(stop_variant(rt, mutated_source("composite.cl", old, new)),
                               data, upstream)
    errors = [rel_err(a, b) for a, b in zip(got + got_grads, want + want_grads)]
    assert max(errors) > 1e-6, "the broken kernel went unnoticed"


def test_colour_loss_only_build_matches_zero_opacity_and_depth_gradients(rt, dtype, rng):
    data = [ops.to_cl(x) for x in random_rays(rng, getattr(torch, dtype.name), 24, 12)]
    general, colour_only = Composite(rt, dtype), Composite(rt, dtype, COLOUR_LOSS_ONLY=True)
    dcolor = rt.to_device(rng.normal(size=(24, 3)).astype(dtype))
    zero = rt.zeros(24, dtype)
    # the colour-only build must not read these: NaN would show if it did
    poison = rt.to_device(np.full(24, np.nan, dtype))
    want = general.backward(*data, dcolor, zero, zero)[:2]
    got = colour_only.backward(*data, dcolor, poison, poison)[:2]
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a.get(), b.get())

"""Bounded kernels (kernels/common.h, "Bounded kernels"): with a device
count limit below the launch's n, a stage computes exactly what it computes
for n = limit (bit for bit) and leaves the samples past the bound untouched
(their outputs keep a NaN sentinel). A cut batch's network pass runs so over
its kept samples, never over the padding slots after them."""

import numpy as np
import pytest

from clnerf.stages.blocked import BLOCK, n_blocks, to_blocked
from clnerf.stages.encoding_hash import HashEncoding, HashEncodingConfig
from clnerf.stages.encoding_sh import SphericalHarmonicsEncoding
from clnerf.stages.field_head import FieldHead
from clnerf.stages.mlp import MLP, MLPConfig

N = 200  # the launch's samples (13 blocks)
LIMITS = [75, 0, 10**6]  # within a block, nothing, past n (no bound)


def device_limit(rt, limit: int):
    return rt.to_device(np.array([limit], np.int32))


def blocked(rt, rng, dtype, n: int, features: int):
    return rt.to_device(to_blocked(rng.normal(size=(n, features)).astype(dtype)))


def assert_bounded(got, want, limit: int, blocks: bool = True):
    """got (host) holds want within the bound, the sentinel past it: by
    blocks of 16 samples (blocked arrays) or by samples."""
    inside = n_blocks(min(limit, N)) if blocks else min(limit, N)
    np.testing.assert_array_equal(got[:inside], want[:inside])
    assert np.isnan(got[inside:]).all()


@pytest.mark.parametrize("limit", LIMITS)
@pytest.mark.parametrize("fused", [True, False])
def test_mlp_forward_and_backward_within_the_bound(rt, dtype, rng, fused, limit):
    config = MLPConfig(n_in=12, width=32, depth=2, n_out=5, n_extra=3)
    bounded, plain = (MLP(rt, dtype, config, seed=4, fused=fused) for _ in range(2))
    x, extra, dy = (blocked(rt, rng, dtype, N, f) for f in (12, 3, 5))
    n = min(limit, N)
    nb = n_blocks(n)
    bounded._grow(n_blocks(N))
    for buffer in [*bounded._outputs, bounded._input_grad]:
        buffer.fill(np.nan)
    y = bounded.forward(x, N, extra=extra, limit=device_limit(rt, limit)).get()
    want = plain.forward(x[:nb], n, extra=extra[:nb]).get() if n else y[:0]
    assert_bounded(y, want, limit)
    dx = bounded.backward(dy, N, need_dx=True).get()
    want_dx = plain.backward(dy[:nb], n, need_dx=True).get() if n else dx[:0]
    assert_bounded(dx, want_dx, limit)
    for got, grad in zip(bounded.weight_grads + bounded.bias_grads,
                         plain.weight_grads + plain.bias_grads):
        np.testing.assert_array_equal(got.get(), grad.get() if n else 0 * got.get())


@pytest.mark.parametrize("limit", LIMITS)
def test_spherical_harmonics_within_the_bound(rt, dtype, rng, limit):
    sh = SphericalHarmonicsEncoding(rt, dtype)
    d = rng.normal(size=(N, 3))
    d = rt.to_device(to_blocked((d / np.linalg.norm(d, axis=1, keepdims=True)).astype(dtype)))
    out = rt.empty((n_blocks(N), 16, BLOCK), dtype)
    out.fill(np.nan)
    got = sh.forward(d, N, out=out, limit=device_limit(rt, limit)).get()
    n = min(limit, N)
    assert_bounded(got, sh.forward(d[:n_blocks(n)], n).get() if n else got[:0], limit)


@pytest.mark.parametrize("limit", LIMITS)
def test_field_head_within_the_bound(rt, dtype, rng, limit):
    head = FieldHead(rt, dtype)
    geo, colour = blocked(rt, rng, dtype, N, 6), blocked(rt, rng, dtype, N, 3)
    drgb = rt.to_device(rng.normal(size=(N, 3)).astype(dtype))
    dsigma = rt.to_device(rng.normal(size=N).astype(dtype))
    accumulated = blocked(rt, rng, dtype, N, 6)
    bound, n = device_limit(rt, limit), min(limit, N)
    nb = n_blocks(n)
    sigma, density, rgb = rt.empty(N, dtype), rt.empty(N, dtype), rt.empty((N, 3), dtype)
    d_colour = rt.empty(colour.shape, dtype)
    for buffer in (sigma, density, rgb, d_colour):
        buffer.fill(np.nan)
    d_geo = accumulated.copy()
    d_geo[nb:].fill(np.nan)
    head.forward(geo, N, sigma, rgb, raw_colour=colour, limit=bound)
    head.forward_density(geo, N, density, limit=bound)
    head.backward_colour(colour, drgb, d_colour, limit=bound)
    head.backward_density(geo, dsigma, d_geo, accumulate=True, limit=bound)
    got = [a.get() for a in (sigma, density, rgb, d_colour, d_geo)]
    if n:
        want = [a.get() for a in (
            *head.forward(geo[:nb], n, raw_colour=colour[:nb]),
            head.backward_colour(colour[:nb], drgb[:n], rt.empty((nb, 3, BLOCK), dtype)),
            head.backward_density(geo[:nb], dsigma[:n], accumulated[:nb], accumulate=True))]
        want.insert(1, want[0])  # the density alone is the forward's
    else:
        want = [a[:0] for a in got]
    for k, (g, w) in enumerate(zip(got, want)):  # sigma, rgb by samples, then blocked
        assert_bounded(g, w, limit, blocks=k >= 3)


@pytest.mark.parametrize("limit", LIMITS)
def test_hash_encoding_forward_within_the_bound(rt, dtype, rng, limit):
    encoding = HashEncoding(rt, dtype, HashEncodingConfig(4, 2, 10, 4, 64))
    table = encoding.init_table(3)
    x = rt.to_device(to_blocked(rng.uniform(-1, 1, size=(N, 3)).astype(dtype)))
    out = rt.empty((n_blocks(N), encoding.config.n_outputs, BLOCK), dtype)
    out.fill(np.nan)
    got = encoding.forward(x, table, N, out=out, limit=device_limit(rt, limit)).get()
    n = min(limit, N)
    want = encoding.forward(x[:n_blocks(n)], table, n).get() if n else got[:0]
    assert_bounded(got, want, limit)


@pytest.mark.parametrize("limit", LIMITS)
def test_hash_encoding_backward_within_the_bound(rt, dtype, rng, limit):
    encoding = HashEncoding(rt, dtype, HashEncodingConfig(4, 2, 10, 4, 64))
    x = rt.to_device(to_blocked(rng.uniform(-1, 1, size=(N, 3)).astype(dtype)))
    dy = blocked(rt, rng, dtype, N, encoding.config.n_outputs)
    n = min(limit, N)
    nb = n_blocks(n)
    got = encoding.backward(x, dy, N, limit=device_limit(rt, limit)).get()
    want = encoding.backward(x[:nb], dy[:nb], n).get() if n else 0 * got
    np.testing.assert_array_equal(got, want)


def test_a_limit_must_be_one_int32(rt):
    with pytest.raises(ValueError, match="limit must be int32 \\[1\\]"):
        SphericalHarmonicsEncoding(rt).forward(rt.zeros((1, 3, BLOCK), np.float32), 16,
                                               limit=rt.zeros(2, np.int32))

"""A field's density alone (what occupancy updates and density lattices
evaluate) is its forward's density, in both precisions, for both models; a
forward of some of the density pass's samples (a cut batch) that reuses its
features is the forward that computes them again."""

import numpy as np
import pytest

from clnerf.models.ngp import NGPConfig, NGPField
from clnerf.models.tiny import TinyConfig, TinyField
from clnerf.stages.blocked import to_blocked
from clnerf.stages.field_head import FieldHead

FIELDS = {
    "ngp": lambda rt, dtype: NGPField(rt, dtype, NGPConfig(n_levels=4, log2_table_size=10,
                                                           max_resolution=64,
                                                           density_bias=0.5), seed=5),
    "tiny": lambda rt, dtype: TinyField(rt, dtype, TinyConfig(pos_freqs=4, width=32, depth=2,
                                                              density="softplus"), seed=5),
}


@pytest.mark.parametrize("model", sorted(FIELDS))
@pytest.mark.parametrize("n", [1, 45, 300])
def test_density_alone_is_the_forwards_density(rt, dtype, rng, model, n):
    """Bit for bit: the same kernels on the same inputs, the colour left out."""
    field = FIELDS[model](rt, dtype)
    positions = rt.to_device(to_blocked(rng.uniform(-1, 1, size=(n, 3)).astype(dtype)))
    directions = rng.normal(size=(n, 3))
    directions = rt.to_device(to_blocked(
        (directions / np.linalg.norm(directions, axis=1, keepdims=True)).astype(dtype)))
    want = field.forward(positions, directions, n)[0].get()
    got = field.density(positions, n).get()
    assert got.shape == (n,) and got.dtype == dtype
    assert np.isfinite(want).all() and (n == 1 or want.std() > 0)  # a field with something in it
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("density", ["trunc_exp", "softplus", "relu"])
def test_head_density_alone_ignores_the_padding_lanes(rt, dtype, rng, density):
    """forward_density reads feature 0 of a wide raw output and writes only
    the real samples: NaN in the padding lanes and in the other features
    reaches nothing."""
    n, features = 37, 5
    stage = FieldHead(rt, dtype, density=density, density_bias=-0.25)
    rows = rng.normal(0, 3, size=(n, features)).astype(dtype)
    blocked = to_blocked(rows)
    blocked[-1, :, n % 16:] = np.nan
    blocked[:, 1:] = np.nan
    raw = rt.to_device(blocked)
    sigma = rt.to_device(np.full(n + 3, -7, dtype))
    got = stage.forward_density(raw, n, sigma[:n]).get()
    colour = rt.to_device(to_blocked(rows[:, 1:4]))
    want = stage.forward(rt.to_device(to_blocked(rows)), n, raw_colour=colour)[0].get()
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(sigma.get()[n:], -7)  # nothing past the real samples


@pytest.mark.parametrize("model", sorted(FIELDS))
@pytest.mark.parametrize("parts", [1, 3])
def test_a_forward_of_kept_samples_is_the_forward_that_encodes_them(rt, dtype, rng, model,
                                                                    parts):
    """Bit for bit, outputs and parameter gradients: forward(kept=(sources,
    count)) of samples the density pass evaluated (77 of 300, in 96 slots:
    the rest padding without gradient) against a forward that encodes those
    positions itself. The pass is one density() call, or three bounded ones
    (100 samples each in launches of 128, past them garbage positions) that
    write their features 128 slots apart, as a cut's rounds do."""
    field = FIELDS[model](rt, dtype)
    marched, n, kept = 300, 96, 77
    x = rng.uniform(-1, 1, size=(marched, 3)).astype(dtype)
    d = rng.normal(size=(n, 3))
    d = rt.to_device(to_blocked((d / np.linalg.norm(d, axis=1, keepdims=True)).astype(dtype)))
    sources = np.sort(rng.choice(marched, size=kept, replace=False)).astype(np.int32)
    x_kept = np.zeros((n, 3), dtype)  # the padding slots at the origin, as the sampler leaves them
    x_kept[:kept] = x[sources]
    x_kept = rt.to_device(to_blocked(x_kept))
    dsigma = np.zeros(n, dtype)
    drgb = np.zeros((n, 3), dtype)
    dsigma[:kept] = rng.normal(size=kept)
    drgb[:kept] = rng.normal(size=(kept, 3))

    part = marched // parts
    slots = sources if parts == 1 else sources // part * 128 + sources % part

    def run(reuse):
        if reuse and parts == 1:
            field.density(rt.to_device(to_blocked(x)), marched)
        elif reuse:
            for j in range(parts):
                garbage = rng.uniform(-50, 50, size=(128, 3)).astype(dtype)
                garbage[:part] = x[j * part:(j + 1) * part]
                field.density(rt.to_device(to_blocked(garbage)), 128,
                              limit=rt.to_device(np.array([part], np.int32)),
                              first=j * 128)
        if reuse:
            kept_arg = (rt.to_device(np.concatenate([slots, np.full(n - kept, -5, np.int32)])),
                        rt.to_device(np.array([kept], np.int32)))
        else:
            kept_arg = None
        sigma, rgb = (a.get()[:kept] for a in field.forward(x_kept, d, n, kept=kept_arg))
        field.backward(rt.to_device(dsigma), rt.to_device(drgb), n)
        return [sigma, rgb] + [g.get() for _, g in field.parameters()]

    want, got = run(False), run(True)
    assert np.abs(want[2]).max() > 0  # a gradient flows
    for w, g in zip(want, got):
        np.testing.assert_array_equal(g, w)


def test_the_ngp_forward_of_kept_samples_takes_the_density_pass_features(rt, rng):
    """With ``kept`` the hash features come from the density pass, not from
    the positions given: positions moved by 0.3 change nothing forward."""
    field = FIELDS["ngp"](rt, np.float64)
    x = rng.uniform(-0.5, 0.5, size=(64, 3))
    sources = rng.permutation(64)[:32].astype(np.int32)
    d = rt.to_device(to_blocked(np.tile([0.0, 0.0, 1.0], (32, 1))))
    field.density(rt.to_device(to_blocked(x)), 64)
    kept = (rt.to_device(sources), rt.to_device(np.array([32], np.int32)))
    moved = rt.to_device(to_blocked(x[sources] + 0.3))
    got = field.forward(moved, d, 32, kept=kept)[0].get()
    want = field.forward(rt.to_device(to_blocked(x[sources])), d, 32)[0].get()
    assert not np.array_equal(field.forward(moved, d, 32)[0].get(), want)
    np.testing.assert_array_equal(got, want)


def test_density_parts_of_an_earlier_capacity_are_freed(rt, rng):
    """Rounds whose parts start at new slots (a grown capacity) free the
    parts of the old ones once a part is allocated; a pass over the same
    slots (an occupancy update's, then a cut's) allocates nothing."""
    field = FIELDS["ngp"](rt, np.float32)
    x = rt.to_device(to_blocked(rng.uniform(-0.5, 0.5, size=(64, 3)).astype(np.float32)))
    for first in (0, 128, 256):
        field.density(x, 64, first=first)
    assert sorted(field._density_parts) == [0, 128, 256]
    parts = dict(field._density_parts)
    field.density(x, 64)  # an update's pass
    for first in (0, 128, 256):
        field.density(x, 64, first=first)
    assert all(field._density_parts[f] is parts[f] for f in parts)
    for first in (0, 200, 400):
        field.density(x, 64, first=first)
    assert sorted(field._density_parts) == [0, 200, 400]

"""A field's density alone (what occupancy updates and density lattices
evaluate) is its forward's density, in both precisions, for both models."""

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

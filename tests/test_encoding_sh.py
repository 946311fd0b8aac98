"""kernels/encoding_sh.cl against clnerf.oracle.reference.sh_encode.

Tolerances. float64: 1e-14 absolute (the values are at most ~1 in size).
float32, against the float64 reference at the same float32 directions
(eps = 2^-23): a coefficient C P(x, y, z) takes at most 6 roundings (the
constant, the products, one difference), each of relative size eps / 2 of
an intermediate that, times the factors still to be applied, is at most 2.7
in magnitude on the unit sphere (the largest is 0.457 |y| 5 z^2): so
|error| <= 6 * 2.7 * eps / 2 < 8 eps.
"""

import numpy as np
import pytest
import torch
from mutation import mutated_source

from clnerf.oracle import ops
from clnerf.oracle import reference as ref
from clnerf.stages.blocked import from_blocked, to_blocked
from clnerf.stages.encoding_sh import SphericalHarmonicsEncoding

EPS32 = 2.0**-23
AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


def tolerance(dtype):
    return 1e-14 if dtype == np.float64 else 8 * EPS32


def unit_directions(rng, n, dtype):
    d = rng.normal(size=(n, 3))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(dtype)


def forward(rt, stage, d):
    """SH of d [N, 3] through the blocked kernel: ([N, 16], blocked y)."""
    y = stage.forward(rt.to_device(to_blocked(d)), len(d)).get()
    return from_blocked(y, len(d)), y


def reference(d):
    return ref.sh_encode(torch.from_numpy(d).double()).numpy()


def sphere_quadrature(n_polar=6, n_azimuth=12):
    """Nodes [n_polar n_azimuth, 3] and weights of a rule exact for
    polynomials of degree <= 2 n_polar - 1 in z (Gauss-Legendre) times
    trigonometric ones of degree < n_azimuth in the azimuth: exact for every
    product Y_i Y_j of bands <= 3 (degree <= 6)."""
    z, wz = np.polynomial.legendre.leggauss(n_polar)
    phi = 2 * np.pi * np.arange(n_azimuth) / n_azimuth
    r = np.sqrt(1 - z**2)
    nodes = np.stack([np.outer(r, np.cos(phi)), np.outer(r, np.sin(phi)),
                      np.outer(z, np.ones(n_azimuth))], -1).reshape(-1, 3)
    weights = np.outer(wz, np.full(n_azimuth, 2 * np.pi / n_azimuth)).reshape(-1)
    return nodes, weights


@pytest.mark.parametrize("n_samples", [1, 17, 100])
def test_forward_matches_reference(rt, dtype, rng, n_samples):
    d = unit_directions(rng, n_samples, dtype)
    got, blocked = forward(rt, SphericalHarmonicsEncoding(rt, dtype), d)
    np.testing.assert_allclose(got, reference(d), rtol=0, atol=tolerance(dtype))
    assert not blocked.transpose(0, 2, 1).reshape(-1, 16)[n_samples:].any(), "padding"


def test_axis_directions(rt, dtype):
    """Along the axes most polynomials vanish: those zeros are exact."""
    d = AXES.astype(dtype)
    got, _ = forward(rt, SphericalHarmonicsEncoding(rt, dtype), d)
    want = reference(d)
    np.testing.assert_allclose(got, want, rtol=0, atol=tolerance(dtype))
    assert (got[want == 0] == 0).all()
    # +z: Y0, Y2 = sqrt(3)/(2 sqrt(pi)), Y6 = sqrt(5)/(2 sqrt(pi)), Y12 = sqrt(7)/(2 sqrt(pi))
    expected = np.array([1, np.sqrt(3), np.sqrt(5), np.sqrt(7)]) / (2 * np.sqrt(np.pi))
    np.testing.assert_allclose(got[4, [0, 2, 6, 12]], expected, rtol=0, atol=tolerance(dtype))


def test_orthonormal_on_the_sphere(rt, dtype):
    """int Y_i Y_j dOmega = delta_ij, by an exact quadrature rule, for the
    kernel's values (and the reference's, which the kernel must match)."""
    nodes, weights = sphere_quadrature()
    got, _ = forward(rt, SphericalHarmonicsEncoding(rt, dtype), nodes.astype(dtype))
    gram = np.einsum("n,ni,nj->ij", weights, got.astype(np.float64), got.astype(np.float64))
    want = np.einsum("n,ni,nj->ij", weights, reference(nodes), reference(nodes))
    np.testing.assert_allclose(want, np.eye(16), rtol=0, atol=1e-13)
    # |Y| <= 1.2: each Gram entry's error is <= 2 (4 pi) 1.2 tolerance
    np.testing.assert_allclose(gram, np.eye(16), rtol=0,
                               atol=1e-13 + 2 * 4 * np.pi * 1.2 * tolerance(dtype))


def test_op_follows_dtype_and_matches_reference(rng):
    d = torch.tensor(unit_directions(rng, 23, np.float32))
    y = ops.sh_encode(d)
    assert y.dtype == torch.float32 and y.shape == (23, 16)
    np.testing.assert_allclose(y.numpy(), reference(d.numpy()), rtol=0, atol=8 * EPS32)


def test_bad_shape_is_refused(rt):
    stage = SphericalHarmonicsEncoding(rt, np.float32)
    with pytest.raises(ValueError, match="d must be"):
        stage.forward(rt.zeros((2, 3, 16), np.float32), 40)


def encoding_matches(rt, stage, rng) -> bool:
    d = unit_directions(rng, 29, np.float64)
    got, _ = forward(rt, stage, d)
    return np.allclose(got, reference(d), rtol=0, atol=1e-12)


@pytest.mark.parametrize("old,new", [
    ("SH_STORE(3, (real)-0.48860251190291987 * x);",
     "SH_STORE(3, (real)-0.48860251190291987 * z);"),                    # wrong component
    ("(real)0.94617469575755997 * z2 - (real)0.31539156525251999",
     "(real)0.94617469575755997 * z2"),                                  # missing term
    ("SH_STORE(10,", "SH_STORE(11,"),                                    # wrong output row
])
def test_mutations_are_caught(rt, rng, old, new):
    assert encoding_matches(rt, SphericalHarmonicsEncoding(rt, np.float64), rng)
    source = mutated_source("encoding_sh.cl", old, new)
    assert not encoding_matches(rt, SphericalHarmonicsEncoding(rt, np.float64, source), rng)

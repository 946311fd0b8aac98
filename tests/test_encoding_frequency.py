"""kernels/encoding_frequency.cl against clnerf.oracle.reference.frequency_encode.

Tolerances. float64: 1e-10 relative. float32, against the float64 reference
evaluated at the same float32 x: the phase 2^k x is a power-of-two scaling,
exact in float32, so an output carries only the error of sin or cos, which
OpenCL bounds by 4 ulp: |error| <= 4 ulp(1) = 2^-21 for outputs in [-1, 1],
for any |x| and L. The inherent error is that of x itself: a float32 x is
off the true value by up to ulp(x) / 2, which octave k turns into a phase
error of 2^k ulp(x) / 2 (test_phase_error_grows_like_2_to_the_k_ulp_x).
The backward sum dx = sum_k 2^k (cos dy_s - sin dy_c) [+ dy_x] has 2L [+1]
terms, each within ~6 eps of its bound 2^k (|dy_s| + |dy_c|) (4 ulp of the
sine, two products and a difference), and the running sum adds up to 2L
roundings of partial sums: |error| <= (6 + 2L) eps * sum of the term bounds.
"""

import numpy as np
import pytest
import torch
from mutation import mutated_source

from clnerf.oracle import ops
from clnerf.oracle import reference as ref
from clnerf.stages.blocked import from_blocked, to_blocked
from clnerf.stages.encoding_frequency import FrequencyEncoding

EPS32 = 2.0**-23
CONFIGS = [  # (n_samples, n_dims, n_freqs, include_input)
    (1, 3, 10, True), (17, 3, 4, False), (45, 1, 6, True), (100, 5, 1, True), (33, 2, 0, True),
]


def encoder(rt, dtype, n_freqs, include_input, source=None):
    return FrequencyEncoding(rt, dtype, n_freqs=n_freqs,
                             include_input=include_input, source=source)


def forward(rt, stage, x):
    """Encode x [N, D] through the blocked kernel; returns the blocked y."""
    return stage.forward(rt.to_device(to_blocked(x)), len(x)).get()


def backward(rt, stage, x, dy):
    return stage.backward(rt.to_device(to_blocked(x)), rt.to_device(to_blocked(dy)),
                          len(x)).get()


def reference_forward(x, n_freqs, include_input):
    return ref.frequency_encode(torch.from_numpy(x).double(), n_freqs, include_input).numpy()


def reference_backward(x, dy, n_freqs, include_input):
    xt = torch.from_numpy(x).double().requires_grad_()
    ref.frequency_encode(xt, n_freqs, include_input).backward(torch.from_numpy(dy).double())
    return xt.grad.numpy()


def backward_scale(dy, n_dims, n_freqs, include_input):
    """Per element sum of |dy_x| and 2^k (|dy_sin_k| + |dy_cos_k|): [N, D]."""
    blocks = np.abs(dy).reshape(len(dy), -1, n_dims)
    weights = np.repeat(2.0 ** np.arange(n_freqs), 2)
    if include_input:
        weights = np.concatenate([[1.0], weights])
    return np.einsum("nbd,b->nd", blocks, weights)


@pytest.mark.parametrize("n_samples,n_dims,n_freqs,include_input", CONFIGS)
def test_forward_matches_reference(rt, dtype, rng, n_samples, n_dims, n_freqs, include_input):
    x = rng.uniform(-1, 1, (n_samples, n_dims)).astype(dtype)
    y = forward(rt, encoder(rt, dtype, n_freqs, include_input), x)
    want = reference_forward(x, n_freqs, include_input)
    atol = 1e-10 if dtype == np.float64 else 4 * 2.0**-23
    np.testing.assert_allclose(from_blocked(y, n_samples), want, rtol=0, atol=atol)
    assert not y.transpose(0, 2, 1).reshape(-1, want.shape[1])[n_samples:].any(), "padding"


@pytest.mark.parametrize("n_samples,n_dims,n_freqs,include_input", CONFIGS)
def test_backward_matches_autograd(rt, dtype, rng, n_samples, n_dims, n_freqs, include_input):
    stage = encoder(rt, dtype, n_freqs, include_input)
    x = rng.uniform(-1, 1, (n_samples, n_dims)).astype(dtype)
    dy = rng.normal(size=(n_samples, stage.n_outputs(n_dims))).astype(dtype)
    dx = backward(rt, stage, x, dy)
    want = reference_backward(x, dy, n_freqs, include_input)
    scale = backward_scale(dy, n_dims, n_freqs, include_input)
    bound = 1e-10 if dtype == np.float64 else (6 + 2 * n_freqs) * EPS32
    assert (np.abs(from_blocked(dx, n_samples) - want) <= bound * scale).all()
    assert not dx.transpose(0, 2, 1).reshape(-1, n_dims)[n_samples:].any(), "padding"


@pytest.mark.parametrize("magnitude", [1e-3, 1.0, 1e2, 1e6])
def test_large_arguments_stay_accurate(rt, rng, magnitude):
    """float32 sin/cos keep their few-ulp accuracy up to |2^k x| ~ 1e9
    (native_sin returns garbage near 1e6 on PoCL)."""
    x = (rng.uniform(-1, 1, (64, 3)) * magnitude).astype(np.float32)
    y = forward(rt, encoder(rt, np.float32, 10, True), x)
    want = reference_forward(x, 10, True)
    got = from_blocked(y, 64)
    np.testing.assert_allclose(got[:, 3:], want[:, 3:], rtol=0, atol=4 * 2.0**-23)
    np.testing.assert_array_equal(got[:, :3], x)


def test_phase_error_grows_like_2_to_the_k_ulp_x(rt, rng):
    """Against the float64 truth at x64, octave k of a float32 encoding of
    x32 = fl(x64) is off by up to 2^k |x64 - x32| <= 2^k ulp(x) / 2, plus 4 ulp."""
    n_freqs = 12
    x64 = rng.uniform(-1, 1, (4096, 1))
    x32 = x64.astype(np.float32)
    got = from_blocked(forward(rt, encoder(rt, np.float32, n_freqs, False), x32), 4096)
    err = np.abs(got - reference_forward(x64, n_freqs, False)).reshape(4096, n_freqs, 2)
    rounding = np.abs(x64 - x32.astype(np.float64))  # [N, 1]
    bound = 2.0 ** np.arange(n_freqs)[None, :, None] * rounding[:, :, None] + 4 * 2.0**-23
    assert (err <= bound).all()
    worst = err.max(axis=(0, 2))
    assert worst[-1] > 100 * worst[0], "phase error should grow with the octave"


@pytest.mark.parametrize("include_input", [True, False])
def test_op_gradcheck_float64(rng, include_input):
    x = torch.tensor(rng.uniform(-1, 1, (7, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: ops.frequency_encode(t, 3, include_input), (x,))


def test_op_follows_dtype_and_matches_reference(rng):
    x = torch.tensor(rng.uniform(-1, 1, (19, 3)), dtype=torch.float32, requires_grad=True)
    y = ops.frequency_encode(x, 5)
    assert y.dtype == torch.float32 and y.shape == (19, 3 * 11)
    np.testing.assert_allclose(y.detach().numpy(), reference_forward(x.detach().numpy(), 5, True),
                               rtol=0, atol=4 * 2.0**-23)
    y.square().sum().backward()
    assert x.grad.dtype == torch.float32 and x.grad.shape == x.shape


def test_bad_configuration_is_refused(rt):
    with pytest.raises(ValueError, match="n_freqs"):
        encoder(rt, np.float32, 31, True)
    with pytest.raises(ValueError, match="n_freqs"):
        encoder(rt, np.float32, 0, False)


def encoding_matches(rt, stage, rng) -> bool:
    x = rng.uniform(-1, 1, (21, 3))
    dy = rng.normal(size=(21, stage.n_outputs(3)))
    y = from_blocked(forward(rt, stage, x), 21)
    dx = from_blocked(backward(rt, stage, x, dy), 21)
    return (np.allclose(y, reference_forward(x, 4, True))
            and np.allclose(dx, reference_backward(x, dy, 4, True)))


@pytest.mark.parametrize("old,new", [
    ("out_row(block, j + 1, dim, n_dims), y)", "out_row(block, j, dim, n_dims), y)"),  # index
    ("grad += freq * (", "grad += ("),                                     # chain-rule factor
])
def test_mutations_are_caught(rt, rng, old, new):
    assert encoding_matches(rt, encoder(rt, np.float64, 4, True), rng)
    source = mutated_source("encoding_frequency.cl", old, new)
    assert not encoding_matches(rt, encoder(rt, np.float64, 4, True, source), rng)

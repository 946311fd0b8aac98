"""Frequency encoding on extreme inputs (issue 6): the box faces, |x| = 1e3
and 1e6, up to L = 16 octaves, and random shapes and magnitudes.

Two errors are measured against float64.
- The kernel's own error: against the float64 encoding of the same float32
  x. The phase 2^k x is a power-of-two scaling, exact in float32, so every
  output carries only the error of sin or cos, which OpenCL bounds by 4 ulp:
  |error| <= 4 ulp(1) = 4 * 2^-23 for any |x| and k (PoCL's sin reduces the
  argument exactly; native_sin would not). The backward dx = sum_k 2^k
  (cos dy_s - sin dy_c) [+ dy_x] is held to (6 + 2L) eps times the sum of
  its terms' bounds (the derivation is in tests/test_encoding_frequency.py).
- The inherent error: against the float64 encoding of the true position
  x64, of which the float32 x is a rounding (|x64 - x| <= ulp(x) / 2).
  Octave k turns that into a phase error of 2^k |x64 - x| radians, which no
  kernel can remove. It bounds the usable range, documented in
  docs_numerics_draft.md from the worst errors measured here.
Denormal inputs and upstream gradients are flushed to zero by float32
kernels (clnerf.runtime): an absolute error of at most the smallest normal
float, times 2^L in the backward sum.
"""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from clnerf.oracle import reference as ref
from clnerf.stages.blocked import from_blocked, to_blocked
from clnerf.stages.encoding_frequency import FrequencyEncoding

EPS32 = 2.0**-23
TINY32 = float(np.finfo(np.float32).tiny)
SIN_TOL = 4 * EPS32  # 4 ulp(1): OpenCL's bound for sin and cos
HYPOTHESIS = settings(max_examples=50, deadline=None, derandomize=True, database=None)

WORST: dict = {}  # (family) -> worst float32 error seen; printed at the end with -s


@pytest.fixture(scope="module", autouse=True)
def report_worst_errors():
    yield
    for family, err in sorted(WORST.items()):
        print(f"\nNUMERICS encoding float32 {family}: worst error {err:.2e}")


def note(family, err):
    WORST[family] = max(WORST.get(family, 0.0), float(err))


def encoder(rt, dtype, n_freqs, include_input):
    return FrequencyEncoding(rt, np.dtype(dtype).name, n_freqs=n_freqs,
                             include_input=include_input)


def encode(rt, stage, x, dy=None):
    """y [N, F] (and dx [N, D] when dy is given) from the kernels."""
    n = len(x)
    xb = rt.to_device(to_blocked(x))
    y = from_blocked(stage.forward(xb, n).get(), n)
    if dy is None:
        return y
    return y, from_blocked(stage.backward(xb, rt.to_device(to_blocked(dy)), n).get(), n)


def reference(x64, dy, n_freqs, include_input):
    """float64 encoding of x64 and, for dy, the autograd gradient."""
    x = torch.tensor(x64, dtype=torch.float64, requires_grad=True)
    y = ref.frequency_encode(x, n_freqs, include_input)
    (dx,) = torch.autograd.grad(y, x, torch.tensor(dy, dtype=torch.float64))
    return y.detach().numpy(), dx.numpy()


def backward_scale(dy, n_dims, n_freqs, include_input):
    """Per element sum of |dy_x| and 2^k (|dy_sin_k| + |dy_cos_k|): [N, D]."""
    blocks = np.abs(dy.astype(np.float64)).reshape(len(dy), -1, n_dims)
    weights = np.repeat(2.0 ** np.arange(n_freqs), 2)
    if include_input:
        weights = np.concatenate([[1.0], weights])
    return np.einsum("nbd,b->nd", blocks, weights)


def check_kernel_error(rt, x32, dy, n_freqs, include_input, family):
    """Forward and backward of float32 x32 against float64 at the same x;
    returns the kernel outputs."""
    stage = encoder(rt, np.float32, n_freqs, include_input)
    y, dx = encode(rt, stage, x32, dy)
    assert np.isfinite(y).all() and np.isfinite(dx).all()
    want_y, want_dx = reference(x32.astype(np.float64), dy, n_freqs, include_input)
    d = x32.shape[1]
    inputs = slice(0, d if include_input else 0)
    if include_input:  # the input copy is exact (up to a flushed denormal)
        assert np.abs(y[:, inputs] - x32).max(initial=0) <= TINY32
    fwd = np.abs(y[:, inputs.stop:] - want_y[:, inputs.stop:]).max(initial=0)
    scale = backward_scale(dy, d, n_freqs, include_input)
    bwd_tol = (6 + 2 * n_freqs) * EPS32
    flush = TINY32 * 2.0 ** (n_freqs + 1) / bwd_tol
    bwd = (np.abs(dx - want_dx) / np.maximum(scale, flush)).max(initial=0)
    note(f"frequency, {family}: forward (abs)", fwd)
    note(f"frequency, {family}: backward (rel. to terms)", bwd)
    assert fwd <= SIN_TOL, fwd
    assert bwd <= bwd_tol, bwd
    return y


# -- box faces, large magnitudes, many octaves ----------------------------------------


@pytest.mark.parametrize("include_input", [True, False])
def test_box_faces(rt, rng, include_input):
    """Positions exactly on the faces of [-1, 1]^3, one ulp inside, at the
    centre, and mixed, with L = 16."""
    faces = np.float32([-1, 1, np.nextafter(np.float32(1), 0), -np.nextafter(np.float32(1), 0),
                        0, 0.5, -0.5])
    x = np.stack(np.meshgrid(faces, faces, faces), -1).reshape(-1, 3).astype(np.float32)
    dy = rng.normal(size=(len(x), 3 * (include_input + 32))).astype(np.float32)
    y = check_kernel_error(rt, x, dy, 16, include_input, "box faces, L = 16")
    # the faces are exact float32 numbers: no inherent error either
    np.testing.assert_allclose(y, ref.frequency_encode(torch.tensor(x, dtype=torch.float64), 16,
                                                       include_input).numpy(),
                               rtol=0, atol=SIN_TOL)


@pytest.mark.parametrize("magnitude", [1.0, 1e3, 1e6])
@pytest.mark.parametrize("n_freqs", [1, 10, 16])
def test_large_positions_and_many_octaves(rt, rng, magnitude, n_freqs):
    """|x| up to 1e3 and 1e6 (and at exactly +-magnitude), L up to 16
    (arguments 2^15 1e6 = 3.3e10): the kernel keeps sin's 4 ulp; against
    the true positions the error is the inherent 2^k |x64 - x32|."""
    x64 = rng.uniform(-1, 1, (512, 2)) * magnitude
    x64[:2] = [[magnitude, -magnitude], [-magnitude, magnitude]]
    x32 = x64.astype(np.float32)
    dy = rng.normal(size=(512, 2 * (1 + 2 * n_freqs))).astype(np.float32)
    y = check_kernel_error(rt, x32, dy, n_freqs, True, f"|x| <= {magnitude:g}, L <= 16")

    # inherent error: octave k against the true x64
    true = ref.frequency_encode(torch.tensor(x64), n_freqs, True).numpy()
    err = np.abs(y[:, 2:] - true[:, 2:]).reshape(512, n_freqs, 2, 2)  # [N, k, sin/cos, D]
    rounding = np.abs(x64 - x32.astype(np.float64))  # [N, D]
    bound = 2.0 ** np.arange(n_freqs)[None, :, None, None] * rounding[:, None, None, :] + SIN_TOL
    assert (err <= bound).all()
    worst_phase = err.max(axis=(0, 2, 3))
    for k in sorted({0, n_freqs - 1}):
        note(f"frequency, inherent (vs true x), |x| <= {magnitude:g}, octave k = {k:2d}", worst_phase[k])


def test_documented_usable_range(rt, rng):
    """The statement in docs_numerics_draft.md: with positions scaled into
    [-1, 1], every octave up to k = 15 (L = 16) is within 2^15 ulp(1)/2 + 4
    ulp = 2e-3 of the truth; at |x| ~ 1e3 octave 9 (L = 10) is off by up to
    2^9 ulp(1e3)/2 = 1.6e-2, and at |x| ~ 1e6 even octave 0 by 3e-2."""
    def worst(magnitude, n_freqs):
        x64 = rng.uniform(-1, 1, (4096, 1)) * magnitude
        y = encode(rt, encoder(rt, np.float32, n_freqs, False), x64.astype(np.float32))
        return np.abs(y - ref.frequency_encode(torch.tensor(x64), n_freqs, False).numpy())

    assert worst(1.0, 16).max() <= 2**15 * EPS32 / 2 + SIN_TOL
    assert worst(1e3, 10).max() <= 2**9 * 2.0**-14 / 2 + SIN_TOL  # ulp(1e3) = 2^-14
    at_1e6 = worst(1e6, 1)
    assert at_1e6.max() <= 2.0**-4 / 2 + SIN_TOL  # ulp(1e6) = 2^-4
    assert at_1e6.max() > 1e-2, "the inherent error at 1e6 should be visible"


# -- property-based: random shapes and magnitudes ------------------------------------------


@HYPOTHESIS
@given(n_samples=st.integers(1, 70), n_dims=st.integers(1, 4),
       config=st.sampled_from([(0, True), (1, True), (1, False), (3, True), (8, False),
                               (16, True), (16, False)]),
       exponent=st.floats(-40, 6), dy_exponent=st.floats(-30, 10),
       seed=st.integers(0, 2**32 - 1))
def test_random_shapes_and_magnitudes(rt, n_samples, n_dims, config, exponent, dy_exponent,
                                      seed):
    """Random sample counts (ragged last block), widths, octave counts, input
    magnitudes from 1e-40 (float32 denormals) to 1e6 and upstream gradients
    from 1e-30 to 1e10; the padding lanes stay zero."""
    n_freqs, include_input = config
    rng = np.random.default_rng(seed)
    x = (rng.uniform(-1, 1, (n_samples, n_dims)) * 10.0**exponent).astype(np.float32)
    width = n_dims * (include_input + 2 * n_freqs)
    dy = (rng.normal(size=(n_samples, width)) * 10.0**dy_exponent).astype(np.float32)
    check_kernel_error(rt, x, dy, n_freqs, include_input, "random shapes and magnitudes")
    stage = encoder(rt, np.float32, n_freqs, include_input)
    yb = stage.forward(rt.to_device(to_blocked(x)), n_samples).get()
    assert not yb.transpose(0, 2, 1).reshape(-1, width)[n_samples:].any(), "padding"


def test_native_sin_would_fail_the_large_positions(rt, rng):
    """The test above can fail: with native_sin/native_cos (DESIGN.md: garbage
    near |x| ~ 1e6 on PoCL) the kernel error at |x| <= 1e6 is far beyond 4 ulp.
    A fact of PoCL's: Intel's runtime's native_sin stays within the bound there
    (1.1e-7 measured)."""
    from mutation import mutated_source

    from clnerf.runtime import implementation_of

    if implementation_of(rt.device) != "pocl":
        pytest.skip(f"native_sin is PoCL's problem, not {rt.device.platform.name.strip()}'s")

    native = mutated_source(
        "encoding_frequency.cl",
        "    return sincos(v, cosine);\n",
        "    *cosine = native_cos(v);\n    return native_sin(v);\n")
    stage = FrequencyEncoding(rt, "float", n_freqs=16, include_input=False, source=native)
    x = (rng.uniform(-1, 1, (256, 1)) * 1e6).astype(np.float32)
    y = encode(rt, stage, x)
    want = ref.frequency_encode(torch.tensor(x, dtype=torch.float64), 16, False).numpy()
    assert not np.abs(y - want).max() <= SIN_TOL


# -- hash encoding: property-based ------------------------------------------------------
# The edge cases of issue 6 for the hash grid (cell boundaries, u = 0 and
# 1 - ulp, outside [0, 1], heavy collisions) have their own tests in
# tests/test_encoding_hash.py; here they are mixed at random, with random
# table and gradient magnitudes. Bounds, float32 against float64 at the same
# x (derived in tests/test_encoding_hash.py's docstring): forward
# (6 N_l + 12) eps max|table| on level l; backward, per table row,
# (3 N_l + 2 + m_row) eps A_row, with m_row the (sample, corner) pairs landing
# on the row and A_row the sum of their |dy|. Flushed denormals add up to
# tiny per product: 8 tiny per feature, m_row tiny per row.

from clnerf.stages.encoding_hash import HashEncoding, HashEncodingConfig  # noqa: E402

HASH_CONFIGS = [
    # hashed levels of 64 rows: every row collides many times
    HashEncodingConfig(n_levels=3, n_features=2, log2_table_size=6, min_resolution=2,
                       max_resolution=32),
    # dense levels, power-of-two resolutions: level boundaries exact in float32
    HashEncodingConfig(n_levels=3, n_features=1, log2_table_size=14, min_resolution=4,
                       max_resolution=16),
]


def hash_positions(rng, n, config):
    """Positions of every kind: inside, on cell boundaries of a random level,
    on the faces and one ulp inside them, outside the box up to 1e6."""
    one_below = float(np.nextafter(np.float32(1), np.float32(0)))
    kinds = rng.integers(0, 4, (n, 3))
    x = rng.uniform(-1, 1, (n, 3))
    level_n = np.asarray(config.resolutions)[rng.integers(0, config.n_levels, (n, 3))]
    boundary = 2.0 * rng.integers(0, level_n + 1) / level_n - 1
    faces = rng.choice([-1.0, 1.0, one_below, -one_below, 0.0], (n, 3))
    outside = rng.choice([-1.0, 1.0], (n, 3)) * 10.0 ** rng.uniform(0, 6, (n, 3))
    x = np.choose(kinds, [x, boundary, faces, outside])
    return x.astype(np.float32)


@HYPOTHESIS
@given(n_samples=st.integers(1, 90), config_index=st.integers(0, len(HASH_CONFIGS) - 1),
       accumulate=st.sampled_from(["serial", "atomic"]), table_exponent=st.floats(-30, 3),
       dy_exponent=st.floats(-30, 3), seed=st.integers(0, 2**32 - 1))
def test_hash_random_shapes_positions_and_magnitudes(rt, n_samples, config_index, accumulate,
                                                     table_exponent, dy_exponent, seed):
    config = HASH_CONFIGS[config_index]
    rng = np.random.default_rng(seed)
    x = hash_positions(rng, n_samples, config)
    table = (rng.uniform(-1, 1, (config.n_rows, config.n_features))
             * 10.0**table_exponent).astype(np.float32)
    dy = (rng.normal(size=(n_samples, config.n_outputs)) * 10.0**dy_exponent).astype(np.float32)
    stage = HashEncoding(rt, "float", config, accumulate=accumulate)
    xb = rt.to_device(to_blocked(x))
    y = from_blocked(stage.forward(xb, rt.to_device(table), n_samples).get(), n_samples)
    grad = stage.backward(xb, rt.to_device(to_blocked(dy)), n_samples).get()
    assert np.isfinite(y).all() and np.isfinite(grad).all()

    x64 = torch.from_numpy(x).double()
    want_y = ref.hash_encode(x64, torch.from_numpy(table).double(), config).numpy()
    table64 = torch.zeros(config.n_rows, config.n_features, dtype=torch.float64,
                          requires_grad=True)
    ref.hash_encode(x64, table64, config).backward(torch.from_numpy(dy).double())
    want_grad = table64.grad.numpy()

    per_level = np.repeat([(6 * n + 12) * EPS32 for n in config.resolutions], config.n_features)
    fwd_bound = per_level * np.abs(table).max() + 8 * TINY32
    fwd = np.abs(y - want_y) / fwd_bound
    rows, _ = ref.hash_grid_corners(x64, config)
    rows = rows.numpy().reshape(-1)  # [N L 8] (sample, level, corner)
    dy_abs = np.repeat(np.abs(dy.astype(np.float64)).reshape(n_samples, config.n_levels, 1,
                                                             config.n_features), 8, 2)
    scale = np.zeros((config.n_rows, config.n_features))
    np.add.at(scale, rows, dy_abs.reshape(-1, config.n_features))
    count = np.bincount(rows, minlength=config.n_rows)[:, None]
    level = np.searchsorted(config.level_offsets, np.arange(config.n_rows), "right") - 1
    resolution = np.asarray(config.resolutions)[level][:, None]
    bwd_bound = (3 * resolution + 2 + count) * EPS32 * scale + count * TINY32
    diff = np.abs(grad - want_grad)
    # a row no sample touches has bound 0 and must be exactly 0
    bwd = np.where(bwd_bound > 0, diff / np.maximum(bwd_bound, 1e-300),
                   np.where(diff > 0, np.inf, 0.0))
    note("hash (hypothesis): forward, error / max|table|",
         np.abs(y - want_y).max() / np.abs(table).max())
    note("hash (hypothesis): forward, error / bound", fwd.max())
    note("hash (hypothesis): backward, error / bound", bwd.max())
    assert fwd.max() <= 1 and bwd.max() <= 1, (fwd.max(), bwd.max())

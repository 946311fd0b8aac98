"""Dense layers and Adam on extreme inputs (issue 6).

MLP (ops.mlp_layer, kernels/mlp.cl): activations of 1e4, zero inputs, ReLU
exactly at 0. Errors are per entry relative to the magnitude of the terms
summed into it, with the float32 tolerance of tests/test_mlp.py: an entry
summing T products is off by ~sqrt(T) eps32 times its magnitude (a random
walk of roundings), and 4 (sqrt(T) + 4) eps32 leaves a factor of 4 plus 4 eps
for the bias, the activation and its derivative (all 1-Lipschitz, so an
error in z reaches y unamplified). Values below the smallest normal float
may be flushed to zero in float32 (clnerf.runtime), an absolute error of at
most tiny times the factor they meet (numerics.flush_floor).

ReLU convention: relu'(0) = 0, as in torch (threshold_backward passes the
gradient only where z > 0). The kernel takes the derivative from the saved
output, [y > 0], which is the same thing.

Adam (kernels/adam.cl): zero gradients, huge gradients (1e30 in float32,
where g^2 overflows), eps = 1e-15; against torch.optim.Adam in float64.
"""

import math

import numpy as np
import pytest
import torch
from mutation import mutated_source
from numerics import elementwise_rel_err, flush_floor, rel_err, scaled_err

from clnerf.oracle import ops
from clnerf.stages.adam import Adam

EPS32 = float(np.finfo(np.float32).eps)
F64_TOL = 1e-10

WORST: dict = {}


@pytest.fixture(scope="module", autouse=True)
def report_worst_errors():
    yield
    for family, err in sorted(WORST.items()):
        print(f"\nNUMERICS float32 {family}: worst error {err:.2e}")


def note(dtype, family, err):
    if np.dtype(dtype) == np.float32:
        WORST[family] = max(WORST.get(family, 0.0), float(err))


def mlp_tolerance(dtype, terms: int) -> float:
    if np.dtype(dtype) == np.float64:
        return F64_TOL
    return 4 * (math.sqrt(terms) + 4) * EPS32


# -- dense layers -------------------------------------------------------------------


def layer_results(x, weight, bias, dy, activation):
    """The kernel through ops.mlp_layer, and float64 torch with the magnitude
    of each entry: {name: (got, want, magnitude)}."""
    dtype = getattr(torch, x.dtype.name)
    leaves = [torch.tensor(a, dtype=dtype, requires_grad=True) for a in (x, weight, bias)]
    y = ops.mlp_layer(*leaves, activation)
    got = [y.detach(), *torch.autograd.grad(y, leaves, torch.tensor(dy, dtype=dtype))]

    ref = [torch.tensor(a, dtype=torch.float64, requires_grad=True) for a in (x, weight, bias)]
    offset = torch.zeros(dy.shape, dtype=torch.float64, requires_grad=True)  # its grad is dz
    z = ref[0] @ ref[1].T + ref[2] + offset
    y64 = {"none": z, "relu": torch.relu(z), "sigmoid": torch.sigmoid(z)}[activation]
    *want, dz = torch.autograd.grad(y64, ref + [offset], torch.tensor(dy, dtype=torch.float64))
    ax, aw, adz = (a.abs() for a in (ref[0].detach(), ref[1].detach(), dz))
    mags = [ax @ aw.T + ref[2].detach().abs() + y64.detach().abs(), adz @ aw, adz.T @ ax,
            adz.sum(0)]
    names = ("y", "dx", "dweight", "dbias")
    return {k: (g.numpy(), w.detach().numpy(), m.numpy())
            for k, g, w, m in zip(names, got, [y64] + want, mags)}


def layer_errors(x, weight, bias, dy, activation, family=None):
    """{name: error / tolerance} (<= 1 passes); finite results asserted; the
    worst raw error is noted under `family`."""
    n, n_in = x.shape
    n_out = weight.shape[0]
    results = layer_results(x, weight, bias, dy, activation)
    terms = {"y": n_in, "dx": n_out, "dweight": n, "dbias": n}
    multiplier = n * np.abs(x).max(initial=1) * np.abs(dy).max(initial=1)
    errors = {}
    for name, (got, want, mag) in results.items():
        assert np.isfinite(got).all(), f"{activation}: {name} is not finite"
        tol = mlp_tolerance(x.dtype, terms[name])
        err = scaled_err(got, want, mag, flush_floor(x.dtype, tol, multiplier))
        errors[name] = err / tol
        if family:
            note(x.dtype, f"{family} (rel. to terms)", err)
    return errors, results


def away_from_kink(rng, x, weight, bias, redraw, margin):
    """Redraw the samples (rows of x) with a pre-activation within `margin`
    of 0 (margin: a function of the terms' magnitude), so that float32
    rounding cannot move z across the relu kink or out of sigmoid's
    saturation between the kernel and the float64 reference."""
    for _ in range(100):
        z = x.astype(np.float64) @ weight.T.astype(np.float64) + bias
        mag = np.abs(x.astype(np.float64)) @ np.abs(weight.T.astype(np.float64)) + np.abs(bias)
        bad = (np.abs(z) < margin(mag)).any(1)
        if not bad.any():
            return x
        x[bad] = redraw(int(bad.sum()))
    raise AssertionError("could not draw inputs away from the kink")


@pytest.mark.parametrize("activation", ["none", "relu", "sigmoid"])
def test_activations_of_1e4(dtype, rng, activation):
    """Inputs, biases and pre-activations of order 1e4 (sigmoid saturated:
    y exactly 0 or 1, no overflow of exp(-z) into NaN, zero derivative)."""
    n, n_in, n_out = 40, 64, 33
    def draw(rows):
        return (rng.normal(size=(rows, n_in)) * 1e4).astype(dtype)
    weight = (rng.uniform(-1, 1, (n_out, n_in)) / 8).astype(dtype)
    bias = (rng.uniform(-1, 1, n_out) * 1e4).astype(dtype)
    margin = {"none": lambda m: 0 * m, "relu": lambda m: 1e-4 * m,
              "sigmoid": lambda m: np.maximum(200.0, 1e-4 * m)}[activation]
    x = away_from_kink(rng, draw(n), weight, bias, draw, margin)
    dy = rng.normal(size=(n, n_out)).astype(dtype)
    errors, results = layer_errors(x, weight, bias, dy, activation,
                                   f"MLP activations of 1e4 ({activation})")
    assert max(errors.values()) <= 1, errors
    if activation == "sigmoid" and dtype == np.float32:  # saturated exactly
        assert set(np.unique(results["y"][0])) <= {0.0, 1.0}
        assert not results["dx"][0].any() and not results["dweight"][0].any()


@pytest.mark.parametrize("activation", ["none", "relu", "sigmoid"])
def test_zero_inputs(dtype, rng, activation):
    """x = 0: y = act(b) exactly, dW = 0 exactly; with b = 0 as well, relu
    sits exactly at its kink and passes nothing back."""
    n, n_in, n_out = 21, 5, 7
    x = np.zeros((n, n_in), dtype)
    weight = rng.uniform(-1, 1, (n_out, n_in)).astype(dtype)
    dy = rng.normal(size=(n, n_out)).astype(dtype)
    for bias in (rng.uniform(-1, 1, n_out).astype(dtype), np.zeros(n_out, dtype)):
        errors, results = layer_errors(x, weight, bias, dy, activation,
                                       f"MLP zero inputs ({activation})")
        assert max(errors.values()) <= 1, errors
        assert not results["dweight"][0].any(), "dW must be exactly 0 for x = 0"
        act = {"none": lambda b: b, "relu": lambda b: np.maximum(b, 0),
               "sigmoid": lambda b: 1 / (1 + np.exp(-b.astype(np.float64)))}[activation]
        np.testing.assert_allclose(results["y"][0], np.broadcast_to(act(bias), (n, n_out)),
                                   rtol=mlp_tolerance(dtype, 1), atol=0)
        if activation == "relu" and not bias.any():
            assert not results["y"][0].any()
            assert not results["dx"][0].any() and not results["dbias"][0].any()


def test_relu_exactly_at_zero(dtype, rng):
    """Pre-activations exactly 0 (small integers, exact in any precision): y =
    0 and relu'(0) = 0, torch's convention, so those samples add nothing to
    dx, dW or db. A kernel with relu'(0) = 1 fails the db check."""
    n, n_in, n_out = 48, 4, 6
    x = rng.integers(-2, 3, (n, n_in)).astype(dtype)
    weight = rng.integers(-1, 2, (n_out, n_in)).astype(dtype)
    bias = rng.integers(-1, 2, n_out).astype(dtype)
    z = x.astype(np.float64) @ weight.T.astype(np.float64) + bias
    at_kink = z == 0
    assert at_kink.sum() >= 20, "the draw should put many entries exactly at the kink"
    dy = rng.normal(size=(n, n_out)).astype(dtype)

    # torch's own convention, which the kernel is to follow
    zt = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    torch.relu(zt).backward(torch.ones(3, dtype=torch.float64))
    assert not zt.grad.any(), "torch: relu'(0) = 0"

    errors, results = layer_errors(x, weight, bias, dy, "relu", "MLP relu exactly at 0")
    assert max(errors.values()) <= 1, errors
    assert not results["y"][0][at_kink].any()
    db_one = np.where(z >= 0, dy, 0).sum(0)  # what relu'(0) = 1 would give
    db_zero = np.where(z > 0, dy, 0).sum(0)
    got_db = results["dbias"][0]
    assert np.abs(got_db - db_zero).max() < 1e-5 * np.abs(dy).sum()
    assert np.abs(got_db - db_one).max() > 1e-2, "the kink samples must not count"


@pytest.mark.xfail(strict=True, reason="known limit of kernels/mlp.cl (not ours to edit): "
                   "sigmoid' is taken as y (1 - y) from the saved float32 output, and y near 1 "
                   "has lost the tail: relative error 4.6e-4 at z = 10, 9e-3 at 12, 17% at 15, "
                   "0 instead of 4e-8 at z >= 17 (docs_numerics_draft.md). Taking the "
                   "derivative from z (e / (1 + e)^2, e = exp(-|z|), as kernels/field_head.cl "
                   "does) would fix it; this test then passes and must lose its mark.")
def test_sigmoid_derivative_keeps_its_upper_tail():
    """sigmoid'(z) for z up to 16 in float32, to 1e-5 relative."""
    z = np.array([2.0, 5.0, 8.0, 10.0, 12.0, 15.0, 16.0], np.float32)[:, None]
    leaves = [torch.tensor(a, requires_grad=True)
              for a in (z, np.ones((1, 1), np.float32), np.zeros(1, np.float32))]
    y = ops.mlp_layer(*leaves, "sigmoid")
    y.backward(torch.ones_like(y))
    z64 = torch.tensor(z, dtype=torch.float64)
    want = (torch.sigmoid(z64) * torch.sigmoid(-z64)).numpy()
    err = elementwise_rel_err(leaves[0].grad.numpy(), want, 1e-30)
    note(np.float32, "MLP sigmoid derivative, upper tail z <= 16 (kernels/mlp.cl limit)", err)
    assert err <= 1e-5, err


# -- Adam -----------------------------------------------------------------------------

# float32, per element of parameters that start at 0 (so that each parameter
# is the sum of its own updates and a relative error is meaningful): every
# step rounds m, v, the root, the division and the parameter a few times
# (<= 8 eps relative to the step), and m and v carry their roundings into
# later steps: over T steps at most ~8 T eps = 1.9e-5 for T = 20.
ADAM_STEPS = 20
ADAM_F32_TOL = 8 * ADAM_STEPS * EPS32


def adam_run(dtype, params, grads, lr=1e-2, source=None, rt=None, **options):
    """Kernel parameters (and state) after one step per gradient set, and the
    same with torch.optim.Adam in float64."""
    from clnerf.runtime import get_runtime

    rt = rt or get_runtime()
    buffers = [(rt.to_device(np.asarray(p, dtype)), rt.to_device(np.zeros_like(p, dtype)))
               for p in params]
    adam = Adam(buffers, rt, source=source, **options)
    for step_grads in grads:
        for (_, grad), g in zip(buffers, step_grads):
            grad.set(np.asarray(g, dtype))
        adam.step(lr)
    got = [p.get() for p, _ in buffers]

    tensors = [torch.tensor(np.asarray(p, dtype), dtype=torch.float64, requires_grad=True)
               for p in params]
    ref = torch.optim.Adam(tensors, lr=lr, **options)
    for step_grads in grads:
        for t, g in zip(tensors, step_grads):
            t.grad = torch.tensor(np.asarray(g, dtype), dtype=torch.float64)
        ref.step()
    return got, [t.detach().numpy() for t in tensors], adam.state_dict()


def test_adam_zero_gradients(dtype, rng):
    """Zero gradients from the start leave parameters and state exactly
    unchanged (0 / (0 + eps) = 0); after nonzero steps, momentum carries on
    as in torch."""
    params = [rng.normal(size=50)]
    got, want, state = adam_run(dtype, params, [[np.zeros(50)]] * 10)
    np.testing.assert_array_equal(got[0], np.asarray(params[0], dtype))
    assert not state["m"][0].any() and not state["v"][0].any()
    grads = [[rng.normal(size=50)] for _ in range(5)] + [[np.zeros(50)]] * 15
    got, want, _ = adam_run(dtype, params, grads)
    err = rel_err(got[0], want[0])
    note(dtype, "Adam zero gradients (rel. to largest parameter)", err)
    assert err <= (F64_TOL if dtype == np.float64 else 5e-6), err  # test_adam.py's bound


@pytest.mark.parametrize("huge", [1e20, 1e30, math.inf])
def test_adam_huge_gradients(dtype, rng, huge):
    """A gradient of 1e20 or 1e30 (g^2 overflows float32) or +-inf, then
    ordinary ones: the parameters stay finite and follow float64 Adam, in
    which the huge gradient makes a step of lr and then dominates m and v
    for a while. (+inf: float64 torch itself gives NaN; the kernel clamps
    it to a finite gradient, a step of at most lr.)"""
    n = 64
    params = [np.zeros(n)]
    first = np.where(rng.random(n) < 0.5, -1.0, 1.0) * huge
    first[: n // 4] = rng.normal(size=n // 4)  # ordinary gradients beside the huge ones
    grads = [[first]] + [[rng.normal(size=n)] for _ in range(ADAM_STEPS - 1)]
    got, want, state = adam_run(dtype, params, grads)
    assert np.isfinite(got[0]).all() and np.isfinite(state["v"][0]).all()
    if math.isinf(huge):
        # compare with float64 Adam given the clamped gradient instead
        clamped = np.clip(first, -2.0**60, 2.0**60)
        _, want, _ = adam_run(np.float64, params, [[clamped]] + grads[1:])
    err = elementwise_rel_err(got[0], want[0], 1e-30)
    note(dtype, f"Adam huge gradients ({huge:g}), per element", err)
    assert err <= (F64_TOL if dtype == np.float64 else ADAM_F32_TOL), err


def test_adam_huge_gradient_without_the_clamp_gives_nan(rt, rng):
    """The clamp is what keeps a 1e30 float32 gradient from making v = inf
    and then inf - inf = NaN in the parameter."""
    unclamped = mutated_source(
        "adam.cl", "const real16 g = g_raw > limit ? limit : g_raw < -limit ? -limit : g_raw;",
        "const real16 g = g_raw;")
    grads = [[np.full(8, 1e30)], [np.ones(8)]]
    got, _, _ = adam_run(np.float32, [np.zeros(8)], grads, source=unclamped, rt=rt)
    assert np.isnan(got[0]).all()
    got, _, _ = adam_run(np.float32, [np.zeros(8)], grads, rt=rt)
    assert np.isfinite(got[0]).all()


def test_adam_nan_gradient_stays_nan(rt):
    """The clamp does not hide a NaN gradient (a NaN guard must see it)."""
    got, _, _ = adam_run(np.float32, [np.zeros(4)], [[np.array([1.0, np.nan, 1.0, 1.0])]], rt=rt)
    assert np.isnan(got[0][1]) and np.isfinite(got[0][[0, 2, 3]]).all()


def test_adam_eps_1e_15(dtype, rng):
    """eps = 1e-15 with gradients of every scale from 1e-20 to 1e2, against
    float64 Adam, per element. Where float32 flushes v = (1 - beta2) g^2 to
    zero (|g| < ~3.4e-18, v below the smallest normal), the root
    sqrt(v / bias2) <= sqrt(tiny / (1 - beta2)) = 3.4e-18 is lost beside eps
    = 1e-15: a relative error of at most 3.4e-18 / 1e-15 = 3.4e-3 in those
    tiny steps (3.4e-10 at the default eps = 1e-8). Above it the float32
    bound holds."""
    scales = 10.0 ** np.arange(-20, 3)
    n = len(scales) * 8
    scale = np.repeat(scales, 8)
    grads = [[rng.normal(size=n) * scale] for _ in range(ADAM_STEPS)]
    got, want, _ = adam_run(dtype, [np.zeros(n)], grads, eps=1e-15)
    flushed = scale < 1e-17 if dtype == np.float32 else np.zeros(n, bool)
    floor = 1e-300
    err_normal = elementwise_rel_err(got[0][~flushed], want[0][~flushed], floor)
    note(dtype, "Adam eps = 1e-15, |g| >= 1e-17, per element", err_normal)
    assert err_normal <= (F64_TOL if dtype == np.float64 else ADAM_F32_TOL), err_normal
    if flushed.any():
        err_flushed = elementwise_rel_err(got[0][flushed], want[0][flushed], floor)
        note(dtype, "Adam eps = 1e-15, |g| < 1e-17 (v flushed), per element", err_flushed)
        bound = math.sqrt(np.finfo(np.float32).tiny / (1 - 0.999)) / 1e-15
        assert err_flushed <= 1.1 * bound + ADAM_F32_TOL, err_flushed

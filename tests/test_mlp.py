"""Dense-layer kernels (kernels/mlp.cl) against the torch reference and autograd.

Errors are measured per entry relative to the magnitude of the terms summed
into it (e.g. ``sum_i |x_i W_i| + |b|`` for a pre-activation), so that an
entry that cancels to nearly zero is held to the accuracy its terms allow.

Tolerances. float64: 1e-10, far above the ~1e-15 a correct kernel reaches and
far below any indexing or missing-term bug. float32: an entry summing T
products accumulates T roundings of at most eps32 * magnitude each; they add
like a random walk, ~sqrt(T) eps32 * magnitude (the worst case T eps32 is
never approached), and 4 (sqrt(T) + 4) eps32 leaves a factor of 4 for the
largest of thousands of entries and 4 eps32 for the bias add, the activation
(exp is correct to 3 ulp) and its derivative. All activations are
1-Lipschitz, so an error in z carries over to y unamplified.

Inputs are drawn so that no pre-activation lies within 1e-4 of its magnitude
from the relu kink: float32 rounding (~1e-6 relative) can then never flip the
relu mask between the kernel and the float64 reference, and finite
differences in gradcheck never straddle the kink.
"""

import dataclasses

import numpy as np
import pytest
import torch
from mutation import mutated_source

from clnerf.oracle import ops, reference
from clnerf.stages.blocked import from_blocked, to_blocked
from clnerf.stages.mlp import ACTIVATIONS, MLP, DenseGrads, DenseLayer, MLPConfig

F64_TOL = 1e-10
KINK_MARGIN = 1e-4
SIZES = [(1, 1, 1), (1, 5, 3), (17, 3, 5), (33, 65, 63), (33, 63, 65), (17, 256, 256),
         (48, 1, 256), (20, 256, 1)]  # (N, I, O)


def tolerance(dtype, terms: int) -> float:
    """Allowed error relative to the magnitude of an entry summing ``terms`` products."""
    if np.dtype(dtype) == np.float64:
        return F64_TOL
    return 4 * (np.sqrt(terms) + 4) * np.finfo(np.float32).eps


def scaled_error(got, want, magnitude) -> float:
    """max |got - want| / magnitude over the entries (0 where both are exact zeros)."""
    got, want, magnitude = (torch.as_tensor(a).detach().to(torch.float64)
                            for a in (got, want, magnitude))
    err = (got - want).abs()
    return float(torch.where(magnitude > 0, err / magnitude.clamp_min(1e-300),
                             err * np.inf).nan_to_num(0.0).max()) if err.numel() else 0.0


# -- data and references ---------------------------------------------------------


def layer_data(rng, dtype, n, n_in, n_out, n_skip=0):
    """Random x, x_skip, weight, bias and dy (numpy, dtype), pre-activations
    kept KINK_MARGIN * magnitude away from 0 by redrawing offending samples."""
    x = rng.normal(size=(n, n_in + n_skip))
    weight = rng.uniform(-1, 1, (n_out, n_in + n_skip)) / np.sqrt(n_in + n_skip)
    bias = rng.uniform(-0.5, 0.5, n_out)
    while True:
        x, weight, bias = (a.astype(dtype).astype(np.float64) for a in (x, weight, bias))
        z = x @ weight.T + bias
        near_kink = (np.abs(z) < KINK_MARGIN * (np.abs(x) @ np.abs(weight).T + np.abs(bias))).any(1)
        if not near_kink.any():
            break
        x[near_kink] = rng.normal(size=(int(near_kink.sum()), n_in + n_skip))
    dy = rng.normal(size=(n, n_out))
    return {"x": x[:, :n_in].astype(dtype), "x_skip": x[:, n_in:].astype(dtype),
            "weight": weight.astype(dtype), "bias": bias.astype(dtype),
            "dy": dy.astype(dtype)}


def reference_results(data, activation):
    """float64 torch values, autograd gradients and the magnitude of each entry."""
    t = {k: torch.tensor(v, dtype=torch.float64, requires_grad=True) for k, v in data.items()}
    x_cat = torch.cat([t["x"], t["x_skip"]], 1)
    # a zero offset per sample and output, whose gradient is dz = dy * act'(z)
    offset = torch.zeros_like(t["dy"], requires_grad=True)
    y = reference.mlp_layer(x_cat, t["weight"], t["bias"] + offset, activation)
    dx, dx_skip, dw, db, dz = torch.autograd.grad(
        y, [t["x"], t["x_skip"], t["weight"], t["bias"], offset], t["dy"])
    n_in = data["x"].shape[1]
    abs_x, abs_w, abs_dz = x_cat.detach().abs(), t["weight"].detach().abs(), dz.abs()
    abs_dx = abs_dz @ abs_w
    return {
        "y": (y.detach(), abs_x @ abs_w.T + t["bias"].detach().abs() + y.detach().abs()),
        "dx": (dx, abs_dx[:, :n_in]),
        "dx_skip": (dx_skip, abs_dx[:, n_in:]),
        "dweight": (dw, abs_dz.T @ abs_x),
        "dbias": (db, abs_dz.sum(0)),
    }


def terms_of(name, n, n_in, n_out):
    """Products summed into one entry of each result."""
    return {"y": n_in, "dx": n_out, "dx_skip": n_out, "dweight": n, "dbias": n}[name]


def scaled_errors(got, want, n, n_in, n_out, dtype):
    """{name: error / tolerance} for each result in got."""
    return {name: scaled_error(value, *want[name])
            / tolerance(dtype, terms_of(name, n, n_in, n_out))
            for name, value in got.items()}


def run_layer(rt, layer, data, n):
    """DenseLayer forward and backward on the device; numpy [N, F] results."""
    def blocked(name):
        return rt.to_device(to_blocked(data[name]))

    x, dy = blocked("x"), blocked("dy")
    x_skip = blocked("x_skip") if layer.n_skip else None
    weight = rt.to_device(data["weight"])
    y = layer.forward(x, weight, rt.to_device(data["bias"]), n, x_skip=x_skip)
    grads = layer.backward(dy, y, x, weight, n, x_skip=x_skip)
    results = {"y": from_blocked(y.get(), n), "dx": from_blocked(grads.dx.get(), n),
               "dweight": grads.dweight.get(), "dbias": grads.dbias.get()}
    if layer.n_skip:
        results["dx_skip"] = from_blocked(grads.dx_skip.get(), n)
    return results


# -- the public op ---------------------------------------------------------------


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
@pytest.mark.parametrize("n,n_in,n_out", SIZES)
def test_mlp_layer_matches_reference(dtype, rng, activation, n, n_in, n_out):
    data = layer_data(rng, dtype, n, n_in, n_out)
    leaves = [torch.tensor(data[k], requires_grad=True) for k in ("x", "weight", "bias")]
    y = ops.mlp_layer(*leaves, activation)
    assert y.dtype == leaves[0].dtype and y.shape == (n, n_out)
    dx, dw, db = torch.autograd.grad(y, leaves, torch.tensor(data["dy"]))
    got = {"y": y.detach(), "dx": dx, "dweight": dw, "dbias": db}
    errors = scaled_errors(got, reference_results(data, activation), n, n_in, n_out, dtype)
    assert max(errors.values()) <= 1, errors


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_mlp_layer_gradcheck(rng, activation):
    data = layer_data(rng, np.float64, 19, 5, 3)
    leaves = [torch.tensor(data[k], requires_grad=True) for k in ("x", "weight", "bias")]
    assert torch.autograd.gradcheck(lambda x, w, b: ops.mlp_layer(x, w, b, activation), leaves)


def test_mlp_layer_computes_no_dx_without_input_grad(rng, monkeypatch):
    """The stage is asked for no dx when x needs no gradient."""
    data = layer_data(rng, np.float64, 17, 3, 5)
    x = torch.tensor(data["x"])
    w, b = (torch.tensor(data[k], requires_grad=True) for k in ("weight", "bias"))
    y = ops.mlp_layer(x, w, b, "relu")
    calls = []
    backward = DenseLayer.backward
    monkeypatch.setattr(DenseLayer, "backward", lambda self, *a, **kw: calls.append(kw)
                        or backward(self, *a, **kw))
    y.backward(torch.tensor(data["dy"]))
    assert [c["need_dx"] for c in calls] == [False]
    assert x.grad is None and w.grad is not None and b.grad is not None


def test_layer_without_dx(rt, rng):
    n, n_in, n_out = 33, 6, 5
    data = layer_data(rng, np.float64, n, n_in, n_out)
    layer = DenseLayer(rt, np.float64, n_in, n_out, "relu")
    x, w = rt.to_device(to_blocked(data["x"])), rt.to_device(data["weight"])
    y = layer.forward(x, w, rt.to_device(data["bias"]), n)
    grads = layer.backward(rt.to_device(to_blocked(data["dy"])), y, x, w, n, need_dx=False)
    assert grads.dx is None and grads.dx_skip is None
    got = {"dweight": grads.dweight.get(), "dbias": grads.dbias.get()}
    errors = scaled_errors(got, reference_results(data, "relu"), n, n_in, n_out, np.float64)
    assert max(errors.values()) <= 1, errors


def test_mlp_layer_rejects_unknown_activation():
    x = torch.zeros(2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="supported"):
        ops.mlp_layer(x, torch.zeros(4, 3, dtype=torch.float64),
                      torch.zeros(4, dtype=torch.float64), "tanh")


# -- the stage: skip input, padding, accumulation ---------------------------------


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
@pytest.mark.parametrize("n,n_in,n_skip,n_out", [(1, 1, 1, 1), (17, 5, 3, 7),
                                                 (33, 63, 39, 65), (20, 256, 39, 256)])
def test_skip_layer_matches_reference(rt, dtype, rng, activation, n, n_in, n_skip, n_out):
    data = layer_data(rng, dtype, n, n_in, n_out, n_skip)
    layer = DenseLayer(rt, dtype, n_in, n_out, activation, n_skip)
    got = run_layer(rt, layer, data, n)
    errors = scaled_errors(got, reference_results(data, activation), n, n_in + n_skip,
                           n_out, dtype)
    assert set(errors) == {"y", "dx", "dx_skip", "dweight", "dbias"}
    assert max(errors.values()) <= 1, errors


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_padding_lanes_stay_zero(rt, rng, activation):
    """act(b) != 0 must not leak into the padded lanes of y, nor into dx."""
    n = 17
    data = layer_data(rng, np.float64, n, 3, 5)
    layer = DenseLayer(rt, np.float64, 3, 5, activation)
    x, w = rt.to_device(to_blocked(data["x"])), rt.to_device(data["weight"])
    y = layer.forward(x, w, rt.to_device(data["bias"] + 1.0), n)
    dx = layer.backward(rt.to_device(to_blocked(data["dy"])), y, x, w, n).dx
    for blocked in (y.get(), dx.get()):
        assert np.all(blocked[-1, :, n % 16:] == 0)


def test_accumulate_dx_adds_to_out(rt, rng):
    n, n_in, n_skip, n_out = 21, 6, 4, 9
    data = layer_data(rng, np.float64, n, n_in, n_out, n_skip)
    layer = DenseLayer(rt, np.float64, n_in, n_out, "sigmoid", n_skip)
    x, x_skip, dy = (rt.to_device(to_blocked(data[k])) for k in ("x", "x_skip", "dy"))
    w = rt.to_device(data["weight"])
    y = layer.forward(x, w, rt.to_device(data["bias"]), n, x_skip=x_skip)
    fresh = layer.backward(dy, y, x, w, n, x_skip=x_skip)
    prior = [rng.normal(size=a.shape) for a in (fresh.dx, fresh.dx_skip)]
    out = DenseGrads(rt.to_device(prior[0]), None, None, rt.to_device(prior[1]))
    summed = layer.backward(dy, y, x, w, n, x_skip=x_skip, accumulate_dx=True, out=out)
    assert summed.dx is out.dx and summed.dx_skip is out.dx_skip
    for total, before, alone in zip((summed.dx, summed.dx_skip), prior,
                                    (fresh.dx, fresh.dx_skip)):
        np.testing.assert_allclose(total.get(), before + alone.get(), rtol=1e-14, atol=1e-14)
    with pytest.raises(ValueError, match="accumulate_dx"):
        layer.backward(dy, y, x, w, n, x_skip=x_skip, accumulate_dx=True)


def test_zero_samples(rt):
    layer = DenseLayer(rt, np.float64, 3, 2, "relu")
    x = rt.empty((0, 3, 16), np.float64)
    w, b = rt.to_device(np.ones((2, 3))), rt.to_device(np.ones(2))
    y = layer.forward(x, w, b, 0)
    grads = layer.backward(rt.empty((0, 2, 16), np.float64), y, x, w, 0)
    assert y.shape == (0, 2, 16) and grads.dx.shape == (0, 3, 16)
    assert np.all(grads.dweight.get() == 0) and np.all(grads.dbias.get() == 0)


def test_many_chunks_reduce_exactly(rt, rng):
    """dW and db summed over many chunks of the two-pass reduction."""
    n, n_in, n_out = 16 * 1000 + 5, 7, 6
    layer = DenseLayer(rt, np.float64, n_in, n_out, "relu")
    assert n > 3 * 16 * layer.chunk_blocks()
    data = layer_data(rng, np.float64, n, n_in, n_out)
    got = run_layer(rt, layer, data, n)
    errors = scaled_errors(got, reference_results(data, "relu"), n, n_in, n_out, np.float64)
    assert max(errors.values()) <= 1, errors


def test_bad_arguments_are_rejected(rt):
    layer = DenseLayer(rt, np.float64, 3, 2)
    w, b = rt.to_device(np.ones((2, 3))), rt.to_device(np.ones(2))
    with pytest.raises(ValueError, match="x must have shape"):
        layer.forward(rt.empty((1, 4, 16), np.float64), w, b, 16)
    with pytest.raises(TypeError, match="dtype"):
        layer.forward(rt.empty((1, 3, 16), np.float32), w, b, 16)
    with pytest.raises(ValueError, match="x_skip"):
        layer.forward(rt.empty((1, 3, 16), np.float64), w, b, 16,
                      x_skip=rt.empty((1, 3, 16), np.float64))


# -- mutation tests: a broken kernel must be caught ---------------------------------

MUTATIONS = {
    # forward: wrong weight column, missing bias term
    "forward_index": ("const real wv = w[r][i];", "const real wv = w[r][width - 1 - i];"),
    "forward_bias": ("acc[b][r] = (real16)(bias[o]);", "acc[b][r] = (real16)(0);"),
    # dx: wrong weight column, missing first output's term
    "dx_index": ("const real wv = wrow[cols[r]];", "const real wv = wrow[cols[0]];"),
    "dx_term": ("dz[b] = dz_s[o * chunk_blocks + c[b]];",
                "dz[b] = o ? dz_s[o * chunk_blocks + c[b]] : (real16)(0);"),
    # dW: wrong staged input feature, missing first block of each chunk
    "dw_index": ("s[f * chunk_blocks + c] = a[(nb_begin + c) * F + f];",
                 "s[f * chunk_blocks + c] = a[(nb_begin + c) * F];"),
    "dw_term": ("for (int c = 0; c < count; ++c) {", "for (int c = 1; c < count; ++c) {"),
    # chunk sum: missing first chunk
    "sum_term": ("for (int c = 0; c < chunks; ++c)", "for (int c = 1; c < chunks; ++c)"),
    # sigmoid derivative: missing factor (1 - y)
    "sigmoid_grad": ("return dy * y * ((real16)(1) - y);", "return dy * y;"),
}


@pytest.mark.parametrize("mutation", sorted(MUTATIONS))
def test_broken_kernel_is_caught(rt, rng, mutation):
    n, n_in, n_skip, n_out = 33, 6, 5, 7
    data = layer_data(rng, np.float64, n, n_in, n_out, n_skip)
    layer = DenseLayer(rt, np.float64, n_in, n_out, "sigmoid", n_skip,
                       source=mutated_source("mlp.cl", *MUTATIONS[mutation]))
    got = run_layer(rt, layer, data, n)
    errors = scaled_errors(got, reference_results(data, "sigmoid"), n, n_in + n_skip,
                           n_out, np.float64)
    assert max(errors.values()) > 1e3, errors


# -- the MLP ---------------------------------------------------------------------------


def torch_mlp(mlp, x, activations, extra=None):
    """The same network in float64 torch, from the MLP's weights (as leaves);
    ``extra`` is the first layer's second input."""
    params = [torch.tensor(a.get(), dtype=torch.float64, requires_grad=True)
              for pair in zip(mlp.weights, mlp.biases) for a in pair]
    h = x
    for index, (layer, w, b, act) in enumerate(zip(mlp.layers, params[::2], params[1::2],
                                                   activations)):
        second = extra if index == 0 else x
        h = reference.mlp_layer(torch.cat([h, second], 1) if layer.n_skip else h, w, b, act)
    return h, params


def assert_mlp_matches(mlp, y, dx, n, want, tol):
    """Output, input gradient and every parameter gradient against ``want``
    (torch tensors in that order), normwise relative to the largest entry."""
    got = [from_blocked(y.get(), n), from_blocked(dx.get(), n)]
    got += [g.get() for pair in zip(mlp.weight_grads, mlp.bias_grads) for g in pair]
    assert len(got) == len(want) == 2 + 2 * len(mlp.layers)
    for index, (a, b) in enumerate(zip(got, want)):
        err = np.abs(a - b.numpy()).max() / np.abs(b.numpy()).max()
        assert err <= tol, (index, err)


@pytest.mark.parametrize("config,n,dtype", [
    # the tiny-NeRF MLP: 8 x 256, encoded input (3 + 3 * 2 * 6) again into layer 5;
    # float64 only: with ~67k relu units some masks flip between float32 and
    # float64, and a flipped unit is a real difference, not a rounding error
    (MLPConfig(39, 256, 8, 4, skip=5), 33, np.dtype(np.float64)),
    (MLPConfig(7, 33, 3, 5, skip=2, output_activation="sigmoid"), 41, np.dtype(np.float64)),
    (MLPConfig(7, 33, 3, 5, skip=2, output_activation="sigmoid"), 41, np.dtype(np.float32)),
    (MLPConfig(3, 16, 1, 1, skip=None, hidden_activation="sigmoid"), 1, np.dtype(np.float64)),
    (MLPConfig(3, 16, 1, 1, skip=None, hidden_activation="sigmoid"), 1, np.dtype(np.float32)),
])
def test_mlp_matches_torch(rt, rng, config, n, dtype):
    mlp = MLP(rt, dtype, config, seed=3)
    x = rng.normal(size=(n, config.n_in)).astype(dtype)
    dy = rng.normal(size=(n, config.n_out)).astype(dtype)
    y = mlp.forward(rt.to_device(to_blocked(x)), n)
    dx = mlp.backward(rt.to_device(to_blocked(dy)), n, need_dx=True)

    x_t = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    activations = [config.hidden_activation] * config.depth + [config.output_activation]
    y_t, params = torch_mlp(mlp, x_t, activations)
    grads = torch.autograd.grad(y_t, [x_t] + params, torch.tensor(dy, dtype=torch.float64))

    # Normwise, relative to the largest entry: through depth + 1 layers each
    # float32 layer adds ~4 (sqrt(width) + 4) eps32 of its magnitude (~3e-6).
    tol = F64_TOL if dtype == np.float64 else 1e-4
    assert_mlp_matches(mlp, y, dx, n, [y_t.detach()] + list(grads), tol)


def test_mlp_extra_input_of_the_first_layer(rt, dtype, rng):
    """n_extra: the first layer reads [x, extra]; extra gets no gradient."""
    config = MLPConfig(16, 24, 2, 3, n_extra=16, output_activation="none")
    n = 45
    mlp = MLP(rt, dtype, config, seed=5)
    x, extra = (rng.normal(size=(n, 16)).astype(dtype) for _ in range(2))
    dy = rng.normal(size=(n, 3)).astype(dtype)
    y = mlp.forward(rt.to_device(to_blocked(x)), n, extra=rt.to_device(to_blocked(extra)))
    dx = mlp.backward(rt.to_device(to_blocked(dy)), n, need_dx=True)
    x_t = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    activations = [config.hidden_activation] * config.depth + [config.output_activation]
    y_t, params = torch_mlp(mlp, x_t, activations, torch.tensor(extra, dtype=torch.float64))
    grads = torch.autograd.grad(y_t, [x_t] + params, torch.tensor(dy, dtype=torch.float64))
    tol = F64_TOL if dtype == np.float64 else 1e-4  # as in test_mlp_matches_torch
    assert_mlp_matches(mlp, y, dx, n, [y_t.detach()] + list(grads), tol)
    with pytest.raises(ValueError, match="extra"):
        mlp.forward(rt.to_device(to_blocked(x)), n)


def test_mlp_parameters_and_init(rt):
    config = MLPConfig(5, 8, 2, 3, skip=1)
    mlp = MLP(rt, np.float32, config, seed=0)
    pairs = mlp.parameters()
    assert len(pairs) == 2 * (config.depth + 1)
    shapes = [(8, 5), (8,), (8, 13), (8,), (3, 8), (3,)]
    for (param, grad), shape, layer in zip(pairs, shapes, [l for l in mlp.layers for _ in 'wb']):
        assert param.shape == grad.shape == shape
        bound = 1 / np.sqrt(layer.n_in + layer.n_skip)
        assert np.all(np.abs(param.get()) <= bound)
    again = MLP(rt, np.float32, config, seed=0)
    assert np.array_equal(again.weights[1].get(), mlp.weights[1].get())


def test_mlp_reuses_buffers(rt, rng):
    """Steps of the same or fewer samples allocate nothing new."""
    mlp = MLP(rt, np.float64, MLPConfig(4, 8, 2, 2, skip=2))
    x = rt.to_device(to_blocked(rng.normal(size=(40, 4))))
    first = mlp.forward(x, 40)
    buffers = [b.base_data for b in mlp._outputs]
    second = mlp.forward(x[:2], 20)
    assert [b.base_data for b in mlp._outputs] == buffers
    assert first.base_data == second.base_data


@pytest.mark.parametrize("bad", [dict(depth=0), dict(skip=0), dict(skip=3)])
def test_mlp_config_is_checked(rt, bad):
    with pytest.raises(ValueError):
        MLP(rt, np.float64, MLPConfig(**{**dict(n_in=3, width=4, depth=2, n_out=1), **bad}))


# -- the fused MLP ----------------------------------------------------------------------

# Fusable shapes: the ngp density and colour networks, the widest and deepest
# network the fused kernels take, narrow ones; sample counts of one partial
# block, of several backward chunks (FUSED_MAX_CHUNK_BLOCKS blocks each) and
# with a partial last chunk.
FUSED_CASES = [
    (MLPConfig(32, 64, 1, 16), 1100),
    (MLPConfig(16, 64, 2, 3, n_extra=16, output_activation="sigmoid"), 777),
    (MLPConfig(8, 128, 3, 128, output_activation="sigmoid"), 530),
    (MLPConfig(3, 16, 1, 1), 1),
    (MLPConfig(5, 7, 2, 2, n_extra=3), 45),
]


def fused_case_data(rng, config, n, dtype):
    x = rng.normal(size=(n, config.n_in)).astype(dtype)
    extra = rng.normal(size=(n, config.n_extra)).astype(dtype) if config.n_extra else None
    dy = rng.normal(size=(n, config.n_out)).astype(dtype)
    return x, extra, dy


def check_mlp_against_torch(rt, mlp, x, extra, dy, tol):
    config, n = mlp.config, len(x)
    blocked_extra = None if extra is None else rt.to_device(to_blocked(extra))
    y = mlp.forward(rt.to_device(to_blocked(x)), n, extra=blocked_extra)
    dx = mlp.backward(rt.to_device(to_blocked(dy)), n, need_dx=True)
    x_t = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    extra_t = None if extra is None else torch.tensor(extra, dtype=torch.float64)
    activations = [config.hidden_activation] * config.depth + [config.output_activation]
    y_t, params = torch_mlp(mlp, x_t, activations, extra_t)
    grads = torch.autograd.grad(y_t, [x_t] + params, torch.tensor(dy, dtype=torch.float64))
    assert_mlp_matches(mlp, y, dx, n, [y_t.detach()] + list(grads), tol)
    return y, dx


@pytest.mark.parametrize("config,n", FUSED_CASES)
@pytest.mark.parametrize("fused", [True, False])
def test_fusable_mlp_matches_torch(rt, rng, config, n, fused):
    """Both paths of a fusable network, float64, relu hidden layers."""
    mlp = MLP(rt, np.float64, config, seed=7, fused=fused)
    assert (mlp.fused is not None) == fused
    y, dx = check_mlp_against_torch(rt, mlp, *fused_case_data(rng, config, n, np.float64),
                                    F64_TOL)
    for blocked in (y.get(), dx.get()):  # padded lanes stay zero
        assert np.all(blocked[-1, :, (n - 1) % 16 + 1:] == 0)


@pytest.mark.parametrize("config,n", FUSED_CASES)
def test_fused_mlp_float32_matches_torch(rt, rng, config, n):
    """float32 with sigmoid hidden layers: a relu mask can flip between float32
    and float64 when a pre-activation lies within rounding of 0, a real
    difference that is not an error; sigmoid is smooth."""
    config = dataclasses.replace(config, hidden_activation="sigmoid")
    mlp = MLP(rt, np.float32, config, seed=7)
    assert mlp.fused is not None
    # as test_mlp_matches_torch: ~4 (sqrt(width) + 4) eps32 per layer, normwise
    check_mlp_against_torch(rt, mlp, *fused_case_data(rng, config, n, np.float32), 1e-4)


def test_fused_mlp_without_input_grad(rt, rng):
    config, n = FUSED_CASES[1]
    fused, layered = (MLP(rt, np.float64, config, seed=2, fused=f) for f in (True, False))
    x, extra, dy = (rt.to_device(to_blocked(a)) for a in fused_case_data(rng, config, n,
                                                                          np.float64))
    for mlp in (fused, layered):
        mlp.forward(x, n, extra=extra)
        assert mlp.backward(dy, n, need_dx=False) is None
    for a, b in zip(fused.weight_grads + fused.bias_grads,
                    layered.weight_grads + layered.bias_grads):
        np.testing.assert_allclose(a.get(), b.get(), rtol=1e-13, atol=1e-13)


def outputs_alone_match(rt, mlp, rng, outputs: int) -> bool:
    """Whether forward(outputs=k) over activation buffers full of NaN gives
    the full forward's first k outputs, writes none of the other outputs nor
    (fused) any hidden activation, and then refuses a backward."""
    config, n = mlp.config, 70
    x, extra, _ = (a if a is None else rt.to_device(to_blocked(a))
                   for a in fused_case_data(rng, config, n, np.float64))
    want = mlp.forward(x, n, extra=extra).get()
    for y in mlp._outputs:
        y.fill(np.nan)
    got = mlp.forward(x, n, extra=extra, outputs=outputs).get()
    untouched = [y.get() for y in mlp._outputs[:-1]] if mlp.fused else []
    with pytest.raises(RuntimeError, match="outputs alone"):
        mlp.backward(rt.to_device(np.zeros_like(want)), n)
    return (np.array_equal(got[:, :outputs], want[:, :outputs])
            and (not mlp.fused or np.isnan(got[:, outputs:]).all())
            and all(np.isnan(y).all() for y in untouched))


@pytest.mark.parametrize("config,n", [case for case in FUSED_CASES if case[0].n_out > 1])
@pytest.mark.parametrize("fused", [True, False])
def test_forward_of_some_outputs_alone(rt, rng, config, n, fused):
    """The density pass's forward (outputs=1) and others: the first outputs
    of a full forward, exactly (the same sums in the same order), and the
    per-layer path computing them among all; the next full forward trains."""
    mlp = MLP(rt, np.float64, config, seed=3, fused=fused)
    for outputs in sorted({1, config.n_out // 2}):
        assert outputs_alone_match(rt, mlp, rng, outputs)
    check_mlp_against_torch(rt, mlp, *fused_case_data(rng, config, n, np.float64), F64_TOL)
    with pytest.raises(ValueError, match="outputs"):
        mlp.forward(rt.zeros((1, config.n_in, 16), np.float64), 1,
                    extra=rt.zeros((1, config.n_extra, 16), np.float64) if config.n_extra
                    else None, outputs=config.n_out + 1)


@pytest.mark.parametrize("old,new", [
    ("last ? min(outputs, layer_out[l]) : layer_out[l]", "layer_out[l]"),  # computes all
    ("last || for_backward, nb0, n);", "for_backward, nb0, n);"),          # output unstored
    ("last || for_backward, nb0, n);", "true, nb0, n);"),                  # hidden stored
])
def test_forward_of_outputs_alone_mutations_are_caught(rt, rng, old, new):
    config = MLPConfig(32, 64, 1, 16)
    assert outputs_alone_match(rt, MLP(rt, np.float64, config, seed=3), rng, 1)
    mutant = MLP(rt, np.float64, config, seed=3, source=mutated_source("mlp.cl", old, new))
    assert not outputs_alone_match(rt, mutant, rng, 1)


@pytest.mark.parametrize("config,fusable", [
    (MLPConfig(32, 64, 1, 16), True),
    (MLPConfig(32, 128, 3, 3), True),
    (MLPConfig(32, 64, 4, 3), False),  # 5 layers
    (MLPConfig(32, 129, 1, 3), False),  # too wide
    (MLPConfig(100, 16, 1, 3, n_extra=29), False),  # first layer reads 129 features
    (MLPConfig(32, 64, 2, 3, skip=1), False),
])
def test_which_networks_fuse(rt, config, fusable):
    assert config.fusable() == fusable
    assert (MLP(rt, np.float32, config).fused is not None) == fusable
    if not fusable:
        with pytest.raises(ValueError, match="cannot run fused"):
            MLP(rt, np.float32, config, fused=True)


FUSED_MUTATIONS = {
    # forward: wrong weight column, missing bias, no hidden activation
    "forward_index": ("const real wv = row[r][i];", "const real wv = row[r][I - 1 - i];"),
    "forward_bias": ("acc[b][r] = (real16)(bias_l[o]);", "acc[b][r] = (real16)(0);"),
    "forward_activation": ("zero_padding(activate(acc[b][r], act), nb0 + b, n)",
                           "zero_padding(acc[b][r], nb0 + b, n)"),
    # forward: extra input one feature off
    "forward_extra": ("h[0][b][N_INPUT + i] = extra[nb * n_extra + i];",
                      "h[0][b][N_INPUT + i] = extra[nb * n_extra];"),
    # backward: output activation's derivative, a hidden one, staged extra input
    "output_grad": ("layer_act[last], nb_begin", "ACT_NONE, nb_begin"),
    "hidden_grad": ("activation_grad(acc[b][r], in_s[s], layer_act[l - 1])", "acc[b][r]"),
    "staged_extra": ("in_s + N_INPUT * chunk_blocks);", "in_s + (N_INPUT - 1) * chunk_blocks);"),
    # backward: the layer below's dz written one row off
    "dz_below": ("in_s - layer_out[l - 1] * chunk_blocks;",
                 "in_s - (layer_out[l - 1] + 1) * chunk_blocks;"),
}


@pytest.mark.parametrize("mutation", sorted(FUSED_MUTATIONS))
def test_broken_fused_kernel_is_caught(rt, rng, mutation):
    config = MLPConfig(5, 12, 2, 4, n_extra=3, output_activation="sigmoid")
    n = 600  # two backward chunks
    x, extra, dy = fused_case_data(rng, config, n, np.float64)
    mlp = MLP(rt, np.float64, config, seed=1,
              source=mutated_source("mlp.cl", *FUSED_MUTATIONS[mutation]))
    with pytest.raises(AssertionError):
        check_mlp_against_torch(rt, mlp, x, extra, dy, 1e-3)


def test_fused_mlp_falls_back_to_layers_where_its_staging_does_not_fit(rt, monkeypatch):
    """A colour network of two 64-wide hidden layers (model ngp's until
    88eb374) stages 294 real16s per sample block in its fused backward:
    36.75 KiB in float64, over a 32 KiB local memory (Oclgrind's; many GPUs
    have 32-48 KiB). Such a device runs it layer by layer."""
    import types

    from clnerf.stages.mlp import FusedMLPKernels

    colour = MLPConfig(16, 64, 2, 3, n_extra=16)
    assert FusedMLPKernels.staged_rows(colour) == 294
    small = types.SimpleNamespace(device=types.SimpleNamespace(local_mem_size=32768))
    assert FusedMLPKernels.fits(small, np.float32, colour)
    assert not FusedMLPKernels.fits(small, np.float64, colour)
    assert MLP(rt, np.float32, colour).fused is not None
    monkeypatch.setattr(FusedMLPKernels, "fits", classmethod(lambda cls, rt, dtype, config: False))
    assert MLP(rt, np.float32, colour).fused is None

"""Adam kernel against torch.optim.Adam over several steps; the lr schedule."""

import math

import numpy as np
import pytest
import torch

from clnerf.adam import Adam, ExponentialDecay

from mutation import mutated_source
from numerics import rel_err

SHAPES = [(1,), (17,), (64, 33), (3, 5, 7)]
STEPS = 20
F64_TOL = 1e-10
# float32, relative to the largest entry: every step rounds the
# parameter and both moments once more (2^-24 relative each) and the update
# lr m / (sqrt(v) + eps) carries a few roundings of a term ~lr |p|; over 20
# steps that is at most ~20 * 2 * 2^-24 = 2.4e-6 (3e-7 measured).
F32_TOL = 5e-6
SCHEDULE = ExponentialDecay(lr0=2e-2, lr1=2e-3, steps=STEPS, warmup=3)


def random_problem(rng, dtype):
    """Initial parameters, and STEPS gradients for each, in the kernel's dtype."""
    params = [rng.normal(size=s).astype(dtype) for s in SHAPES]
    grads = [[rng.normal(size=s).astype(dtype) for s in SHAPES] for _ in range(STEPS)]
    return params, grads


def run_kernel(rt, params, grads, source=None, **options):
    """Parameters and Adam state after one kernel step per gradient set."""
    buffers = [(rt.to_device(p), rt.to_device(np.zeros_like(p))) for p in params]
    adam = Adam(buffers, rt, source=source, **options)
    for t, step_grads in enumerate(grads):
        for (_, grad), g in zip(buffers, step_grads):
            grad.set(g)
        adam.step(SCHEDULE(t))
    return [p.get() for p, _ in buffers], adam.state_dict()


def run_torch(params, grads, **options):
    """The same with torch.optim.Adam in float64."""
    tensors = [torch.tensor(p, dtype=torch.float64, requires_grad=True) for p in params]
    adam = torch.optim.Adam(tensors, lr=SCHEDULE(0), **options)
    for t, step_grads in enumerate(grads):
        for p, g in zip(tensors, step_grads):
            p.grad = torch.tensor(g, dtype=torch.float64)
        for group in adam.param_groups:
            group["lr"] = SCHEDULE(t)
        adam.step()
    state = [adam.state[p] for p in tensors]
    return ([p.detach().numpy() for p in tensors],
            {"m": [s["exp_avg"].numpy() for s in state],
             "v": [s["exp_avg_sq"].numpy() for s in state]})


def flat(arrays):
    return np.concatenate([a.ravel() for a in arrays])


def adam_error(rt, rng, dtype, source=None, **options):
    """Largest error of the parameters, m and v against torch.optim.Adam, each
    relative to its largest entry over all parameter tensors (one tensor's
    entries can be near zero by chance; the roundings scale with the largest)."""
    params, grads = random_problem(rng, dtype)
    got_params, got_state = run_kernel(rt, params, grads, source, **options)
    want_params, want_state = run_torch(params, grads, **options)
    assert got_state["step"] == STEPS
    errors = [rel_err(flat(got_params), flat(want_params))]
    errors += [rel_err(flat(got_state[key]), flat(want_state[key])) for key in ("m", "v")]
    return max(errors)


@pytest.mark.parametrize("options", [{}, dict(weight_decay=0.1), dict(betas=(0.8, 0.99), eps=1e-3)],
                         ids=["default", "weight-decay", "betas-eps"])
def test_adam_matches_torch(rt, dtype, rng, options):
    tol = F64_TOL if dtype == np.float64 else F32_TOL
    assert adam_error(rt, rng, dtype, **options) <= tol


def test_state_round_trip_continues_the_same_run(rt, rng):
    params, grads = random_problem(rng, np.float32)
    buffers = [(rt.to_device(p), rt.to_device(g)) for p, g in zip(params, grads[0])]
    adam = Adam(buffers, rt)
    for _ in range(3):
        adam.step(1e-2)
    copies = [(rt.to_device(p.get()), g) for p, g in buffers]
    resumed = Adam(copies, rt)
    resumed.load_state_dict(adam.state_dict())
    for _ in range(3):
        adam.step(1e-2)
        resumed.step(1e-2)
    assert resumed.step_count == adam.step_count == 6
    for (p, _), (q, _) in zip(buffers, copies):
        np.testing.assert_array_equal(p.get(), q.get())


def test_bad_input_is_refused(rt):
    p = rt.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="at least one"):
        Adam([], rt)
    with pytest.raises(ValueError, match="elements"):
        Adam([(p, rt.zeros(11, np.float32))], rt)
    with pytest.raises(TypeError, match="dtype"):
        Adam([(p, rt.zeros(12, np.float64))], rt)
    adam = Adam([(p, rt.zeros(12, np.float32))], rt)
    with pytest.raises(ValueError, match="shape"):
        adam.load_state_dict({"step": 1, "m": [np.zeros(12)], "v": [np.zeros(12)]})
    with pytest.raises(ValueError, match="arrays"):
        adam.load_state_dict({"step": 1, "m": [], "v": []})


def test_exponential_decay_schedule():
    lr = ExponentialDecay(lr0=1e-2, lr1=1e-4, steps=100)
    assert lr(0) == 1e-2
    assert math.isclose(lr(50), 1e-3, rel_tol=1e-12)
    assert math.isclose(lr(100), 1e-4, rel_tol=1e-12) and lr(1000) == lr(100)
    warm = ExponentialDecay(lr0=1e-2, lr1=1e-4, steps=100, warmup=10)
    assert math.isclose(warm(0), lr(0) / 10, rel_tol=1e-12)
    assert math.isclose(warm(4), lr(4) / 2, rel_tol=1e-12)
    assert all(warm(t) < warm(t + 1) for t in range(9))
    assert all(warm(t) == lr(t) for t in range(9, 200))
    with pytest.raises(ValueError):
        ExponentialDecay(lr0=0.0, lr1=1e-4, steps=100)
    with pytest.raises(ValueError):
        ExponentialDecay(lr0=1e-2, lr1=1e-4, steps=0)


@pytest.mark.parametrize("old,new,options", [
    ("(m_i / bias1)", "m_i", {}),  # first bias correction dropped
    ("sqrt(v_i / bias2)", "sqrt(v_i)", {}),  # second bias correction dropped
    ("(g * g - v[i])", "(g - v[i])", {}),  # wrong second moment
    ("grad[i] + weight_decay * param[i]", "grad[i]", dict(weight_decay=0.1)),  # no decay
], ids=["bias1", "bias2", "moment2", "weight-decay"])
def test_broken_kernel_is_caught(rt, rng, old, new, options):
    source = mutated_source("adam.cl", old, new)
    error = adam_error(rt, rng, np.float64, source=source, **options)
    assert not error <= 1e-3, "the broken kernel went unnoticed"

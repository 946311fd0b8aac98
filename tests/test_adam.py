"""Adam kernel against torch.optim.Adam over several steps, at sizes that
exercise its real16 blocks, work-item ranges and tail; the guard; the lr
schedule."""

import math

import numpy as np
import pytest
import torch
from mutation import mutated_source
from numerics import rel_err

from clnerf.stages import adam as adam_module
from clnerf.stages.adam import BLOCK, ITEM_BLOCKS, Adam, ExponentialDecay

SHAPES = [(1,), (17,), (64, 33), (3, 5, 7)]
STEPS = 20
F64_TOL = 1e-10
# float32, relative to the largest entry: every step rounds the
# parameter and both moments once more (2^-24 relative each) and the update
# lr m / (sqrt(v) + eps) carries a few roundings of a term ~lr |p|; over 20
# steps that is at most ~20 * 2 * 2^-24 = 2.4e-6 (3e-7 measured).
F32_TOL = 5e-6
SCHEDULE = ExponentialDecay(lr0=2e-2, lr1=2e-3, steps=STEPS, warmup=3)


def random_problem(rng, dtype, shapes=SHAPES, steps=STEPS):
    """Initial parameters, and `steps` gradients for each, in the kernel's dtype."""
    params = [rng.normal(size=s).astype(dtype) for s in shapes]
    grads = [[rng.normal(size=s).astype(dtype) for s in shapes] for _ in range(steps)]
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


def adam_error(rt, rng, dtype, source=None, shapes=SHAPES, steps=STEPS, **options):
    """Largest error of the parameters, m and v against torch.optim.Adam, each
    relative to its largest entry over all parameter tensors (one tensor's
    entries can be near zero by chance; the roundings scale with the largest)."""
    params, grads = random_problem(rng, dtype, shapes, steps)
    got_params, got_state = run_kernel(rt, params, grads, source, **options)
    want_params, want_state = run_torch(params, grads, **options)
    assert got_state["step"] == steps
    errors = [rel_err(flat(got_params), flat(want_params))]
    errors += [rel_err(flat(got_state[key]), flat(want_state[key])) for key in ("m", "v")]
    return max(errors)


@pytest.mark.parametrize("options", [{}, dict(weight_decay=0.1), dict(betas=(0.8, 0.99), eps=1e-3)],
                         ids=["default", "weight-decay", "betas-eps"])
def test_adam_matches_torch(rt, dtype, rng, options):
    tol = F64_TOL if dtype == np.float64 else F32_TOL
    assert adam_error(rt, rng, dtype, **options) <= tol


# The kernel updates n // 16 real16 blocks, ITEM_BLOCKS to a work-item, and
# work-item 0 the n % 16 left over: sizes below, at and above one block and
# one work-item's range, several work-items with and without a tail, and the
# ngp hash table's order of size.
ITEM = BLOCK * ITEM_BLOCKS
SIZES = [1, 15, BLOCK, BLOCK + 1, 2 * BLOCK + 1, ITEM - 1, ITEM, ITEM + 1, 3 * ITEM + 5,
         1_000_003]


def test_adam_matches_torch_at_every_size(rt, dtype, rng):
    """Each size is a parameter tensor of its own. The error is relative to
    the largest entry of all, but an element the kernel left out would keep
    its initial value, off by ~lr, far beyond the tolerance."""
    tol = F64_TOL if dtype == np.float64 else F32_TOL
    assert adam_error(rt, rng, dtype, shapes=[(n,) for n in SIZES], steps=3,
                      weight_decay=0.1) <= tol


def guard_skips(rt, dtype, source=None):
    """Whether steps guarded by a NaN or an infinite loss leave every
    parameter, m and v exactly as they were, while a finite loss then updates
    every element (sizes with a tail, one and several work-items)."""
    rng = np.random.default_rng(5)
    buffers = [(rt.to_device(rng.normal(size=n).astype(dtype)),
                rt.to_device(rng.normal(size=n).astype(dtype))) for n in (17, 3 * ITEM + 5)]
    adam = Adam(buffers, rt, source=source)

    def snapshot():
        state = adam.state_dict()
        return [p.get() for p, _ in buffers] + state["m"] + state["v"]

    adam.step(1e-2)  # nonzero moments, so that a skipped step shows in them too
    before = snapshot()
    for loss in (np.nan, np.inf, -np.inf):
        adam.step(1e-2, guard=rt.to_device(np.array([loss, 1.0], dtype)))
        if any((a != b).any() for a, b in zip(before, snapshot())):
            return False
    adam.step(1e-2, guard=rt.to_device(np.array([0.5], dtype)))
    return all((a != b).all() for a, b in zip(before, snapshot()))


def test_non_finite_guard_skips_the_step(rt, dtype):
    assert guard_skips(rt, dtype)


def test_step_scalars():
    """step_size and eps_hat carry the bias corrections: with them the update
    step_size m / (sqrt(v) + eps_hat) is lr (m / bias1) / (sqrt(v / bias2) + eps)."""
    lr, betas, eps = 1e-2, (0.9, 0.99), 1e-6
    m, v = 0.3, 0.04
    for t in (1, 2, 10, 1000):
        bias1, bias2 = 1 - betas[0] ** t, 1 - betas[1] ** t
        step_size, eps_hat = adam_module.step_scalars(lr, t, betas, eps)
        assert math.isclose(step_size * m / (math.sqrt(v) + eps_hat),
                            lr * (m / bias1) / (math.sqrt(v / bias2) + eps), rel_tol=1e-14)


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
    # over the budget (its share spent: progress), no faster than over the steps
    assert lr(7, progress=0.0) == 1e-2 and lr(700, progress=2.0) == lr(100)
    assert math.isclose(lr(900, progress=0.5), lr(50), rel_tol=1e-12)
    assert lr(20, progress=0.5) == lr(20) and lr(20, progress=0.1) == lr(10)
    assert math.isclose(warm(8, progress=0.05), lr(5) * 0.9, rel_tol=1e-12)
    with pytest.raises(ValueError):
        ExponentialDecay(lr0=0.0, lr1=1e-4, steps=100)
    with pytest.raises(ValueError):
        ExponentialDecay(lr0=1e-2, lr1=1e-4, steps=0)


@pytest.mark.parametrize("old,new,options", [
    ("(g * g - *v)", "(g - *v)", {}),  # wrong second moment
    ("grad + weight_decay * *p", "grad", dict(weight_decay=0.1)),  # no decay
    ("(sqrt(*v) + eps_hat)", "sqrt(*v)", dict(eps=1.0)),  # no eps (of the order of sqrt(v))
    # the last block of each work-item's range left out
    ("min(first + ITEM_BLOCKS, full)", "min(first + ITEM_BLOCKS - 1, full)", {}),
    ("get_global_id(0) != 0 || tail == 0", "get_global_id(0) != 0 || tail >= 0", {}),  # no tail
    ("    for (int l = 0; l < tail; ++l) {\n        p_l[l]",
     "    for (int l = 1; l < tail; ++l) {\n        p_l[l]", {}),  # first tail element not read
], ids=["moment2", "weight-decay", "eps", "item-range", "tail", "tail-read"])
def test_broken_kernel_is_caught(rt, rng, old, new, options):
    source = mutated_source("adam.cl", old, new)
    error = adam_error(rt, rng, np.float64, source=source, **options)
    assert not error <= 1e-3, "the broken kernel went unnoticed"


def test_broken_guard_is_caught(rt):
    source = mutated_source("adam.cl", "if (!isfinite(guard[0]))", "if (false)")
    assert not guard_skips(rt, np.float64, source), "the broken guard went unnoticed"


def without_bias1(lr, t, betas, eps):
    return lr * math.sqrt(1 - betas[1] ** t), eps * math.sqrt(1 - betas[1] ** t)


def without_bias2(lr, t, betas, eps):
    return lr / (1 - betas[0] ** t), eps


@pytest.mark.parametrize("broken", [without_bias1, without_bias2], ids=["bias1", "bias2"])
def test_broken_bias_correction_is_caught(rt, rng, monkeypatch, broken):
    """The bias corrections are in the host's step_scalars (kernel arguments)."""
    monkeypatch.setattr(adam_module, "step_scalars", broken)
    error = adam_error(rt, rng, np.float64)
    assert not error <= 1e-3, "the broken bias correction went unnoticed"

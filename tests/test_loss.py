"""Colour loss kernel against the torch reference and torch autograd."""

import numpy as np
import pytest
import torch
from mutation import mutated_source
from numerics import elementwise_rel_err

from clnerf.oracle import reference
from clnerf.runtime import real_name
from clnerf.stages.loss import ColourLoss

F64_TOL = 1e-10
# float32, relative: dpred = l'(d) / n is two or three roundings of exact
# float32 inputs (~2e-7). The means add n positive terms: a tree of depth 8
# per work-group, a strided sum of up to 46 partials (n = 3e6) and another
# tree of depth 8, at most ~62 roundings, 62 * 2^-24 = 3.7e-6 in the worst
# case (1e-7 measured). 1e-5 leaves room for the operands' spread.
F32_TOL = 1e-5
CONFIGS = [dict(kind="mse"), dict(kind="huber", delta=0.5), dict(kind="huber", delta=0.05)]


def config_id(config):
    return "-".join(str(v) for v in config.values())


def random_colours(rng, dtype, n_rays):
    """pred, target: [R, 3] colours in [0, 1]; their residuals straddle any
    Huber delta below 1."""
    return rng.random((n_rays, 3)).astype(dtype), rng.random((n_rays, 3)).astype(dtype)


def reference_loss(stage, pred, target):
    """(loss, mse, dpred) from the float64 reference and autograd."""
    p = torch.tensor(pred, dtype=torch.float64, requires_grad=True)
    t = torch.tensor(target, dtype=torch.float64)
    if stage.kind == "mse":
        loss = reference.mse_loss(p, t)
    else:
        loss = reference.huber_loss(p, t, stage.delta)
    loss.backward()
    return loss.item(), reference.mse_loss(p.detach(), t).item(), p.grad.numpy()


def loss_errors(stage, pred, target):
    """Relative errors of the stage's (loss, mse, dpred) against the reference."""
    rt = stage.rt
    loss, dpred = stage.forward(rt.to_device(pred), rt.to_device(target))
    got = (*loss.get(), dpred.get())
    want = reference_loss(stage, pred, target)
    floor = np.finfo(stage.dtype).tiny
    return [elementwise_rel_err(g, w, floor) for g, w in zip(got, want)]


@pytest.mark.parametrize("n_rays", [1, 17, 1000003])
@pytest.mark.parametrize("config", CONFIGS, ids=config_id)
def test_loss_matches_reference(rt, dtype, rng, config, n_rays):
    stage = ColourLoss(rt, real_name(dtype), **config)
    errors = loss_errors(stage, *random_colours(rng, dtype, n_rays))
    tol = F64_TOL if dtype == np.float64 else F32_TOL
    assert max(errors) <= tol, dict(zip(("loss", "mse", "dpred"), errors))


def test_reference_huber_is_torch_huber(rng):
    pred, target = (torch.tensor(a) for a in random_colours(rng, np.float64, 100))
    for delta in (0.05, 0.5, 2.0):
        want = torch.nn.functional.huber_loss(pred, target, delta=delta)
        assert abs(float(reference.huber_loss(pred, target, delta) - want)) <= 1e-15


def test_loss_is_deterministic_and_fills_given_buffers(rt, rng):
    stage = ColourLoss(rt, "float", kind="huber", delta=0.1)
    pred, target = (rt.to_device(a) for a in random_colours(rng, np.float32, 100003))
    loss, dpred = rt.empty(2, np.float32), rt.empty((100003, 3), np.float32)
    runs = [tuple(a.get() for a in stage.forward(pred, target, dpred=dpred, loss=loss))
            for _ in range(3)]
    for got in runs[1:]:
        np.testing.assert_array_equal(got[0], runs[0][0])
        np.testing.assert_array_equal(got[1], runs[0][1])
    got_loss, got_dpred = stage.forward(pred, target, dpred=dpred, loss=loss)
    assert got_loss is loss and got_dpred is dpred


def test_smaller_batch_after_larger_one(rt, rng):
    """The per-work-group scratch sized for a large batch serves a small one."""
    stage = ColourLoss(rt, "double")
    loss_errors(stage, *random_colours(rng, np.float64, 100003))
    assert max(loss_errors(stage, *random_colours(rng, np.float64, 17))) <= F64_TOL


def test_bad_input_is_refused(rt):
    with pytest.raises(ValueError, match="not supported"):
        ColourLoss(rt, "float", kind="l1")
    with pytest.raises(ValueError, match="delta"):
        ColourLoss(rt, "float", kind="huber", delta=0.0)
    stage = ColourLoss(rt, "float")
    colours = rt.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match=r"\[R, 3\]"):
        stage.forward(colours, rt.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="empty"):
        stage.forward(*(rt.zeros((0, 3), np.float32),) * 2)
    with pytest.raises(ValueError, match="dpred"):
        stage.forward(colours, colours, dpred=rt.zeros((3, 3), np.float32))
    with pytest.raises(TypeError, match="dtype"):
        stage.forward(colours, rt.zeros((4, 3), np.float64))


@pytest.mark.parametrize("config,old,new", [
    (CONFIGS[0], "return 2 * d;", "return d;"),  # MSE gradient off by 2
    (CONFIGS[1], "return c * (fabs(d) - c / 2);", "return c * fabs(d);"),  # missing term
    (CONFIGS[1], "clamp(d, -(real)HUBER_DELTA, (real)HUBER_DELTA)", "d"),  # unclamped
    (CONFIGS[0], "element_grad(d) / (real)n", "element_grad(d)"),  # gradient of the sum
    (CONFIGS[0], "sums[lid + width]", "sums[lid + width / 2]"),  # wrong tree index
    (CONFIGS[0], "k += GROUP_SIZE", "k += 2 * GROUP_SIZE"),  # partials skipped
], ids=["mse-grad", "huber-loss", "huber-grad", "mean", "tree", "strided"])
def test_broken_kernel_is_caught(rt, rng, config, old, new):
    broken = ColourLoss(rt, "double", source=mutated_source("loss.cl", old, new), **config)
    # 100003 rays: 1172 partials, more than one per work-item of loss_final
    errors = loss_errors(broken, *random_colours(rng, np.float64, 100003))
    assert not max(errors) <= 1e-3, "the broken kernel went unnoticed"

"""The distortion loss of the compositing backward (-DDISTORTION) against torch
autograd through the double sum of its definition."""

import numpy as np
import pytest
import torch
from mutation import mutated_source
from test_composite import F64_TOL, rel_err

from clnerf.oracle import ops, reference
from clnerf.stages.composite import Composite, distortion_defines

NEAR, FAR = 0.5, 8.0
WEIGHT = 20.0  # large, so that the loss's share of dsigma is not lost in the colour's
# float32: the weights, their prefix sums and s carry ~count * eps32 relative
# rounding (<= 40 samples: ~5e-6), and the pair term sums 40 of them; 2e-4, as
# the plain compositing (tests/test_composite.py), leaves a factor of > 10.
F32_TOL = 2e-4


def marched_rays(rng, dtype, n_rays=24, max_count=40):
    """Packed rays as a march makes them: each ray's intervals follow one
    another in [NEAR, FAR] (gaps between some: skipped empty cells), some
    rays empty, densities from fog to opaque."""
    counts = rng.integers(0, max_count + 1, n_rays)
    counts[rng.random(n_rays) < 0.15] = 0
    starts = np.cumsum(counts) - counts
    t_start, t_end = [], []
    for count in counts:
        edges = np.sort(rng.uniform(NEAR, FAR, 2 * count)).reshape(count, 2)
        t_start.append(edges[:, 0])
        t_end.append(edges[:, 1])
    t = lambda a: torch.tensor(np.concatenate(a) if len(a) else np.zeros(0), dtype=dtype)
    t_start, t_end = t(t_start), t(t_end)
    n = t_start.shape[0]
    sigma = torch.tensor(rng.exponential(1.0, n) * 10.0 ** rng.uniform(-2, 1.5, n), dtype=dtype)
    rgb = torch.tensor(rng.random((n, 3)), dtype=dtype)
    bg = torch.tensor(rng.random(3), dtype=dtype)
    packed = torch.from_numpy(np.stack([starts, counts], 1).astype(np.int32))
    return sigma, rgb, t_start, t_end, packed, bg


def reference_gradients(data, upstream, disparity):
    """(dsigma, drgb) of sum(upstream . composite) + WEIGHT / R sum_r L_dist(r)."""
    sigma, rgb, t_start, t_end, packed, bg = data
    sigma, rgb = (x.detach().clone().requires_grad_() for x in (sigma, rgb))
    outs = reference.composite(sigma, rgb, t_start, t_end, packed, bg)
    loss = sum((o * u).sum() for o, u in zip(outs, upstream))
    dist = reference.distortion(sigma, t_start, t_end, packed, NEAR, FAR, disparity)
    loss = loss + WEIGHT / packed.shape[0] * dist.sum()
    return torch.autograd.grad(loss, (sigma, rgb))


def kernel_gradients(rt, dtype, data, upstream, disparity, source=None):
    stage = Composite(rt, dtype, source=source, **distortion_defines(WEIGHT, NEAR, FAR, disparity))
    args = [ops.to_cl(x) for x in data]
    grads = stage.backward(*args, *[ops.to_cl(u) for u in upstream])[:2]
    return [torch.from_numpy(g.get()) for g in grads]


def draw(rng, dtype):
    tdtype = getattr(torch, np.dtype(dtype).name)
    data = marched_rays(rng, tdtype)
    n_rays = data[4].shape[0]
    upstream = [torch.tensor(rng.normal(size=s), dtype=tdtype)
                for s in ((n_rays, 3), n_rays, n_rays)]
    return data, upstream


@pytest.mark.parametrize("disparity", [False, True])
def test_distortion_gradient_matches_autograd(rt, dtype, rng, disparity):
    data, upstream = draw(rng, dtype)
    got = kernel_gradients(rt, dtype, data, upstream, disparity)
    data64 = [x.double() if x.is_floating_point() else x for x in data]
    want = reference_gradients(data64, [u.double() for u in upstream], disparity)
    tol = F64_TOL if dtype == np.float64 else F32_TOL
    for a, b in zip(got, want):
        assert rel_err(a.double(), b) <= tol


def test_distortion_term_is_a_large_part_of_the_gradient(rt, rng):
    """The test above would not notice a missing term that is tiny: here the
    loss's own share of dsigma is far above the tolerance."""
    data, upstream = draw(rng, np.float64)
    with_term = reference_gradients(data, upstream, True)[0]
    plain = Composite(rt, np.float64).backward(*[ops.to_cl(x) for x in data],
                                               *[ops.to_cl(u) for u in upstream])[0]
    assert rel_err(torch.from_numpy(plain.get()), with_term) > 1e-2


@pytest.mark.parametrize("old,new", [
    ("(real)(2.0 / 3.0) * w[l] * ds", "(real)(1.0 / 3.0) * w[l] * ds"),   # the self term
    ("(real)2 * p - p_total", "p - p_total"),                              # prefix weight
    ("return ((real)1 / n - (real)1 / t) / ((real)1 / n - (real)1 / f);",
     "return (t - n) / (f - n);"),                                          # s in t, not 1/t
])
def test_broken_distortion_is_caught(rt, rng, old, new):
    data, upstream = draw(rng, np.float64)
    want = reference_gradients(data, upstream, True)
    got = kernel_gradients(rt, np.float64, data, upstream, True,
                           mutated_source("composite.cl", old, new))
    assert max(rel_err(a, b) for a, b in zip(got, want)) > 1e-6


@pytest.mark.parametrize("weight,near,far", [(0, 1, 2), (0.1, 0, 2), (0.1, 2, 1),
                                             (0.1, 1, float("inf"))])
def test_distortion_defines_refuse_bad_values(weight, near, far):
    with pytest.raises(ValueError, match="distortion loss"):
        distortion_defines(weight, near, far, True)


@pytest.mark.parametrize("scene", ["bounded", "unbounded"])
def test_training_with_distortion_builds_it_over_the_scene_range(rt, scene):
    """TrainConfig.distortion reaches the training compositing (over the
    rays' range, in disparity when contracted), and steps stay finite."""
    from clnerf.data import load_dataset
    from clnerf.run.loop import scene_bounds
    from clnerf.run.step import TrainConfig, Trainer

    dataset = load_dataset(None, downscale=4, progress=False)
    config = TrainConfig.for_model("ngp", distortion=0.01, scene=scene, batch_rays=256,
                                   target_samples=0)
    bounds = scene_bounds(dataset, config)
    trainer = Trainer(rt, dataset.train, bounds, dataset.background, config)
    defines = trainer.renderer.composite.defines
    assert defines["DISTORTION"] == 0.01
    assert (defines["DISTORTION_NEAR"], defines["DISTORTION_FAR"]) == (bounds.near, bounds.far)
    assert defines["DISTORTION_DISPARITY"] == int(scene == "unbounded")
    for _ in range(3):
        trainer.step()
    assert np.isfinite(trainer.last_loss()).all()

"""Per-image colour transforms against the torch reference and torch autograd."""

import numpy as np
import pytest
import torch
from mutation import mutated_source
from numerics import flush_floor, scaled_err

from clnerf.oracle import reference
from clnerf.runtime import real_name
from clnerf.stages.appearance import Appearance, held_out_transform, matrices

F64_TOL = 1e-10
# float32, relative to the sum of the magnitudes of each entry's terms: the
# per-ray results are three or four roundings (~2.4e-7); a per-image gradient
# sums n products in chunks of 256 (partial sums of <= 256 terms, then up to
# n / 256 partials: 1 + 255 + 390 roundings for n = 100003 rays in one
# image, 646 * 2^-24 = 3.9e-5 at worst, 1.6e-7 measured). 1e-4 leaves room.
F32_TOL = 1e-4
ERROR_NAMES = ("out", "dcolor", "dtransforms")


def random_case(rng, dtype, n_rays, n_images):
    """transforms [N, 12] near the identity, colours [R, 3] in [0, 1], image
    indices int32 [R] (image 0 of several left without rays), upstream [R, 3]."""
    transforms = rng.normal(0, 0.3, size=(n_images, 12)).astype(dtype)
    color = rng.random((n_rays, 3)).astype(dtype)
    low = 1 if n_images > 2 else 0
    image_index = rng.integers(low, n_images, size=n_rays).astype(np.int32)
    dout = rng.normal(size=(n_rays, 3)).astype(dtype)
    return transforms, color, image_index, dout


def run_kernel(stage, transforms, color, image_index, dout):
    """out, dcolor and dtransforms from the stage; dtransforms starts as NaN
    so that every row (an image without rays too) must be written."""
    rt = stage.rt
    t, c, i, g = (rt.to_device(a) for a in (transforms, color, image_index, dout))
    out = stage.forward(t, c, i)
    dtransforms = rt.to_device(np.full(transforms.shape, np.nan, stage.dtype))
    dcolor = stage.backward(t, c, i, g, dtransforms)
    return out.get(), dcolor.get(), dtransforms.get()


def run_reference(transforms, color, image_index, dout):
    """out, dcolor, dtransforms and the magnitudes of their terms, in float64."""
    t, c = (torch.tensor(a, dtype=torch.float64, requires_grad=True) for a in (transforms, color))
    index = torch.tensor(image_index)
    out = reference.appearance(c, t, index)
    (out * torch.tensor(dout, dtype=torch.float64)).sum().backward()
    # the same sums with every term made positive
    t_abs, c_abs, g_abs = (torch.tensor(np.abs(a), dtype=torch.float64)
                           for a in (transforms, color, dout))
    rows = t_abs[index.long()]
    d_abs = rows[:, :9].reshape(-1, 3, 3)
    out_mag = c_abs + (d_abs @ c_abs[:, :, None])[:, :, 0] + rows[:, 9:]
    dcolor_mag = g_abs + (d_abs.transpose(1, 2) @ g_abs[:, :, None])[:, :, 0]
    per_ray = torch.cat([(g_abs[:, :, None] * c_abs[:, None, :]).reshape(-1, 9), g_abs], 1)
    dtransforms_mag = torch.zeros(t.shape, dtype=torch.float64).index_add_(0, index.long(), per_ray)
    values = (out.detach(), c.grad, t.grad)
    return ([v.numpy() for v in values],
            [m.numpy() for m in (out_mag, dcolor_mag, dtransforms_mag)])


def appearance_errors(stage, case, tol):
    got = run_kernel(stage, *case)
    want, magnitude = run_reference(*case)
    floor = flush_floor(stage.dtype, tol, float(np.abs(case[3]).max(initial=1)))
    return dict(zip(ERROR_NAMES, (scaled_err(g, w, m, floor)
                                  for g, w, m in zip(got, want, magnitude))))


def tolerance(dtype):
    return F64_TOL if dtype == np.float64 else F32_TOL


@pytest.mark.parametrize("n_rays, n_images", [(1, 1), (17, 5), (1000, 300), (100003, 20)])
def test_appearance_matches_reference(rt, dtype, rng, n_rays, n_images):
    stage = Appearance(rt, real_name(dtype))
    tol = tolerance(dtype)
    errors = appearance_errors(stage, random_case(rng, dtype, n_rays, n_images), tol)
    assert max(errors.values()) <= tol, errors


def test_all_rays_of_one_image(rt, dtype, rng):
    """One image holds every ray of a large batch: the longest per-image sum."""
    stage = Appearance(rt, real_name(dtype))
    tol = tolerance(dtype)
    transforms, color, _, dout = random_case(rng, dtype, 100003, 1)
    case = (transforms, color, np.zeros(100003, np.int32), dout)
    errors = appearance_errors(stage, case, tol)
    assert max(errors.values()) <= tol, errors


def test_identity_changes_nothing_and_images_without_rays_get_zero(rt, rng):
    stage = Appearance(rt, "float")
    _, color, image_index, dout = random_case(rng, np.float32, 1000, 7)
    transforms = np.zeros((7, 12), np.float32)
    out, dcolor, dtransforms = run_kernel(stage, transforms, color, image_index, dout)
    np.testing.assert_array_equal(out, color)
    np.testing.assert_array_equal(dcolor, dout)
    np.testing.assert_array_equal(dtransforms[0], np.zeros(12))  # image 0 has no rays


def test_the_held_out_transform_is_the_mean(rng):
    transforms = rng.normal(size=(9, 12)).astype(np.float32)
    a, b = matrices(transforms)
    mean_a, mean_b = matrices(held_out_transform(transforms))
    np.testing.assert_allclose(mean_a[0], a.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(mean_b[0], b.mean(0), rtol=1e-6, atol=1e-7)
    assert held_out_transform(transforms).dtype == np.float32


def test_no_rays(rt):
    stage = Appearance(rt, "float")
    empty = np.zeros((0, 3), np.float32)
    out, dcolor, dtransforms = run_kernel(stage, np.ones((3, 12), np.float32), empty,
                                          np.zeros(0, np.int32), empty)
    assert out.shape == (0, 3) and dcolor.shape == (0, 3)
    np.testing.assert_array_equal(dtransforms, np.zeros((3, 12)))


def test_bad_input_is_refused(rt):
    stage = Appearance(rt, "float")
    transforms = rt.zeros((4, 12), np.float32)
    color = rt.zeros((10, 3), np.float32)
    index = rt.zeros(10, np.int32)
    with pytest.raises(ValueError, match=r"\[N, 12\]"):
        stage.forward(rt.zeros((4, 9), np.float32), color, index)
    with pytest.raises(ValueError, match="int32"):
        stage.forward(transforms, color, rt.zeros(10, np.int64))
    with pytest.raises(ValueError, match="int32"):
        stage.forward(transforms, color, rt.zeros(9, np.int32))
    with pytest.raises(TypeError, match="dtype"):
        stage.forward(transforms, rt.zeros((10, 3), np.float64), index)
    with pytest.raises(ValueError, match="dtransforms"):
        stage.backward(transforms, color, index, color, rt.zeros((3, 12), np.float32))


@pytest.mark.parametrize("old,new", [
    ("c + ((real3)(dot(d0, c), dot(d1, c), dot(d2, c)) + b)",
     "c + ((real3)(dot(d0, c), dot(d1, c), dot(d2, c)))"),  # offset dropped
    ("c + ((real3)(dot(d0, c), dot(d1, c), dot(d2, c)) + b)",
     "c + ((real3)(dot(d0, c), dot(d2, c), dot(d1, c)) + b)"),  # rows swapped
    ("g + (g.x * d0 + g.y * d1 + g.z * d2)",
     "g + (real3)(dot(d0, g), dot(d1, g), dot(d2, g))"),  # A g instead of A^T g
    ("*b = load_real3(3, t);", "*b = load_real3(2, t);"),  # offset read from row 2 of D
    ("if (!any(vload16(0, image_index + r) == (int16)(i)))",
     "if (any(vload16(0, image_index + r) == (int16)(i)))"),  # the wrong blocks skipped
    ("if (image_index[k] == i)", "if (image_index[k] != i)"),  # other images' rays
    ("            if (image_index[r] == i)\n", "            if (image_index[r] >= 0)\n"),  # tail
    ("s0 += p0;", "s0 = p0;"),  # earlier chunks lost
    ("min(n_rays, start + CHUNK_RAYS)", "min(n_rays, start + CHUNK_RAYS - 1)"),  # rays skipped
    ("p1 += g.y * c;", "p1 += g.x * c;"),  # wrong outer product row
], ids=["offset", "rows", "transpose", "offset-row", "block-skip", "image-match", "tail-match",
        "chunks", "chunk-end", "outer"])
def test_broken_kernel_is_caught(rt, rng, old, new):
    broken = Appearance(rt, "double", source=mutated_source("appearance.cl", old, new))
    errors = appearance_errors(broken, random_case(rng, np.float64, 3001, 6), F64_TOL)
    assert not max(errors.values()) <= 1e-3, "the broken kernel went unnoticed"

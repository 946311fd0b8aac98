"""Denormal numbers (issue 6): does PoCL flush them, what do they cost, and
is the fix (float32 programs built with -cl-denorms-are-zero, clnerf.runtime)
correct.

Findings on PoCL 3.0 (pthread, this machine's Xeon):
- By default PoCL keeps IEEE gradual underflow in float32 and float64
  (the device reports CL_FP_DENORM for both).
- Every operation that reads or writes a denormal takes a microcode assist:
  with inputs scaled into the denormal range a 64->64 dense layer ran ~75x
  slower backward (~115x forward), Adam ~35x, compositing ~7x (transmittance
  behind an opaque surface, or gradients behind it), the field-head backward
  ~2.5x, the frequency encoding ~2.5x.
- With -cl-denorms-are-zero PoCL flushes them (per program: it sets the
  worker threads' MXCSR for that kernel only, nothing leaks into other
  kernels or the host), and every stage runs at its normal speed. It flushes
  float64 too, so float64 programs (the checking path) are built without it.
test_denormal_slowdown_per_stage prints the current numbers (run with -s);
timings are reported, never asserted.
"""

import time

import numpy as np
import pyopencl as cl
import pytest
import torch
from numerics import composite_exact, elementwise_rel_err, flush_floor, scaled_err

from clnerf.oracle import reference
from clnerf.runtime import FLUSH_DENORMALS, Runtime, read_kernel_source
from clnerf.stages.adam import Adam
from clnerf.stages.blocked import from_blocked, to_blocked
from clnerf.stages.composite import Composite
from clnerf.stages.field_head import FieldHead
from clnerf.stages.mlp import DenseLayer

TINY32 = float(np.finfo(np.float32).tiny)
TINY64 = float(np.finfo(np.float64).tiny)
PROBE = """
__kernel void probe(__global const real *x, __global real *half_x, __global real *triple_x)
{
    const int i = get_global_id(0);
    half_x[i] = x[i] * (real)0.5;   /* a denormal result */
    triple_x[i] = x[i] * (real)3;   /* a denormal operand (x[1]) */
}
"""


def probe(rt, real):
    """x = [tiny, tiny / 4]: returns (x * 0.5, x * 3) computed by a kernel."""
    dtype = np.dtype(np.float64 if real == "double" else np.float32)
    tiny = np.finfo(dtype).tiny
    x = rt.to_device(np.array([tiny, tiny / 4], dtype))
    half, triple = rt.empty(2, dtype), rt.empty(2, dtype)
    kernel = rt.kernel("probe.cl", "probe", real, source=read_kernel_source("probe.cl", PROBE))
    rt.launch(kernel, 2, None, x, half, triple)
    return half.get(), triple.get(), tiny


def is_pocl(rt) -> bool:
    return "portable computing language" in rt.device.platform.name.lower()


def test_build_options_flush_float32_only(rt):
    assert FLUSH_DENORMALS in rt.build_options("float")
    assert FLUSH_DENORMALS not in rt.build_options("double")
    keep = Runtime(rt.device, flush_denormals=False)
    assert FLUSH_DENORMALS not in keep.build_options("float")


def test_float32_kernels_flush_denormals(rt):
    """float32: x * 0.5 at the smallest normal gives 0 (or, on a driver that
    ignores the hint, the exact denormal), never anything else."""
    half, triple, tiny = probe(rt, "float")
    for got, exact in ((half[0], tiny / 2), (triple[1], tiny / 4 * 3)):
        assert got in (0.0, np.float32(exact))
    if is_pocl(rt):  # what this project measured on PoCL 3.0
        assert half[0] == 0 and triple[1] == 0


def test_float64_kernels_keep_denormals(rt):
    """float64 (the checking path) keeps IEEE gradual underflow exactly."""
    if "cl_khr_fp64" not in rt.device.extensions:
        pytest.skip("no float64")
    half, triple, tiny = probe(rt, "double")
    assert half[0] == tiny / 2 and triple[1] == tiny / 4 * 3


def test_flush_can_be_turned_off(rt):
    """Runtime(flush_denormals=False) builds float32 with gradual underflow,
    where the device supports it; flushing programs leave it unaffected."""
    if not rt.device.single_fp_config & cl.device_fp_config.DENORM:
        pytest.skip("the device does not support float32 denormals")
    probe(rt, "float")  # a flushing program has run on these threads before
    half, triple, tiny = probe(Runtime(rt.device, flush_denormals=False), "float")
    assert half[0] == np.float32(tiny / 2) and triple[1] == np.float32(tiny / 4 * 3)


# -- each stage is right with values in the denormal range ----------------------------
# with the flush (float32 built with -cl-denorms-are-zero, the default) and
# without it: no stage may rely on the flush, nor on its absence.


@pytest.fixture(scope="module")
def keeping_rt(rt):
    """A runtime whose float32 programs keep IEEE gradual underflow."""
    if not rt.device.single_fp_config & cl.device_fp_config.DENORM:
        pytest.skip("the device does not support float32 denormals")
    return Runtime(rt.device, flush_denormals=False)


@pytest.fixture(params=["flush", "keep"])
def denormal_rt(request, rt):
    return rt if request.param == "flush" else request.getfixturevalue("keeping_rt")


# float32 tolerance for normal-range entries of these small cases: the
# compositing bound of tests/test_numerics_composite.py for short rays
# (2 * 88 + 16 + 4 sqrt(count)) eps; flushed entries are held to the floor.
COMPOSITE_TOL = (2 * 88 + 16 + 4 * 8) * float(np.finfo(np.float32).eps)


@pytest.mark.parametrize("gradient_scale", [1.0, 1e-30, 1e-39, 1e-44])
def test_composite_with_denormal_transmittance_and_gradients(denormal_rt, rng, gradient_scale):
    """Rays that pass an opaque front (tau = 87.5) and continue with T in
    [1e-45, 1e-38], and upstream gradients scaled down to the denormal range."""
    rt = denormal_rt
    n_rays, k = 16, 64
    dt = np.float32(1 / k)
    t_start = np.tile(np.arange(k, dtype=np.float32) / k, n_rays)
    x = np.full((n_rays, k), 15.5 / k)
    x[:, 0] = 87.5
    x[::2, 0] = rng.uniform(0, 90, n_rays // 2)  # and some T around the edge
    data = dict(sigma=(x.ravel() / dt).astype(np.float32), t_start=t_start,
                t_end=t_start + dt, rgb=rng.random((n_rays * k, 3)).astype(np.float32),
                background=np.ones(3, np.float32))
    packed = np.stack([np.arange(n_rays) * k, np.full(n_rays, k)], 1).astype(np.int32)
    up = [(rng.normal(size=s) * gradient_scale).astype(np.float32)
          for s in ((n_rays, 3), n_rays, n_rays)]
    stage = Composite(rt, "float")
    args = [rt.to_device(data[key]) for key in ("sigma", "rgb", "t_start", "t_end")]
    args += [rt.to_device(packed), rt.to_device(data["background"])]
    outs = stage.forward(*args)
    grads = stage.backward(*args, *(rt.to_device(u) for u in up), need_dbackground=True)
    got = dict(zip(("color", "opacity", "depth", "dsigma", "drgb", "dbackground"),
                   [a.get() for a in (*outs, *grads)]))
    want, mag = composite_exact(data["sigma"], data["rgb"], data["t_start"], data["t_end"],
                                packed, data["background"], *up)
    floor = flush_floor(np.float32, COMPOSITE_TOL, 8.0)  # |g| <= |dcolor| 3 + |dop| + |ddepth| 2
    for name in got:
        assert np.isfinite(got[name]).all(), name
        err = scaled_err(got[name], want[name], mag[name], floor)
        assert err <= COMPOSITE_TOL, (name, err)


@pytest.mark.parametrize("scale", [1e-30, 1e-37, 1e-39, 1e-44])
def test_dense_layer_backward_with_denormal_gradients(denormal_rt, rng, scale):
    """dy of 1e-30 (normal) down to 1e-44 (deep in the denormal range):
    dx, dW and db agree with float64 to the float32 bound of
    tests/test_mlp.py, or are flushed (absolute error below the floor)."""
    rt = denormal_rt
    n, width = 64, 32
    x = rng.normal(size=(n, width)).astype(np.float32)
    weight = (rng.uniform(-1, 1, (width, width)) / np.sqrt(width)).astype(np.float32)
    bias = rng.uniform(-0.5, 0.5, width).astype(np.float32)
    dy = (rng.normal(size=(n, width)) * scale).astype(np.float32)
    layer = DenseLayer(rt, "float", width, width, "none")
    xb, w = rt.to_device(to_blocked(x)), rt.to_device(weight)
    y = layer.forward(xb, w, rt.to_device(bias), n)
    grads = layer.backward(rt.to_device(to_blocked(dy)), y, xb, w, n)
    x64, w64, dy64 = (a.astype(np.float64) for a in (x, weight, dy))
    want = {"dx": dy64 @ w64, "dweight": dy64.T @ x64, "dbias": dy64.sum(0)}
    mag = {"dx": np.abs(dy64) @ np.abs(w64), "dweight": np.abs(dy64).T @ np.abs(x64),
           "dbias": np.abs(dy64).sum(0)}
    got = {"dx": from_blocked(grads.dx.get(), n), "dweight": grads.dweight.get(),
           "dbias": grads.dbias.get()}
    for name, terms in (("dx", width), ("dweight", n), ("dbias", n)):
        tol = 4 * (np.sqrt(terms) + 4) * float(np.finfo(np.float32).eps)
        floor = flush_floor(np.float32, tol, terms * np.abs(x).max())  # terms flushed, summed
        assert np.isfinite(got[name]).all(), name
        err = scaled_err(got[name], want[name], mag[name], floor)
        assert err <= tol, (name, err)


def test_field_head_with_denormal_densities_and_gradients(denormal_rt, rng):
    """trunc_exp of raw densities in [-103, -87] (sigma from 1e-45 to 1e-38),
    and upstream gradients of 1e-39."""
    rt = denormal_rt
    n = 256
    rows = rng.normal(0, 3, (n, 4))
    rows[:, 0] = np.linspace(-103, -87, n)
    rows = rows.astype(np.float32)
    dsigma = (rng.normal(size=n) * 1e-39).astype(np.float32)
    drgb = (rng.normal(size=(n, 3)) * 1e-39).astype(np.float32)
    head = FieldHead(rt, "float")
    raw = rt.to_device(to_blocked(rows))
    sigma, rgb = head.forward(raw, n)
    draw = from_blocked(head.backward(raw, rt.to_device(dsigma), rt.to_device(drgb)).get(), n)
    raw64 = torch.tensor(rows, dtype=torch.float64, requires_grad=True)
    sigma64, rgb64 = reference.field_head(raw64, "trunc_exp", 0.0)
    ((sigma64 * torch.tensor(dsigma, dtype=torch.float64)).sum()
     + (rgb64 * torch.tensor(drgb, dtype=torch.float64)).sum()).backward()
    tol = 1e-5  # tests/test_field_head.py's float32 bound
    for got, want, mult in ((sigma.get(), sigma64.detach().numpy(), 1.0),
                            (rgb.get(), rgb64.detach().numpy(), 1.0),
                            (draw, raw64.grad.numpy(), np.exp(15))):
        assert np.isfinite(got).all()
        assert elementwise_rel_err(got, want, flush_floor(np.float32, tol, mult)) <= tol


def test_adam_with_denormal_gradients(denormal_rt, rng):
    """Gradients of 1e-39 (and m, v decaying into the denormal range after
    the gradients stop): parameters match float64 Adam; flushed moments are
    zeros, never garbage."""
    rt = denormal_rt
    n = 128
    p0 = rng.normal(size=n).astype(np.float32)
    grads = [rng.normal(size=n) * 1e-39 for _ in range(5)] + [np.zeros(n)] * 5
    param, grad = rt.to_device(p0), rt.to_device(np.zeros(n, np.float32))
    adam = Adam([(param, grad)], rt)
    for g in grads:
        grad.set(g.astype(np.float32))
        adam.step(1e-2)
    t = torch.tensor(p0, dtype=torch.float64, requires_grad=True)
    ref = torch.optim.Adam([t], lr=1e-2)
    for g in grads:
        t.grad = torch.tensor(g.astype(np.float32), dtype=torch.float64)
        ref.step()
    state = adam.state_dict()
    assert np.isfinite(state["m"][0]).all() and np.isfinite(state["v"][0]).all()
    # the float64 steps are lr * 1e-39 / (1e-39 + 1e-8) = 1e-33: far below
    # the parameters' own rounding, so they must come out unchanged
    np.testing.assert_array_equal(param.get(), p0)
    np.testing.assert_allclose(param.get(), t.detach().numpy(), rtol=1e-7, atol=0)


# -- timings (reported, never asserted) ------------------------------------------------


def median_times(rt, first, second, reps=5):
    """Median wall times around finish() of two calls, run alternately (so
    that a change in the load of the shared cores affects both alike)."""
    first(), second()
    rt.finish()
    times = ([], [])
    for _ in range(reps):
        for fn, out in zip((first, second), times):
            start = time.perf_counter()
            fn()
            rt.finish()
            out.append(time.perf_counter() - start)
    return tuple(float(np.median(t)) for t in times)


def stage_cases(rt, rng):
    """(name, run on normal data, run on denormal data, result getter) per stage."""
    f = np.float32
    cases = []
    # compositing: 512 rays x 64 samples; T in [1e-45, 1e-38] behind an
    # opaque front, or upstream gradients of 1e-39
    n_rays, k = 512, 64
    t0 = np.tile(np.arange(k, dtype=f) / k, n_rays)
    packed = rt.to_device(np.stack([np.arange(n_rays) * k, np.full(n_rays, k)], 1).astype(np.int32))
    ts, te = rt.to_device(t0), rt.to_device(t0 + f(1 / k))
    rgb, bg = rt.to_device(rng.random((n_rays * k, 3)).astype(f)), rt.to_device(np.ones(3, f))
    sig = rt.to_device(rng.exponential(2.0, n_rays * k).astype(f))
    x = np.full((n_rays, k), 15.5, f)
    x[:, 0] = 87.5 * k
    sig_d = rt.to_device(x.ravel())
    dc = rt.to_device(rng.normal(size=(n_rays, 3)).astype(f))
    dc_d = rt.to_device((rng.normal(size=(n_rays, 3)) * 1e-39).astype(f))
    zero = rt.zeros(n_rays, f)
    comp = Composite(rt, "float")
    cases.append(("composite forward, T denormal",
                  lambda: comp.forward(sig, rgb, ts, te, packed, bg),
                  lambda: comp.forward(sig_d, rgb, ts, te, packed, bg)))
    cases.append(("composite backward, T denormal",
                  lambda: comp.backward(sig, rgb, ts, te, packed, bg, dc, zero, zero),
                  lambda: comp.backward(sig_d, rgb, ts, te, packed, bg, dc, zero, zero)))
    cases.append(("composite backward, dcolor 1e-39",
                  lambda: comp.backward(sig, rgb, ts, te, packed, bg, dc, zero, zero),
                  lambda: comp.backward(sig, rgb, ts, te, packed, bg, dc_d, zero, zero)))
    # field head: 65536 samples (the kernel is cheap)
    n_head = 65536
    head = FieldHead(rt, "float")
    raw = rt.to_device(to_blocked(rng.normal(0, 3, (n_head, 4)).astype(f)))
    rows = rng.normal(0, 3, (n_head, 4))
    rows[:, 0] = rng.uniform(-103, -88, n_head)
    raw_d = rt.to_device(to_blocked(rows.astype(f)))
    ds, dr = rt.to_device(rng.normal(size=n_head).astype(f)), rt.to_device(rng.normal(size=(n_head, 3)).astype(f))
    ds_d = rt.to_device((rng.normal(size=n_head) * 1e-39).astype(f))
    dr_d = rt.to_device((rng.normal(size=(n_head, 3)) * 1e-39).astype(f))
    cases.append(("field head forward, sigma denormal", lambda: head.forward(raw, n_head),
                  lambda: head.forward(raw_d, n_head)))
    cases.append(("field head backward, gradients 1e-39", lambda: head.backward(raw, ds, dr),
                  lambda: head.backward(raw, ds_d, dr_d)))
    # a 64 -> 64 relu layer, 2048 samples
    n_mlp = 2048
    layer = DenseLayer(rt, "float", 64, 64, "relu")
    xb = rt.to_device(to_blocked(rng.normal(size=(n_mlp, 64)).astype(f)))
    w = rt.to_device((rng.uniform(-1, 1, (64, 64)) / 8).astype(f))
    b = rt.to_device(np.zeros(64, f))
    y = layer.forward(xb, w, b, n_mlp)
    dy = rt.to_device(to_blocked(rng.normal(size=(n_mlp, 64)).astype(f)))
    dy_d = rt.to_device(to_blocked((rng.normal(size=(n_mlp, 64)) * 1e-39).astype(f)))
    cases.append(("MLP 64->64 relu backward, dy 1e-39",
                  lambda: layer.backward(dy, y, xb, w, n_mlp), lambda: layer.backward(dy_d, y, xb, w, n_mlp)))
    # Adam over 2^20 parameters
    n_adam = 1 << 20
    p = rt.to_device(rng.normal(size=n_adam).astype(f))
    g = rt.to_device(rng.normal(size=n_adam).astype(f))
    g_d = rt.to_device((rng.normal(size=n_adam) * 1e-39).astype(f))
    adam, adam_d = Adam([(p, g)], rt), Adam([(rt.to_device(p.get()), g_d)], rt)
    cases.append(("Adam, gradients 1e-39", lambda: adam.step(1e-3), lambda: adam_d.step(1e-3)))
    return cases


def test_denormal_slowdown_per_stage(rt, rng):
    """Median wall time around finish() of each stage on normal and on
    denormal-range data, with the flush (the default) and without it. Prints
    the table; asserts only that every result is finite."""
    lines = []
    for label, runtime in (("flushed (default)", rt),
                           ("not flushed", Runtime(rt.device, flush_denormals=False))):
        for name, normal, denormal in stage_cases(runtime, rng):
            t_normal, t_denormal = median_times(runtime, normal, denormal)
            for result in (normal(), denormal()):
                for buf in (result if isinstance(result, tuple) else (result,)):
                    if buf is not None and hasattr(buf, "get"):
                        assert np.isfinite(buf.get()).all(), name
            lines.append(f"{label:18s} {name:38s} normal {t_normal * 1e3:7.2f} ms  "
                         f"denormal {t_denormal * 1e3:8.2f} ms  x{t_denormal / t_normal:6.2f}")
    print("\nNUMERICS denormal slowdown (median of 5, wall time around finish()):")
    print("\n".join(lines))

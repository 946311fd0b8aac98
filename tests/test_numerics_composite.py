"""Compositing on stiff and extreme inputs (issue 6), against the float64
closed form of tests/numerics.py (composite_exact), which is itself checked
against torch autograd below.

Error measure. Every output and gradient entry is compared with the float64
value relative to its magnitude, the sum of the absolute values of the terms
that make it up (numerics.scaled_err): an entry that cancels (dsigma_k =
dt_k (T_{k+1} g_k - S_k)) is held to the accuracy its terms allow, one that
underflows is held to an absolute floor of a flushed denormal (float32
kernels flush denormals to zero; numerics.flush_floor) times the largest
factor it can meet.

Tolerance (float32). T_i = exp(-tau_i) is off relatively by the absolute
error of tau_i: each x_j = sigma_j dt_j is rounded once (eps/2 relative), the
compensated prefix sum, its final rounding and the backward's tau_i + x_i
round about once each, so |d tau| <= 2 eps tau. Only transmittances above the
flush floor matter, tau <= TAU_VISIBLE = 88, hence 2 * 88 eps; exp, expm1 and
the products add a few ulp (16 eps allowed), and the sums over a ray's
samples (colour, depth, the suffix S_k) add one rounding per sample, which
add up like a random walk: 4 sqrt(count) eps. The plain running sum of tau
that the kernel used before fails this on a 4095-sample ray (9.6e-4 measured
against a bound of 5.4e-5; test_transparent_stretch_then_surface).
"""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from numerics import composite_exact, flush_floor, scaled_err

from clnerf.oracle import reference
from clnerf.stages.blocked import from_blocked, to_blocked
from clnerf.stages.composite import Composite
from clnerf.stages.field_head import FieldHead

EPS32 = float(np.finfo(np.float32).eps)
TAU_VISIBLE = 88.0  # exp(-88) is about the smallest normal float32
F64_TOL = 1e-10
OPTICAL_DEPTHS = [0.0, 1e-30, 1e-8, 1.0, 17.4, 88.0, 104.0, 1e4, 1e30, math.inf]
QUANTITIES = ("color", "opacity", "depth", "dsigma", "drgb", "dbackground")
HYPOTHESIS = settings(max_examples=50, deadline=None, derandomize=True, database=None)

WORST: dict = {}  # family -> worst float32 error seen (printed at the end, run with -s)


@pytest.fixture(scope="module", autouse=True)
def report_worst_errors():
    yield
    for family, err in sorted(WORST.items()):
        print(f"\nNUMERICS composite float32 {family}: worst error {err:.2e}")


def tolerance(dtype, count: int) -> float:
    if np.dtype(dtype) == np.float64:
        return F64_TOL
    return EPS32 * (2 * TAU_VISIBLE + 16 + 4 * math.sqrt(max(count, 1)))


# -- data ------------------------------------------------------------------------


def pack(rays):
    """Rays given as lists of (x, dt) -> sigma, t_start, t_end, packed_info.

    sigma = x / dt (x itself at dt = 0, so that an "inf at dt = 0" sample is
    sigma = inf with an empty interval). Samples sit side by side from t = 1.
    dt is a power of two so that t_end - t_start is exact.
    """
    sigma, t_start, t_end, packed = [], [], [], []
    for ray in rays:
        packed.append((len(sigma), len(ray)))
        t = 1.0
        for x, dt in ray:
            sigma.append(x / dt if dt > 0 else x)
            t_start.append(t)
            t_end.append(t + dt)
            t += dt
    return (np.array(sigma), np.array(t_start), np.array(t_end),
            np.array(packed, np.int32).reshape(-1, 2))


def with_colours(rng, sigma, t_start, t_end, packed, background):
    return dict(sigma=sigma, rgb=rng.random((len(sigma), 3)), t_start=t_start,
                t_end=t_end, packed=packed, background=np.asarray(background, float))


def upstream(rng, n_rays):
    return dict(dcolor=rng.normal(size=(n_rays, 3)), dopacity=rng.normal(size=n_rays),
                ddepth=rng.normal(size=n_rays))


# -- running and measuring -------------------------------------------------------


def run_kernel(rt, dtype, data, up, source=None):
    """Forward and backward of the Composite stage; numpy results."""
    stage = Composite(rt, np.dtype(dtype).name, source=source)
    dev = lambda a: rt.to_device(np.asarray(a, dtype))
    args = [dev(data["sigma"]), dev(np.asarray(data["rgb"]).reshape(-1, 3)),
            dev(data["t_start"]), dev(data["t_end"]),
            rt.to_device(np.asarray(data["packed"], np.int32).reshape(-1, 2)),
            dev(data["background"])]
    color, opacity, depth = stage.forward(*args)
    dsigma, drgb, dbg = stage.backward(*args, dev(up["dcolor"]), dev(up["dopacity"]),
                                       dev(up["ddepth"]), need_dbackground=True)
    return dict(color=color.get(), opacity=opacity.get(), depth=depth.get(),
                dsigma=dsigma.get(), drgb=drgb.get(), dbackground=dbg.get())


def cast(dtype, data, up):
    """Inputs rounded to the kernel's dtype, as both the kernel and the
    float64 reference see them."""
    data = {k: (v if k == "packed" else np.asarray(v, dtype)) for k, v in data.items()}
    up = {k: np.asarray(v, dtype) for k, v in up.items()}
    return data, up


def multiplier(data, up) -> float:
    """The largest factor a flushed transmittance or weight can meet: colours,
    background and upstream gradients, interval midpoints and lengths."""
    def big(a):
        a = np.abs(np.asarray(a, np.float64))
        return float(a.max()) if a.size else 0.0
    g = big(up["dcolor"]) * 3 + big(up["dopacity"]) + big(up["ddepth"]) * big(data["t_end"])
    dt = np.asarray(data["t_end"], np.float64) - np.asarray(data["t_start"], np.float64)
    return max(1.0, g) * max(1.0, big(data["rgb"]), big(data["background"])) * max(1.0, big(dt))


def composite_errors(rt, dtype, data, up, source=None):
    """(errors per quantity, kernel results, reference values, tolerance);
    asserts that every result is finite."""
    data, up = cast(dtype, data, up)
    got = run_kernel(rt, dtype, data, up, source)
    for name, value in got.items():
        assert np.isfinite(value).all(), f"{name} is not finite"
    want, mag = composite_exact(data["sigma"], data["rgb"], data["t_start"], data["t_end"],
                                data["packed"], data["background"], up["dcolor"],
                                up["dopacity"], up["ddepth"])
    counts = np.asarray(data["packed"]).reshape(-1, 2)[:, 1]
    tol = tolerance(dtype, int(counts.max(initial=1)))
    floor = flush_floor(dtype, tol, multiplier(data, up))
    errors = {k: scaled_err(got[k], want[k], mag[k], floor) for k in QUANTITIES}
    return errors, got, want, tol


def check(rt, dtype, data, up, family):
    errors, got, want, tol = composite_errors(rt, dtype, data, up)
    if np.dtype(dtype) == np.float32:
        WORST[family] = max(WORST.get(family, 0.0), max(errors.values()))
    assert max(errors.values()) <= tol, (family, errors, tol)
    return got, want


# -- the reference itself --------------------------------------------------------


def test_closed_form_reference_matches_torch_autograd(rng):
    """composite_exact agrees with clnerf.oracle.reference.composite and torch
    autograd in float64 where autograd is well defined (finite densities)."""
    rays = [[(x, 0.25) for x in rng.exponential(1.0, n)] for n in (1, 5, 0, 17)]
    sigma, t_start, t_end, packed = pack(rays)
    data = with_colours(rng, sigma, t_start, t_end, packed, rng.random(3))
    up = upstream(rng, len(rays))
    want, _ = composite_exact(*(data[k] for k in ("sigma", "rgb", "t_start", "t_end",
                                                  "packed", "background")),
                              up["dcolor"], up["dopacity"], up["ddepth"])
    t = {k: torch.tensor(v, dtype=torch.float64) for k, v in data.items() if k != "packed"}
    leaves = [t["sigma"].requires_grad_(), t["rgb"].requires_grad_(),
              t["background"].requires_grad_()]
    outs = reference.composite(leaves[0], leaves[1], t["t_start"], t["t_end"],
                               torch.from_numpy(packed), leaves[2])
    loss = sum((o * torch.tensor(up[k])).sum()
               for o, k in zip(outs, ("dcolor", "dopacity", "ddepth")))
    grads = torch.autograd.grad(loss, leaves)
    for name, value in zip(("color", "opacity", "depth"), outs):
        np.testing.assert_allclose(want[name], value.detach().numpy(), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(want["dsigma"], grads[0].numpy(), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(want["drgb"], grads[1].numpy(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(want["dbackground"].sum(0), grads[2].numpy(), rtol=1e-12)


# -- optical depth sweep -----------------------------------------------------------


@pytest.mark.parametrize("background", [0.0, 1.0])
def test_optical_depth_sweep(rt, dtype, rng, background):
    """sigma dt from 0 to +inf: alone, between two ordinary samples, twice in a
    row, and at dt = 0, where it must contribute nothing."""
    rays = []
    for x in OPTICAL_DEPTHS:
        rays += [[(x, 0.5)], [(0.5, 0.5), (x, 0.5), (1.0, 0.5)], [(x, 0.5), (x, 0.25)],
                 [(0.5, 0.5), (x, 0.0), (1.0, 0.5)]]
    data = with_colours(rng, *pack(rays), np.full(3, background))
    got, _ = check(rt, dtype, data, upstream(rng, len(rays)), "optical depth 0 .. +inf")
    packed = data["packed"]
    for k, x in enumerate(OPTICAL_DEPTHS):
        alone, at_dt0 = 4 * k, 4 * k + 3
        first = packed[alone, 0]
        if x == math.inf:  # opaque: exactly the sample's colour, no gradient to sigma
            np.testing.assert_array_equal(got["opacity"][alone], 1.0)
            np.testing.assert_array_equal(got["color"][alone],
                                          data["rgb"][first].astype(dtype))
            assert got["dsigma"][first] == 0 and not got["dbackground"][alone].any()
        if x == 0.0:  # empty: exactly the background
            np.testing.assert_array_equal(got["color"][alone], np.full(3, background))
            assert got["opacity"][alone] == 0
        # the dt = 0 sample: no weight, no gradient, whatever its density
        middle = packed[at_dt0, 0] + 1
        assert got["dsigma"][middle] == 0 and not got["drgb"][middle].any()


def test_float32_opaque_sample_still_passes_its_transmittance(rt, rng):
    """At sigma dt = 17.4, 1 - exp(-x) rounds to 1 in float32, but the
    transmittance behind, exp(-17.4) = 2.8e-8, must keep full relative
    precision (it is exp(-tau), never 1 - alpha)."""
    data = with_colours(rng, *pack([[(17.4, 0.5), (1.0, 0.5)]]), np.ones(3))
    up = upstream(rng, 1)
    got, want = check(rt, np.float32, data, up, "optical depth 0 .. +inf")
    assert np.float32(-np.expm1(np.float32(-17.4))) == 1.0  # the premise
    np.testing.assert_allclose(got["dbackground"], want["dbackground"], rtol=1e-5)
    np.testing.assert_allclose(got["drgb"][1], want["drgb"][1], rtol=1e-5)


# -- whole rays: empty, opaque, none, long ------------------------------------------


@pytest.mark.parametrize("background", [0.0, 1.0])
def test_empty_opaque_and_sampleless_rays(rt, dtype, rng, background):
    """All-empty rays (sigma 0, or dt 0), all-opaque rays (sigma +inf, 1e30,
    1e4 per unit length), rays with no samples between them."""
    rays = [[(0.0, 0.125)] * 8, [(math.inf, 0.0)] * 5, [], [(math.inf, 0.125)] * 8, [],
            [(1e30, 0.125)] * 6, [(1e4, 0.125)] * 3, [], [(0.0, 0.125)] * 3 + [(math.inf, 0.125)]]
    data = with_colours(rng, *pack(rays), np.full(3, background))
    got, _ = check(rt, dtype, data, upstream(rng, len(rays)), "empty, opaque, sampleless rays")
    for r in (0, 1, 2, 4, 7):  # nothing in the way: exactly the background
        np.testing.assert_array_equal(got["color"][r], np.full(3, background))
        assert got["opacity"][r] == 0 and got["depth"][r] == 0
    assert got["opacity"][3] == 1 and got["opacity"][5] == 1


def test_no_samples_at_all(rt, dtype, rng):
    data = with_colours(rng, *pack([[], [], []]), [0.25, 0.5, 1.0])
    got, _ = check(rt, dtype, data, upstream(rng, 3), "empty, opaque, sampleless rays")
    np.testing.assert_array_equal(got["color"], [[0.25, 0.5, 1.0]] * 3)


@pytest.mark.parametrize("background", [0.0, 1.0])
def test_long_rays(rt, dtype, rng, background):
    """Rays of 1 and 4096 samples: random densities; a uniform fog whose
    transmittance crosses the float32 (tau ~ 104) and float64 (tau ~ 745)
    underflow halfway; 4096 samples of a density far beyond opaque."""
    rays = [[(rng.exponential(1.0), 0.5)],
            [(x, 2.0**-10) for x in rng.exponential(2.0 * 2**-10, 4096)],
            [(0.5, 2.0**-10)] * 4096,
            [(1e6, 2.0**-10)] * 4096]
    data = with_colours(rng, *pack(rays), np.full(3, background))
    check(rt, dtype, data, upstream(rng, len(rays)), "rays of 1 and 4096 samples")


def unbounded_rays(rng):
    """Samples spaced as in a contracted scene's march: steps of
    clamp(t / 256, 2^-9, inf) from t = 0.05 to 10^3, so far samples are
    longer than near ones by three decades and sigma dt reaches 1e3 and
    beyond there for the same density. Densities: a thin fog, a fog with a
    surface halfway, and a far backdrop (dense only past t = 100, sigma dt
    about 2e3 there) in front of which the ray is nearly empty."""
    starts = [0.05]
    while starts[-1] < 1e3:
        starts.append(starts[-1] + max(starts[-1] / 256, 2.0**-9))
    t = np.array(starts)
    t_start, t_end = t[:-1], t[1:]
    fog = rng.exponential(0.05, t_start.size)
    surface = fog + np.where(np.abs(t_start - 3.0) < 0.05, 40.0, 0.0)
    backdrop = np.where(t_start > 100, 500.0, 1e-4)
    sigma = np.concatenate([fog, surface, backdrop])
    packed = np.array([[k * t_start.size, t_start.size] for k in range(3)], np.int32)
    return sigma, np.tile(t_start, 3), np.tile(t_end, 3), packed


@pytest.mark.parametrize("background", [0.0, 1.0])
def test_unbounded_spacing(rt, dtype, rng, background):
    """The long far samples of an unbounded scene are stiff (sigma dt >> 1)
    and still composite within the tolerance."""
    sigma, t_start, t_end, packed = unbounded_rays(rng)
    assert (sigma * (t_end - t_start)).max() > 1e3 and packed[0, 1] > 1500
    data = with_colours(rng, sigma, t_start, t_end, packed, np.full(3, background))
    check(rt, dtype, data, upstream(rng, len(packed)), "unbounded spacing to t = 1e3")


def stretch_then_surface(rng, n=4095):
    """4095 samples of equal optical depth 69/4095 (T = 1e-30 behind them),
    a surface (x = 10) and one more sample."""
    ray = [(69.0 / n, 2.0**-11)] * n + [(10.0, 2.0**-11), (1.0, 2.0**-11)]
    return with_colours(rng, *pack([ray]), np.ones(3))


def test_transparent_stretch_then_surface(rt, dtype, rng):
    """A surface behind a long nearly transparent stretch (transmittance
    1e-30 before it): its weight, colour gradient and density gradient keep
    float32 relative precision. Equal steps are the worst case for a plain
    running sum of tau, whose roundings all go the same way."""
    n = 4095
    data = stretch_then_surface(rng, n)
    got, want = check(rt, dtype, data, upstream(rng, 1), "surface behind T ~ 1e-30")
    surface = n
    assert 1e-31 < abs(want["drgb"][surface]).max() < 1e-29
    rel = np.abs(got["drgb"][surface] / want["drgb"][surface] - 1).max()
    assert rel <= tolerance(dtype, n + 2), rel


def test_gradients_where_transmittance_underflows(rt, dtype, rng):
    """x = 30 per sample: T steps through 1e-13, 1e-26, 1e-39 (float32
    denormal, flushed), ... and underflows to 0 in both precisions; every
    gradient stays finite and exact to the floor (no NaN, no 0/0)."""
    rays = [[(30.0, 0.25)] * 40, [(30.0, 0.25)] * 3 + [(1e-3, 0.25)] * 30,
            [(math.inf, 0.25)] + [(1.0, 0.25)] * 4]
    data = with_colours(rng, *pack(rays), np.ones(3))
    got, want = check(rt, dtype, data, upstream(rng, len(rays)), "gradients under underflow")
    # behind tau = 780 (sample 26 on) T = 0 even in float64
    assert not got["drgb"][26:40].any() and not want["drgb"][26:40].any()
    if dtype == np.float32:  # tau >= 90: T below the smallest normal, flushed
        assert not got["drgb"][3:40].any()


# -- density activation and compositing together ------------------------------------


def raw_densities():
    """-1e4 .. 1e4: a symmetric log grid plus the activations' corners."""
    grid = np.logspace(-3, 4, 29)
    corners = [0.0, 14.9, 15.0, 15.1, 87.9, 88.0, 88.1, 88.7, 89.0, 100.0]
    values = np.concatenate([grid, corners])
    return np.concatenate([-values, values])


@pytest.mark.parametrize("density", ["trunc_exp", "softplus", "relu"])
def test_density_activation_into_compositing(rt, dtype, rng, density):
    """Raw densities from -1e4 to 1e4 through the field head, then composited
    with dt up to 4: sigma up to exp(88) = 1.7e38, so sigma dt overflows
    float32 (+inf) for trunc_exp, which compositing takes as opaque. Checks
    sigma, the composite and the chained gradient d loss / d raw against
    float64, and that all are finite."""
    raws = raw_densities()
    dts = [2.0**-10, 1.0, 4.0]
    n_rays = len(raws) * len(dts)
    # ray (raw, dt): the raw sample over dt, then a raw-0 sample over 0.5
    rows = np.zeros((2 * n_rays, 4))
    rows[0::2, 0] = np.tile(raws, len(dts))
    rows[:, 1:] = rng.normal(0, 2, (2 * n_rays, 3))
    dt = np.empty(2 * n_rays)
    dt[0::2], dt[1::2] = np.repeat(dts, len(raws)), 0.5
    t_start = 1.0 + np.zeros(2 * n_rays)
    t_start[1::2] += dt[0::2]
    t_end = t_start + dt
    packed = np.stack([np.arange(n_rays) * 2, np.full(n_rays, 2)], 1).astype(np.int32)
    up = {k: np.asarray(v, dtype) for k, v in upstream(rng, n_rays).items()}
    rows, t_start, t_end = (a.astype(dtype) for a in (rows, t_start, t_end))
    bg = np.ones(3, dtype)

    # the kernels, chained on the device
    head = FieldHead(rt, np.dtype(dtype).name, density=density)
    comp = Composite(rt, np.dtype(dtype).name)
    raw = rt.to_device(to_blocked(rows))
    sigma, rgb = head.forward(raw, len(rows))
    args = [sigma, rgb, rt.to_device(t_start), rt.to_device(t_end), rt.to_device(packed),
            rt.to_device(bg)]
    color, opacity, depth = comp.forward(*args)
    dsigma, drgb, _ = comp.backward(*args, *(rt.to_device(up[k]) for k in
                                             ("dcolor", "dopacity", "ddepth")))
    draw = from_blocked(head.backward(raw, dsigma, drgb).get(), len(rows))
    got = dict(sigma=sigma.get(), color=color.get(), opacity=opacity.get(),
               depth=depth.get(), draw=draw)
    for name, value in got.items():
        assert np.isfinite(value).all(), f"{density}: {name} is not finite"

    # float64: the reference activations, the closed-form composite, autograd
    raw64 = torch.tensor(rows, dtype=torch.float64, requires_grad=True)
    sigma64, rgb64 = reference.field_head(raw64, density, 0.0)
    want, mag = composite_exact(sigma64.detach().numpy(), rgb64.detach().numpy(), t_start,
                                t_end, packed, bg, up["dcolor"], up["dopacity"], up["ddepth"])

    def chain(dsig, dcol):
        (g,) = torch.autograd.grad((sigma64 * torch.tensor(dsig)).sum()
                                   + (rgb64 * torch.tensor(dcol)).sum(), raw64,
                                   retain_graph=True)
        return g.numpy()
    # the activations' derivatives are >= 0, so the chained magnitudes are too
    want["draw"], mag["draw"] = chain(want["dsigma"], want["drgb"]), chain(mag["dsigma"], mag["drgb"])
    want["sigma"], mag["sigma"] = sigma64.detach().numpy(), np.abs(sigma64.detach().numpy())
    # A flushed dsigma meets the activation's derivative, at most exp(15)
    # for trunc_exp (its gradient clamp) and 1 for softplus and relu.
    tol = tolerance(dtype, 2) * 4  # the reason is at the assert
    base = flush_floor(dtype, tol, multiplier(dict(rgb=[1.0], background=bg,
                                                   t_start=t_start, t_end=t_end), up))
    floors = {k: base for k in got}
    floors["draw"] = base * (math.exp(15) if density == "trunc_exp" else 1.0)
    errors = {k: scaled_err(got[k], want[k], mag[k], floors[k]) for k in got}
    if np.dtype(dtype) == np.float32:
        family = f"density activation ({density}) into compositing"
        WORST[family] = max(WORST.get(family, 0.0), max(errors.values()))
    # sigma itself is off by a few ulp (exp, log1p: <= 4 eps), which
    # x = sigma dt carries into every T behind it as x * 4 eps <= 4 * 88 eps,
    # twice the compositing bound's tau term again: a factor of 4 covers it.
    assert max(errors.values()) <= tol, errors


# -- property-based: random ragged rays, random magnitudes ----------------------------


def magnitudes(low, high):
    """0, +inf, or 10^u for u uniform in [low, high]."""
    return st.one_of(st.just(0.0), st.just(math.inf),
                     st.floats(low, high).map(lambda e: 10.0**e))


ray_strategy = st.lists(st.lists(st.tuples(magnitudes(-30, 30), magnitudes(-8, 1)),
                                 min_size=0, max_size=48), min_size=1, max_size=12)


@HYPOTHESIS
@given(rays=ray_strategy, seed=st.integers(0, 2**32 - 1), background=st.floats(0, 1))
def test_random_ragged_rays(rt, rays, seed, background):
    """Random packed rays (empty ones included) of random lengths, densities
    over 60 decades (and 0, +inf) and intervals from 1e-8 to 10 (and 0), in
    float32 and float64."""
    rng = np.random.default_rng(seed)
    # (sigma, dt) pairs: dt = inf means an interval of 0 here
    rays = [[(s, 0.0 if math.isinf(dt) else dt) for s, dt in ray] for ray in rays]
    sigma, t_start, t_end, packed = [], [], [], []
    for ray in rays:
        packed.append((len(sigma), len(ray)))
        t = rng.uniform(0, 2)
        for s, dt in ray:
            sigma.append(s)
            t_start.append(t)
            t_end.append(t + dt)
            t += dt
    data = with_colours(rng, np.array(sigma), np.array(t_start), np.array(t_end),
                        np.array(packed, np.int32).reshape(-1, 2), np.full(3, background))
    up = upstream(rng, len(rays))
    for dtype in (np.float32, np.float64):
        check(rt, dtype, data, up, "random ragged rays (hypothesis)")


# -- the fixes are needed: without them these tests fail ------------------------------


def test_plain_running_sum_of_tau_fails_the_stretch(rt, rng):
    """Without the compensation (a plain tau += x), the 4095-sample stretch is
    off by ~1e-3 in float32, far outside the tolerance."""
    from mutation import mutated_source

    plain = mutated_source("composite.cl", "*comp += *sum >= x ? (*sum - t) + x : (x - t) + *sum;",
                           "")
    data = stretch_then_surface(rng)
    errors, *_, tol = composite_errors(rt, np.float32, data, upstream(rng, 1), source=plain)
    assert max(errors.values()) > 4 * tol, errors
    errors, *_, tol = composite_errors(rt, np.float32, data, upstream(rng, 1))
    assert max(errors.values()) <= tol, errors


def test_unclamped_optical_depth_turns_opaque_into_nan(rt, rng):
    """Without OPTICAL_DEPTH_MAX, sigma = +inf makes the compensated sum
    inf - inf = NaN: the clamp is what keeps an opaque sample exact."""
    from mutation import mutated_source

    unclamped = mutated_source("composite.cl",
                               "return x > OPTICAL_DEPTH_MAX ? OPTICAL_DEPTH_MAX : x;",
                               "return x;")
    data = with_colours(rng, *pack([[(0.5, 0.5), (math.inf, 0.5), (1.0, 0.5)]]), np.ones(3))
    data, up = cast(np.float32, data, upstream(rng, 1))
    with np.errstate(invalid="ignore"):
        got = run_kernel(rt, np.float32, data, up, source=unclamped)
    assert not np.isfinite(got["color"]).all()
    got = run_kernel(rt, np.float32, data, up)
    assert np.isfinite(got["color"]).all() and got["opacity"][0] == 1

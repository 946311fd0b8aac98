"""Cutting a marched batch behind its opaque fronts (Sampler.cut, training):
against a host reference that repeats the kernel's sums operation by
operation, in both precisions, with the capacity cap, rays without samples,
huge, infinite and NaN densities, for one density pass over every marched
sample and for rounds of a few samples of the rays still open."""

import numpy as np
import pytest
from mutation import mutated_source

from clnerf.stages.blocked import from_blocked
from clnerf.stages.sampling import CutRounds, PackedSamples, Sampler


def marched(rng, n_rays, dtype, most=40):
    """Packed samples of random rays (some without samples): packed_info
    int32 [R, 2], contiguous intervals per ray, and their ray indices."""
    counts = rng.integers(0, most, size=n_rays) * (rng.random(n_rays) > 0.2)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    total = int(counts.sum())
    widths = rng.uniform(0.001, 0.05, size=total).astype(dtype)
    t_starts = np.empty(total, dtype)
    for r in range(n_rays):
        s = slice(starts[r], starts[r] + counts[r])
        t_starts[s] = rng.uniform(0, 1) + np.concatenate([[0], np.cumsum(widths[s])[:-1]])
    info = np.stack([starts, counts], axis=1).astype(np.int32)
    return info, t_starts, (t_starts + widths).astype(dtype), \
        np.repeat(np.arange(n_rays), counts).astype(np.int32)


def reference_cut(info, t_starts, t_ends, sigma, transmittance, capacity, dtype):
    """(cut packed_info, kept sample indices, K): sample s of a ray kept while
    the ray's optical depth in front of it, summed in ``dtype`` sample by
    sample as the kernel does, is below -log(transmittance)."""
    dtype = np.dtype(dtype).type
    tau_cut = dtype(-np.log(transmittance))
    counts = []
    for start, count in info:
        tau, kept = dtype(0), 0
        while kept < count and tau < tau_cut:
            s = start + kept
            tau = dtype(tau + dtype(sigma[s] * dtype(t_ends[s] - t_starts[s])))
            kept += 1
        counts.append(kept)
    counts = np.array(counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rooms = np.clip(capacity - starts, 0, counts)
    kept = np.concatenate([np.arange(s, s + k) for s, k in zip(info[:, 0], rooms)] + [[]])
    return np.stack([starts, rooms], axis=1), kept.astype(int), int(counts.sum())


class LookupDensity:
    """The density callback of Sampler.cut for given densities of the
    marched samples: sample s's sigma[s], looked up by the bits of its
    position as sample_points makes it (so the rounds' positions must be
    those bits). Counts the samples evaluated and records which sample
    each slot of the density pass holds (``slot_samples``)."""

    def __init__(self, rt, stage, samples, origins, directions, sigma):
        self.rt, self.dtype = rt, stage.dtype
        n = samples.t_starts.shape[0]
        positions, _ = stage.points(samples, origins, directions)
        rows = from_blocked(positions.get(), n)
        self.index = {row.tobytes(): s for s, row in enumerate(rows)}
        assert len(self.index) == n  # every sample at its own position
        self.sigma, self.evaluated, self.slot_samples = sigma, 0, {}

    def __call__(self, positions, n, limit, first):
        m = min(n, int(limit.get()[0]))
        samples = [self.index[row.tobytes()] for row in from_blocked(positions.get(), m)]
        self.slot_samples.update({first + i: s for i, s in enumerate(samples)})
        self.evaluated += m
        sigma = np.full(n, np.nan, self.dtype)  # past the round: never read
        sigma[:m] = self.sigma[samples]
        return self.rt.to_device(sigma)


def run_cut(rt, stage, info, t_starts, t_ends, ray_indices, sigma, transmittance, capacity,
            rounds=(0, 16), rng=None):
    """Sampler.cut of marched rays (random origins and directions: every
    sample at its own position) with densities sigma, in those rounds;
    returns (out, K, the LookupDensity)."""
    dev = rt.to_device
    n_rays = info.shape[0]
    rng = rng or np.random.default_rng(5)
    origins = rng.normal(size=(n_rays, 3)).astype(stage.dtype)
    directions = rng.normal(size=(n_rays, 3))
    directions = (directions / np.linalg.norm(directions, axis=1, keepdims=True)).astype(
        stage.dtype)
    samples = PackedSamples(dev(info), dev(t_starts), dev(t_ends), dev(ray_indices),
                            dev(np.array([t_starts.size], np.int32)))
    density = LookupDensity(rt, stage, samples, dev(origins), dev(directions), sigma)
    out = PackedSamples.empty(rt, n_rays, capacity, stage.dtype, sources=True)
    kept_total = rt.empty(1, np.int32)
    state = CutRounds.empty(rt, n_rays, t_starts.size, stage.dtype, *rounds)
    stage.cut(samples, dev(origins), dev(directions), None, density, transmittance, state,
              out, kept_total)
    return out, int(kept_total.get()[0]), density


def evaluated_in_rounds(info, kept_counts, rounds):
    """Samples a cut in ``rounds`` (n_rounds, round_samples) evaluates: a ray
    is evaluated up to the first round's end at or past its kept count."""
    n_rounds, k = rounds
    total = 0
    for (_, count), kept in zip(info, kept_counts):
        ends = [j * k for j in range(1, n_rounds + 1) if j * k >= kept] + [count]
        total += min(count, ends[0]) if kept else 0
    return total


def densities(rng, n, dtype, extremes=False):
    """Densities from empty to opaque (log-uniform), with huge, infinite and
    NaN values among them when ``extremes``."""
    sigma = np.exp(rng.uniform(-8, 8, size=n))
    if extremes:
        picks = rng.random(n)
        sigma[picks < 0.05] = 3e38 if dtype == np.float32 else 1e300
        sigma[(picks >= 0.05) & (picks < 0.08)] = np.inf
        sigma[(picks >= 0.08) & (picks < 0.1)] = np.nan
    return sigma.astype(dtype)


ROUNDS = [(0, 16), (3, 16), (2, 1), (5, 3)]  # (n_rounds, round_samples); 0: one pass


@pytest.mark.parametrize("n_rays", [1, 77, 300])
@pytest.mark.parametrize("extremes", [False, True])
@pytest.mark.parametrize("transmittance", [1e-4, 0.5])
@pytest.mark.parametrize("rounds", ROUNDS)
def test_cut_matches_reference(rt, dtype, rng, n_rays, extremes, transmittance, rounds):
    """The kept samples, their sources (each one's density-pass slot holds
    it) and the samples evaluated: in rounds, only up to the end of the
    round in which a ray's front is crossed."""
    stage = Sampler(rt, dtype)
    info, t0, t1, rays = marched(rng, n_rays, dtype)
    sigma = densities(rng, t0.size, dtype, extremes)
    capacity = max(16, t0.size)  # room for every sample: nothing capped
    out, kept_total, density = run_cut(rt, stage, info, t0, t1, rays, sigma, transmittance,
                                       capacity, rounds, rng)
    want_info, kept, want_total = reference_cut(info, t0, t1, sigma, transmittance, capacity,
                                                dtype)
    assert kept_total == want_total == kept.size
    assert 0 < want_total < t0.size or n_rays == 1  # something cut, something kept
    np.testing.assert_array_equal(out.packed_info.get(), want_info)
    assert int(out.total.get()[0]) == want_total
    np.testing.assert_array_equal(out.t_starts.get()[:want_total], t0[kept])
    np.testing.assert_array_equal(out.t_ends.get()[:want_total], t1[kept])
    np.testing.assert_array_equal(out.ray_indices.get()[:want_total], rays[kept])
    sources = out.sources.get()[:want_total]
    np.testing.assert_array_equal([density.slot_samples[s] for s in sources], kept)
    assert density.evaluated == evaluated_in_rounds(info, want_info[:, 1], rounds)
    if rounds[0] and n_rays > 1:
        assert density.evaluated < t0.size  # samples behind the fronts left out
    if not rounds[0]:
        assert density.evaluated == t0.size


@pytest.mark.parametrize("rounds", [(0, 16), (3, 4)])
def test_capacity_caps_the_kept_samples_like_the_march(rt, dtype, rng, rounds):
    """A ray that would pass slot C keeps its nearest samples below it,
    later rays none; total = C; K counts every sample in front of the cut."""
    stage = Sampler(rt, dtype)
    info, t0, t1, rays = marched(rng, 120, dtype)
    sigma = densities(rng, t0.size, dtype)
    _, _, everything = reference_cut(info, t0, t1, sigma, 1e-4, t0.size, dtype)
    capacity = everything // 2 + 3
    out, kept_total, density = run_cut(rt, stage, info, t0, t1, rays, sigma, 1e-4, capacity,
                                       rounds, rng)
    want_info, kept, _ = reference_cut(info, t0, t1, sigma, 1e-4, capacity, dtype)
    assert kept_total == everything and int(out.total.get()[0]) == capacity == kept.size
    got_info = out.packed_info.get()
    np.testing.assert_array_equal(got_info, want_info)
    assert (got_info[:, 0] + got_info[:, 1] <= capacity)[got_info[:, 1] > 0].all()
    np.testing.assert_array_equal(out.t_starts.get(), t0[kept])
    np.testing.assert_array_equal(out.ray_indices.get(), rays[kept])
    np.testing.assert_array_equal([density.slot_samples[s] for s in out.sources.get()], kept)


@pytest.mark.parametrize("rounds", [(0, 16), (2, 5)])
def test_transparent_rays_keep_every_sample_and_opaque_ones_one(rt, dtype, rng, rounds):
    """sigma = 0 keeps whole rays; an infinitely dense first sample keeps
    only that one (and, in rounds, only the first round is evaluated)."""
    stage = Sampler(rt, dtype)
    info, t0, t1, rays = marched(rng, 50, dtype)
    out, kept, _ = run_cut(rt, stage, info, t0, t1, rays, np.zeros(t0.size, dtype), 1e-4,
                           t0.size, rounds, rng)
    np.testing.assert_array_equal(out.packed_info.get(), info)
    assert kept == t0.size
    out, kept, density = run_cut(rt, stage, info, t0, t1, rays,
                                 np.full(t0.size, np.inf, dtype), 1e-4, t0.size, rounds, rng)
    np.testing.assert_array_equal(out.packed_info.get()[:, 1], np.minimum(info[:, 1], 1))
    first_round = rounds[1] if rounds[0] else info[:, 1].max()
    assert density.evaluated == np.minimum(info[:, 1], first_round).sum()


def test_bad_arguments_are_refused(rt):
    stage = Sampler(rt, np.float32)
    samples = PackedSamples.empty(rt, 4, 16, np.float32)
    rays = rt.zeros((4, 3), np.float32)

    def density(positions, n, limit, first):
        return rt.zeros(n, np.float32)

    def out(n_rays=4, sources=True):
        return PackedSamples.empty(rt, n_rays, 16, np.float32, sources=sources)

    def cut(out=out(), transmittance=1e-4, rounds=CutRounds.empty(rt, 4, 16, np.float32),
            origins=rays, samples=samples):
        stage.cut(samples, origins, rays, None, density, transmittance, rounds, out,
                  rt.empty(1, np.int32))

    with pytest.raises(ValueError, match="packed_info"):
        cut(out=out(n_rays=5))
    with pytest.raises(ValueError, match="no sources"):
        cut(out=out(sources=False))
    with pytest.raises(ValueError, match="transmittance"):
        cut(transmittance=1.0)
    with pytest.raises(ValueError, match="rounds for 5"):
        cut(rounds=CutRounds.empty(rt, 5, 16, np.float32))
    with pytest.raises(ValueError, match="48 marched slots, rounds for at most 16"):
        cut(samples=PackedSamples.empty(rt, 4, 48, np.float32))
    with pytest.raises(TypeError, match="origins"):
        cut(origins=rt.zeros((4, 3), np.float64))
    with pytest.raises(ValueError, match="round_samples >= 1"):
        CutRounds.empty(rt, 4, 16, np.float32, 2, 0)


@pytest.mark.parametrize("old, new", [
    ("consumed < claimed && tau < tau_cut", "consumed < claimed && tau <= tau_cut"),
    ("min(kept_total[0], capacity)", "kept_total[0]"),
    ("cut_t_ends[start + k] = t_ends[first + k]", "cut_t_ends[start + k] = t_starts[first + k]"),
    ("\n                                 - j * round_samples;", ";"),
    ("const int n = min(round_samples, packed.s1 - claimed);",
     "const int n = min(round_samples + 1, packed.s1 - claimed);"),
])
def test_mutations_are_caught(rt, rng, old, new):
    """The reference comparison notices a broken cut (the <= mutation with
    a cut at tau exactly reached: empty samples, then one of optical depth
    tau_cut, the third of a ray, so that a ray's kept samples span rounds of 2)."""
    stage = Sampler(rt, np.float64, source=mutated_source("sampling.cl", old, new))
    info, t0, t1, rays = marched(rng, 60, np.float64)
    sigma = densities(rng, t0.size, np.float64)
    starts = info[info[:, 1] > 3, 0]  # rays of more than three samples: depth exactly 1 at the 3rd
    sigma[starts] = sigma[starts + 1] = 0
    sigma[starts + 2] = 1 / (t1[starts + 2] - t0[starts + 2])
    transmittance = float(np.exp(-1.0))
    uncapped, _, everything = reference_cut(info, t0, t1, sigma, transmittance, t0.size,
                                            np.float64)
    capacity = everything // 2  # capped
    rounds = (3, 2)
    out, _, density = run_cut(rt, stage, info, t0, t1, rays, sigma, transmittance, capacity,
                              rounds, rng)
    want_info, kept, _ = reference_cut(info, t0, t1, sigma, transmittance, capacity, np.float64)
    sources = out.sources.get()[:kept.size]
    same = (np.array_equal(out.packed_info.get(), want_info) and out.total.get()[0] == kept.size
            and np.array_equal(out.t_ends.get()[:kept.size], t1[kept])
            and np.array_equal([density.slot_samples.get(s, -1) for s in sources], kept)
            and density.evaluated == evaluated_in_rounds(info, uncapped[:, 1], rounds))
    assert not same


def test_a_cut_batch_renders_as_the_whole_batch(rt, rng):
    """Renderer.cut_behind on rays through an opaque ball in thin fog: the
    network sees under 70% of the marched samples, and the colours differ
    from those of every marched sample by at most the transmittance left
    behind the cut (1e-4 of a colour in [0, 1], and as much of the
    background)."""
    from host_field import HostField

    from clnerf.models.renderer import Renderer, SceneBounds
    from clnerf.stages.occupancy import OccupancyGrid

    dtype, n = np.float64, 300
    bounds = SceneBounds((-1.0, -1.0, -1.0, 1.0, 1.0, 1.0), 0.1, 10.0)
    field = HostField(rt, dtype, lambda x: np.where((x**2).sum(1) < 0.25, 200.0, 0.5),
                      lambda x: (x + 1) / 2)
    grid = OccupancyGrid(rt, dtype, bounds.aabb, 16, step_size=2 * 3 ** 0.5 / 128)
    renderer = Renderer(rt, dtype, field, bounds, 32, grid)
    origins = rng.normal(size=(n, 3))
    origins *= 3 / np.linalg.norm(origins, axis=1, keepdims=True)
    directions = rng.uniform(-0.6, 0.6, size=(n, 3)) - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    rays = (rt.to_device(origins.astype(dtype)), rt.to_device(directions.astype(dtype)))
    background = rt.to_device(np.array([0.2, 0.9, 0.4], dtype))

    whole = renderer.march(*rays, seed=3, step=1, jitter=True, slot=0)
    want = renderer.render(whole, background)[0].get()
    batch = renderer.march(*rays, seed=3, step=1, jitter=True, slot=1)
    renderer.cut_behind(batch, 1e-4, renderer.evaluated_slots(batch))
    got = renderer.render(batch, background)[0].get()
    kept = int(batch.kept.result()[0])
    assert batch.marched == renderer.evaluated_slots(whole)
    assert batch.slots == batch.marched and kept < 0.7 * batch.marched, (kept, batch.marched)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-4)
    assert np.abs(got - want).max() > 0  # the cut left something out

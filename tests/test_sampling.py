"""kernels/sampling.cl against clnerf.oracle.reference: packing scan, stratified
samples (with and without jitter), sample points; and the Philox generator.

Tolerances: float64 to 1e-10 (relative to the largest t or coordinate).
float32: an edge t_near + (k + offset) (t_far - t_near) / n takes four
roundings of numbers no larger than max |t| (8 eps allowed, relative to
max |t|); a position (o + d t - centre) * scale takes five roundings of
numbers bounded by |o| + |t| (16 eps allowed, relative to that bound times the
scale).
"""

import numpy as np
import pytest
import torch
from mutation import mutated_source
from stats import uniform_chi2_pvalue

from clnerf.oracle import reference as ref
from clnerf.stages.sampling import SCAN_GROUP, PackedSamples, Sampler

EPS32 = 2.0**-23
BOX = (-2.0, -1.0, -0.5, 2.0, 3.0, 1.5)


def random_intervals(rng, n_rays, dtype, miss_fraction=0.3):
    """t_near, t_far [R] with about miss_fraction empty (t_near == t_far)."""
    t_near = rng.uniform(0.1, 3, n_rays)
    t_far = t_near + rng.uniform(0.5, 4, n_rays)
    miss = rng.uniform(size=n_rays) < miss_fraction
    t_far[miss] = t_near[miss]
    return t_near.astype(dtype), t_far.astype(dtype)


def device_samples(rt, stage, t_near, t_far, n_samples, **options):
    """Run Sampler.stratified; returns host copies (packed_info, t_starts,
    t_ends, ray_indices), each cut to the total S."""
    samples = stage.stratified(rt.to_device(t_near), rt.to_device(t_far), n_samples,
                               **options)
    total = int(samples.total.get()[0])
    return (samples.packed_info.get(), samples.t_starts.get()[:total],
            samples.t_ends.get()[:total], samples.ray_indices.get()[:total])


def reference_samples(t_near, t_far, n_samples, offsets, disparity=False):
    return [a.numpy() for a in ref.stratified_samples(
        torch.from_numpy(t_near).double(), torch.from_numpy(t_far).double(),
        n_samples, offsets, disparity)]


def assert_samples_match(got, want, dtype):
    packed_info, t_starts, t_ends, ray_indices = got
    want_info, want_starts, want_ends, want_rays = want
    np.testing.assert_array_equal(packed_info, want_info)
    np.testing.assert_array_equal(ray_indices, want_rays)
    scale = max(np.abs(want_ends).max(initial=0), 1)
    atol = (1e-10 if dtype == np.float64 else 8 * EPS32) * scale
    np.testing.assert_allclose(t_starts, want_starts, rtol=0, atol=atol)
    np.testing.assert_allclose(t_ends, want_ends, rtol=0, atol=atol)


# -- Philox4x32-10 --------------------------------------------------------------

RANDOM123_KNOWN_ANSWERS = [  # Random123 kat_vectors: counter, key, result
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0),
     (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
]


@pytest.mark.parametrize("counter,key,want", RANDOM123_KNOWN_ANSWERS)
def test_reference_philox_known_answers(counter, key, want):
    """The torch Philox matches Random123; the kernels match the torch Philox
    bit for bit (jitter and pixel-pick tests), so they match Random123 too."""
    got = ref.philox4x32_10(torch.tensor(counter, dtype=torch.int64), key)
    assert tuple(int(w) for w in got) == want


# -- packing scan -----------------------------------------------------------------


@pytest.mark.parametrize("n_rays", [1, SCAN_GROUP - 1, SCAN_GROUP, SCAN_GROUP + 1, 1000,
                                    SCAN_GROUP**2 * 2 + 77])
def test_pack_is_an_exclusive_scan(rt, rng, n_rays):
    """Sizes around one work-group, and enough blocks that the block scan
    walks several chunks; a third of the counts are 0."""
    counts = rng.integers(0, 40, n_rays) * (rng.uniform(size=n_rays) > 0.33)
    packed_info = rt.to_device(np.stack([np.full(n_rays, -1), counts], 1).astype(np.int32))
    total = rt.empty(1, np.int32)
    Sampler(rt, np.float32).pack(packed_info, total)
    np.testing.assert_array_equal(packed_info.get()[:, 0], np.cumsum(counts) - counts)
    np.testing.assert_array_equal(packed_info.get()[:, 1], counts)
    assert total.get()[0] == counts.sum()


# -- stratified samples ---------------------------------------------------------------


@pytest.mark.parametrize("n_rays,n_samples", [(1, 1), (37, 7), (130, 64)])
def test_midpoint_grid_matches_reference(rt, dtype, rng, n_rays, n_samples):
    t_near, t_far = random_intervals(rng, n_rays, dtype)
    got = device_samples(rt, Sampler(rt, dtype), t_near, t_far, n_samples, jitter=False)
    want = reference_samples(t_near, t_far, n_samples,
                             torch.zeros(n_rays, n_samples + 1))
    assert_samples_match(got, want, dtype)


@pytest.mark.parametrize("n_rays,n_samples", [(37, 7), (130, 64)])
def test_jittered_samples_match_reference(rt, dtype, rng, n_rays, n_samples):
    """The kernel draws exactly the reference's Philox jitter."""
    t_near, t_far = random_intervals(rng, n_rays, dtype)
    seed, step = 2**35 + 11, 77
    got = device_samples(rt, Sampler(rt, dtype), t_near, t_far, n_samples,
                         seed=seed, step=step)
    offsets = ref.sample_edge_offsets(n_rays, n_samples, seed, step)
    assert_samples_match(got, reference_samples(t_near, t_far, n_samples, offsets), dtype)


@pytest.mark.parametrize("jitter", [False, True])
def test_contracted_scene_samples_are_uniform_in_disparity(rt, dtype, rng, jitter):
    """Built for a scene contraction, the strata are uniform in 1 / t: far
    samples long, near ones short, over rays to t = 1e3."""
    n_rays, n_samples = 50, 32
    t_near, _ = random_intervals(rng, n_rays, dtype, miss_fraction=0.2)
    t_far = np.where(np.arange(n_rays) % 5 == 0, t_near, 1e3).astype(dtype)
    got = device_samples(rt, Sampler(rt, dtype, contraction=True), t_near, t_far, n_samples,
                         seed=9, step=4, jitter=jitter)
    offsets = (ref.sample_edge_offsets(n_rays, n_samples, 9, 4) if jitter
               else torch.zeros(n_rays, n_samples + 1))
    want = reference_samples(t_near, t_far, n_samples, offsets, disparity=True)
    packed_info, t_starts, t_ends, ray_indices = got
    np.testing.assert_array_equal(packed_info, want[0])
    np.testing.assert_array_equal(ray_indices, want[3])
    # edge t = 1 / ((1 - s) / near + s / far): the roundings of s = (k + offset) / n
    # (2 eps relative) reach t multiplied by dt/ds s / t = t (1/near - 1/far) s < t / near,
    # the rest add a few eps: |error| <= 4 eps (1 + t / near) t
    eps = 1e-15 if dtype == np.float64 else EPS32
    for got_t, want_t in ((t_starts, want[1]), (t_ends, want[2])):
        near = t_near[ray_indices].astype(np.float64)
        bound = 4 * eps * (1 + want_t / near) * want_t
        assert (np.abs(got_t - want_t) <= bound).all(), np.max(np.abs(got_t - want_t) / bound)
    lengths = t_ends - t_starts
    assert lengths.max() > 100 * lengths.min()


def test_all_rays_missing_give_no_samples(rt, dtype):
    t = np.linspace(1, 2, 21).astype(dtype)
    packed_info, t_starts, _, _ = device_samples(rt, Sampler(rt, dtype), t, t, 8)
    assert len(t_starts) == 0 and not packed_info.any()


def test_jitter_is_deterministic_per_seed_and_step(rt):
    stage = Sampler(rt, np.float32)
    t_near, t_far = np.zeros(50, np.float32), np.full(50, 4, np.float32)

    def starts(seed, step):
        return device_samples(rt, stage, t_near, t_far, 16, seed=seed, step=step)[1]

    first = starts(seed=3, step=5)
    np.testing.assert_array_equal(starts(seed=3, step=5), first)
    inner = np.arange(first.size) % 16 != 0  # edge 0 is t_near, never jittered
    assert np.mean(starts(seed=3, step=6)[inner] != first[inner]) > 0.99
    assert np.mean(starts(seed=4, step=5)[inner] != first[inner]) > 0.99


def test_jitter_is_uniform_within_each_stratum(rt, dtype):
    """Stratum width 1: inner edge k is uniform in [k - 1/2, k + 1/2), the
    intervals tile [t_near, t_far] and each midpoint stays in its stratum."""
    n_rays, n_samples = 4000, 8
    t_near, t_far = np.zeros(n_rays, dtype), np.full(n_rays, n_samples, dtype)
    _, t_starts, t_ends, _ = device_samples(rt, Sampler(rt, dtype), t_near, t_far,
                                            n_samples, seed=9, step=1)
    starts, ends = t_starts.reshape(n_rays, n_samples), t_ends.reshape(n_rays, n_samples)
    np.testing.assert_array_equal(starts[:, 1:], ends[:, :-1])
    assert (starts[:, 0] == 0).all() and (ends[:, -1] == n_samples).all()
    middle = (starts + ends) / 2
    assert ((middle >= np.arange(n_samples)) & (middle <= np.arange(1, n_samples + 1))).all()
    for k in range(1, n_samples):
        offset = starts[:, k] - (k - 0.5)
        assert offset.min() >= 0 and offset.max() < 1
        counts = np.histogram(offset, bins=20, range=(0, 1))[0]
        assert uniform_chi2_pvalue(counts) > 1e-3, f"edge {k}"


def test_preallocated_output_is_reused(rt, rng):
    stage = Sampler(rt, np.float32)
    t_near, t_far = random_intervals(rng, 40, np.float32)
    out = PackedSamples.empty(rt, 40, 40 * 5, np.float32)
    samples = stage.stratified(rt.to_device(t_near), rt.to_device(t_far), 5, out=out)
    assert samples is out
    with pytest.raises(ValueError, match="capacity"):
        stage.stratified(rt.to_device(t_near), rt.to_device(t_far), 6, out=out)


# -- sample points ---------------------------------------------------------------------


@pytest.mark.parametrize("aabb", [None, BOX])
def test_points_match_reference(rt, dtype, rng, aabb):
    n_rays, n_samples = 29, 5
    stage = Sampler(rt, dtype)
    t_near, t_far = random_intervals(rng, n_rays, dtype)
    origins = (rng.normal(size=(n_rays, 3)) * 2).astype(dtype)
    directions = rng.normal(size=(n_rays, 3))
    directions = (directions / np.linalg.norm(directions, axis=1, keepdims=True)).astype(dtype)
    samples = stage.stratified(rt.to_device(t_near), rt.to_device(t_far), n_samples,
                               seed=1, step=2)
    positions, sample_directions = stage.points(samples, rt.to_device(origins),
                                                rt.to_device(directions), aabb)
    total = int(samples.total.get()[0])
    host = [torch.from_numpy(a.get()[:total]).double()
            for a in (samples.t_starts, samples.t_ends)]
    want_x, want_d = ref.sample_points(*host, torch.from_numpy(samples.ray_indices.get()[:total]),
                                       torch.from_numpy(origins).double(),
                                       torch.from_numpy(directions).double(), aabb)
    # positions, sample_directions: real [NB, 3, 16] -> [capacity padded, 3]
    got_x = positions.get().transpose(0, 2, 1).reshape(-1, 3)
    got_d = sample_directions.get().transpose(0, 2, 1).reshape(-1, 3)
    assert got_x.shape[0] == -(-n_rays * n_samples // 16) * 16
    bound = np.abs(origins).max() + t_far.max()
    scale = 1 if aabb is None else 2 / min(np.subtract(BOX[3:], BOX[:3]))
    atol = (1e-10 if dtype == np.float64 else 16 * EPS32) * bound * scale
    np.testing.assert_allclose(got_x[:total], want_x.numpy(), rtol=0, atol=atol)
    np.testing.assert_array_equal(got_d[:total], want_d.numpy())
    assert not got_x[total:].any() and not got_d[total:].any()


# -- mutations ------------------------------------------------------------------------


def pack_matches(rt, stage, rng) -> bool:
    counts = rng.integers(0, 9, SCAN_GROUP * 3 + 5)
    packed_info = rt.to_device(np.stack([counts, counts], 1).astype(np.int32))
    total = rt.empty(1, np.int32)
    stage.pack(packed_info, total)
    return (np.array_equal(packed_info.get()[:, 0], np.cumsum(counts) - counts)
            and total.get()[0] == counts.sum())


def jitter_matches(rt, stage, rng) -> bool:
    t_near, t_far = random_intervals(rng, 50, np.float64)
    got = device_samples(rt, stage, t_near, t_far, 6, seed=5, step=6)
    offsets = ref.sample_edge_offsets(50, 6, 5, 6)
    want = reference_samples(t_near, t_far, 6, offsets)
    return all(np.allclose(a, b) for a, b in zip(got, want))


def points_match(rt, stage, rng) -> bool:
    t_near, t_far = random_intervals(rng, 50, np.float64)
    origins = rng.normal(size=(50, 3))
    samples = stage.stratified(rt.to_device(t_near), rt.to_device(t_far), 6, jitter=False)
    positions, _ = stage.points(samples, rt.to_device(origins), rt.to_device(origins))
    total = int(samples.total.get()[0])
    host = [torch.from_numpy(a.get()[:total])
            for a in (samples.t_starts, samples.t_ends, samples.ray_indices)]
    want_x, _ = ref.sample_points(*host, torch.from_numpy(origins), torch.from_numpy(origins))
    got_x = positions.get().transpose(0, 2, 1).reshape(-1, 3)[:total]
    return np.allclose(got_x, want_x.numpy())


@pytest.mark.parametrize("old,new,matches", [
    ("block_starts[get_group_id(0)] + inclusive", "inclusive", pack_matches),  # offset lost
    ("((real)k + offset)", "((real)k - offset)", jitter_matches),             # jitter mirrored
    ("positions[BLOCKED_INDEX(s, 1, 3)] = x.y",
     "positions[BLOCKED_INDEX(s, 1, 3)] = x.z", points_match),                 # wrong component
])
def test_mutations_are_caught(rt, rng, old, new, matches):
    assert matches(rt, Sampler(rt, np.float64), rng)
    assert not matches(rt, Sampler(rt, np.float64, mutated_source("sampling.cl", old, new)), rng)

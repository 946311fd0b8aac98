"""kernels/occupancy.cl and the ray marcher of kernels/sampling.cl against
numpy references that repeat their arithmetic; the renderer's grid path.

Tolerances: the marcher runs without fma contraction, so the numpy reference,
doing the same IEEE operations in the same precision, gives the same t values
and cells bit for bit: packed layouts and t values must match exactly. The
grid's jittered points take three roundings ((i + u) w - 1, possibly fused):
densities of a smooth field at them match to 1e-12 (float64) or 1e-5
(float32) relative, and bits are compared where the density is not within
that of the threshold.
"""


import numpy as np
import pytest
import torch
from host_field import HostField
from mutation import mutated_source

from clnerf.data import load_dataset
from clnerf.models.renderer import Renderer, SceneBounds
from clnerf.oracle import reference as ref
from clnerf.run.step import TrainConfig, Trainer
from clnerf.stages.blocked import from_blocked
from clnerf.stages.occupancy import OCCUPANCY_BLOCK, OccupancyGrid, pack_bits
from clnerf.stages.rays import Rays
from clnerf.stages.sampling import FAR_STEPS_PER_CELL, PackedSamples, Sampler

PHILOX_STREAM_MARCH_JITTER = 3  # kernels/common.h
PHILOX_STREAM_OCCUPANCY = 4
BOX = (-1.5, -1.0, -0.5, 1.5, 1.0, 1.5)  # not a cube: axes cannot be swapped unnoticed
CUBE = (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5)


def blob(x):
    """A smooth density with values on both sides of any threshold."""
    return 40 * np.exp(-4 * ((x - [0.2, -0.1, 0.3]) ** 2).sum(1))


def expected_words(occupied):
    """Bit c % 32 of word c / 32 set for every occupied cell c (bool [n])."""
    words = np.zeros(-(-occupied.size // 32), np.uint32)
    for c in np.flatnonzero(occupied):
        words[c // 32] |= np.uint32(1 << (c % 32))
    return words


def unpack_bits(words, n):
    return np.unpackbits(words.astype("<u4").view(np.uint8), bitorder="little")[:n] == 1


def expected_blocks(occupied, resolution):
    """The coarse level: block (I, J, K) occupied iff a cell (i, j, k) with
    (i, j, k) // 8 = (I, J, K) is. Returns bool [B^3] in the flat order."""
    blocks = -(-resolution // OCCUPANCY_BLOCK)
    padded = np.zeros((blocks * OCCUPANCY_BLOCK,) * 3, bool)
    padded[:resolution, :resolution, :resolution] = occupied.reshape((resolution,) * 3)
    shape = (blocks, OCCUPANCY_BLOCK) * 3
    return padded.reshape(shape).any(axis=(1, 3, 5)).reshape(-1)


# -- the grid update ---------------------------------------------------------------


def cell_draws(n_cells, seed, update):
    """Philox words [G^3, 4] of every cell of update ``update`` (occupancy.cl's counter)."""
    counter = ref.philox_counter(torch.arange(n_cells), 0, update, PHILOX_STREAM_OCCUPANCY)
    return ref.philox4x32_10(counter, ref.philox_key(seed)).numpy()


class ReferenceGrid:
    """The update of clnerf.stages.occupancy in numpy, in the grid's precision."""

    def __init__(self, grid: OccupancyGrid):
        self.g, self.real = grid, grid.dtype.type
        self.density = np.zeros(grid.n_cells, grid.dtype)
        self.occupied = np.ones(grid.n_cells, bool)
        self.updates = 0

    def update(self, sigma):
        g, real, n = self.g, self.real, self.g.n_cells
        bits = cell_draws(n, g.seed, self.updates)
        uniform = ref.philox_uniform(torch.from_numpy(bits)).numpy().astype(g.dtype)
        picked = (self.updates < g.warmup_updates) | self.occupied | (
            uniform[:, 0] < real(g.fraction))
        c = np.arange(n)
        G = g.resolution
        coords = np.stack([c // (G * G), c // G % G, c % G], 1).astype(g.dtype)
        x = (coords[picked] + uniform[picked, 1:]) * real(2 / G) - real(1)
        self.density[picked] = np.maximum(self.density[picked] * real(g.decay),
                                          sigma(x.astype(np.float64)).astype(g.dtype))
        self.threshold = min(self.density.astype(np.float64).mean(), g.density_threshold)
        self.occupied = self.density > self.threshold
        self.updates += 1
        return picked.sum()


def assert_grid_matches(grid, want, dtype):
    tol = 1e-12 if dtype == np.float64 else 1e-5
    np.testing.assert_allclose(grid.density.get(), want.density, rtol=tol, atol=0)
    assert grid.threshold.get()[0] == pytest.approx(want.threshold, rel=tol)
    got = unpack_bits(grid.bitfield.get(), grid.n_cells)
    clear = np.abs(want.density - want.threshold) > 2 * tol * want.threshold
    np.testing.assert_array_equal(got[clear], want.occupied[clear])
    assert not unpack_bits(grid.bitfield.get(), grid.bitfield.shape[0] * 32)[grid.n_cells:].any()


@pytest.mark.parametrize("resolution,scale", [(10, 1.0), (16, 0.02)])
def test_updates_match_reference(rt, dtype, resolution, scale):
    """Two warm-up updates of every cell, then partial ones (occupied cells
    and a quarter of the rest), in chunks that do not divide the picks.
    scale 1: the threshold is density_threshold; scale 0.02: the mean."""
    def sigma(x):
        return scale * blob(x)

    grid = OccupancyGrid(rt, dtype, CUBE, resolution, warmup_updates=2, chunk=100, seed=7)
    field, want = HostField(rt, dtype, sigma), ReferenceGrid(grid)
    for _ in range(5):
        evaluated = field.evaluated
        picked = want.update(sigma)
        grid.update(field)
        assert field.evaluated - evaluated == picked
        assert_grid_matches(grid, want, dtype)
    assert picked < grid.n_cells  # the later updates were partial
    mean_rules = want.density.mean() < grid.density_threshold
    assert mean_rules == (scale < 1)


def test_bitfield_packs_cells_in_order(rt):
    """One cell in three occupied, G^3 = 1000 not a multiple of 32 (a partial
    last word); occupied_fraction counts the bits."""
    resolution = 10
    grid = OccupancyGrid(rt, np.float64, CUBE, resolution, warmup_updates=1)

    def every_third_cell(x):
        i, j, k = np.floor((x + 1) * resolution / 2).astype(int).T
        return np.where(((i * resolution + j) * resolution + k) % 3 == 0, 100.0, 0.0)

    grid.update(HostField(rt, np.float64, every_third_cell))
    occupied = np.arange(grid.n_cells) % 3 == 0
    np.testing.assert_array_equal(grid.bitfield.get(), expected_words(occupied))
    assert grid.occupied_fraction() == occupied.mean()


@pytest.mark.parametrize("resolution", [16, 20])
def test_blocks_are_occupied_when_a_cell_is(rt, rng, resolution):
    """The coarse level of a sparse grid; G = 20 leaves partial blocks."""
    grid = OccupancyGrid(rt, np.float32, CUBE, resolution)
    occupied = rng.uniform(size=resolution**3) < 0.002
    grid.set_occupancy(occupied)
    want = expected_blocks(occupied, resolution)
    assert 0 < want.mean() < 1
    np.testing.assert_array_equal(grid.block_bitfield.get(), expected_words(want))


def expected_box(occupied, resolution):
    """The occupied box: (first i, j, k, end i, j, k) of the occupied cells,
    (G, G, G, 0, 0, 0) when none is."""
    cells = np.argwhere(np.asarray(occupied).reshape((resolution,) * 3))
    if not len(cells):
        return [resolution] * 3 + [0] * 3
    return list(cells.min(0)) + list(cells.max(0) + 1)


@pytest.mark.parametrize("resolution,case", [
    (16, "sparse"), (20, "sparse"), (36, "sparse"),  # 36^3 / 32: words span rows
    (7, "one"), (33, "corners"), (10, "empty"), (12, "full")])
def test_occupied_box_holds_the_occupied_cells(rt, rng, resolution, case):
    """The box of the occupied cells, per axis, whatever the occupancy; a
    load_state rebuilds it too."""
    grid = OccupancyGrid(rt, np.float32, CUBE, resolution)
    cells = np.zeros((resolution,) * 3, bool)
    if case == "sparse":
        cells = rng.uniform(size=cells.shape) < 0.001
        cells[tuple(rng.integers(0, resolution, 3))] = True
    elif case == "one":
        cells[3, 0, 6] = True
    elif case == "corners":
        cells[0, resolution - 1, 4] = cells[resolution - 1, 2, 0] = True
    elif case == "full":
        cells[:] = True
    grid.set_occupancy(cells)
    np.testing.assert_array_equal(grid.occupied_box.get(), expected_box(cells, resolution))
    other = rng.uniform(size=cells.shape) < 0.01
    grid.load_state(grid.density.get(), pack_bits(other.reshape(-1)), 3)
    np.testing.assert_array_equal(grid.occupied_box.get(), expected_box(other, resolution))


def test_all_occupied_before_the_first_update(rt):
    grid = OccupancyGrid(rt, np.float32, CUBE, 10)
    np.testing.assert_array_equal(grid.bitfield.get(), expected_words(np.ones(1000, bool)))
    np.testing.assert_array_equal(grid.block_bitfield.get(), expected_words(np.ones(8, bool)))
    np.testing.assert_array_equal(grid.occupied_box.get(), [0, 0, 0, 10, 10, 10])
    assert grid.occupied_fraction() == 1


def test_grid_of_a_sphere_holds_its_cells(rt, dtype):
    """Density 100 inside a sphere of radius 0.6, 0 outside: every cell wholly
    inside is occupied, every cell wholly outside is empty."""
    resolution, radius = 32, 0.6
    grid = OccupancyGrid(rt, dtype, CUBE, resolution, warmup_updates=1)
    field = HostField(rt, dtype, lambda x: np.where((x**2).sum(1) < radius**2, 100.0, 0.0))
    for _ in range(3):
        grid.update(field)
    # per cell: distances from the centre of its nearest and farthest points
    edges = np.linspace(-1, 1, resolution + 1)
    lo, hi = edges[:-1], edges[1:]
    nearest = np.where(lo > 0, lo, np.where(hi < 0, hi, 0)) ** 2
    farthest = np.maximum(lo**2, hi**2)
    near = nearest[:, None, None] + nearest[None, :, None] + nearest[None, None, :]
    far = farthest[:, None, None] + farthest[None, :, None] + farthest[None, None, :]
    occupied = unpack_bits(grid.bitfield.get(), grid.n_cells).reshape((resolution,) * 3)
    assert occupied[far.reshape(occupied.shape) < radius**2].all()
    assert not occupied[near.reshape(occupied.shape) > radius**2].any()
    box = grid.occupied_box.get()
    np.testing.assert_array_equal(box, expected_box(occupied, resolution))
    assert 0 < box[0] < box[3] < resolution  # the sphere's cells, not the grid's


# -- the marcher -----------------------------------------------------------------------


def random_rays(rng, n_rays, dtype, aabb=BOX):
    """A quarter of the rays start inside the box, a quarter miss it, the rest
    come in from outside; unit directions."""
    lo, hi = np.asarray(aabb[:3]), np.asarray(aabb[3:])
    origins = rng.normal(size=(n_rays, 3))
    origins *= 5 / np.linalg.norm(origins, axis=1, keepdims=True)
    targets = rng.uniform(lo, hi, (n_rays, 3))
    inside = np.arange(n_rays) % 4 == 0
    origins[inside] = rng.uniform(lo, hi, (inside.sum(), 3))
    directions = targets - origins
    missing = np.arange(n_rays) % 4 == 1
    directions[missing] = np.cross(origins[missing], rng.normal(size=(missing.sum(), 3)))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return origins.astype(dtype), directions.astype(dtype)


def march_offsets(n_rays, seed, step):
    """Jitter u in [0, 1) of each ray's start (sampling.cl's counter)."""
    counter = ref.philox_counter(torch.arange(n_rays), 0, step, PHILOX_STREAM_MARCH_JITTER)
    bits = ref.philox4x32_10(counter, ref.philox_key(seed))
    return ref.philox_uniform(bits[:, 0]).numpy()


def reference_march(origins, directions, t_near, t_far, occupied, aabb, resolution,
                    step_size, max_samples, offsets):
    """Every candidate k tested, in the kernels' precision and operation order.
    Returns (packed_info [R, 2], t_starts, t_ends, ray_indices)."""
    dtype = origins.dtype
    real = dtype.type
    lo, hi = np.asarray(aabb[:3], float), np.asarray(aabb[3:], float)
    box_min, cells_per_unit = lo.astype(dtype), (resolution / (hi - lo)).astype(dtype)
    step = real(step_size)
    t0 = t_near + offsets.astype(dtype) * step
    n_candidates = int(np.max((t_far - t0) / step, initial=0)) + 2
    k = np.arange(n_candidates + 1).astype(dtype)
    edges = t0[:, None] + k[None, :] * step  # edge k starts candidate k
    t_start, t_end = edges[:, :-1], edges[:, 1:]
    taken = t_end <= t_far[:, None]
    p = origins[:, None] + directions[:, None] * ((t_start + t_end) * real(0.5))[..., None]
    cell = np.clip(np.floor((p - box_min) * cells_per_unit), 0, resolution - 1).astype(int)
    index = (cell[..., 0] * resolution + cell[..., 1]) * resolution + cell[..., 2]
    keep = taken & occupied[index]
    keep &= np.cumsum(keep, 1) <= max_samples
    counts = keep.sum(1)
    packed_info = np.stack([np.cumsum(counts) - counts, counts], 1)
    ray_indices = np.broadcast_to(np.arange(len(origins))[:, None], keep.shape)[keep]
    return packed_info, t_start[keep], t_end[keep], ray_indices


def device_march(rt, sampler, origins, directions, grid, step_size, max_samples=1024,
                 out=None, clip_box=None, **options):
    """Clip (to the grid's box unless clip_box is given) and march on the
    device; host copies (t_near, t_far) and (packed_info, t_starts, t_ends,
    ray_indices), cut to the total."""
    o, d = rt.to_device(origins), rt.to_device(directions)
    t_near, t_far = Rays(rt, origins.dtype).clip_to_box(o, d, clip_box or grid.aabb, 0.0, 20.0)
    samples = sampler.march(o, d, t_near, t_far, grid, step_size, max_samples,
                            out=out, **options)
    total = int(samples.total.get()[0])
    return (t_near.get(), t_far.get()), (
        samples.packed_info.get(), samples.t_starts.get()[:total],
        samples.t_ends.get()[:total], samples.ray_indices.get()[:total])


def grid_with(rt, dtype, occupied, resolution, aabb=BOX):
    """An OccupancyGrid whose bitfield marks the cells occupied (bool [G^3])."""
    grid = OccupancyGrid(rt, dtype, aabb, resolution)
    grid.set_occupancy(occupied)
    return grid


def clustered_occupancy(rng, resolution, block_fraction=0.3, cell_fraction=0.3):
    """Cells occupied with probability cell_fraction inside a random
    block_fraction of the coarse blocks, so that the march meets empty blocks,
    empty cells of occupied blocks and occupied cells."""
    blocks = rng.uniform(size=(-(-resolution // OCCUPANCY_BLOCK),) * 3) < block_fraction
    block_of_cell = np.repeat(np.repeat(np.repeat(blocks, OCCUPANCY_BLOCK, 0), OCCUPANCY_BLOCK, 1),
                              OCCUPANCY_BLOCK, 2)[:resolution, :resolution, :resolution]
    cells = rng.uniform(size=(resolution,) * 3) < cell_fraction
    return (block_of_cell & cells).reshape(-1)


def assert_same_samples(got, want):
    for name, a, b in zip(("packed_info", "t_starts", "t_ends", "ray_indices"), got, want):
        np.testing.assert_array_equal(a, b, err_msg=name)


@pytest.mark.parametrize("jitter", [False, True])
@pytest.mark.parametrize("resolution,steps_per_cell,max_samples,block_fraction", [
    (36, 4.0, 1024, 0.3),  # the usual: several steps per cell, partial blocks
    (24, 0.4, 1024, 0.5),  # steps longer than cells
    (7, 20.0, 9, 1.0),     # one block, per-ray cap
])
def test_march_matches_reference(rt, dtype, rng, jitter, resolution, steps_per_cell,
                                 max_samples, block_fraction):
    n_rays = 300
    occupied = clustered_occupancy(rng, resolution, block_fraction)
    grid = grid_with(rt, dtype, occupied, resolution)
    step_size = 2.0 / resolution / steps_per_cell  # the smallest cell side is 2 / G
    origins, directions = random_rays(rng, n_rays, dtype)
    (t_near, t_far), got = device_march(rt, Sampler(rt, dtype), origins, directions, grid,
                                        step_size, max_samples, jitter=jitter, seed=3,
                                        step=11)
    offsets = march_offsets(n_rays, 3, 11) if jitter else np.zeros(n_rays)
    want = reference_march(origins, directions, t_near, t_far, occupied, BOX, resolution,
                           step_size, max_samples, offsets)
    assert_same_samples(got, want)
    counts = got[0][:, 1]
    missing = np.arange(n_rays) % 4 == 1
    assert (counts[missing] == 0).all() and (counts[~missing] > 0).mean() > 0.2
    assert (counts == max_samples).any() == (max_samples < 1024)


def confined_occupancy(rng, resolution, cell_fraction):
    """Cells occupied with probability cell_fraction inside the box of cells
    [G/4, 3G/4) x [G/3, G) x [0, G/2), which reaches the grid's sides at
    y = G and z = 0; its two extreme corners occupied, so it is the
    occupied box."""
    first = np.array([resolution // 4, resolution // 3, 0])
    end = np.array([3 * resolution // 4, resolution, resolution // 2])
    cells = np.zeros((resolution,) * 3, bool)
    inner = tuple(slice(a, b) for a, b in zip(first, end))
    cells[inner] = rng.uniform(size=tuple(end - first)) < cell_fraction
    cells[tuple(first)] = cells[tuple(end - 1)] = True
    return cells.reshape(-1), list(first) + list(end)


@pytest.mark.parametrize("jitter", [False, True])
@pytest.mark.parametrize("clip_box", [None, (-3.0, -2.0, -1.5, 2.5, 2.0, 3.0)])
def test_march_clipped_to_the_occupied_box_matches_reference(rt, dtype, rng, jitter,
                                                             clip_box):
    """Occupancy confined to a box of cells: the march tests only the
    candidates near it and keeps exactly the samples of testing every
    candidate. Rays clipped to a box larger than the grid's have candidates
    beyond the grid, which the cell lookup clamps into its side cells: where
    the occupied box reaches a side, those are kept too."""
    resolution, n_rays = 24, 400
    occupied, box = confined_occupancy(rng, resolution, 0.3)
    grid = grid_with(rt, dtype, occupied, resolution)
    np.testing.assert_array_equal(grid.occupied_box.get(), box)
    step_size = 2.0 / resolution / 4
    origins, directions = random_rays(rng, n_rays, dtype)
    (t_near, t_far), got = device_march(rt, Sampler(rt, dtype), origins, directions, grid,
                                        step_size, jitter=jitter, seed=5, step=2,
                                        clip_box=clip_box)
    offsets = march_offsets(n_rays, 5, 2) if jitter else np.zeros(n_rays)
    want = reference_march(origins, directions, t_near, t_far, occupied, BOX, resolution,
                           step_size, 1024, offsets)
    assert_same_samples(got, want)
    assert (got[0][:, 1] > 0).mean() > 0.2
    if clip_box is not None:  # some samples lie beyond the grid, in clamped cells
        p = origins[got[3]] + directions[got[3]] * ((got[1] + got[2]) / 2)[:, None]
        assert ((p[:, 1] > BOX[4]) | (p[:, 2] < BOX[2])).any()


def test_march_in_an_empty_grid_gives_no_samples(rt, dtype, rng):
    grid = grid_with(rt, dtype, np.zeros(16**3, bool), 16)
    origins, directions = random_rays(rng, 100, dtype)
    _, (packed_info, t_starts, _, _) = device_march(rt, Sampler(rt, dtype), origins,
                                                    directions, grid, 0.01)
    assert len(t_starts) == 0 and not packed_info.any()


def test_march_in_a_full_grid_is_uniform_marching(rt, dtype, rng):
    """Every candidate kept: t_k = t0 + k step while t_{k+1} <= t_far, so a ray
    gets floor((t_far - t0) / step) samples (to rounding) that tile its range."""
    step_size = 0.01
    grid = OccupancyGrid(rt, dtype, BOX, 16)  # all occupied before any update
    origins, directions = random_rays(rng, 100, dtype)
    (t_near, t_far), (packed_info, t_starts, t_ends, rays) = device_march(
        rt, Sampler(rt, dtype), origins, directions, grid, step_size, seed=1, step=2)
    t0 = t_near + march_offsets(100, 1, 2).astype(dtype) * dtype.type(step_size)
    k = np.arange(len(rays)) - packed_info[rays, 0]
    np.testing.assert_array_equal(t_starts, t0[rays] + k.astype(dtype) * dtype.type(step_size))
    np.testing.assert_array_equal(t_ends[:-1][np.diff(rays) == 0], t_starts[1:][np.diff(rays) == 0])
    assert (t_ends <= t_far[rays]).all()
    expected = np.floor((t_far - t0) / step_size).clip(0)
    assert np.abs(packed_info[:, 1] - expected).max() <= 1


def test_march_stops_at_the_capacity(rt, dtype, rng):
    """Capacity C below S: the rays' samples up to slot C are those of the
    uncapped march, the ray across slot C keeps its nearest ones, later rays
    none, and total = C."""
    resolution, n_rays = 16, 40
    occupied = clustered_occupancy(rng, resolution, 0.5, 0.5)
    grid, sampler = grid_with(rt, dtype, occupied, resolution), Sampler(rt, dtype)
    origins, directions = random_rays(rng, n_rays, dtype)
    _, full = device_march(rt, sampler, origins, directions, grid, 0.02)
    capacity = int(full[0][:, 1].sum()) * 2 // 3 + 1
    out = PackedSamples.empty(rt, n_rays, capacity, dtype)
    _, (packed_info, t_starts, t_ends, rays) = device_march(rt, sampler, origins, directions,
                                                            grid, 0.02, out=out)
    assert len(t_starts) == capacity
    np.testing.assert_array_equal(packed_info[:, 0], full[0][:, 0])
    np.testing.assert_array_equal(packed_info[:, 1],
                                  np.clip(capacity - full[0][:, 0], 0, full[0][:, 1]))
    for got, want in zip((t_starts, t_ends, rays), full[1:]):
        np.testing.assert_array_equal(got, want[:capacity])


# -- rendering through the grid -------------------------------------------------------------


def cube_field(rt, dtype):
    """A smooth density, 12 prod_i cos^2(3 pi x_i / 2) in |x_i| < 1/3 and 0
    outside (world [-0.5, 0.5]^3: cell-aligned for G = 48 on CUBE), colour
    varying with position. With an opacity threshold below any density in
    its support cells, a grid of it is exact (marching loses nothing to empty
    cells) and the midpoint rule converges as step^2."""
    def sigma(x):
        inside = (np.abs(x) < 1 / 3).all(1)
        return np.where(inside, 12 * np.prod(np.cos(1.5 * np.pi * x) ** 2, 1), 0.0)

    return HostField(rt, dtype, sigma, lambda x: (x + 1) / 2)


def render(rt, renderer, origins, directions, background):
    color, opacity, _ = renderer.forward(rt.to_device(origins), rt.to_device(directions),
                                         rt.to_device(background))
    return color.get(), opacity.get()


def test_marched_rendering_converges_to_stratified(rt):
    """Compositing the marched samples approaches compositing 4096 stratified
    samples as the step shrinks, as step^2 (16x per 4x step)."""
    dtype = np.dtype(np.float64)
    rng = np.random.default_rng(5)
    field, bounds = cube_field(rt, dtype), SceneBounds(CUBE, 0.0, 20.0)
    origins, directions = random_rays(rng, 64, dtype, CUBE)
    background = np.array([1.0, 0.5, 0.0])
    want, _ = render(rt, Renderer(rt, dtype, field, bounds, 4096), origins, directions,
                     background)
    errors = []
    for steps_per_diagonal in (128, 512, 2048):
        grid = OccupancyGrid(rt, dtype, CUBE, 48, step_size=3 * 3**0.5 / steps_per_diagonal,
                             opacity_threshold=1e-9, warmup_updates=1)
        grid.update(field)
        renderer = Renderer(rt, dtype, field, bounds, 16, grid=grid)
        got, _ = render(rt, renderer, origins, directions, background)
        errors.append(np.abs(got - want).max())
    assert errors[0] > 8 * errors[1] > 64 * errors[2] and errors[2] < 1e-4, errors
    assert renderer.n_evaluated < 64 * 2048 / 4  # the empty space was left out


def test_renderer_grows_its_sample_buffers(rt):
    """n_samples = 1 slot per ray is far too few for a full grid: the batch
    is marched again into larger buffers and loses nothing."""
    dtype = np.dtype(np.float64)
    rng = np.random.default_rng(6)
    field, bounds = cube_field(rt, dtype), SceneBounds(CUBE, 0.0, 20.0)
    origins, directions = random_rays(rng, 32, dtype, CUBE)
    background = np.zeros(3)
    grid = OccupancyGrid(rt, dtype, CUBE, 48)
    small = Renderer(rt, dtype, field, bounds, 1, grid=grid)
    large = Renderer(rt, dtype, field, bounds, 1024, grid=grid)
    np.testing.assert_array_equal(render(rt, small, origins, directions, background)[0],
                                  render(rt, large, origins, directions, background)[0])
    assert small.n_evaluated == large.n_evaluated > 32 * 100


def test_training_through_the_grid_reduces_the_loss(rt):
    """The trainer's step with a grid renderer swapped in, the grid refreshed
    every 8 steps: the API the trainer calls."""
    scene = load_dataset(None, progress=False)
    bounds = SceneBounds(tuple(scene.aabb_min) + tuple(scene.aabb_max), scene.near, scene.far)
    config = TrainConfig(batch_rays=256, lr=1e-2, lr_final=1e-3, decay_steps=40,
                         model_config={"width": 32, "depth": 2, "pos_freqs": 4})
    trainer = Trainer(rt, scene.train, bounds, scene.background, config)
    grid = OccupancyGrid(rt, np.float32, bounds.aabb, 32, step_size=0.02, warmup_updates=1)
    trainer.renderer = Renderer(rt, np.float32, trainer.field, bounds, 64, grid=grid)
    losses = []
    for step in range(40):
        if step % 8 == 0:
            grid.update(trainer.field)
        trainer.step()
        losses.append(trainer.last_loss()[0])
    assert np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses


# -- mutations ------------------------------------------------------------------------


def march_matches(rt, sampler, rng, confined=False, axis_rays=False) -> bool:
    """The march against the reference, in clustered occupancy or in a
    fully occupied box of cells (rays clipped to a box beyond the grid's);
    with ``axis_rays``, directions with one or two zero components (infinite
    slab and block-face distances) and origins on cell faces along them."""
    resolution = 30
    occupied = (confined_occupancy(rng, resolution, 1.0)[0] if confined
                else clustered_occupancy(rng, resolution))
    clip_box = (-3.0, -2.0, -1.5, 2.5, 2.0, 3.0) if confined else None
    grid = grid_with(rt, np.float64, occupied, resolution)
    origins, directions = random_rays(rng, 200, np.float64)
    if axis_rays:
        lo, hi = np.asarray(BOX[:3]), np.asarray(BOX[3:])
        for axes, rows in (((0,), slice(0, None, 2)), ((1, 2), slice(1, None, 4))):
            for axis in axes:
                directions[rows, axis] = 0
                cells = rng.integers(0, resolution + 1, origins[rows].shape[0])
                origins[rows, axis] = lo[axis] + cells * (hi[axis] - lo[axis]) / resolution
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    (t_near, t_far), got = device_march(rt, sampler, origins, directions, grid, 0.02,
                                        jitter=False, clip_box=clip_box)
    want = reference_march(origins, directions, t_near, t_far, occupied, BOX, resolution,
                           0.02, 1024, np.zeros(200))
    return all(np.array_equal(a, b) for a, b in zip(got, want))


@pytest.mark.parametrize("confined", [False, True])
def test_march_of_rays_along_axes_matches_reference(rt, rng, confined):
    assert march_matches(rt, Sampler(rt, np.float64), rng, confined, axis_rays=True)


@pytest.mark.parametrize("old,new", [
    ("(real)0.5) - 1;\n    return past", "(real)0.5) + 1;\n    return past"),  # jumps too far
    ("((t_start + t_end) * (real)0.5)", "(t_start)"),      # cell of the wrong point
    ("(real)block.y, (real)block.z) + ray->ahead",
     "(real)block.x, (real)block.z) + ray->ahead"),        # wrong face of a block
])
def test_march_mutations_are_caught(rt, rng, old, new):
    assert march_matches(rt, Sampler(rt, np.float64), rng)
    broken = Sampler(rt, np.float64, mutated_source("sampling.cl", old, new))
    assert not march_matches(rt, broken, rng)


@pytest.mark.parametrize("old,new", [
    ("span.s1 + m->step", "span.s1"),                                # stops too early
    ("(real)(1 << 30)) - 1 : 0;", "(real)(1 << 30)) + 1 : 0;"),      # starts too late
    ("end.y < g ? hi.y : INFINITY", "hi.y"),                         # no clamped cells beyond
    ("first.z > 0 ? lo.z : -INFINITY", "lo.z"),                      # ... on either side
    ("(real)box[0], (real)box[1]", "(real)box[1], (real)box[0]"),  # box axes swapped
])
def test_occupied_box_mutations_are_caught(rt, rng, old, new):
    assert march_matches(rt, Sampler(rt, np.float64), rng, confined=True)
    broken = Sampler(rt, np.float64, mutated_source("sampling.cl", old, new))
    assert not march_matches(rt, broken, rng, confined=True)


def grid_update_matches(rt, source, rng) -> bool:
    grid = OccupancyGrid(rt, np.float64, CUBE, 10, warmup_updates=1, chunk=300, source=source)
    def sigma(x):
        return 0.02 * blob(x)  # the mean sets the threshold

    field, want = HostField(rt, np.float64, sigma), ReferenceGrid(grid)
    for _ in range(3):
        want.update(sigma)
        grid.update(field)
    got = unpack_bits(grid.bitfield.get(), grid.n_cells)
    return (np.allclose(grid.density.get(), want.density, rtol=1e-12, atol=0)
            and np.array_equal(got, want.occupied))


@pytest.mark.parametrize("old,new", [
    ("density[c] * decay", "density[c]"),                          # no decay
    ("word |= 1u << b;", "word |= 1u << (31 - b);"),              # bits reversed
    ("fmin(sum / (real)n_cells", "fmin(sum"),                     # sum, not mean
    ("|| occupancy_bit(bitfield, c)", ""),                        # occupied cells not refreshed
    ("philox_uniform(bits.z)", "philox_uniform(bits.y)"),         # jitter components tied
    ("to_real3(cell_coords(c, resolution))", "to_real3(cell_coords(c + 1, resolution))"),
])
def test_grid_mutations_are_caught(rt, rng, old, new):
    assert grid_update_matches(rt, None, rng)
    assert not grid_update_matches(rt, mutated_source("occupancy.cl", old, new), rng)


# ------------------------------------------------------------- contraction


def unit_box_map(aabb, dtype):
    """(centre, scale) taking the box to [-1, 1]^3, in the kernels' precision."""
    lo, hi = np.asarray(aabb[:3], float), np.asarray(aabb[3:], float)
    return ((lo + hi) / 2).astype(dtype), (2 / (hi - lo)).astype(dtype)


def field_coordinates(x, aabb, dtype):
    """sampling.cl's field_coordinates in the kernels' precision: the box to
    [-1, 1]^3, the L-inf contraction beyond it, halved."""
    real = dtype.type
    centre, scale = unit_box_map(aabb, dtype)
    y = (x - centre) * scale
    n = np.abs(y).max(-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        contracted = (real(2) - real(1) / n) * (y / n)
    return np.where(n <= 1, y, contracted) * real(0.5)


def far_step(aabb, resolution):
    """Sampler.march's world step at |y| = 1 beyond the foreground."""
    _, scale = unit_box_map(aabb, np.float64)
    return 2 * (2 / resolution / FAR_STEPS_PER_CELL) / scale.max()


def reference_contracted_march(origins, directions, t_near, t_far, occupied, aabb,
                               resolution, step_size, max_samples, offsets):
    """The contracted march ray by ray, in the kernels' precision and
    operation order. Returns (packed_info [R, 2], t_starts, t_ends, ray_indices)."""
    dtype = origins.dtype
    real = dtype.type
    step, beyond, half = real(step_size), real(far_step(aabb, resolution)), \
        real(resolution) * real(0.5)
    centre, scale = unit_box_map(aabb, dtype)

    def step_at(p):  # contracted_step at the point p
        n = np.abs((p - centre) * scale).max()
        return max(step, n * n * beyond) if n > 1 else step

    starts, ends, rays, counts = [], [], [], []
    for r in range(len(origins)):
        t, kept = t_near[r] + real(offsets[r]) * step_at(origins[r] + directions[r] * t_near[r]), 0
        while kept < max_samples:
            t_end = t + step_at(origins[r] + directions[r] * t)
            if not t_end <= t_far[r]:
                break
            p = origins[r] + directions[r] * ((t + t_end) * real(0.5))
            f = field_coordinates(p[None], aabb, dtype)[0]
            cell = np.clip(np.floor((f + real(1)) * half), 0, resolution - 1).astype(int)
            if occupied[(cell[0] * resolution + cell[1]) * resolution + cell[2]]:
                starts.append(t), ends.append(t_end), rays.append(r)
                kept += 1
            t = t_end
        counts.append(kept)
    counts = np.array(counts)
    packed_info = np.stack([np.cumsum(counts) - counts, counts], 1)
    return (packed_info, np.array(starts, dtype), np.array(ends, dtype),
            np.array(rays, np.int32))


@pytest.mark.parametrize("jitter", [False, True])
def test_contracted_march_matches_reference(rt, dtype, rng, jitter):
    """Rays from inside and outside the foreground box run to far = 1e4
    through a grid over all of (contracted) space, with steps uniform in
    contracted space beyond the box; the kept samples are those of the host
    march, bit for bit, and no ray takes more than the bound on candidates."""
    n_rays, resolution, step_size, far = 60, 24, 0.02, 1e4
    occupied = clustered_occupancy(rng, resolution, 0.5, 0.4)
    grid = grid_with(rt, dtype, occupied, resolution)
    origins, directions = random_rays(rng, n_rays, dtype)
    o, d = rt.to_device(origins), rt.to_device(directions)
    everywhere = (-np.inf,) * 3 + (np.inf,) * 3
    t_near, t_far = Rays(rt, dtype).clip_to_box(o, d, everywhere, 0.05, far)
    assert np.all(t_near.get() == dtype.type(0.05)) and np.all(t_far.get() == dtype.type(far))
    samples = Sampler(rt, dtype, contraction=True).march(
        o, d, t_near, t_far, grid, step_size, 1024, seed=5, step=2, jitter=jitter)
    total = int(samples.total.get()[0])
    got = (samples.packed_info.get(), samples.t_starts.get()[:total],
           samples.t_ends.get()[:total], samples.ray_indices.get()[:total])
    offsets = march_offsets(n_rays, 5, 2) if jitter else np.zeros(n_rays)
    want = reference_contracted_march(origins, directions, t_near.get(), t_far.get(), occupied,
                                      BOX, resolution, step_size, 1024, offsets)
    assert_same_samples(got, want)
    lengths = got[2] - got[1]
    assert lengths.max() > 1000 * lengths.min()  # far steps are long ones
    # at most: crossing the foreground (its diagonal / step), then about
    # FAR_STEPS_PER_CELL G / 4 steps to infinity (twice that for the square's diagonal)
    foreground = np.linalg.norm(np.subtract(BOX[3:], BOX[:3])) / step_size
    assert got[0][:, 1].max() <= foreground + FAR_STEPS_PER_CELL * resolution


def contracted_march_matches(rt, source, rng) -> bool:
    resolution, n_rays = 16, 40
    occupied = clustered_occupancy(rng, resolution, 0.6, 0.5)
    grid = grid_with(rt, np.float64, occupied, resolution)
    origins, directions = random_rays(rng, n_rays, np.float64)
    o, d = rt.to_device(origins), rt.to_device(directions)
    t_near, t_far = Rays(rt, np.float64).clip_to_box(o, d, (-np.inf,) * 3 + (np.inf,) * 3,
                                                     0.05, 100.0)
    samples = Sampler(rt, np.float64, source, contraction=True).march(
        o, d, t_near, t_far, grid, 0.03, 1024, jitter=False)
    total = int(samples.total.get()[0])
    got = (samples.packed_info.get(), samples.t_starts.get()[:total],
           samples.t_ends.get()[:total], samples.ray_indices.get()[:total])
    want = reference_contracted_march(origins, directions, t_near.get(), t_far.get(), occupied,
                                      BOX, resolution, 0.03, 1024, np.zeros(n_rays))
    return all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(got, want))


@pytest.mark.parametrize("old,new", [
    ("((real)2 - (real)1 / n) * (y / n)", "((real)2 - n) * (y / n)"),  # wrong contraction
    ("max_of_numbers(m->step, n * n * m->far_step)",
     "max_of_numbers(m->step, n * m->far_step)"),  # far steps
    ("grid_cell((f + (real)1) * half_cells", "grid_cell(f * half_cells"),  # cell of the wrong point
])
def test_contracted_march_mutations_are_caught(rt, rng, old, new):
    assert contracted_march_matches(rt, None, rng)
    assert not contracted_march_matches(rt, mutated_source("sampling.cl", old, new), rng)


def test_contracted_points_cover_all_of_space(rt, dtype, rng):
    """sample_points built with the contraction: the foreground box at
    [-1/2, 1/2]^3, everything beyond it inside [-1, 1]^3."""
    n = 500
    lo, hi = np.asarray(BOX[:3]), np.asarray(BOX[3:])
    inside = rng.uniform(lo, hi, (n, 3))
    away = rng.normal(size=(n, 3))
    far = away / np.linalg.norm(away, axis=1, keepdims=True) * (3 + 10.0 ** rng.uniform(0, 6, (n, 1)))
    points = np.concatenate([inside, far]).astype(dtype)
    origins = rt.to_device(points)
    directions = rt.to_device(np.tile(np.array([1.0, 0, 0], dtype), (2 * n, 1)))
    samples = PackedSamples.empty(rt, 2 * n, 2 * n, dtype)
    samples.t_starts.set(np.zeros(2 * n, dtype))
    samples.t_ends.set(np.zeros(2 * n, dtype))
    samples.ray_indices.set(np.arange(2 * n, dtype=np.int32))
    samples.total.set(np.array([2 * n], np.int32))
    positions, _ = Sampler(rt, dtype, contraction=True).points(samples, origins, directions, BOX)
    got = from_blocked(positions.get(), 2 * n)
    np.testing.assert_allclose(got, field_coordinates(points, BOX, dtype),
                               rtol=4 * np.finfo(dtype).eps, atol=4 * np.finfo(dtype).eps)
    assert np.abs(got[:n]).max() <= 0.5 and np.abs(got).max() <= 1.0
    assert (np.abs(got[n:]).max(1) > 0.5).all()

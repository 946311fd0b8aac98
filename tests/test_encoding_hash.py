"""kernels/encoding_hash.cl against clnerf.oracle.reference.hash_encode.

Tolerances. float64: forward within 1e-12 max|table|, table gradient within
1e-10 of each row's scale A_row = sum of |dy| over the (sample, corner)
pairs that land on the row.

float32, against the float64 reference at the same float32 x (eps = 2^-23):
- Forward. The kernel's p = fl(fl(fl(x + 1) 0.5) N) is off u N by at most
  N eps (one rounding of x + 1, relative eps/2 of a value <= 2, then of the
  product <= N). The feature is continuous and trilinear in p (a different
  cell choice at a boundary changes nothing beyond rounding), with
  |dy/dp_axis| <= max|t_i - t_j| <= 2 max|table|: over 3 axes 6 N eps
  max|table|. The blend adds the rounding of two weight products, eight
  products and eight sums, each relative eps to a term bounded by
  max|table| (weights sum to 1): 12 eps max|table| in all. So
  |error| <= (6 N_l + 12) eps max|table| on level l.
- Backward. Each weight is off by at most 3 N eps (three factors, each off
  by N eps in the fraction), its product with dy rounds twice more, and a
  row summing m contributions in any order (the atomic path has no fixed
  order) adds at most (m - 1) eps sum |terms|. So
  |error_row| <= (3 N_l + 2 + m_row) eps A_row.
Heavy collisions make m_row large and that bound loose; the exact-sum test
(vertex positions, integer dy) checks the collision path with no rounding
at all, in both precisions and both accumulation modes.
"""

import numpy as np
import pyopencl as cl
import pytest
import torch
from mutation import mutated_source

from clnerf.oracle import ops
from clnerf.oracle import reference as ref
from clnerf.stages.blocked import from_blocked, n_blocks, to_blocked
from clnerf.stages.encoding_hash import (
    HashEncoding,
    HashEncodingConfig,
    choose_accumulate,
)

EPS32 = 2.0**-23
ACCUMULATE = ["serial", "atomic"]
MIXED = HashEncodingConfig(n_levels=4, n_features=2, log2_table_size=10,
                           min_resolution=3, max_resolution=24)  # 2 dense, 2 hashed levels
CONFIGS = {
    "mixed": MIXED,
    "one_feature": HashEncodingConfig(n_levels=3, n_features=1, log2_table_size=9,
                                      min_resolution=4, max_resolution=40),
    "four_features": HashEncodingConfig(n_levels=2, n_features=4, log2_table_size=8,
                                        min_resolution=5, max_resolution=9),
    # F = 1 and 3 take the serial kernel's feature-by-feature adds, F = 2, 4
    # and 16 its row vectors (16: four shuffles, the widest row)
    "three_features": HashEncodingConfig(n_levels=2, n_features=3, log2_table_size=8,
                                         min_resolution=4, max_resolution=10),
    "sixteen_features": HashEncodingConfig(n_levels=2, n_features=16, log2_table_size=7,
                                           min_resolution=3, max_resolution=8),
    "one_level": HashEncodingConfig(n_levels=1, n_features=2, log2_table_size=12,
                                    min_resolution=7, max_resolution=7),
}
COLLIDING = HashEncodingConfig(n_levels=3, n_features=2, log2_table_size=4,
                               min_resolution=2, max_resolution=64)  # 16 rows a hashed level


def encoder(rt, dtype, config, accumulate="serial", source=None):
    return HashEncoding(rt, dtype, config, accumulate=accumulate, source=source)


def random_table(config, dtype, rng):
    """Entries of order 1, so that absolute errors read as relative ones."""
    return rng.uniform(-1, 1, (config.n_rows, config.n_features)).astype(dtype)


def forward(rt, stage, x, table):
    y = stage.forward(rt.to_device(to_blocked(x)), rt.to_device(table), len(x)).get()
    return from_blocked(y, len(x)), y


def backward(rt, stage, x, dy):
    return stage.backward(rt.to_device(to_blocked(x)), rt.to_device(to_blocked(dy)),
                          len(x)).get()


def reference_forward(x, table, config):
    return ref.hash_encode(torch.from_numpy(x).double(), torch.from_numpy(table).double(),
                           config).numpy()


def reference_backward(x, dy, config):
    table = torch.zeros(config.n_rows, config.n_features, dtype=torch.float64,
                        requires_grad=True)
    ref.hash_encode(torch.from_numpy(x).double(), table, config).backward(
        torch.from_numpy(dy).double())
    return table.grad.numpy()


def level_bound(config, per_level):
    """[L F] per output feature from a per-level value (list of L)."""
    return np.repeat(np.asarray(per_level, np.float64), config.n_features)


def forward_tolerance(config, dtype, table):
    scale = np.abs(table).max()
    if dtype == np.float64:
        return 1e-12 * scale
    return level_bound(config, [(6 * n + 12) * EPS32 * scale for n in config.resolutions])


def backward_tolerance(config, dtype, x, dy):
    """Per table element bound (see the module doc): [rows, F]."""
    rows, _ = ref.hash_grid_corners(torch.from_numpy(x).double(), config)
    rows = rows.numpy()  # [N, L, 8]
    dy_abs = np.abs(dy).reshape(len(x), config.n_levels, 1, config.n_features)
    scale = np.zeros((config.n_rows, config.n_features))
    np.add.at(scale, rows.reshape(-1), np.broadcast_to(
        dy_abs, rows.shape + (config.n_features,)).reshape(-1, config.n_features))
    if dtype == np.float64:
        return 1e-10 * scale
    count = np.bincount(rows.reshape(-1), minlength=config.n_rows)[:, None]
    level = np.searchsorted(config.level_offsets, np.arange(config.n_rows), "right") - 1
    resolution = np.asarray(config.resolutions)[level][:, None]
    return (3 * resolution + 2 + count) * EPS32 * scale


def positions(rng, n, dtype, spread=1.2):
    """Uniform in [-spread, spread]^3: beyond the box for spread > 1."""
    return rng.uniform(-spread, spread, (n, 3)).astype(dtype)


# -- configuration ------------------------------------------------------------------


def test_default_config_is_instant_ngp():
    config = HashEncodingConfig()
    assert config.growth_factor == pytest.approx(np.exp(np.log(128) / 15), rel=1e-15)
    assert config.resolutions[:6] == [16, 22, 30, 42, 58, 80]
    assert config.resolutions[-1] == 2048
    # (N + 1)^3 <= 2^19 exactly for N <= 79: the first five levels are dense
    assert config.hashed == [False] * 5 + [True] * 11
    assert config.level_rows[:2] == [17**3, 23**3] and config.level_rows[-1] == 2**19
    assert config.level_offsets[1] == 17**3
    assert config.n_rows == sum(config.level_rows) and config.n_outputs == 32


def test_finest_resolution_survives_rounding():
    """16 b^15 = 4095.99999999999 in floating point for N_max = 4096."""
    config = HashEncodingConfig(min_resolution=16, max_resolution=4096)
    assert config.resolutions[-1] == 4096 and config.resolutions[0] == 16


@pytest.mark.parametrize("fields,match", [
    (dict(n_levels=0), "n_levels"), (dict(n_features=0), "n_features"),
    (dict(log2_table_size=0), "log2_table_size"), (dict(log2_table_size=25), "log2_table_size"),
    (dict(min_resolution=64, max_resolution=32), "resolution"),
    (dict(n_levels=1, min_resolution=8, max_resolution=16), "one level"),
])
def test_bad_config_is_refused(fields, match):
    with pytest.raises(ValueError, match=match):
        HashEncodingConfig(**fields)


def test_init_table_is_seeded_and_small():
    config = CONFIGS["mixed"]
    table = config.init_table(7)
    assert table.shape == (config.n_rows, 2) and table.dtype == np.float32
    assert np.abs(table).max() <= 1e-4 and np.abs(table).max() > 0.9e-4
    np.testing.assert_array_equal(table, config.init_table(7))
    assert not np.array_equal(table, config.init_table(8))


def test_accumulation_choice(rt):
    is_cpu = bool(rt.device.type & cl.device_type.CPU)
    assert choose_accumulate("auto", rt.device, "float") == ("serial" if is_cpu else "atomic")
    assert choose_accumulate("serial", rt.device, "double") == "serial"
    with pytest.raises(ValueError, match="accumulate"):
        choose_accumulate("sorted", rt.device, "float")


# -- forward and backward against the reference ---------------------------------------


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("n_samples", [1, 17, 333])
def test_forward_matches_reference(rt, dtype, rng, name, n_samples):
    config = CONFIGS[name]
    x, table = positions(rng, n_samples, dtype), random_table(config, dtype, rng)
    got, blocked = forward(rt, encoder(rt, dtype, config), x, table)
    want = reference_forward(x, table, config)
    assert (np.abs(got - want) <= forward_tolerance(config, dtype, table)).all()
    assert not blocked.transpose(0, 2, 1).reshape(-1, config.n_outputs)[n_samples:].any()


@pytest.mark.parametrize("accumulate", ACCUMULATE)
@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("n_samples", [1, 45, 333])
def test_backward_matches_autograd(rt, dtype, rng, accumulate, name, n_samples):
    config = CONFIGS[name]
    x = positions(rng, n_samples, dtype)
    dy = rng.normal(size=(n_samples, config.n_outputs)).astype(dtype)
    got = backward(rt, encoder(rt, dtype, config, accumulate), x, dy)
    want = reference_backward(x, dy, config)
    assert (np.abs(got - want) <= backward_tolerance(config, dtype, x, dy)).all()


@pytest.mark.parametrize("accumulate", ACCUMULATE)
def test_backward_under_heavy_collisions(rt, dtype, rng, accumulate):
    """5000 samples on 16-row levels: every row sums ~2500 contributions."""
    x = positions(rng, 5000, dtype, spread=1.0)
    dy = rng.normal(size=(5000, COLLIDING.n_outputs)).astype(dtype)
    got = backward(rt, encoder(rt, dtype, COLLIDING, accumulate), x, dy)
    want = reference_backward(x, dy, COLLIDING)
    assert (np.abs(got - want) <= backward_tolerance(COLLIDING, dtype, x, dy)).all()


@pytest.mark.parametrize("accumulate", ACCUMULATE)
def test_colliding_sums_are_exact(rt, dtype, rng, accumulate):
    """Positions on grid vertices of every level (weights exactly 0 or 1) and
    integer dy: every sum is an exact integer whatever the order, so the
    gradient must equal the reference's exactly, collisions and all."""
    config = HashEncodingConfig(n_levels=2, n_features=2, log2_table_size=3,
                                min_resolution=4, max_resolution=8)
    vertices = rng.integers(0, 5, (3000, 3))  # u = k / 4: a vertex of N = 4 and of N = 8
    x = (vertices / 2.0 - 1.0).astype(dtype)  # exact
    dy = rng.integers(-8, 9, (3000, config.n_outputs)).astype(dtype)
    got = backward(rt, encoder(rt, dtype, config, accumulate), x, dy)
    np.testing.assert_array_equal(got, reference_backward(x, dy, config))


# -- edge positions --------------------------------------------------------------------


def vertex_rows(config, vertices):
    """Table rows of integer vertices [N, 3] on a one-level config."""
    return ref.hash_grid_rows(torch.from_numpy(vertices), config.resolutions[0],
                              config.hashed[0], config.log2_table_size).numpy()


@pytest.mark.parametrize("hashed", [False, True])
def test_vertices_read_their_row_exactly(rt, dtype, rng, hashed):
    """On cell boundaries the weights are exactly 0 and 1: the feature is the
    vertex's row, bit for bit; u = 0 and u = 1 (x = -1 and 1, the last vertex,
    reached through the last cell at fraction 1) included."""
    config = HashEncodingConfig(n_levels=1, n_features=2, log2_table_size=12 if not hashed else 5,
                                min_resolution=8, max_resolution=8)
    vertices = np.concatenate([rng.integers(0, 9, (200, 3)), [[0, 0, 0], [8, 8, 8], [0, 8, 3]]])
    x = (vertices / 4.0 - 1.0).astype(dtype)
    table = random_table(config, dtype, rng)
    got, _ = forward(rt, encoder(rt, dtype, config), x, table)
    np.testing.assert_array_equal(got, table[vertex_rows(config, vertices)])


def test_one_ulp_below_the_top(rt, dtype, rng):
    """u = 1 - ulp/2 (the largest value below 1 in the [0, 1] frame) stays in
    the last cell, at a fraction just below 1, and reads no row beyond it."""
    config = CONFIGS["mixed"]
    u_top = np.nextafter(dtype.type(1), dtype.type(0))
    x_top = 2 * u_top - 1  # exact: (x_top + 1) / 2 = u_top
    assert (x_top + 1) * dtype.type(0.5) == u_top
    x_low = np.nextafter(dtype.type(-1), dtype.type(0))  # u just above 0
    x = np.array([[x_top] * 3, [x_top, -1, 0], [x_low] * 3, [x_low, x_top, 1]], dtype=dtype)
    table = random_table(config, dtype, rng)
    got, _ = forward(rt, encoder(rt, dtype, config), x, table)
    assert (np.abs(got - reference_forward(x, table, config))
            <= forward_tolerance(config, dtype, table)).all()


def test_outside_the_box_is_clamped(rt, dtype, rng):
    """A position beyond [-1, 1] takes the value at the nearest point of the
    box; a NaN coordinate reads as -1 (the kernel never indexes out of the
    table, whatever the input)."""
    config = CONFIGS["mixed"]
    stage = encoder(rt, dtype, config)
    table = random_table(config, dtype, rng)
    outside = np.array([[1.5, -3, 0.25], [1e30, -1e30, 2], [np.inf, -np.inf, -0.5],
                        [np.nan, 0.5, np.nan]], dtype=dtype)
    clamped = np.nan_to_num(outside, nan=-1.0).clip(-1, 1)
    got, _ = forward(rt, stage, outside, table)
    want, _ = forward(rt, stage, clamped, table)
    np.testing.assert_array_equal(got, want)


# -- buffers, op, errors ---------------------------------------------------------------


def test_out_buffers_are_reused_and_overwritten(rt, rng):
    config = CONFIGS["mixed"]
    stage = encoder(rt, np.float32, config)
    x = rt.to_device(to_blocked(positions(rng, 40, np.float32)))
    table = rt.to_device(random_table(config, np.float32, rng))
    y = stage.forward(x, table, 40)
    assert stage.forward(x, table, 40, out=y) is y
    dy = rt.to_device(rng.normal(size=y.shape).astype(np.float32))
    grad = stage.backward(x, dy, 40)
    first = grad.get()
    assert stage.backward(x, dy, 40, out=grad) is grad
    np.testing.assert_array_equal(grad.get(), first)  # zeroed, not accumulated


def overwrites_every_row(rt, stage, dtype, rng) -> bool:
    """Whether a backward into a table gradient full of NaN gives the
    reference gradient, 0 exactly in the rows no sample touches."""
    config = stage.config
    x, dy = positions(rng, 50, dtype), rng.normal(size=(50, config.n_outputs)).astype(dtype)
    out = rt.to_device(np.full((config.n_rows, config.n_features), np.nan, dtype))
    got = stage.backward(rt.to_device(to_blocked(x)), rt.to_device(to_blocked(dy)), 50,
                         out=out).get()
    want = reference_backward(x.astype(np.float64), dy.astype(np.float64), config)
    assert (want == 0).any()
    return (np.array_equal(got == 0, want == 0)
            and np.allclose(got, want, rtol=0,
                            atol=np.max(backward_tolerance(config, dtype, x, dy))))


@pytest.mark.parametrize("accumulate", ACCUMULATE)
@pytest.mark.parametrize("name", ["mixed", "three_features"])  # levels start unaligned
def test_backward_overwrites_every_row_of_out(rt, dtype, rng, accumulate, name):
    """Every row of out is written (the serial kernel zeros each level's
    rows itself: one by one up to the first 16-aligned element and after
    the last, real16 rows between)."""
    config = CONFIGS[name]
    assert any(offset * config.n_features % 16 for offset in config.level_offsets[1:])
    assert overwrites_every_row(rt, encoder(rt, dtype, config, accumulate), dtype, rng)


@pytest.mark.parametrize("old,new", [
    ("e % BLOCK != 0; ++e)\n        grad_table[e] = 0;", "e % BLOCK != 0; ++e)\n        ;"),
    ("e < end; ++e)\n        grad_table[e] = 0;", "e < end; ++e)\n        ;"),
    ("rows[r] = (real16)0;", ";"),
])
def test_level_clear_mutations_are_caught(rt, rng, old, new):
    stage = encoder(rt, np.float64, CONFIGS["three_features"], "serial",
                    mutated_source("encoding_hash.cl", old, new))
    assert not overwrites_every_row(rt, stage, np.float64, rng)


def test_shapes_and_dtypes_are_checked(rt, rng):
    stage = encoder(rt, np.float32, CONFIGS["mixed"])
    x = rt.to_device(to_blocked(positions(rng, 20, np.float32)))
    with pytest.raises(ValueError, match="table"):
        stage.forward(x, rt.zeros((3, 2), np.float32), 20)
    with pytest.raises(TypeError, match="dtype"):
        stage.forward(x, rt.zeros((MIXED.n_rows, 2), np.float64), 20)
    with pytest.raises(ValueError, match="x"):
        stage.forward(x, rt.zeros((MIXED.n_rows, 2), np.float32), 40)


def test_op_gradcheck_float64(rng):
    config = HashEncodingConfig(n_levels=2, n_features=2, log2_table_size=5,
                                min_resolution=2, max_resolution=6)
    table = torch.tensor(random_table(config, np.float64, rng), requires_grad=True)
    x = torch.tensor(positions(rng, 9, np.float64))
    assert torch.autograd.gradcheck(lambda t: ops.hash_encode(x, t, config), (table,))


def test_op_follows_dtype_and_matches_reference(rng):
    config = CONFIGS["mixed"]
    table = torch.tensor(random_table(config, np.float32, rng), requires_grad=True)
    x = torch.tensor(positions(rng, 19, np.float32))
    y = ops.hash_encode(x, table, config)
    assert y.dtype == torch.float32 and y.shape == (19, config.n_outputs)
    want = reference_forward(x.numpy(), table.detach().numpy(), config)
    tolerance = forward_tolerance(config, np.dtype(np.float32), table.detach().numpy())
    assert (np.abs(y.detach().numpy() - want) <= tolerance).all()
    y.square().sum().backward()
    assert table.grad.dtype == torch.float32 and table.grad.shape == table.shape


def test_portable_gather_agrees_with_the_cpu_one(rt, rng):
    """The float32 build on an AVX-512 CPU gathers with one instruction; the
    portable form (what a GPU compiles) must give the same bits."""
    x, table = positions(rng, 300, np.float32), random_table(MIXED, np.float32, rng)
    portable = mutated_source("encoding_hash.cl",
                              "#if defined(__AVX512F__) && !defined(REAL_IS_DOUBLE)", "#if 0")
    got, _ = forward(rt, encoder(rt, np.float32, MIXED, source=portable), x, table)
    want, _ = forward(rt, encoder(rt, np.float32, MIXED), x, table)
    np.testing.assert_array_equal(got, want)


# -- gather (reusing a forward's features) ----------------------------------------------


def gathered(rt, stage, y_from, sources, count, n):
    """stage.gather on host arrays: y_from [M, L F] rows, sources int [>= n]."""
    y = stage.gather([(0, rt.to_device(to_blocked(y_from)))],
                     rt.to_device(sources.astype(np.int32)),
                     rt.to_device(np.array([count], np.int32)), n)
    return from_blocked(y.get(), n), y.get()


@pytest.mark.parametrize("name", ["mixed", "three_features", "sixteen_features"])
@pytest.mark.parametrize("count_shift", [-9, 0, 5])  # count below, at and past n
def test_gather_copies_the_source_rows(rt, dtype, rng, name, count_shift):
    """y[s] = y_from[sources[s]] for s < min(count, n), zeros after (the
    padding of a cut batch); the padding lanes of the last block are 0."""
    config = CONFIGS[name]
    stage = encoder(rt, dtype, config)
    m, n = 300, 45
    y_from = rng.normal(size=(m, config.n_outputs)).astype(dtype)
    sources = rng.integers(0, m, size=n + 20)  # entries past count are garbage
    count = n + count_shift
    got, blocked = gathered(rt, stage, y_from, sources, count, n)
    kept = min(count, n)
    np.testing.assert_array_equal(got[:kept], y_from[sources[:kept]])
    np.testing.assert_array_equal(got[kept:], 0)
    assert blocked.shape == (3, config.n_outputs, 16)
    np.testing.assert_array_equal(blocked[-1, :, n % 16:], 0)


@pytest.mark.parametrize("n_parts", [2, 4, 5, 9])  # one launch reads up to 4
def test_gather_of_parts_takes_each_samples_part_and_leaves_the_others(rt, dtype, rng,
                                                                       n_parts):
    """Sources numbered over parts of 64 slots each, the parts at firsts
    0, 64, ...: a gather from some of the parts copies the samples whose
    source lies in one of them and leaves the others as out held them; a
    gather from the rest then completes the rows."""
    stage = encoder(rt, dtype, MIXED)
    n, count = 77, 70
    parts = [rng.normal(size=(64, MIXED.n_outputs)).astype(dtype) for _ in range(n_parts)]
    device_parts = [(64 * j, rt.to_device(to_blocked(part))) for j, part in enumerate(parts)]
    sources = rng.integers(0, 64 * n_parts, size=n).astype(np.int32)
    dev_sources, dev_count = rt.to_device(sources), rt.to_device(np.array([count], np.int32))
    sentinel = np.full((n_blocks(n), MIXED.n_outputs, 16), 7, dtype)
    out = rt.to_device(sentinel)
    chosen = [j for j in range(n_parts) if j % 3 != 1]  # in order, and a gap
    stage.gather([device_parts[j] for j in reversed(chosen)], dev_sources, dev_count, n,
                 out=out)
    got = from_blocked(out.get(), n)
    mine = np.isin(sources[:count] // 64, chosen)
    rows = np.concatenate(parts)
    assert 0 < mine.sum() < count
    np.testing.assert_array_equal(got[:count][mine], rows[sources[:count][mine]])
    np.testing.assert_array_equal(got[:count][~mine], 7)  # the other parts': untouched
    np.testing.assert_array_equal(got[count:], 0)
    np.testing.assert_array_equal(out.get()[-1, :, n % 16:], 0)
    stage.gather([device_parts[j] for j in range(n_parts) if j not in chosen], dev_sources,
                 dev_count, n, out=out)
    np.testing.assert_array_equal(from_blocked(out.get(), n)[:count], rows[sources[:count]])


def test_gather_of_a_forward_is_the_forward_of_the_gathered_positions(rt, rng):
    """The features gathered from an encoding of marched positions equal,
    bit for bit, those of encoding the gathered positions."""
    stage = encoder(rt, np.float32, MIXED)
    x = positions(rng, 200, np.float32)
    table = random_table(MIXED, np.float32, rng)
    _, y_from = forward(rt, stage, x, table)
    sources = np.sort(rng.choice(200, size=77, replace=False))
    got = stage.gather([(0, rt.to_device(y_from))], rt.to_device(sources.astype(np.int32)),
                       rt.to_device(np.array([77], np.int32)), 77).get()
    np.testing.assert_array_equal(from_blocked(got, 77), forward(rt, stage, x[sources], table)[0])


def test_gather_refuses_bad_arguments(rt):
    stage = encoder(rt, np.float32, MIXED)
    y_from = rt.zeros((2, MIXED.n_outputs, 16), np.float32)
    count = rt.zeros(1, np.int32)
    with pytest.raises(ValueError, match="sources"):
        stage.gather([(0, y_from)], rt.zeros(10, np.int32), count, 20)
    with pytest.raises(ValueError, match="int32"):
        stage.gather([(0, y_from)], rt.zeros(20, np.int64), count, 20)
    with pytest.raises(TypeError, match="y_from"):
        stage.gather([(0, rt.zeros((2, MIXED.n_outputs, 16), np.float64))],
                     rt.zeros(20, np.int32), count, 20)


# -- mutations -----------------------------------------------------------------------------


def encoding_matches(rt, stage, rng, config=MIXED) -> bool:
    x = positions(rng, 37, np.float64)
    table = random_table(config, np.float64, rng)
    dy = rng.normal(size=(37, config.n_outputs))
    got, _ = forward(rt, stage, x, table)
    grad = backward(rt, stage, x, dy)
    return (np.allclose(got, reference_forward(x, table, config), rtol=0, atol=1e-12)
            and np.allclose(grad, reference_backward(x, dy, config), rtol=0, atol=1e-12))


COMMON_MUTATIONS = [
    ("(index + (uint)level_offset[level]) * N_FEATURES", "index * N_FEATURES"),  # level offset
    ("(tx ^ ty ^ tz) & TABLE_MASK", "(tx ^ ty) & TABLE_MASK"),                   # hash term
    ("weight[axis][0] = (real)1 - fraction;", "weight[axis][0] = fraction;"),    # weight
]
FEATURE_OFFSET = ("add_to_table(grad_table + row_start + f,",
                  "add_to_table(grad_table + row_start,")
GATHER_OFFSET = ("corner[f] = gather16(table + f,", "corner[f] = gather16(table,")


# The layout turns between feature-major and lane-major values (log2 F
# perfect shuffles each): once instead of twice for F = 4, and each one
# left out for F = 2.
TO_LANE_MAJOR_ONCE = ("width *= 2)\n        perfect_shuffle(v, false);",
                      "width *= 4)\n        perfect_shuffle(v, false);")
TO_FEATURE_MAJOR_ONCE = ("width *= 2)\n        perfect_shuffle(v, true);",
                         "width *= 4)\n        perfect_shuffle(v, true);")

# (accumulate, config, old, new): each path, where it runs. Feature by feature:
# the atomic backward and the serial one for F = 3, the forward for F = 3; row
# vectors: the forward (its weights spread over the rows, its sums turned
# back) and the serial backward (its values turned), F = 2 with a turn left
# out and F = 4 turned once, not twice; the forward's lanes' rows.
PATH_MUTATIONS = [
    ("atomic", "mixed", *FEATURE_OFFSET),
    ("serial", "three_features", *FEATURE_OFFSET),
    ("serial", "three_features", *GATHER_OFFSET),
    ("serial", "mixed", "to_lane_major(value[b]);", ";"),
    ("atomic", "mixed", "to_feature_major(feature);", ";"),
    ("atomic", "mixed", "to_lane_major(axis_weight[axis][side]);", ";"),
    ("serial", "four_features", *TO_LANE_MAJOR_ONCE),
    ("atomic", "four_features", *TO_LANE_MAJOR_ONCE),
    ("atomic", "four_features", *TO_FEATURE_MAJOR_ONCE),
    ("serial", "mixed", "&corners->element[b])[lane]);", "&corners->element[b])[0]);"),
]


def check_mutation_is_caught(rt, rng, accumulate, config, old, new):
    assert encoding_matches(rt, encoder(rt, np.float64, config, accumulate), rng, config)
    source = mutated_source("encoding_hash.cl", old, new)
    assert not encoding_matches(rt, encoder(rt, np.float64, config, accumulate, source), rng,
                                config)


@pytest.mark.parametrize("accumulate", ACCUMULATE)
@pytest.mark.parametrize("old,new", COMMON_MUTATIONS)
def test_mutations_are_caught(rt, rng, accumulate, old, new):
    check_mutation_is_caught(rt, rng, accumulate, MIXED, old, new)


@pytest.mark.parametrize("accumulate,name,old,new", PATH_MUTATIONS)
def test_path_mutations_are_caught(rt, rng, accumulate, name, old, new):
    check_mutation_is_caught(rt, rng, accumulate, CONFIGS[name], old, new)

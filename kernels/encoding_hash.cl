/* encoding_hash.cl: multiresolution hash encoding (Mueller et al., "Instant
 * Neural Graphics Primitives", 2022), forward and backward into the table.
 *
 * Build defines: N_LEVELS (L), N_FEATURES (F), LOG2_TABLE_SIZE (T), comma
 * lists of ints: LEVEL_RESOLUTIONS (N_l), LEVEL_OFFSETS (first table row of
 * level l, and the table's row count after the last level's), LEVEL_HASHED
 * (1 where level l is hashed); and GRAD_ATOMIC (how the backward adds into
 * the table, see there).
 *
 * A position x in [-1, 1]^3 maps to u = (x + 1) / 2, clamped to [0, 1]^3
 * (a NaN coordinate counts as 0), and on level l to p = u N_l. The cell is
 * c = min(floor(p), N_l - 1) per axis, so u = 1 lies in the last cell at
 * fraction 1, and the fraction is w = p - c in [0, 1]. Vertex v = c + b,
 * b in {0, 1}^3, is table row offset_l + index_l(v), with
 *   dense  (the (N_l + 1)^3 vertices fit in 2^T rows):
 *          index = v_x + (N_l + 1) (v_y + (N_l + 1) v_z),
 *   hashed: index = (v_x * 1 ^ v_y * 2654435761 ^ v_z * 805459861) mod 2^T,
 * products wrapping in 32 bits. Feature f of level l is the trilinear blend
 *   y[l F + f] = sum_b prod_axes (b ? w : 1 - w) table[row(c + b), f],
 * so the backward is d table[row(c + b), f] += weight_b dy[l F + f], summed
 * over every (sample, corner) that lands on a row: rows shared by hash
 * collisions (or by neighbouring samples) add up. Nothing flows into x.
 *
 * One work-item per (sample block, level): the 16 samples of a block in the
 * lanes of a real16, so that cell, weight and index arithmetic run on
 * vectors; only the table reads and adds are per lane. Rows of 16 lanes are
 * read and written through real16 pointers: buffers start at
 * CL_DEVICE_MEM_BASE_ADDR_ALIGN, at least the size of a long16, so every row
 * is aligned (PoCL calls vload16/vstore16 out of line; the pointers made the
 * forward ~25% faster).
 * x: real [NB, 3, 16]; table, grad_table: real [rows, F]; y, dy: real
 * [NB, L F, 16] (level-major features).
 */

#define N_OUTPUTS (N_LEVELS * N_FEATURES)
#define TABLE_MASK ((1u << LOG2_TABLE_SIZE) - 1u)
#define PRIME_Y 2654435761u
#define PRIME_Z 805459861u

__constant int level_resolution[N_LEVELS] = {LEVEL_RESOLUTIONS};
__constant int level_offset[N_LEVELS + 1] = {LEVEL_OFFSETS};
__constant int level_hashed[N_LEVELS] = {LEVEL_HASHED};

#define convert_real16 CLNERF_CAT(convert_, CLNERF_CAT(REAL, 16))

/* PoCL 3.0 does not inline helpers into its several work-group variants of
 * a kernel, nor unroll these short loops by itself: forcing the inlining
 * halved the forward time, the unrolling took another ~20%. */
#define INLINE inline __attribute__((always_inline))

/* The eight corners of each lane's cell on one level: the index of the
 * corner row's first table element (row F) and the trilinear weight,
 * corner b = bx + 2 by + 4 bz; and the weights' per-axis factors,
 * axis_weight[axis][side] (1 - w, w). */
typedef struct {
    uint16 element[8];
    real16 weight[8];
    real16 axis_weight[3][2];
} cell_corners;

/* Lower vertex c of the cell holding coordinate x (in [-1, 1]) on a grid of
 * `resolution` cells, and the fraction p - c in [0, 1] (see the file doc).
 * Written with ?: and conversions, which PoCL inlines, instead of
 * fmin/fmax/floor, which it calls: u >= 0, so truncating p is its floor;
 * a NaN fails both tests and gives u = 0. */
INLINE uint16 grid_cell(real16 x, int resolution, real16* fraction)
{
    const real16 t = (x + (real)1) * (real)0.5;
    const real16 u = t > (real16)0 ? (t < (real16)1 ? t : (real16)1) : (real16)0;
    const real16 p = u * (real)resolution;
    const uint16 last = (uint16)(resolution - 1), floor_p = convert_uint16(p);
    const uint16 cell = floor_p > last ? last : floor_p;
    *fraction = p - convert_real16(cell);
    return cell;
}

/* Corners of the cells of block `block`'s samples on level `level`, written
 * to *corners (an out pointer, not a returned struct: a struct return is a
 * noalias pointer whose inlining leaves llvm.experimental.noalias.scope.decl
 * calls in the code, which Oclgrind 21.10 cannot run). */
INLINE void level_corners(__global const real16* x, int block, int level,
                          cell_corners* corners)
{
    const int resolution = level_resolution[level];
    const bool hashed = level_hashed[level];
    /* Per axis, the index terms of the two vertices c and c + 1: the vertex
     * times the axis multiplier (dense strides or hash primes). */
    const uint side = (uint)resolution + 1;
    const uint multiplier[3] = {1, hashed ? PRIME_Y : side, hashed ? PRIME_Z : side * side};
    uint16 term[3][2];
    real16 weight[3][2];
#pragma unroll
    for (int axis = 0; axis < 3; ++axis) {
        real16 fraction;
        const uint16 cell = grid_cell(x[block * 3 + axis], resolution, &fraction);
        term[axis][0] = cell * multiplier[axis];
        term[axis][1] = term[axis][0] + multiplier[axis];
        weight[axis][0] = corners->axis_weight[axis][0] = (real)1 - fraction;
        weight[axis][1] = corners->axis_weight[axis][1] = fraction;
    }
#pragma unroll
    for (int b = 0; b < 8; ++b) {
        const uint16 tx = term[0][b & 1], ty = term[1][(b >> 1) & 1], tz = term[2][b >> 2];
        const uint16 index = hashed ? (tx ^ ty ^ tz) & TABLE_MASK : tx + ty + tz;
        corners->element[b] = (index + (uint)level_offset[level]) * N_FEATURES;
        corners->weight[b] = weight[0][b & 1] * weight[1][(b >> 1) & 1] * weight[2][b >> 2];
    }
}

/* For F = 2, 4, 8 or 16 a table row's F features are read and (without
 * GRAD_ATOMIC) added as one real_row vector: one load, add and store
 * instead of F. Between the [F][16] feature-major values of a block and
 * the [16][F] lane-major rows of its lanes, the two shuffles below. */
#if N_FEATURES == 2 || N_FEATURES == 4 || N_FEATURES == 8 || N_FEATURES == 16
#define ROW_VECTORS 1
typedef CLNERF_CAT(REAL, N_FEATURES) real_row;

/* v[0..F) read as one sequence of 16 F values, v[0] first, is replaced by
 * its perfect shuffle: out[2 i] = in[i], out[2 i + 1] = in[i + 8 F]. That
 * rotates the bits of a value's position (f, lane) left by one, so log2 F
 * shuffles turn feature-major [F][16] into lane-major [16][F]: lane l's row
 * is real_row l of the array. The inverse (out[i] = in[2 i], out[i + 8 F]
 * = in[2 i + 1]) rotates them right: log2 F of those turn lane-major rows
 * back into feature-major vectors. Component lists compile to one
 * vpermt2ps per output vector (and .even/.odd, the same shuffles, crash
 * Oclgrind 21.10). */
INLINE void perfect_shuffle(real16 v[N_FEATURES], const bool inverse)
{
    real16 in[N_FEATURES];
#pragma unroll
    for (int f = 0; f < N_FEATURES; ++f)
        in[f] = v[f];
#pragma unroll
    for (int j = 0; j < N_FEATURES / 2; ++j) {
        if (inverse) {
            const real16 a = in[2 * j], b = in[2 * j + 1];
            v[j] = (real16)(a.s0, a.s2, a.s4, a.s6, a.s8, a.sa, a.sc, a.se,
                            b.s0, b.s2, b.s4, b.s6, b.s8, b.sa, b.sc, b.se);
            v[j + N_FEATURES / 2] = (real16)(a.s1, a.s3, a.s5, a.s7, a.s9, a.sb, a.sd, a.sf,
                                             b.s1, b.s3, b.s5, b.s7, b.s9, b.sb, b.sd, b.sf);
        } else {
            const real16 a = in[j], b = in[j + N_FEATURES / 2];
            v[2 * j] = (real16)(a.s0, b.s0, a.s1, b.s1, a.s2, b.s2, a.s3, b.s3,
                                a.s4, b.s4, a.s5, b.s5, a.s6, b.s6, a.s7, b.s7);
            v[2 * j + 1] = (real16)(a.s8, b.s8, a.s9, b.s9, a.sa, b.sa, a.sb, b.sb,
                                    a.sc, b.sc, a.sd, b.sd, a.se, b.se, a.sf, b.sf);
        }
    }
}

/* The log2 F shuffles between feature-major [F][16] and lane-major [16][F]. */
INLINE void to_lane_major(real16 v[N_FEATURES])
{
#pragma unroll
    for (int width = 1; width < N_FEATURES; width *= 2)
        perfect_shuffle(v, false);
}

INLINE void to_feature_major(real16 v[N_FEATURES])
{
#pragma unroll
    for (int width = 1; width < N_FEATURES; width *= 2)
        perfect_shuffle(v, true);
}

/* Each corner's weight repeated over the F features of a row, lane-major
 * like the rows (lane l's weight at l F .. l F + F - 1 of the F vectors).
 * The products are corners.weight's own (the same factors in the same
 * order), formed from the six spread axis factors: spreading the eight
 * finished weights instead measured 1.03x the forward's time (75k samples,
 * T = 17, two A/B runs). */
INLINE void row_weights(const cell_corners* corners, real16 weight[8][N_FEATURES])
{
    real16 axis_weight[3][2][N_FEATURES];
#pragma unroll
    for (int axis = 0; axis < 3; ++axis)
#pragma unroll
        for (int side = 0; side < 2; ++side) {
#pragma unroll
            for (int f = 0; f < N_FEATURES; ++f)
                axis_weight[axis][side][f] = corners->axis_weight[axis][side];
            to_lane_major(axis_weight[axis][side]);
        }
#pragma unroll
    for (int b = 0; b < 8; ++b)
#pragma unroll
        for (int f = 0; f < N_FEATURES; ++f)
            weight[b][f] = axis_weight[0][b & 1][f] * axis_weight[1][(b >> 1) & 1][f] *
                           axis_weight[2][b >> 2][f];
}
#else
#define ROW_VECTORS 0
#endif

/* table[e[lane]] for the 16 lanes. On an AVX-512 CPU (PoCL compiles for the
 * host) one vgatherdps instruction: the forward took 31 ms instead of 46 ms
 * with the 16 scalar loads and inserts that LLVM makes of the portable form
 * (S = 262144, L = 16, T = 19). float64 (the checking path) keeps that form. */
#if defined(__AVX512F__) && !defined(REAL_IS_DOUBLE)
#define GATHER_INSTRUCTION 1
typedef float avx512_floats __attribute__((vector_size(64)));
typedef int avx512_ints __attribute__((vector_size(64)));
INLINE real16 gather16(__global const real* table, uint16 e)
{
    /* The builtin takes a private pointer; a global one cannot be cast to
     * it directly (the address spaces are one on a CPU). */
    return as_float16(__builtin_ia32_gathersiv16sf(
        (avx512_floats)(float16)0, (const void*)(uintptr_t)table, (avx512_ints)as_int16(e),
        (ushort)0xffff, sizeof(float)));
}
#else
#define GATHER_INSTRUCTION 0
INLINE real16 gather16(__global const real* table, uint16 e)
{
    return (real16)(table[e.s0], table[e.s1], table[e.s2], table[e.s3],
                    table[e.s4], table[e.s5], table[e.s6], table[e.s7],
                    table[e.s8], table[e.s9], table[e.sa], table[e.sb],
                    table[e.sc], table[e.sd], table[e.se], table[e.sf]);
}
#endif

/* feature[0..F) = the block's features on one level, feature-major [F][16]:
 * a feature of 16 lanes at a time, gathered. */
INLINE void gathered_features(const cell_corners* corners, __global const real* table,
                              real16 feature[N_FEATURES])
{
#pragma unroll
    for (int f = 0; f < N_FEATURES; ++f)
        feature[f] = 0;
#pragma unroll
    for (int b = 0; b < 8; ++b) {
        real16 corner[N_FEATURES];  /* corner b's features: [F][16] */
#pragma unroll
        for (int f = 0; f < N_FEATURES; ++f)
            corner[f] = gather16(table + f, corners->element[b]);
#pragma unroll
        for (int f = 0; f < N_FEATURES; ++f)
            feature[f] += corners->weight[b] * corner[f];
    }
}

#if ROW_VECTORS
/* The same from a real_row a lane and corner: the rows are weighted
 * (row_weights) and summed lane-major [16][F] as they are read, and the
 * sums turned feature-major once, instead of every corner's rows (75k
 * samples, L = 16, T = 17, alone on two cores: 5.52-6.73 against 6.49-8.00
 * ms). Each value's products and sums are the same as gathered, in the same
 * order: the same bits. */
INLINE void row_features(const cell_corners* corners, __global const real* table,
                         real16 feature[N_FEATURES])
{
    real16 weight[8][N_FEATURES];
    row_weights(corners, weight);
#pragma unroll
    for (int f = 0; f < N_FEATURES; ++f)
        feature[f] = 0;
#pragma unroll
    for (int b = 0; b < 8; ++b) {
        real16 corner[N_FEATURES];  /* corner b's rows: [16][F] */
#pragma unroll
        for (int lane = 0; lane < BLOCK; ++lane)
            ((real_row*)corner)[lane] = *(__global const real_row*)(
                table + ((const uint*)&corners->element[b])[lane]);
#pragma unroll
        for (int f = 0; f < N_FEATURES; ++f)
            feature[f] += weight[b][f] * corner[f];
    }
    to_feature_major(feature);
}
#endif

/* Global range (NB, L): work-item (block, level). Padding lanes give 0.
 * Bounded by limit (int32 [1]; common.h, "Bounded kernels"). A corner's
 * rows are read one real_row a lane where F allows (half the loads and
 * vector inserts for F = 2; 75k samples, L = 16, alone on two cores: T = 14
 * 6.98 against 7.76 ms, T = 17 13.47 against 14.02, T = 18 15.40 against
 * 15.77, where the larger tables miss the caches), except on AVX-512,
 * whose gather instruction takes a feature of 16 lanes at once. */
__kernel void hash_encode_forward(int n_samples, __global const int* restrict limit,
                                  __global const real16* restrict x,
                                  __global const real* restrict table,
                                  __global real16* restrict y)
{
    n_samples = min(n_samples, limit[0]);
    const int block = tail_first_global_id(0), level = get_global_id(1);
    if (block * BLOCK >= n_samples)
        return;
    cell_corners corners;
    level_corners(x, block, level, &corners);
    const lane_mask valid = sample_lanes(block, n_samples);
    real16 feature[N_FEATURES];
#if ROW_VECTORS && !GATHER_INSTRUCTION
    row_features(&corners, table, feature);
#else
    gathered_features(&corners, table, feature);
#endif
#pragma unroll
    for (int f = 0; f < N_FEATURES; ++f)
        y[block * N_OUTPUTS + level * N_FEATURES + f] = valid ? feature[f] : (real16)0;
}

/* ---- backward: grad_table[row, f] += weight dy, for every lane and corner.
 * Core OpenCL has no floating-point atomic add. With GRAD_ATOMIC, every
 * (block, level) is its own work-item and adds with a compare-and-swap loop
 * on the value's bits (32-bit atomic_cmpxchg for float, 64-bit atom_cmpxchg
 * of cl_khr_int64_base_atomics for double): any number of work-items may hit
 * one row. Without it, one work-item owns a level and walks all its blocks,
 * adding plainly: levels have disjoint rows, so no two work-items ever touch
 * one row, and the host launches exactly one work-item per level. */
#if GRAD_ATOMIC
#ifdef REAL_IS_DOUBLE
#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
typedef long real_bits;
#define compare_exchange atom_cmpxchg
#define as_real_bits as_long
#define as_real as_double
#else
typedef int real_bits;
#define compare_exchange atomic_cmpxchg
#define as_real_bits as_int
#define as_real as_float
#endif
INLINE void add_to_table(__global real* element, real value)
{
    /* Every access to the element is atomic (a plain first read races with
     * another work-item's exchange): the first exchange guesses 0, the bits
     * of a cleared gradient, and otherwise returns the element's value. */
    volatile __global real_bits* bits = (volatile __global real_bits*)element;
    real_bits seen = 0, expected;
    do {
        expected = seen;
        seen = compare_exchange(bits, expected, as_real_bits(as_real(expected) + value));
    } while (seen != expected);
}
#else
INLINE void add_to_table(__global real* element, real value)
{
    *element += value;
}
#endif

/* Without GRAD_ATOMIC the backward adds whole rows (S = 64512 samples along
 * 2304 rays, L = 16, F = 2, T = 17, model ngp: 5.7 -> 4.8 ms); the atomic
 * path adds feature by feature (a compare-and-swap is one element wide). */
#define ADD_ROWS (ROW_VECTORS && !GRAD_ATOMIC)

/* Adds the contributions of block `block`'s samples on level `level`. One
 * pass over the lanes adds all 8 corners of a lane: consecutive samples of
 * a ray often share a cell, and a pass per corner made each add wait for
 * the previous lane's add to the same row (store-to-load forwarding); with
 * the corners inside, the 8 rows of a cell are 8 independent chains
 * (9.1 -> 5.7 ms in the setting above). Not kept, all measured slower than
 * this in that setting: summing the lanes of a run in one cell with a
 * segmented scan before adding (26% of the lanes end a run on the coarsest
 * level, 84% on the finest), interleaving two blocks, and prefetching the
 * next block's rows. */
INLINE void accumulate_block(__global const real16* x, __global const real16* dy,
                             __global real* grad_table, int n_samples,
                             int block, int level)
{
    cell_corners corners;
    level_corners(x, block, level, &corners);
    const int n_lanes = min(BLOCK, n_samples - block * BLOCK);
    real16 dy_level[N_FEATURES];
#pragma unroll
    for (int f = 0; f < N_FEATURES; ++f)
        dy_level[f] = dy[block * N_OUTPUTS + level * N_FEATURES + f];
    /* value[b]: corner b's weight times dy, [F][16] (lane-major [16][F]
     * after the shuffles); lanes are read through pointers into it. */
    real16 value[8][N_FEATURES];
#pragma unroll
    for (int b = 0; b < 8; ++b) {
#pragma unroll
        for (int f = 0; f < N_FEATURES; ++f)
            value[b][f] = corners.weight[b] * dy_level[f];
#if ADD_ROWS
        to_lane_major(value[b]);
#endif
    }
    for (int lane = 0; lane < n_lanes; ++lane) {
#pragma unroll
        for (int b = 0; b < 8; ++b) {
            const uint row_start = ((const uint*)&corners.element[b])[lane];
#if ADD_ROWS
            *(__global real_row*)(grad_table + row_start) += ((const real_row*)value[b])[lane];
#else
#pragma unroll
            for (int f = 0; f < N_FEATURES; ++f)
                add_to_table(grad_table + row_start + f, ((const real*)&value[b][f])[lane]);
#endif
        }
    }
}

/* Zeros level `level`'s rows of grad_table: the elements before the first
 * 16-aligned one and after the last whole real16 one by one, the rest as
 * real16 rows (aligned: buffers start at CL_DEVICE_MEM_BASE_ADDR_ALIGN). */
INLINE void clear_level(__global real* grad_table, int level)
{
    const int end = level_offset[level + 1] * N_FEATURES;
    int e = level_offset[level] * N_FEATURES;
    for (; e < end && e % BLOCK != 0; ++e)
        grad_table[e] = 0;
    __global real16* rows = (__global real16*)(grad_table + e);
    const int n_rows = (end - e) / BLOCK;
    for (int r = 0; r < n_rows; ++r)
        rows[r] = (real16)0;
    for (e += n_rows * BLOCK; e < end; ++e)
        grad_table[e] = 0;
}

/* Global range (work-items per level, L); work-item (item, level) does
 * blocks [item * blocks_per_item, (item + 1) * blocks_per_item). With
 * GRAD_ATOMIC grad_table must hold zeros (the host clears it). Without it
 * the host launches one item per level (blocks_per_item >= NB), which
 * zeros its level's rows and then adds into them while they are still in
 * the cache: lego 800x800, one training run, 7.67 ms a step against 10.46
 * ms after a clEnqueueFillBuffer of the table (which took another ~1.7 ms).
 * Bounded by limit (int32 [1]; common.h, "Bounded kernels"). */
__kernel void hash_encode_backward(int n_samples, const int blocks_per_item,
                                   __global const int* restrict limit,
                                   __global const real16* restrict x,
                                   __global const real16* restrict dy,
                                   __global real* restrict grad_table)
{
    n_samples = min(n_samples, limit[0]);
    const int item = tail_first_global_id(0), level = get_global_id(1);
    const int n_blocks = (n_samples + BLOCK - 1) / BLOCK;
    const int first = item * blocks_per_item;
    const int end = min(first + blocks_per_item, n_blocks);
#if !GRAD_ATOMIC
    clear_level(grad_table, level);
#endif
    for (int block = first; block < end; ++block)
        accumulate_block(x, dy, grad_table, n_samples, block, level);
}

/* ---- reuse: the features of samples an earlier forward encoded.
 * For s < count[0]: y[s] = part_j[sources[s] - first_j] for the part j
 * with first_j <= sources[s] < first_j + n_from_j, and y[s] as it was if no
 * part of this launch holds sources[s]; 0 for s from count[0] to n_samples.
 * A cut batch's network pass takes the features its density pass computed
 * in rounds, one part a round, instead of encoding the kept samples again:
 * a copy of L F values instead of 8 L table gathers. Up to GATHER_PARTS
 * parts a launch (unused ones have n_from 0); the host launches again for
 * more.
 * One work-item per block of 16 samples: each lane finds its part and its
 * source's element once (its own element of y where no part holds it),
 * then every feature row of the block is built in registers from one load
 * per lane and written as one real16. 53k samples from four parts in runs
 * of about ten, alone on two cores: 1.5 ms; copying lane by lane into a
 * private row read back as a real16 (store-forwarding stalls) took 2.3,
 * one launch per part, each over every sample, 3.6.
 * sources: int32 [>= count[0]] slots of the density pass; count: int32 [1];
 * firsts, n_froms: the parts' first slots and sizes; part_j: real
 * [ceil(n_from_j / 16), L F, 16]; y: real [NB, L F, 16]. */
#define GATHER_PARTS 4

__kernel void hash_encode_gather(const int n_samples,
                                 __global const int* restrict sources,
                                 __global const int* restrict count,
                                 const int4 firsts, const int4 n_froms,
                                 __global const real* restrict part_0,
                                 __global const real* restrict part_1,
                                 __global const real* restrict part_2,
                                 __global const real* restrict part_3,
                                 __global real16* restrict y)
{
    const int block = get_global_id(0);
    if (block * BLOCK >= n_samples)
        return;
    const int n_kept = min(count[0], n_samples);
    __global const real* const parts[GATHER_PARTS] = {part_0, part_1, part_2, part_3};
    const int first[GATHER_PARTS] = {firsts.s0, firsts.s1, firsts.s2, firsts.s3};
    const int n_from[GATHER_PARTS] = {n_froms.s0, n_froms.s1, n_froms.s2, n_froms.s3};
    __global real16* const out = y + block * N_OUTPUTS;
    if (block * BLOCK >= n_kept) {
#pragma unroll
        for (int f = 0; f < N_OUTPUTS; ++f)
            out[f] = (real16)0;
        return;
    }
    /* lane l reads from[l][f BLOCK] for feature f: a part's element, or its
     * own element of y (kept as it was), or past count lane 0's (zeroed after
     * the read: nothing is read that may be unwritten) */
    __global const real* from[BLOCK];
#pragma unroll
    for (int lane = 0; lane < BLOCK; ++lane) {
        const int s = block * BLOCK + lane;
        from[lane] = lane > 0 && s >= n_kept ? from[0] : (__global const real*)out + lane;
        if (s >= n_kept)
            continue;
        const int slot = sources[s];
#pragma unroll
        for (int j = 0; j < GATHER_PARTS; ++j) {
            const int source = slot - first[j];
            if (source >= 0 && source < n_from[j])
                from[lane] = parts[j] + BLOCKED_INDEX(source, 0, N_OUTPUTS);
        }
    }
    const lane_mask kept = sample_lanes(block, n_kept);
#pragma unroll
    for (int f = 0; f < N_OUTPUTS; ++f) {
        const int e = f * BLOCK;
        const real16 row = (real16)(from[0][e], from[1][e], from[2][e], from[3][e],
                                    from[4][e], from[5][e], from[6][e], from[7][e],
                                    from[8][e], from[9][e], from[10][e], from[11][e],
                                    from[12][e], from[13][e], from[14][e], from[15][e]);
        out[f] = kept ? row : (real16)0;
    }
}

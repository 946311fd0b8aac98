/* occupancy.cl: the occupancy grid's refresh from the density field.
 *
 * The grid holds a density estimate per cell, density: real [G^3], and the
 * bitfield of occupied cells (layout in common.h). One update, in order:
 *   occupancy_select        which cells to evaluate: all of them, or the
 *                           occupied ones plus a random fraction of the rest;
 *   (Sampler.pack)          exclusive scan of the picks;
 *   occupancy_compact       the list of picked cells;
 *   occupancy_cell_points   a jittered point in each listed cell, blocked,
 *                           for the field (chunk by chunk);
 *   occupancy_decay_max     density_c = max(density_c decay, sigma(point_c));
 *   occupancy_partial_sums  per work-group sums of the densities;
 *   occupancy_threshold     threshold = min(mean density, density_threshold);
 *   occupancy_bitfield      bit c = density_c > threshold;
 *   occupancy_blocks        the coarse level: bit b = any bit of block b;
 *   occupancy_box           the box of the occupied cells (common.h).
 * The reductions run with local size REDUCE_GROUP (a build define).
 *
 * Cell c of update u (the grid's u-th, from 0) draws Philox4x32-10 keyed by
 * the seed at counter (c, 0, u, stream): word x picks it, words y, z, w
 * jitter its point.
 */

/* The coordinates (i, j, k) of flat cell c = (i G + j) G + k. */
inline int3 cell_coords(uint c, int resolution)
{
    const uint g = resolution;
    return (int3)(c / (g * g), (c / g) % g, c % g);
}

inline real3 to_real3(int3 v)
{
    return (real3)((real)v.x, (real)v.y, (real)v.z);
}

/* count of selection[c] = 1 if cell c is evaluated in this update: every
 * cell when `all`, else the occupied cells and, of the others, those whose
 * Philox word x gives a uniform u < fraction.
 * bitfield: uint [ceil(G^3 / 32)]; selection: int32 [G^3, 2] (start, count),
 * count written. */
__kernel void occupancy_select(const int n_cells, const int all, const real fraction,
                               const uint2 key, const uint update,
                               __global const uint* bitfield,
                               __global int* selection)
{
    const int c = get_global_id(0);
    if (c >= n_cells)
        return;
    const uint4 bits = philox4x32_10((uint4)(c, 0, update, PHILOX_STREAM_OCCUPANCY), key);
    const bool picked = all || occupancy_bit(bitfield, c)
                        || philox_uniform(bits.x) < fraction;
    selection[2 * c + 1] = picked;
}

/* cells[start_c] = c for every picked cell, so cells lists the picked cells
 * in increasing order. selection: int32 [G^3, 2] (start, count) after the
 * scan; cells: int32 [>= number picked]. */
__kernel void occupancy_compact(const int n_cells, __global const int* selection,
                                __global int* cells)
{
    const int c = get_global_id(0);
    if (c >= n_cells)
        return;
    const int2 pick = vload2(c, selection);
    if (pick.s1)
        cells[pick.s0] = c;
}

/* The point of slot j (cell c = cells[first + j]) in [-1, 1]^3:
 *   x = (coords(c) + u) cell_width - 1,  u = the cell's Philox words y, z, w
 * as uniforms in [0, 1), cell_width = 2 / G; zeros in slots n .. n_padded - 1.
 * cells: int32 [>= first + n]; positions: real [NB, 3, 16], NB 16 = n_padded. */
__kernel void occupancy_cell_points(const int first, const int n, const int n_padded,
                                    const int resolution, const real cell_width,
                                    const uint2 key, const uint update,
                                    __global const int* cells,
                                    __global real* positions)
{
    const int j = get_global_id(0);
    if (j >= n_padded)
        return;
    real3 x = 0;
    if (j < n) {
        const uint c = cells[first + j];
        const uint4 bits = philox4x32_10((uint4)(c, 0, update, PHILOX_STREAM_OCCUPANCY), key);
        const real3 u = (real3)(philox_uniform(bits.y), philox_uniform(bits.z),
                                philox_uniform(bits.w));
        x = (to_real3(cell_coords(c, resolution)) + u) * cell_width - 1;
    }
    positions[BLOCKED_INDEX(j, 0, 3)] = x.x;
    positions[BLOCKED_INDEX(j, 1, 3)] = x.y;
    positions[BLOCKED_INDEX(j, 2, 3)] = x.z;
}

/* density_c = max(density_c decay, sigma_j) for the cells c = cells[first + j]
 * of one chunk, j < n (each cell is listed once, so no two work-items meet).
 * A NaN sigma leaves the decayed value (fmax ignores NaN).
 * cells: int32 [>= first + n]; sigma: real [n]; density: real [G^3]. */
__kernel void occupancy_decay_max(const int first, const int n, const real decay,
                                  __global const int* cells,
                                  __global const real* sigma,
                                  __global real* density)
{
    const int j = get_global_id(0);
    if (j >= n)
        return;
    const int c = cells[first + j];
    density[c] = fmax(density[c] * decay, sigma[j]);
}

/* Sum of value over the work-group (tree in local memory); every work-item
 * of the group must call it and gets the sum. */
inline real group_sum(real value, __local real* scratch)
{
    const int lid = get_local_id(0);
    scratch[lid] = value;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int width = REDUCE_GROUP / 2; width > 0; width /= 2) {
        if (lid < width)
            scratch[lid] += scratch[lid + width];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    const real sum = scratch[0];
    barrier(CLK_LOCAL_MEM_FENCE);
    return sum;
}

/* partials[g] = the sum of the densities of work-group g: work-item i of the
 * launch adds density[i], density[i + global size], ... (a fixed order, so
 * the mean is the same in every run). density: real [G^3]; partials: real
 * [number of work-groups]. */
__kernel void occupancy_partial_sums(const int n_cells, __global const real* density,
                                     __global real* partials)
{
    __local real scratch[REDUCE_GROUP];
    real sum = 0;
    for (int c = get_global_id(0); c < n_cells; c += get_global_size(0))
        sum += density[c];
    sum = group_sum(sum, scratch);
    if (get_local_id(0) == 0)
        partials[get_group_id(0)] = sum;
}

/* threshold[0] = min(sum(partials) / n_cells, density_threshold), by one
 * work-group. partials: real [n_partials]; threshold: real [1]. */
__kernel void occupancy_threshold(const int n_partials, const int n_cells,
                                  const real density_threshold,
                                  __global const real* partials,
                                  __global real* threshold)
{
    __local real scratch[REDUCE_GROUP];
    real sum = 0;
    for (int g = get_local_id(0); g < n_partials; g += REDUCE_GROUP)
        sum += partials[g];
    sum = group_sum(sum, scratch);
    if (get_local_id(0) == 0)
        threshold[0] = fmin(sum / (real)n_cells, density_threshold);
}

/* Word w of the bitfield: bit b is set iff cell c = 32 w + b exists and
 * density_c > threshold[0]. density: real [G^3]; threshold: real [1];
 * bitfield: uint [n_words = ceil(G^3 / 32)]. */
__kernel void occupancy_bitfield(const int n_words, const int n_cells,
                                 __global const real* density,
                                 __global const real* threshold,
                                 __global uint* bitfield)
{
    const int w = get_global_id(0);
    if (w >= n_words)
        return;
    const real limit = threshold[0];
    uint word = 0;
    for (int b = 0; b < 32; ++b) {
        const int c = 32 * w + b;
        if (c < n_cells && density[c] > limit)
            word |= 1u << b;
    }
    bitfield[w] = word;
}

/* Word w of the coarse level: bit b is set iff block B = 32 w + b exists and
 * any cell of it is occupied (the cells (i, j, k) with i / OCCUPANCY_BLOCK =
 * I and so on, inside the grid). bitfield: uint [ceil(G^3 / 32)]; blocks:
 * uint [n_words = ceil(B^3 / 32)], B = ceil(G / OCCUPANCY_BLOCK). */
__kernel void occupancy_blocks(const int n_words, const int resolution,
                               const int block_resolution,
                               __global const uint* bitfield, __global uint* blocks)
{
    const int w = get_global_id(0);
    if (w >= n_words)
        return;
    const int n_blocks = block_resolution * block_resolution * block_resolution;
    uint word = 0;
    for (int b = 0; b < 32 && 32 * w + b < n_blocks; ++b) {
        const int3 first = cell_coords(32 * w + b, block_resolution) * OCCUPANCY_BLOCK;
        const int3 last = min(first + OCCUPANCY_BLOCK, resolution);
        bool any = false;
        for (int i = first.x; i < last.x; ++i)
            for (int j = first.y; j < last.y; ++j)
                for (int k = first.z; k < last.z; ++k)
                    any |= occupancy_bit(bitfield,
                                         occupancy_cell_index((int3)(i, j, k), resolution));
        word |= (uint)any << b;
    }
    blocks[w] = word;
}

/* The occupied box (common.h): one work-group of REDUCE_GROUP work-items,
 * each taking the words w = lid, lid + REDUCE_GROUP, ... and the cells of
 * their set bits, folded with local atomic min / max (the marcher clips its
 * rays to the box, sampling.cl). bitfield: uint [n_words = ceil(G^3 / 32)];
 * box: int32 [6]. */
__kernel void occupancy_box(const int n_words, const int resolution,
                            __global const uint* bitfield, __global int* box)
{
    __local int folded[6];
    const int lid = get_local_id(0);
    if (lid < 6)
        folded[lid] = lid < 3 ? resolution : 0;
    barrier(CLK_LOCAL_MEM_FENCE);
    int3 first = (int3)(resolution), end = (int3)(0);
    for (int w = lid; w < n_words; w += REDUCE_GROUP) {
        const uint word = bitfield[w];
        for (int b = 0; word != 0 && b < 32; ++b) {
            if ((word >> b) & 1u) {
                const int3 cell = cell_coords(32 * w + b, resolution);
                first = min(first, cell);
                end = max(end, cell + 1);
            }
        }
    }
    atomic_min(&folded[0], first.x);
    atomic_min(&folded[1], first.y);
    atomic_min(&folded[2], first.z);
    atomic_max(&folded[3], end.x);
    atomic_max(&folded[4], end.y);
    atomic_max(&folded[5], end.z);
    barrier(CLK_LOCAL_MEM_FENCE);
    if (lid < 6)
        box[lid] = folded[lid];
}

/* sampling.cl: stratified samples along clipped rays, packed per ray.
 *
 * Packed layout (the nerfacc convention): the samples of ray r are
 * s = start_r .. start_r + count_r - 1 of the per-sample arrays, with
 * packed_info[r] = (start_r, count_r) and start the exclusive prefix sum of
 * count. Packing is count -> scan -> write, all on the device:
 *   stratified_counts        count column of packed_info;
 *   scan_block_totals        per work-group sums of the counts;
 *   scan_block_starts        one work-group scans those sums chunk by chunk
 *                            and writes the total S;
 *   scan_write_starts        each work-group scans its counts again, offset
 *                            by its block start;
 *   stratified_samples       the intervals [t_start, t_end] and ray indices;
 *   sample_points            positions and directions in the blocked layout;
 *   cut_round, cut_samples   a marched batch cut behind its opaque fronts
 *                            (training; see the section at the end).
 * The scan kernels run with local size SCAN_GROUP (a build define).
 */

/* Contraction of a * b + c into an fma is off in this file, so that the
 * samples are IEEE arithmetic operation by operation and a host reference
 * can repeat them exactly (the march's candidates and cells included). */
#pragma OPENCL FP_CONTRACT OFF

/* Inclusive prefix sum of value over the work-group (Hillis-Steele in local
 * memory, log2(SCAN_GROUP) steps). Every work-item of the group must call it;
 * the caller puts a barrier between two calls on the same scratch. */
inline int group_inclusive_sum(int value, __local int* scratch)
{
    const int lid = get_local_id(0);
    scratch[lid] = value;
    barrier(CLK_LOCAL_MEM_FENCE);
    for (int offset = 1; offset < SCAN_GROUP; offset *= 2) {
        const int left = lid >= offset ? scratch[lid - offset] : 0;
        barrier(CLK_LOCAL_MEM_FENCE);
        scratch[lid] += left;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    return scratch[lid];
}

/* block_totals[g] = sum of the counts of work-group g.
 * packed_info: int32 [R, 2] (start, count), count read; block_totals: int32
 * [ceil(R / SCAN_GROUP)]. */
__kernel void scan_block_totals(const int n_rays,
                                __global const int* packed_info,
                                __global int* block_totals)
{
    __local int scratch[SCAN_GROUP];
    const int ray = get_global_id(0);
    const int count = ray < n_rays ? packed_info[2 * ray + 1] : 0;
    const int sum = group_inclusive_sum(count, scratch);
    if (get_local_id(0) == SCAN_GROUP - 1)
        block_totals[get_group_id(0)] = sum;
}

/* Exclusive prefix sum of the block totals, by one work-group walking them in
 * chunks of SCAN_GROUP with a running carry; total[0] = sum of all counts.
 * block_totals, block_starts: int32 [n_blocks]; total: int32 [1]. */
__kernel void scan_block_starts(const int n_blocks,
                                __global const int* block_totals,
                                __global int* block_starts,
                                __global int* total)
{
    __local int scratch[SCAN_GROUP];
    const int lid = get_local_id(0);
    int carry = 0;
    for (int chunk = 0; chunk < n_blocks; chunk += SCAN_GROUP) {
        const int block = chunk + lid;
        const int value = block < n_blocks ? block_totals[block] : 0;
        const int inclusive = group_inclusive_sum(value, scratch);
        if (block < n_blocks)
            block_starts[block] = carry + inclusive - value;
        carry += scratch[SCAN_GROUP - 1];
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    if (lid == 0)
        total[0] = carry;
}

/* start_r = block_starts[group] + exclusive sum of the counts before r in its
 * group. packed_info: int32 [R, 2] (start, count), start written. */
__kernel void scan_write_starts(const int n_rays,
                                __global const int* block_starts,
                                __global int* packed_info)
{
    __local int scratch[SCAN_GROUP];
    const int ray = get_global_id(0);
    const int count = ray < n_rays ? packed_info[2 * ray + 1] : 0;
    const int inclusive = group_inclusive_sum(count, scratch);
    if (ray < n_rays)
        packed_info[2 * ray] = block_starts[get_group_id(0)] + inclusive - count;
}

/* count_r = n_samples if the ray hits the box (t_far > t_near), else 0.
 * t_near, t_far: real [R]; packed_info: int32 [R, 2], count written. */
__kernel void stratified_counts(const int n_rays, const int n_samples,
                                __global const real* t_near,
                                __global const real* t_far,
                                __global int* packed_info)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    packed_info[2 * ray + 1] = t_far[ray] > t_near[ray] ? n_samples : 0;
}

/* Edge k of the n intervals that tile [near, far], in units of the stratum
 * width w = (far - near) / n: edge 0 is near, edge n is far, and inner edge k
 * sits at near + (k + offset) w with offset in [-1/2, 1/2) (0 without
 * jitter, which gives the uniform midpoint grid). With SCENE_CONTRACTION the strata
 * are uniform in disparity instead, 1/t = (1 - s) / near + s / far with
 * s = (k + offset) / n, as the contracted space is uniform far away. */
inline real interval_edge(int k, int n, real near, real far, real offset)
{
    if (k == 0)
        return near;
    if (k == n)
        return far;
#ifdef SCENE_CONTRACTION
    const real s = (offset + (real)k) / (real)n;
    return (real)1 / (((real)1 - s) / near + s / far);  /* two positive terms: no cancellation */
#else
    return near + ((real)k + offset) * ((far - near) / (real)n);
#endif
}

/* Jitter offset of inner edge k of a ray: uniform in [-1/2, 1/2), from the
 * Philox draw keyed by the seed at counter (k, ray, step, stream). */
inline real edge_offset(int k, int ray, uint2 key, uint step)
{
    const uint4 bits = philox4x32_10(
        (uint4)(k, ray, step, PHILOX_STREAM_SAMPLE_JITTER), key);
    return philox_uniform(bits.x) - (real)0.5;
}

/* Sample i of ray r is the interval [edge i, edge i + 1]: consecutive samples
 * share an edge, so the intervals tile [t_near, t_far] exactly, and each
 * sample's midpoint lies in its stratum [near + i w, near + (i + 1) w].
 * One work-item per (ray, edge k), k = 0 .. n_samples: edge k starts sample
 * k and ends sample k - 1 (one Philox draw per edge). Rays with count 0 are
 * idle. t_near, t_far: real [R]; packed_info: int32 [R, 2] (start, count);
 * t_starts, t_ends: real [S]; ray_indices: int32 [S]. */
__kernel void stratified_samples(const int n_rays, const int n_samples,
                                 const int jitter, const uint2 key,
                                 const uint step,
                                 __global const real* restrict t_near,
                                 __global const real* restrict t_far,
                                 __global const int* restrict packed_info,
                                 __global real* restrict t_starts,
                                 __global real* restrict t_ends,
                                 __global int* restrict ray_indices)
{
    const int n_edges = n_samples + 1;
    const int slot = get_global_id(0);
    if (slot >= n_rays * n_edges)
        return;
    const int ray = slot / n_edges, k = slot % n_edges;
    const int2 packed = vload2(ray, packed_info);
    if (packed.s1 == 0)
        return;
    const real offset = jitter ? edge_offset(k, ray, key, step) : 0;
    const real edge = interval_edge(k, n_samples, t_near[ray], t_far[ray], offset);
    const int s = packed.s0 + k;
    if (k < n_samples) {
        t_starts[s] = edge;
        ray_indices[s] = ray;
    }
    if (k > 0)
        t_ends[s - 1] = edge;
}

/* fmin and fmax (a NaN operand is dropped), fabs, ceil to an int (of a
 * value in int range) and |y|_inf, with comparisons and a truncating
 * conversion: PoCL 3.0 calls the builtins out of line (per candidate in the
 * contracted march), and the calls keep its vectorizer off a kernel. */
inline real min_of_numbers(real a, real b) { return b < a || a != a ? b : a; }
inline real max_of_numbers(real a, real b) { return b > a || a != a ? b : a; }
inline real magnitude(real x) { return x < 0 ? -x : x; }
inline int ceil_to_int(real v)
{
    const int t = (int)v; /* truncated: ceil(v) for v <= 0, floor(v) above */
    return (real)t < v ? t + 1 : t;
}
inline real inf_norm(real3 y)
{
    return max_of_numbers(max_of_numbers(magnitude(y.x), magnitude(y.y)), magnitude(y.z));
}

/* ---- scene contraction (built with -DSCENE_CONTRACTION) ------------------------
 *
 * For scenes without bounds (a real capture's background), world points
 * are first mapped so that the foreground box becomes [-1, 1]^3,
 * y = (x - centre) * scale, then contracted into [-2, 2]^3 by the L-inf
 * contraction of mip-NeRF 360 / nerfacto and halved:
 *   field(y) = y / 2                              for |y|_inf <= 1,
 *   field(y) = (2 - 1 / |y|_inf) y / |y|_inf / 2   beyond,
 * so the field and the occupancy grid cover all of space in [-1, 1]^3, the
 * foreground at full resolution in [-1/2, 1/2]^3, and the region beyond it
 * with a resolution falling as 1 / |y|^2 (a shell at distance r covers
 * 1/(2r^2) of a field unit per scene unit). Without SCENE_CONTRACTION, field(y) = y. */
inline real3 field_coordinates(real3 x, real3 centre, real3 scale)
{
    const real3 y = (x - centre) * scale;
#ifdef SCENE_CONTRACTION
    const real n = inf_norm(y);
    return (n <= 1 ? y : ((real)2 - (real)1 / n) * (y / n)) * (real)0.5;
#else
    return y;
#endif
}

/* The field coordinates of the midpoint of [t_start, t_end] on the ray
 * o + t d (the contracted march, sample_points and a cut's rounds give a
 * sample the same bits). */
inline real3 midpoint_position(real3 o, real3 d, real t_start, real t_end, real3 centre,
                               real3 scale)
{
    const real t_mid = (t_start + t_end) * (real)0.5;
    return field_coordinates(o + d * t_mid, centre, scale);
}

/* Sample positions at interval midpoints in field coordinates (above):
 *   x_s = field_coordinates(o_r + d_r (t_start_s + t_end_s) / 2),
 * (centre = 0, scale = 1 for world coordinates) and directions d_s = d_r,
 * for s < total[0]; zeros for the rest of the n_padded blocked slots.
 * t_starts, t_ends: real [S]; ray_indices: int32 [S]; origins, directions:
 * real [R, 3]; positions, sample_directions: real [NB, 3, 16]. */
__kernel void sample_points(const int n_padded, __global const int* total,
                            __global const real* t_starts,
                            __global const real* t_ends,
                            __global const int* ray_indices,
                            __global const real* origins,
                            __global const real* directions,
                            const real3 centre, const real3 scale,
                            __global real* positions,
                            __global real* sample_directions)
{
    const int s = get_global_id(0);
    if (s >= n_padded)
        return;
    real3 x = 0, d = 0;
    if (s < total[0]) {
        const int ray = ray_indices[s];
        d = load_real3(ray, directions);
        x = midpoint_position(load_real3(ray, origins), d, t_starts[s], t_ends[s], centre, scale);
    }
    positions[BLOCKED_INDEX(s, 0, 3)] = x.x;
    positions[BLOCKED_INDEX(s, 1, 3)] = x.y;
    positions[BLOCKED_INDEX(s, 2, 3)] = x.z;
    sample_directions[BLOCKED_INDEX(s, 0, 3)] = d.x;
    sample_directions[BLOCKED_INDEX(s, 1, 3)] = d.y;
    sample_directions[BLOCKED_INDEX(s, 2, 3)] = d.z;
}

/* ---- ray marching through an occupancy grid ----------------------------
 *
 * Ray r marches from t0 = t_near + offset * step, offset uniform in [0, 1)
 * from Philox at counter (r, 0, rng_step, stream) (0 without jitter), in
 * fixed steps: candidate k is the interval [t0 + k step, t0 + (k + 1) step],
 * taken while it ends by t_far, and kept when the grid cell holding its
 * midpoint m_k is occupied, until max_kept samples are kept:
 *   cell(p) = clamp(floor((p - box_min) * cells_per_unit), 0, G - 1),
 *   p = o + d m_k,  m_k = (t_start + t_end) / 2.
 * Candidates in an empty cell of an occupied block are stepped over one by
 * one (with several steps per cell that is cheaper here than a DDA). In an
 * empty block the march jumps (a DDA step) towards the first candidate whose
 * midpoint lies past the block's exit t_exit, less one step of margin, so
 * that no rounding in t_exit can skip a candidate the cell test would keep:
 * the kept samples are exactly those of testing every k. Before and after
 * the grid's occupied box the march does not test at all: it starts at the
 * last candidate whose midpoint lies a half step or more before the ray
 * enters the box and stops at the first one that ends a step or more after
 * it leaves (occupied_span): candidates between t_near and the box or between
 * the box and t_far are empty, the same exact samples for less work (at lego
 * 100x100 the counting march took 1.6 instead of 2.4 ms a step).
 *
 * With SCENE_CONTRACTION the grid covers field coordinates (all of space,
 * see field_coordinates) and the steps grow beyond the foreground
 * (contracted_step): the march above the bounded one.
 */

/* The grid and the march step, as the kernels receive them. */
typedef struct {
    real3 box_min, cells_per_unit; /* cells_per_unit = G / (max - min) */
    real3 block_size;              /* OCCUPANCY_BLOCK (max - min) / G */
    int resolution, block_resolution;
    real step, inv_step;
    real3 centre, scale;           /* field coordinates (SCENE_CONTRACTION) */
    real far_step;                 /* the step at |y| = 1 beyond it (SCENE_CONTRACTION) */
} March;

/* A ray with what finding a block's exit needs: 1 / d (+inf where d = 0) and
 * the side of a block it leaves by, ahead = 1 for d >= 0, 0 for d < 0. */
typedef struct {
    real3 o, d, inv_d, ahead;
} Ray;

inline real inverse_or_inf(real d)
{
    return d == 0 ? INFINITY : 1 / d;
}

inline Ray make_ray(real3 o, real3 d)
{
    const Ray ray = {o, d,
                     (real3)(inverse_or_inf(d.x), inverse_or_inf(d.y), inverse_or_inf(d.z)),
                     (real3)(d.x >= 0, d.y >= 0, d.z >= 0)};
    return ray;
}

/* The candidate index to test after candidate k found `block` empty: one
 * before the first candidate whose midpoint is past the block's exit t_exit
 * (or past t_far), and at least k + 1. t_exit is the nearest crossing of the
 * block's three faces ahead: (face - o) / d, +inf where d = 0 (a NaN of
 * 0 * inf, a ray on a face it runs along, is dropped by the minimum). */
inline int skip_empty_block(int k, int3 block, const Ray* ray, real t0, real t_far,
                            const March* m)
{
    const real3 corner = (real3)((real)block.x, (real)block.y, (real)block.z) + ray->ahead;
    const real3 t = (m->box_min + corner * m->block_size - ray->o) * ray->inv_d;
    const real t_exit = min_of_numbers(min_of_numbers(min_of_numbers(t.x, t.y), t.z), t_far);
    const int past = ceil_to_int((t_exit - t0) * m->inv_step - (real)0.5) - 1;
    return past > k + 1 ? past : k + 1;
}

/* A kept sample [t_start, t_end] of ray `index` goes to `slot` of t_starts,
 * t_ends (real [C]) and ray_indices (int32 [C]) when `write` (the counting
 * pass only counts). */
inline void keep_sample(int index, real t_start, real t_end, const bool write, int slot,
                        __global real* t_starts, __global real* t_ends,
                        __global int* ray_indices)
{
    if (write) {
        t_starts[slot] = t_start;
        t_ends[slot] = t_end;
        ray_indices[slot] = index;
    }
}

/* Narrows [*t_in, *t_out] to where o + t d lies between lo and hi along one
 * axis: inv_d = 1 / d (d != 0); lo and hi may be infinite. With d = 0 the
 * span stays if o lies in [lo, hi] and empties otherwise (no 0 * inf). */
inline void clip_slab(real o, real d, real inv_d, real lo, real hi, real* t_in, real* t_out)
{
    if (d == 0) {
        if (!(lo <= o && o <= hi))
            *t_out = -INFINITY;
        return;
    }
    const real ta = (lo - o) * inv_d, tb = (hi - o) * inv_d;
    *t_in = max_of_numbers(*t_in, min_of_numbers(ta, tb));
    *t_out = min_of_numbers(*t_out, max_of_numbers(ta, tb));
}

/* The span (t_in, t_out) of the ray inside the world box of the occupied
 * cells box = (first i, j, k; end i, j, k) (common.h): from box_min + first
 * / cells_per_unit to box_min + end / cells_per_unit, per axis, except that a
 * box that reaches a side of the grid reaches on to infinity there (the cell
 * lookup clamps points beyond the grid into its side cells). The midpoint of
 * every candidate in an occupied cell lies in it; t_in > t_out (or NaN) when
 * the ray misses it, or no cell is occupied. The box is widened by
 * OCCUPIED_BOX_MARGIN cells on each side, far more than the rounding of a
 * midpoint's cell (a ray almost parallel to a face stays within rounding of
 * it over a long span of t). */
#define OCCUPIED_BOX_MARGIN ((real)0.0625)
inline real2 occupied_span(const Ray* ray, const March* m, __global const int* box)
{
    const real3 first = (real3)((real)box[0], (real)box[1], (real)box[2]);
    const real3 end = (real3)((real)box[3], (real)box[4], (real)box[5]);
    const real3 lo = m->box_min + (first - OCCUPIED_BOX_MARGIN) / m->cells_per_unit;
    const real3 hi = m->box_min + (end + OCCUPIED_BOX_MARGIN) / m->cells_per_unit;
    const real g = (real)m->resolution;
    real t_in = -INFINITY, t_out = INFINITY;
    clip_slab(ray->o.x, ray->d.x, ray->inv_d.x, first.x > 0 ? lo.x : -INFINITY,
              end.x < g ? hi.x : INFINITY, &t_in, &t_out);
    clip_slab(ray->o.y, ray->d.y, ray->inv_d.y, first.y > 0 ? lo.y : -INFINITY,
              end.y < g ? hi.y : INFINITY, &t_in, &t_out);
    clip_slab(ray->o.z, ray->d.z, ray->inv_d.z, first.z > 0 ? lo.z : -INFINITY,
              end.z < g ? hi.z : INFINITY, &t_in, &t_out);
    return (real2)(t_in, t_out);
}

#ifdef SCENE_CONTRACTION
/* The step of a candidate starting at scene point y (the foreground box at
 * [-1, 1]^3): `step` inside the foreground, and beyond it n^2 far_step,
 * n = |y|_inf, growing as the contraction shrinks space, so that a step
 * moves the contracted point by about the same amount everywhere (the
 * contraction's radial derivative is 1 / (2 n^2)): uniform in contracted
 * space, which far away is uniform in disparity 1 / t. From the box's edge
 * to infinity a ray takes a bounded number of candidates, about
 * 1 / (2 scale far_step). */
inline real contracted_step(real3 y, const March* m)
{
    const real n = inf_norm(y);
    return n > 1 ? max_of_numbers(m->step, n * n * m->far_step) : m->step;
}
#endif

/* The grid cell clamp(floor(v), 0, G - 1) of v (cells from the grid's
 * corner), per axis, written as a clamp with ?: and a truncating conversion,
 * which PoCL inlines, where it calls floor and clamp (builtins) for every
 * candidate (lego 800x800, one training run: the counting march 1.59 against
 * 2.99 ms a step with the calls, the writing one 1.10 against 1.96). The
 * same cell for every v: truncation is floor on [0, G - 1], and values below
 * 0 (or NaN) and above G - 1 clamp to 0 and G - 1 either way. */
inline __attribute__((always_inline)) int3 grid_cell(real3 v, int resolution)
{
    const real3 last = (real3)((real)(resolution - 1)), zero = (real3)(0);
    return convert_int3(v > zero ? (v < last ? v : last) : zero);
}

/* March one ray and return the number of samples kept, at most max_kept;
 * when `write`, sample j goes to slot start + j of t_starts, t_ends (real
 * [C]) and ray_indices (int32 [C]).
 *
 * Bounded: candidate k is [t0 + k step, t0 + (k + 1) step], kept when the
 * grid cell of its midpoint is occupied; empty coarse blocks are jumped
 * (see above), and a candidate in the empty block just jumped from (the
 * margin) steps on without a new jump; only the candidates from a step
 * before the occupied box's span to a step after it are tested.
 *
 * Contracted: candidate k + 1 starts where candidate k ends, t_(k+1) = t_k +
 * contracted_step(y(t_k)), from t_0 = t0, and is kept when the grid cell of
 * its midpoint's field coordinates is occupied:
 *   cell = clamp(floor((field(m) + 1) G / 2), 0, G - 1).
 * Every candidate is tested (the grid's coarse blocks, boxes in field
 * coordinates, are curved in world space). Both take candidates while they
 * end by t_far. */
inline int march_ray(int index, const Ray* ray, real t0, real t_far, int max_kept,
                     const March* m, __global const uint* cells,
                     __global const uint* blocks, __global const int* occupied_box,
                     const bool write, int start,
                     __global real* t_starts, __global real* t_ends,
                     __global int* ray_indices)
{
    int kept = 0;
#ifdef SCENE_CONTRACTION
    const real half_cells = (real)m->resolution * (real)0.5;
    for (real t_start = t0; kept < max_kept;) {
        const real3 y = (ray->o + ray->d * t_start - m->centre) * m->scale;
        const real t_end = t_start + contracted_step(y, m);
        if (!(t_end <= t_far))
            break;
        const real3 f = midpoint_position(ray->o, ray->d, t_start, t_end, m->centre, m->scale);
        const int3 cell = grid_cell((f + (real)1) * half_cells, m->resolution);
        if (occupancy_bit(cells, occupancy_cell_index(cell, m->resolution)))
            keep_sample(index, t_start, t_end, write, start + kept++, t_starts, t_ends,
                        ray_indices);
        t_start = t_end;
    }
#else
    /* Candidate k ends at t0 + (k + 1) step: those below k_first =
     * floor(steps_before) - 1 end a step or more before the span (k_first
     * capped at 2^30 - 1, and at least 0), those ending past t_stop start
     * past it. */
    const real2 span = occupied_span(ray, m, occupied_box);
    if (!(span.s0 <= span.s1))
        return 0;
    const real steps_before = (span.s0 - t0) * m->inv_step;
    const int k_first = steps_before >= 1
                        ? (int)min_of_numbers(steps_before, (real)(1 << 30)) - 1 : 0;
    const real t_stop = min_of_numbers(t_far, span.s1 + m->step);
    int3 skipped = (int3)(-1);
    for (int k = k_first; kept < max_kept;) {
        const real t_start = t0 + (real)k * m->step;
        const real t_end = t0 + (real)(k + 1) * m->step;
        if (!(t_end <= t_stop))
            break;
        const real3 p = ray->o + ray->d * ((t_start + t_end) * (real)0.5);
        const int3 cell = grid_cell((p - m->box_min) * m->cells_per_unit, m->resolution);
        const int3 block = cell / OCCUPANCY_BLOCK;
        if (!(block.x == skipped.x && block.y == skipped.y && block.z == skipped.z)
            && !occupancy_bit(blocks, occupancy_cell_index(block, m->block_resolution))) {
            skipped = block;
            k = skip_empty_block(k, block, ray, t0, t_far, m);
            continue;
        }
        if (occupancy_bit(cells, occupancy_cell_index(cell, m->resolution)))
            keep_sample(index, t_start, t_end, write, start + kept++, t_starts, t_ends,
                        ray_indices);
        ++k;
    }
#endif
    return kept;
}

/* Where ray r's march starts: t_near + offset first_step (see above), the
 * first step being the one a candidate at t_near takes. */
inline real march_start(int ray, __global const real* origins,
                        __global const real* directions, real t_near, const March* m,
                        int jitter, uint2 key, uint rng_step)
{
    if (!jitter)
        return t_near;
#ifdef SCENE_CONTRACTION
    const real3 y = (load_real3(ray, origins) + load_real3(ray, directions) * t_near - m->centre)
                    * m->scale;
    const real first_step = contracted_step(y, m);
#else
    const real first_step = m->step;
#endif
    const uint4 bits = philox4x32_10(
        (uint4)(ray, 0, rng_step, PHILOX_STREAM_MARCH_JITTER), key);
    return t_near + philox_uniform(bits.x) * first_step;
}

#define MARCH_ARGS                                                              \
    const int n_rays, __global const real* origins,                             \
        __global const real* directions, __global const real* t_near,          \
        __global const real* t_far, const real3 box_min,                        \
        const real3 cells_per_unit, const real3 block_size, const int resolution, \
        const int block_resolution, const real step, const real3 centre,        \
        const real3 scale, const real far_step, const int max_samples,          \
        const int jitter, const uint2 key,                                      \
        const uint rng_step, __global const uint* cells, __global const uint* blocks, \
        __global const int* occupied_box

#define MARCH_OF_ARGS                                                           \
    {box_min, cells_per_unit, block_size, resolution, block_resolution, step,    \
     (real)1 / step, centre, scale, far_step}

/* count_r = the number of samples ray r keeps, at most max_samples.
 * origins, directions: real [R, 3]; t_near, t_far: real [R]; cells: uint
 * [ceil(G^3 / 32)] and blocks: uint [ceil(B^3 / 32)], the grid's two levels;
 * packed_info: int32 [R, 2] (start, count), count written. */
__kernel void march_counts(MARCH_ARGS, __global int* packed_info)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    const March m = MARCH_OF_ARGS;
    const real t0 = march_start(ray, origins, directions, t_near[ray], &m, jitter, key,
                                rng_step);
    const Ray r = make_ray(load_real3(ray, origins), load_real3(ray, directions));
    packed_info[2 * ray + 1] = march_ray(ray, &r, t0, t_far[ray], max_samples, &m, cells,
                                         blocks, occupied_box, false, 0, 0, 0, 0);
}

/* The slots below `capacity` that ray `ray` keeps of its packed (start,
 * count) = packed_info[ray] (its nearest samples; none if it starts past
 * them); its count is rewritten to that where capped. */
inline int room_below(const int ray, const int capacity, __global int* packed_info)
{
    const int2 packed = vload2(ray, packed_info);
    const int room = clamp(capacity - packed.s0, 0, packed.s1);
    if (room < packed.s1)
        packed_info[2 * ray + 1] = room;
    return room;
}

/* The same march again, writing the samples into the slots of the scan.
 * Slots stop at the capacity C: a ray whose samples would pass it keeps
 * only those below it (its nearest), later rays keep none, its count is
 * rewritten to what it keeps, and total[0] becomes min(S, C).
 * packed_info: int32 [R, 2] (start, count) after the scan; t_starts,
 * t_ends: real [C]; ray_indices: int32 [C]; total: int32 [1]. */
__kernel void march_samples(MARCH_ARGS, const int capacity, __global int* packed_info,
                            __global real* t_starts, __global real* t_ends,
                            __global int* ray_indices, __global int* total)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    if (ray == 0)
        total[0] = min(total[0], capacity);
    const int room = room_below(ray, capacity, packed_info);
    if (room == 0)
        return;
    const March m = MARCH_OF_ARGS;
    const real t0 = march_start(ray, origins, directions, t_near[ray], &m, jitter, key,
                                rng_step);
    const Ray r = make_ray(load_real3(ray, origins), load_real3(ray, directions));
    march_ray(ray, &r, t0, t_far[ray], room, &m, cells, blocks, occupied_box, true,
              packed_info[2 * ray], t_starts, t_ends, ray_indices);
}

/* ---- cutting a marched batch behind its opaque fronts (training) --------
 *
 * Sample s of a ray has the transmittance T_s = exp(-tau_s) in front of it,
 * tau_s = sum over the ray's earlier samples q of sigma_q (t_end_q -
 * t_start_q). Its weight in the ray's colour is at most T_s, and so are its
 * own gradient and the share of its ray's loss it passes on: once T_s <
 * exp(-tau_cut) the network's forward and backward on it buy nothing the
 * colour can show (instant-NGP leaves such samples out of training the
 * same way). T falls monotonically along a ray, so a ray keeps a prefix:
 * sample s is kept while the optical depth summed before it, sample by
 * sample, is below tau_cut (the sample that crosses it is kept).
 *
 * The densities come in rounds, so that the samples behind a ray's front
 * are mostly never evaluated: round j < n_rounds evaluates the next
 * round_samples samples of each ray still open, round n_rounds all those
 * left of the rays still open (rounds of 16 at 800x800 lego evaluate 0.57
 * of the marched samples, the kept ones 0.47; one round over all of them, 1).
 *   cut_round (j)   sums the densities of round j - 1 into each open ray's
 *                   depth, closes the rays that crossed tau_cut or ran out
 *                   of samples (their kept count into cut_info), claims
 *                   round j's samples of the others and writes their
 *                   positions (the host then evaluates the density of
 *                   round j's positions, a bounded launch: the round's size
 *                   is a device count, round_total);
 *   cut_round (n_rounds + 1, round_samples 0) closes every ray;
 *   (scan)          starts of the kept samples, their total K;
 *   cut_samples     the kept samples copied, packed, capped at C slots like
 *                   march_samples (a ray that would pass slot C keeps those
 *                   below it, later rays none; total[0] = min(K, C)).
 * A round's samples take their slots by an atomic add, in no fixed order;
 * a sample's density does not depend on its slot, so the cut (and all that
 * follows it) is the same in every order and for any number of rounds.
 * A NaN or infinite density ends its ray's kept prefix after that sample. */

/* Round `round` of a cut (above), one work-item per ray.
 * packed_info: int32 [R, 2] (start, count) of the marched samples; t_starts,
 * t_ends: real [>= S]; origins, directions: real [R, 3]; centre, scale: the
 * field coordinates (sample_points); sigma: real [>= the last round's
 * total], its densities (unread in round 0); ray_state: int32 [R, 2]
 * (consumed, claimed): the samples summed into ray_tau (real [R]) and those
 * given to rounds so far; round_starts: int32 [n_rounds + 1, R], ray r's
 * first slot in each round; last_total: int32 [1], the last round's
 * samples (unread in round 0), copied to round_sizes[round - 1] (int32
 * [n_rounds + 1], for the host); round_total: int32 [1], 0 before the
 * round, its samples after; next_total: int32 [1], set to 0 (the next
 * round's); cut_info: int32 [R, 2], count column: the kept count once a
 * ray is closed, -1 while open; positions: real [NB, 3, 16], the round's
 * samples. */
__kernel void cut_round(const int n_rays, const int round, const int round_samples,
                        const real tau_cut, __global const int* packed_info,
                        __global const real* t_starts, __global const real* t_ends,
                        __global const real* origins, __global const real* directions,
                        const real3 centre, const real3 scale, __global const real* sigma,
                        __global int* ray_state, __global real* ray_tau,
                        __global int* round_starts, __global const int* last_total,
                        __global int* round_sizes, __global int* round_total,
                        __global int* next_total, __global int* cut_info,
                        __global real* positions)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    if (ray == 0) {
        next_total[0] = 0;
        if (round > 0)
            round_sizes[round - 1] = last_total[0];
    }
    const int2 packed = vload2(ray, packed_info);
    int consumed = 0, claimed = 0;
    real tau = 0;
    if (round > 0) {
        if (cut_info[2 * ray + 1] >= 0)
            return;  /* closed in an earlier round */
        consumed = ray_state[2 * ray];
        claimed = ray_state[2 * ray + 1];
        tau = ray_tau[ray];
        const int slot = round_starts[(round - 1) * n_rays + ray] - consumed;
        while (consumed < claimed && tau < tau_cut) {
            const int s = packed.s0 + consumed;
            tau += sigma[slot + consumed] * (t_ends[s] - t_starts[s]);
            ++consumed;
        }
    }
    if (!(tau < tau_cut) || consumed == packed.s1 || round_samples == 0) {
        cut_info[2 * ray + 1] = consumed;
        return;
    }
    const int n = min(round_samples, packed.s1 - claimed);
    const int first = atomic_add(round_total, n);
    round_starts[round * n_rays + ray] = first;
    const real3 o = load_real3(ray, origins), d = load_real3(ray, directions);
    for (int i = 0; i < n; ++i) {
        const int s = packed.s0 + claimed + i;
        const real3 x = midpoint_position(o, d, t_starts[s], t_ends[s], centre, scale);
        positions[BLOCKED_INDEX(first + i, 0, 3)] = x.x;
        positions[BLOCKED_INDEX(first + i, 1, 3)] = x.y;
        positions[BLOCKED_INDEX(first + i, 2, 3)] = x.z;
    }
    ray_state[2 * ray] = consumed;
    ray_state[2 * ray + 1] = claimed + n;
    ray_tau[ray] = tau;
    cut_info[2 * ray + 1] = -1;
}

/* The kept samples of each ray at their packed slots, capped at capacity.
 * packed_info, t_starts, t_ends, ray_indices: the marched samples (int32
 * [R, 2], real [>= S], real [>= S], int32 [>= S]); kept_total: int32 [1],
 * K from the scan; cut_info: int32 [R, 2] (start, count) after the scan,
 * counts rewritten where capped; round_starts: int32 [n_rounds + 1, R] of
 * cut_round, rounds `region` slots apart in the density pass's outputs;
 * cut_t_starts, cut_t_ends: real [C]; cut_ray_indices: int32 [C];
 * cut_sources: int32 [C], each kept sample's slot in the density pass's
 * outputs (sample k of a ray is in round j = min(k / round_samples,
 * n_rounds), at slot j region + round_starts[j, ray] + k - j round_samples);
 * cut_total: int32 [1] = min(K, C). */
__kernel void cut_samples(const int n_rays, const int capacity, const int n_rounds,
                          const int round_samples, const int region,
                          __global const int* packed_info,
                          __global const real* t_starts, __global const real* t_ends,
                          __global const int* ray_indices, __global const int* kept_total,
                          __global const int* round_starts,
                          __global int* cut_info, __global real* cut_t_starts,
                          __global real* cut_t_ends, __global int* cut_ray_indices,
                          __global int* cut_sources, __global int* cut_total)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    if (ray == 0)
        cut_total[0] = min(kept_total[0], capacity);
    const int room = room_below(ray, capacity, cut_info);
    const int first = packed_info[2 * ray], start = cut_info[2 * ray];
    for (int k = 0; k < room; ++k) {
        const int j = min(k / round_samples, n_rounds);
        cut_t_starts[start + k] = t_starts[first + k];
        cut_t_ends[start + k] = t_ends[first + k];
        cut_ray_indices[start + k] = ray_indices[first + k];
        cut_sources[start + k] = j * region + round_starts[j * n_rays + ray] + k
                                 - j * round_samples;
    }
}

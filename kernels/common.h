/* common.h: prepended by clnerf.runtime to every kernel file.
 *
 * Build-time scalar type. The host passes -DREAL=float or -DREAL=double (and
 * -DREAL_IS_DOUBLE for the latter, which needs cl_khr_fp64). Every kernel is
 * written against `real` and its vector forms so that one source runs in
 * float64 for checking and float32 for speed.
 */
#ifndef REAL
#define REAL float
#endif

/* Passing a real16 by value to a helper is an ABI note on x86 CPUs without
 * AVX-512 (clang's -Wpsabi); every call is inside one program, so it is
 * harmless and would only fill the build log. */
#if defined(__clang__)
#pragma clang diagnostic ignored "-Wpsabi"
#endif

#ifdef REAL_IS_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

#define CLNERF_CAT_(a, b) a##b
#define CLNERF_CAT(a, b) CLNERF_CAT_(a, b)

typedef REAL real;
typedef CLNERF_CAT(REAL, 2) real2;
typedef CLNERF_CAT(REAL, 3) real3;
typedef CLNERF_CAT(REAL, 4) real4;
typedef CLNERF_CAT(REAL, 8) real8;
typedef CLNERF_CAT(REAL, 16) real16;

/* Blocked activation layout, used by every per-sample network stage:
 * 16 samples side by side in the lanes of a real16, features of one block
 * contiguous. Sample n, feature f of an F-wide activation lives at
 * BLOCKED_INDEX(n, f, F) = ((n / 16) * F + f) * 16 + n % 16.
 * N is padded to a multiple of 16; padded samples hold zeros. */
#define BLOCK 16
#define BLOCKED_INDEX(n, f, F) ((((n) / BLOCK) * (F) + (f)) * BLOCK + (n) % BLOCK)

/* Bounded kernels. A kernel with an int32 [1] argument `limit` next to its
 * sample count n computes what it would for n = min(n, limit[0]) samples and
 * leaves the samples from there to n unread and unwritten: launches are
 * sized for n on the host, which never waits for the count (a cut batch's
 * kept samples, clnerf.models.renderer), and the work-items past the bound
 * return. clnerf.stages.stage.Stage.bound passes 2^31 - 1 for no bound.
 * They take their work-groups tail first (below): PoCL's CPU driver deals a
 * launch's work-groups to its threads in chunks, the largest first (about
 * half of them, at most 64, on two threads), so an empty tail dealt last
 * left one thread with most of the work (the fused mlp_backward at half its 35k samples' bound: 2.19 ms,
 * as long as unbounded; tail first 1.12 ms). */
inline __attribute__((always_inline)) size_t tail_first_group_id(uint dim)
{
    return get_num_groups(dim) - 1 - get_group_id(dim);
}

inline __attribute__((always_inline)) size_t tail_first_global_id(uint dim)
{
    return tail_first_group_id(dim) * get_local_size(dim) + get_local_id(dim);
}

/* Element i of an array of packed triples, real [n, 3], as vload3(i, p) and
 * vstore3(v, i, p) take it, with plain element accesses: PoCL 3.0 calls
 * vload3 and vstore3 out of line, and the calls keep it from vectorizing a
 * kernel across its work-items (gather_rgb_on_random_background, 8064 rays
 * from 90 800x800 images: 1.79 ms with them, 0.95 ms without). */
inline __attribute__((always_inline)) real3 load_real3(size_t i, __global const real* p)
{
    return (real3)(p[3 * i], p[3 * i + 1], p[3 * i + 2]);
}

inline __attribute__((always_inline)) void store_real3(real3 v, size_t i, __global real* p)
{
    p[3 * i] = v.x;
    p[3 * i + 1] = v.y;
    p[3 * i + 2] = v.z;
}

/* A per-lane mask of a real16 (for select and ?:), and the lanes of sample
 * block `block` that hold samples (index < n_samples): padding lanes false. */
#ifdef REAL_IS_DOUBLE
typedef long16 lane_mask;
#else
typedef int16 lane_mask;
#endif

inline __attribute__((always_inline)) lane_mask sample_lanes(int block, int n_samples)
{
    const lane_mask lane = (lane_mask)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    return lane < (lane_mask)(n_samples - block * BLOCK);
}

/* ---- Counter-based RNG: Philox4x32-10 (Salmon et al., SC'11; Random123) ----
 * philox4x32_10(counter, key) is a keyed bijection of a 128-bit counter, so a
 * random number is a pure function of (key, counter): work-items draw
 * independent numbers with no state and no host upload. Callers key it with
 * the run's seed (two 32-bit words) and put (element index, ..., step,
 * stream) in the counter, where each caller takes its own stream id below so
 * that no two callers ever share a counter. clnerf.reference.philox4x32_10 is
 * the same function in torch, checked against Random123's known answers. */
#define PHILOX_M0 0xD2511F53u
#define PHILOX_M1 0xCD9E8D57u
#define PHILOX_W0 0x9E3779B9u
#define PHILOX_W1 0xBB67AE85u

#define PHILOX_STREAM_PIXEL_PICK 1u    /* rays.cl: training pixel picks */
#define PHILOX_STREAM_SAMPLE_JITTER 2u /* sampling.cl: stratified jitter */
#define PHILOX_STREAM_MARCH_JITTER 3u  /* sampling.cl: ray-marching start offset */
#define PHILOX_STREAM_OCCUPANCY 4u     /* occupancy.cl: cell picks and jitter */
#define PHILOX_STREAM_BACKGROUND 5u    /* rays.cl: random training backgrounds */

/* Ten rounds of: (c0, c1, c2, c3) <- (hi(M1 c2) ^ c1 ^ k0, lo(M1 c2),
 * hi(M0 c0) ^ c3 ^ k1, lo(M0 c0)) with (k0, k1) += (W0, W1) after each,
 * hi/lo the words of a 64-bit product. Kept in scalar words: the same rounds
 * on a uint4 ran 2-3x slower on PoCL (its vectorizer gives up on them). */
inline uint4 philox4x32_10(uint4 counter, uint2 key)
{
    uint c0 = counter.x, c1 = counter.y, c2 = counter.z, c3 = counter.w;
    uint k0 = key.x, k1 = key.y;
    for (int round = 0; round < 10; ++round) {
        const ulong p0 = (ulong)PHILOX_M0 * c0, p1 = (ulong)PHILOX_M1 * c2;
        c0 = (uint)(p1 >> 32) ^ c1 ^ k0;
        c1 = (uint)p1;
        c2 = (uint)(p0 >> 32) ^ c3 ^ k1;
        c3 = (uint)p0;
        k0 += PHILOX_W0;
        k1 += PHILOX_W1;
    }
    return (uint4)(c0, c1, c2, c3);
}

/* Uniform real in [0, 1) from the top 24 bits of a word: (bits >> 8) 2^-24,
 * exact in float and double, so both precisions draw the same numbers. */
inline real philox_uniform(uint bits)
{
    return (real)(bits >> 8) * (real)0x1p-24;
}

/* Uniform integer in [0, n) from two words read as w = hi 2^32 + lo:
 * floor(w n / 2^64), computed exactly (bias below n / 2^64). */
inline uint philox_below(uint2 bits, uint n)
{
    const ulong hi = (ulong)bits.y * n, lo = ((ulong)bits.x * n) >> 32;
    return (uint)((hi + lo) >> 32);
}
/* ---- end of Philox4x32-10 ---- */

/* ---- Occupancy grid layout (occupancy.cl writes it, sampling.cl reads it) ----
 * A G^3 grid over the scene box; cell (i, j, k), i along x, has the flat index
 * c = (i G + j) G + k, and its occupancy is bit c % 32 of word c / 32 of a
 * uint bitfield of ceil(G^3 / 32) words (bits past G^3 are 0). A coarse level
 * of B^3 blocks, B = ceil(G / OCCUPANCY_BLOCK), is laid out the same way: cell
 * (i, j, k) lies in block (i, j, k) / OCCUPANCY_BLOCK, occupied iff any of its
 * cells is. The occupied box, int32 [6] = (first i, j, k; end i, j, k), is
 * the smallest box of cells [first, end) that holds every occupied cell
 * (first = G, end = 0 when none is). */
#define OCCUPANCY_BLOCK 8 /* cells along each side of a coarse block */

inline uint occupancy_cell_index(int3 cell, int resolution)
{
    return ((uint)cell.x * resolution + cell.y) * resolution + cell.z;
}

inline bool occupancy_bit(__global const uint* bitfield, uint cell)
{
    return (bitfield[cell >> 5] >> (cell & 31u)) & 1u;
}
/* ---- end of occupancy grid layout ---- */

/* bench_ceilings.cl: the device's own ceilings, measured by `clnerf bench`.
 *
 * Build defines: VEC_WIDTH (1, 2, 4, 8 or 16), the width of the vectors each
 * work-item computes on. The tool tries every width and keeps the fastest,
 * so nothing here assumes a CPU's SIMD width or a GPU's scalar lanes.
 */

#if VEC_WIDTH == 1
typedef real vec;
#else
typedef CLNERF_CAT(real, VEC_WIDTH) vec;
#endif

/* Eight independent multiply-add chains, written a * b + c (on PoCL this ran
 * ~4x faster than fma()), unrolled four times: 32 multiply-adds, 64 flops
 * per vector lane per iteration. With 0 < b < 1 every chain converges to
 * c / (1 - b) and stays a normal number; the sum of the chains is written
 * so that none of the work can be optimised away.
 * out: vec [global size] */
#define MULTIPLY_ADD_8 \
    a0 = a0 * b + c; a1 = a1 * b + c; a2 = a2 * b + c; a3 = a3 * b + c; \
    a4 = a4 * b + c; a5 = a5 * b + c; a6 = a6 * b + c; a7 = a7 * b + c;

__kernel void peak_multiply_add(const int iterations, const real b, const real c,
                                __global vec *out)
{
    const int gid = get_global_id(0);
    vec a0 = (vec)((real)(gid % 1024) * (real)1e-4);
    vec a1 = a0 + (real)0.1, a2 = a0 + (real)0.2, a3 = a0 + (real)0.3;
    vec a4 = a0 + (real)0.4, a5 = a0 + (real)0.5, a6 = a0 + (real)0.6, a7 = a0 + (real)0.7;
    for (int i = 0; i < iterations; ++i) {
        MULTIPLY_ADD_8
        MULTIPLY_ADD_8
        MULTIPLY_ADD_8
        MULTIPLY_ADD_8
    }
    out[gid] = ((a0 + a1) + (a2 + a3)) + ((a4 + a5) + (a6 + a7));
}

/* Copy bandwidth: each work-item moves one vector, read once, written once.
 * src, dst: vec [n] */
__kernel void copy_vectors(const int n, __global const vec *src, __global vec *dst)
{
    const int i = get_global_id(0);
    if (i < n)
        dst[i] = src[i];
}

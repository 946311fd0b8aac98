/* encoding_frequency.cl: NeRF frequency (positional) encoding, forward and
 * backward, in the blocked layout.
 *
 * For a D-wide input x, with L = N_FREQS and I = INCLUDE_INPUT (build
 * defines), the output is the concatenation of D-wide feature blocks
 *   [x,] sin(2^0 x), cos(2^0 x), sin(2^1 x), cos(2^1 x), ..., cos(2^(L-1) x)
 * (no factor of pi), F = D (I + 2 L) features in all. 2^k x is exact in
 * floating point, so each output carries only the error of sin or cos, while
 * the phase error inherited from x's own rounding grows as 2^k ulp(x).
 *   Backward: dx = I dy_x + sum_k 2^k (cos(2^k x) dy_sin_k - sin(2^k x) dy_cos_k).
 * One work-item per (block, dimension): the 16 samples of a block in the
 * lanes of a real16, so that sincos runs on vectors (PoCL does not vectorize
 * across work-items through a call to sin: one element per work-item ran
 * ~10x slower). The loop over k has a compile-time bound and unrolls.
 * Padding samples (n >= n_samples) give zeros, whatever x holds there.
 * x, dx: real [NB, D, 16]; y, dy: real [NB, F, 16].
 */

#define N_BLOCKS_OUT (INCLUDE_INPUT + 2 * N_FREQS)

/* sin(v), and cos(v) in *cosine: one sincos call (PoCL's vector sincos is
 * ~1.6x faster than sin and cos apart, the same values), or, built with
 * SIN_AND_COS_APART, two calls: for Oclgrind 21.10, whose uninitialised-value
 * check cannot follow sincos's private out pointer (it stops the kernel). */
inline real16 sine_and_cosine(real16 v, real16* cosine)
{
#ifdef SIN_AND_COS_APART
    *cosine = cos(v);
    return sin(v);
#else
    return sincos(v, cosine);
#endif
}

/* Row (of 16 lanes) of feature block j, dimension dim, in block `block` of
 * the output [NB, F, 16]. */
inline int out_row(int block, int j, int dim, int n_dims)
{
    return (block * N_BLOCKS_OUT + j) * n_dims + dim;
}

/* x row `pair` of [NB * D, 16] is (block, dim) = (pair / D, pair % D). */
__kernel void frequency_encode_forward(const int n_samples, const int n_dims,
                                       const int n_pairs,
                                       __global const real* restrict x,
                                       __global real* restrict y)
{
    const int pair = get_global_id(0);
    if (pair >= n_pairs)
        return;
    const int block = pair / n_dims, dim = pair % n_dims;
    const lane_mask valid = sample_lanes(block, n_samples);
    const real16 value = select((real16)0, vload16(pair, x), valid);
    if (INCLUDE_INPUT)
        vstore16(value, out_row(block, 0, dim, n_dims), y);
    for (int k = 0; k < N_FREQS; ++k) {
        real16 cosine;
        const real16 sine = sine_and_cosine(value * (real)(1 << k), &cosine);
        const int j = INCLUDE_INPUT + 2 * k;
        vstore16(sine, out_row(block, j, dim, n_dims), y);
        vstore16(select((real16)0, cosine, valid),
                 out_row(block, j + 1, dim, n_dims), y);
    }
}

__kernel void frequency_encode_backward(const int n_samples, const int n_dims,
                                        const int n_pairs,
                                        __global const real* restrict x,
                                        __global const real* restrict dy,
                                        __global real* restrict dx)
{
    const int pair = get_global_id(0);
    if (pair >= n_pairs)
        return;
    const int block = pair / n_dims, dim = pair % n_dims;
    const real16 value = vload16(pair, x);
    real16 grad = INCLUDE_INPUT ? vload16(out_row(block, 0, dim, n_dims), dy)
                                : (real16)0;
    for (int k = 0; k < N_FREQS; ++k) {
        const real freq = (real)(1 << k);
        real16 cosine;
        const real16 sine = sine_and_cosine(value * freq, &cosine);
        const int j = INCLUDE_INPUT + 2 * k;
        grad += freq * (cosine * vload16(out_row(block, j, dim, n_dims), dy) -
                        sine * vload16(out_row(block, j + 1, dim, n_dims), dy));
    }
    vstore16(select((real16)0, grad, sample_lanes(block, n_samples)), pair, dx);
}

/* field_head.cl: the NeRF output activations, between the MLP's raw output
 * and compositing, and their backward.
 *
 * The raw inputs are network outputs in the blocked layout; for sample n, x is
 * the raw density and y_c (c = 0..2) the raw colour:
 *   sigma_n   = density(x + density_bias)
 *   rgb_{n,c} = sigmoid(y_c) = 1 / (1 + exp(-y_c))
 * The density activation is chosen at build time:
 *   DENSITY_TRUNC_EXP: density(x) = exp(min(x, EXP_MAX)), EXP_MAX < 88.7 so
 *                      that float32 exp cannot overflow; its gradient is taken
 *                      as exp(min(x, EXP_GRAD_MAX)) (truncated exponential)
 *   DENSITY_SOFTPLUS:  density(x) = log(1 + exp(x)) = log1p(exp(-|x|)) + max(x, 0),
 *                      gradient sigmoid(x)
 *   DENSITY_RELU:      density(x) = max(x, 0), gradient 1 if x > 0 else 0
 * Every formula here is finite for every finite input.
 *
 * One work-item handles one block of 16 samples as the lanes of a real16, so
 * that exp and friends run as vector calls (PoCL does not vectorize a
 * work-item loop around a scalar exp call).
 */

/* |x|, min and clamp as comparisons: PoCL 3.0 calls fabs, select and the
 * integer min and clamp out of line (as it does vload16 and vstore16: the
 * kernels read and write blocked rows through real16 pointers). */
inline real16 magnitude(const real16 x) { return x < 0 ? -x : x; }
inline int min_int(const int a, const int b) { return a < b ? a : b; }

/* Clamps are written as comparisons, not fmin/fmax, so that a NaN passes
 * through (fmin(NaN, c) = c would hide a diverged network from the loss). */
inline real16 clamp_above(const real16 x, const real c) { return x > c ? (real16)(c) : x; }
inline real16 clamp_below_zero(const real16 x) { return x < 0 ? (real16)(0) : x; }

/* sigmoid(y) = 1 / (1 + e^-y) = e^y / (1 + e^y), written with e = exp(-|y|)
 * <= 1 so that nothing overflows. */
inline real16 sigmoid(const real16 y)
{
    const real16 e = exp(-magnitude(y));
    return (y >= 0 ? (real16)(1) : e) / (1 + e);
}

/* sigmoid'(y) = sigmoid(y) sigmoid(-y) = e / (1 + e)^2 with e = exp(-|y|):
 * exact in both tails, unlike s (1 - s) once s rounds to 1. */
inline real16 sigmoid_grad(const real16 y)
{
    const real16 e = exp(-magnitude(y));
    return e / ((1 + e) * (1 + e));
}

#if defined(DENSITY_TRUNC_EXP)
inline real16 density(const real16 x) { return exp(clamp_above(x, (real)EXP_MAX)); }
inline real16 density_grad(const real16 x) { return exp(clamp_above(x, (real)EXP_GRAD_MAX)); }
#elif defined(DENSITY_SOFTPLUS)
inline real16 density(const real16 x) { return log1p(exp(-magnitude(x))) + clamp_below_zero(x); }
inline real16 density_grad(const real16 x) { return sigmoid(x); }
#elif defined(DENSITY_RELU)
inline real16 density(const real16 x) { return clamp_below_zero(x); }
inline real16 density_grad(const real16 x) { return x > 0 ? (real16)(1) : (real16)(0); }
#else
#error "field_head.cl: define DENSITY_TRUNC_EXP, DENSITY_SOFTPLUS or DENSITY_RELU"
#endif

/* Lanes 0..count-1 of v to out[stride * l]. */
inline void store_lanes(const real16 v, const int count, __global real *out, const int stride)
{
    const real *lanes = (const real *)&v;
    for (int l = 0; l < count; ++l)
        out[stride * l] = lanes[l];
}

/* in[stride * l] as lane l for l < count, zero in the other lanes: a whole
 * block as one vector of 16 loads, a partial one through memory. */
inline real16 load_lanes(const __global real *in, const int count, const int stride)
{
    if (count == BLOCK)
        return (real16)(in[0], in[stride], in[2 * stride], in[3 * stride], in[4 * stride],
                        in[5 * stride], in[6 * stride], in[7 * stride], in[8 * stride],
                        in[9 * stride], in[10 * stride], in[11 * stride], in[12 * stride],
                        in[13 * stride], in[14 * stride], in[15 * stride]);
    real16 v = 0;
    real *lanes = (real *)&v;
    for (int l = 0; l < count; ++l)
        lanes[l] = in[stride * l];
    return v;
}

/* Forward: one work-item per block b, samples 16 b .. 16 b + count - 1;
 * bounded by limit (common.h, "Bounded kernels"), as the backward is.
 * raw_density: real16 [NB][Fd] blocked, raw density at feature 0;
 * raw_colour: real16 [NB][Fc] blocked, raw colour at features c0 .. c0 + 2
 * (the tiny model passes one [NB, 4, 16] buffer as both, with c0 = 1);
 * sigma: real [S];  rgb: real [S, 3]; limit: int32 [1] */
__kernel void field_head_forward(int n_samples, __global const int *limit,
                                 __global const real16 *raw_density,
                                 const int density_features,
                                 __global const real16 *raw_colour,
                                 const int colour_features,
                                 const int colour_offset,
                                 const real density_bias,
                                 __global real *sigma,
                                 __global real *rgb)
{
    n_samples = min_int(n_samples, limit[0]);
    const int b = tail_first_global_id(0);
    const int first = b * BLOCK;
    if (first >= n_samples)
        return;
    const int count = min_int(BLOCK, n_samples - first);
    const real16 x = raw_density[density_features * b];
    store_lanes(density(x + density_bias), count, sigma + first, 1);
    for (int c = 0; c < 3; ++c) {
        const real16 y = raw_colour[colour_features * b + colour_offset + c];
        store_lanes(sigmoid(y), count, rgb + 3 * first + c, 3);
    }
}

/* Density alone (occupancy updates, density lattices, a cut's rounds):
 * sigma of samples 16 b .. 16 b + count - 1, one work-item per block b,
 * bounded by limit (common.h, "Bounded kernels").
 * raw_density: real16 [NB][Fd] blocked, raw density at feature 0;
 * sigma: real [S]; limit: int32 [1] */
__kernel void field_head_density_forward(int n_samples, __global const int *limit,
                                         __global const real16 *raw_density,
                                         const int density_features,
                                         const real density_bias,
                                         __global real *sigma)
{
    n_samples = min_int(n_samples, limit[0]);
    const int b = tail_first_global_id(0);
    const int first = b * BLOCK;
    if (first >= n_samples)
        return;
    const real16 x = raw_density[density_features * b];
    store_lanes(density(x + density_bias), min_int(BLOCK, n_samples - first), sigma + first, 1);
}

/* The backward is two kernels, one work-item per block b < n_blocks writing
 * all 16 lanes; lanes of padding samples (16 b + l >= n_samples) get zero.
 * Split so that a model whose colour network reads the density features can
 * run the colour backward, then its colour network, then add the density
 * gradient into feature 0 of that network's input gradient (accumulate). */

/* Lanes of block b below the bound, the count of its samples (0 to 16) */
inline int block_count(const int n_samples, const int b)
{
    const int count = n_samples - b * BLOCK;
    return count < 0 ? 0 : min_int(count, BLOCK);
}

/* d_raw_density[b, 0] (+)= dsigma * density'(x).
 * raw_density, d_raw_density: real16 [NB][Fd];  dsigma: real [S] */
__kernel void field_head_density_backward(int n_samples, __global const int *limit,
                                          int n_blocks,
                                          __global const real16 *raw_density,
                                          const int density_features,
                                          const real density_bias,
                                          __global const real *dsigma,
                                          const int accumulate,
                                          __global real16 *d_raw_density)
{
    n_samples = min_int(n_samples, limit[0]);
    n_blocks = min_int(n_blocks, (n_samples + BLOCK - 1) / BLOCK);
    const int b = tail_first_global_id(0);
    if (b >= n_blocks)
        return;
    const int count = block_count(n_samples, b);
    const real16 lane = (real16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const int at = density_features * b;
    const real16 x = raw_density[at];
    real16 dx = load_lanes(dsigma + b * BLOCK, count, 1) * density_grad(x + density_bias);
    dx = lane < count ? dx : (real16)(0);
    if (accumulate)
        dx += d_raw_density[at];
    d_raw_density[at] = dx;
}

/* d_raw_colour[b, c0 + c] = drgb[., c] * sigmoid'(y_c).
 * raw_colour, d_raw_colour: real16 [NB][Fc];  drgb: real [S, 3] */
__kernel void field_head_colour_backward(int n_samples, __global const int *limit,
                                         int n_blocks,
                                         __global const real16 *raw_colour,
                                         const int colour_features,
                                         const int colour_offset,
                                         __global const real *drgb,
                                         __global real16 *d_raw_colour)
{
    n_samples = min_int(n_samples, limit[0]);
    n_blocks = min_int(n_blocks, (n_samples + BLOCK - 1) / BLOCK);
    const int b = tail_first_global_id(0);
    if (b >= n_blocks)
        return;
    const int count = block_count(n_samples, b);
    const real16 lane = (real16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    for (int c = 0; c < 3; ++c) {
        const int at = colour_features * b + colour_offset + c;
        const real16 dy = load_lanes(drgb + 3 * b * BLOCK + c, count, 3)
                          * sigmoid_grad(raw_colour[at]);
        d_raw_colour[at] = lane < count ? dy : (real16)(0);
    }
}

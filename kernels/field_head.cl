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

/* sigmoid(y) = 1 / (1 + e^-y) = e^y / (1 + e^y), written with e = exp(-|y|)
 * <= 1 so that nothing overflows. */
inline real16 sigmoid(const real16 y)
{
    const real16 e = exp(-fabs(y));
    return select(e, (real16)(1), y >= 0) / (1 + e);
}

/* sigmoid'(y) = sigmoid(y) sigmoid(-y) = e / (1 + e)^2 with e = exp(-|y|):
 * exact in both tails, unlike s (1 - s) once s rounds to 1. */
inline real16 sigmoid_grad(const real16 y)
{
    const real16 e = exp(-fabs(y));
    return e / ((1 + e) * (1 + e));
}

/* Clamps are written as comparisons, not fmin/fmax, so that a NaN passes
 * through (fmin(NaN, c) = c would hide a diverged network from the loss). */
inline real16 clamp_above(const real16 x, const real c) { return x > c ? (real16)(c) : x; }
inline real16 clamp_below_zero(const real16 x) { return x < 0 ? (real16)(0) : x; }

#if defined(DENSITY_TRUNC_EXP)
inline real16 density(const real16 x) { return exp(clamp_above(x, (real)EXP_MAX)); }
inline real16 density_grad(const real16 x) { return exp(clamp_above(x, (real)EXP_GRAD_MAX)); }
#elif defined(DENSITY_SOFTPLUS)
inline real16 density(const real16 x) { return log1p(exp(-fabs(x))) + clamp_below_zero(x); }
inline real16 density_grad(const real16 x) { return sigmoid(x); }
#elif defined(DENSITY_RELU)
inline real16 density(const real16 x) { return clamp_below_zero(x); }
inline real16 density_grad(const real16 x) { return select((real16)(0), (real16)(1), x > 0); }
#else
#error "field_head.cl: define DENSITY_TRUNC_EXP, DENSITY_SOFTPLUS or DENSITY_RELU"
#endif

/* Lanes 0..count-1 of v to out[stride * l]. */
inline void store_lanes(const real16 v, const int count, __global real *out, const int stride)
{
    real lanes[BLOCK];
    vstore16(v, 0, lanes);
    for (int l = 0; l < count; ++l)
        out[stride * l] = lanes[l];
}

/* in[stride * l] as lane l for l < count, zero in the other lanes. */
inline real16 load_lanes(const __global real *in, const int count, const int stride)
{
    real lanes[BLOCK];
    for (int l = 0; l < BLOCK; ++l)
        lanes[l] = l < count ? in[stride * l] : (real)0;
    return vload16(0, lanes);
}

/* Forward: one work-item per block b, samples 16 b .. 16 b + count - 1;
 * bounded by limit (common.h, "Bounded kernels"), as the backward is.
 * raw_density: real [NB, Fd, 16] blocked, raw density at feature 0;
 * raw_colour: real [NB, Fc, 16] blocked, raw colour at features c0 .. c0 + 2
 * (the tiny model passes one [NB, 4, 16] buffer as both, with c0 = 1);
 * sigma: real [S];  rgb: real [S, 3]; limit: int32 [1] */
__kernel void field_head_forward(int n_samples, __global const int *limit,
                                 __global const real *raw_density,
                                 const int density_features,
                                 __global const real *raw_colour,
                                 const int colour_features,
                                 const int colour_offset,
                                 const real density_bias,
                                 __global real *sigma,
                                 __global real *rgb)
{
    n_samples = min(n_samples, limit[0]);
    const int b = tail_first_global_id(0);
    const int first = b * BLOCK;
    if (first >= n_samples)
        return;
    const int count = min(BLOCK, n_samples - first);
    const real16 x = vload16(density_features * b, raw_density);
    store_lanes(density(x + density_bias), count, sigma + first, 1);
    for (int c = 0; c < 3; ++c) {
        const real16 y = vload16(colour_features * b + colour_offset + c, raw_colour);
        store_lanes(sigmoid(y), count, rgb + 3 * first + c, 3);
    }
}

/* Density alone (occupancy updates, density lattices, a cut's rounds):
 * sigma of samples 16 b .. 16 b + count - 1, one work-item per block b,
 * bounded by limit (common.h, "Bounded kernels").
 * raw_density: real [NB, Fd, 16] blocked, raw density at feature 0;
 * sigma: real [S]; limit: int32 [1] */
__kernel void field_head_density_forward(int n_samples, __global const int *limit,
                                         __global const real *raw_density,
                                         const int density_features,
                                         const real density_bias,
                                         __global real *sigma)
{
    n_samples = min(n_samples, limit[0]);
    const int b = tail_first_global_id(0);
    const int first = b * BLOCK;
    if (first >= n_samples)
        return;
    const real16 x = vload16(density_features * b, raw_density);
    store_lanes(density(x + density_bias), min(BLOCK, n_samples - first), sigma + first, 1);
}

/* The backward is two kernels, one work-item per block b < n_blocks writing
 * all 16 lanes; lanes of padding samples (16 b + l >= n_samples) get zero.
 * Split so that a model whose colour network reads the density features can
 * run the colour backward, then its colour network, then add the density
 * gradient into feature 0 of that network's input gradient (accumulate). */

/* d_raw_density[b, 0] (+)= dsigma * density'(x).
 * raw_density, d_raw_density: real [NB, Fd, 16];  dsigma: real [S] */
__kernel void field_head_density_backward(int n_samples, __global const int *limit,
                                          int n_blocks,
                                          __global const real *raw_density,
                                          const int density_features,
                                          const real density_bias,
                                          __global const real *dsigma,
                                          const int accumulate,
                                          __global real *d_raw_density)
{
    n_samples = min(n_samples, limit[0]);
    n_blocks = min(n_blocks, (n_samples + BLOCK - 1) / BLOCK);
    const int b = tail_first_global_id(0);
    if (b >= n_blocks)
        return;
    const int first = b * BLOCK;
    const int count = clamp(n_samples - first, 0, BLOCK);
    const real16 lane = (real16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const int at = density_features * b;
    const real16 x = vload16(at, raw_density);
    real16 dx = select((real16)(0),
                       load_lanes(dsigma + first, count, 1) * density_grad(x + density_bias),
                       lane < count);
    if (accumulate)
        dx += vload16(at, d_raw_density);
    vstore16(dx, at, d_raw_density);
}

/* d_raw_colour[b, c0 + c] = drgb[., c] * sigmoid'(y_c).
 * raw_colour, d_raw_colour: real [NB, Fc, 16];  drgb: real [S, 3] */
__kernel void field_head_colour_backward(int n_samples, __global const int *limit,
                                         int n_blocks,
                                         __global const real *raw_colour,
                                         const int colour_features,
                                         const int colour_offset,
                                         __global const real *drgb,
                                         __global real *d_raw_colour)
{
    n_samples = min(n_samples, limit[0]);
    n_blocks = min(n_blocks, (n_samples + BLOCK - 1) / BLOCK);
    const int b = tail_first_global_id(0);
    if (b >= n_blocks)
        return;
    const int first = b * BLOCK;
    const int count = clamp(n_samples - first, 0, BLOCK);
    const real16 lane = (real16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    for (int c = 0; c < 3; ++c) {
        const int at = colour_features * b + colour_offset + c;
        const real16 y = vload16(at, raw_colour);
        const real16 dy = load_lanes(drgb + 3 * first + c, count, 3) * sigmoid_grad(y);
        vstore16(select((real16)(0), dy, lane < count), at, d_raw_colour);
    }
}

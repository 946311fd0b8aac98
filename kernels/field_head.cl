/* field_head.cl: the NeRF output activations, between the MLP's raw output
 * and compositing, and their backward.
 *
 * raw is the MLP output in the blocked layout, real [NB, 4, 16]; for sample
 * n, feature 0 is the raw density x and features 1..3 the raw colour y_c:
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

#define RAW_FEATURES 4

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

#if defined(DENSITY_TRUNC_EXP)
inline real16 density(const real16 x) { return exp(fmin(x, (real)EXP_MAX)); }
inline real16 density_grad(const real16 x) { return exp(fmin(x, (real)EXP_GRAD_MAX)); }
#elif defined(DENSITY_SOFTPLUS)
inline real16 density(const real16 x) { return log1p(exp(-fabs(x))) + fmax(x, (real)0); }
inline real16 density_grad(const real16 x) { return sigmoid(x); }
#elif defined(DENSITY_RELU)
inline real16 density(const real16 x) { return fmax(x, (real)0); }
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

/* Forward: one work-item per block b, samples 16 b .. 16 b + count - 1.
 * raw: real [NB, 4, 16] blocked;  sigma: real [S];  rgb: real [S, 3] */
__kernel void field_head_forward(const int n_samples,
                                 __global const real *raw,
                                 const real density_bias,
                                 __global real *sigma,
                                 __global real *rgb)
{
    const int b = get_global_id(0);
    const int first = b * BLOCK;
    if (first >= n_samples)
        return;
    const int count = min(BLOCK, n_samples - first);
    const real16 x = vload16(RAW_FEATURES * b, raw);
    store_lanes(density(x + density_bias), count, sigma + first, 1);
    for (int c = 0; c < 3; ++c) {
        const real16 y = vload16(RAW_FEATURES * b + 1 + c, raw);
        store_lanes(sigmoid(y), count, rgb + 3 * first + c, 3);
    }
}

/* Backward: one work-item per block b < n_blocks, writing all 16 lanes;
 * lanes of padding samples (16 b + l >= n_samples) get zero gradients.
 * raw, draw: real [NB, 4, 16] blocked;  dsigma: real [S];  drgb: real [S, 3] */
__kernel void field_head_backward(const int n_samples,
                                  const int n_blocks,
                                  __global const real *raw,
                                  const real density_bias,
                                  __global const real *dsigma,
                                  __global const real *drgb,
                                  __global real *draw)
{
    const int b = get_global_id(0);
    if (b >= n_blocks)
        return;
    const int first = b * BLOCK;
    const int count = clamp(n_samples - first, 0, BLOCK);
    const real16 lane = (real16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const real16 zero = (real16)(0);
    const real16 x = vload16(RAW_FEATURES * b, raw);
    const real16 dx = load_lanes(dsigma + first, count, 1) * density_grad(x + density_bias);
    vstore16(select(zero, dx, lane < count), RAW_FEATURES * b, draw);
    for (int c = 0; c < 3; ++c) {
        const real16 y = vload16(RAW_FEATURES * b + 1 + c, raw);
        const real16 dy = load_lanes(drgb + 3 * first + c, count, 3) * sigmoid_grad(y);
        vstore16(select(zero, dy, lane < count), RAW_FEATURES * b + 1 + c, draw);
    }
}

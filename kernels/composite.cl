/* composite.cl: front-to-back volume compositing of packed rays, and its
 * backward.
 *
 * Per ray r with samples i = start .. start+count-1 (packed_info[r]):
 *   x_i     = sigma_i dt_i,            dt_i = t_end_i - t_start_i
 *   tau_i   = sum_{j<i} x_j            (log-space transmittance)
 *   T_i     = exp(-tau_i),  alpha_i = -expm1(-x_i),  w_i = T_i alpha_i
 *   color   = sum_i w_i c_i + T_N bg,  opacity = sum_i w_i = 1 - T_N,
 *   depth   = sum_i w_i (t_start_i + t_end_i) / 2
 * T_N = exp(-tau_N) is the transmittance left after the last sample; the
 * kernels use it (and -expm1(-tau_N) for the opacity) instead of 1 - sum w,
 * which is the same quantity without the cancellation.
 *
 * A sample with dt = 0 contributes nothing (x = 0 even when sigma = +inf).
 * No cumulative product of (1 - alpha), no division by T, no epsilon.
 *
 * Early ray termination (build with -DTRANSMITTANCE_STOP=T_stop, e.g. 1e-4):
 * a ray stops before the first sample i with T_i < T_stop, i.e. with
 * tau_i > -log(T_stop), as if its samples from i on were empty. The samples
 * dropped would add sum_{j>=i} w_j c_j + T_N bg, the kept ones add T_i bg,
 * both in [0, T_i max(c, bg)], so each colour channel is off by less than
 * T_stop max(max_j c_j, bg) and the opacity by less than T_stop (the depth by
 * less than T_stop t_far). The backward is the exact gradient of the stopped
 * forward: dropped samples get zero gradients. Without the define (the
 * default) nothing stops.
 *
 * Distortion loss (build with -DDISTORTION=lambda, the backward only): the
 * backward adds the gradient of lambda / R sum_r L_dist(r), mip-NeRF 360's
 * regulariser (Barron et al. 2022, eq. 15), to the colour loss's:
 *   L_dist = sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 ds_i,
 * over the samples' intervals [s(t_start_i), s(t_end_i)] (midpoint m_i,
 * width ds_i) in the normalised ray distance
 *   s(t) = (t - n) / (f - n)                (bounded scenes), or
 *   s(t) = (1/n - 1/t) / (1/n - 1/f)        (DISTORTION_DISPARITY: unbounded),
 * n, f = DISTORTION_NEAR, DISTORTION_FAR, the scene's ray range. It is small
 * when a ray's weight gathers in one short interval and large when it is
 * spread along the ray as a fog. With P_k = sum_{j<k} w_j, Q_k = sum_{j<k}
 * w_j m_j and P, Q their totals over the ray (samples sorted along it),
 *   dL_dist/dw_k = 2 (m_k (2 P_k - P) + Q - 2 Q_k) + 2/3 w_k ds_k,
 * which enters the backward below as a term of g_k, L being linear in the
 * w's to first order whatever its form. An extra chunked sweep makes the
 * weights and keeps P_k, Q_k in drgb (as scratch, overwritten after use).
 *
 * tau is a compensated (Neumaier) sum: a plain float32 running sum of many
 * similar optical depths rounds the same way at every step, and 4095 steps
 * of 69/4095 were off by ~1e-3 in tau, hence ~1e-3 relative in every T
 * behind them (tests/test_numerics_composite.py); compensated, tau carries
 * about one rounding whatever the number of samples.
 *
 * Weights come CHUNK samples at a time: a scalar sweep puts each sample's
 * x_i and tau_i into the lanes of a chunk, one real16 exp and one expm1
 * weigh the whole chunk, and a second scalar sweep adds the terms in sample
 * order. A work-item per ray loops over a data-dependent number of samples,
 * which PoCL's vectoriser (LLVM 14) cannot vectorise across rays: sample by
 * sample it called a scalar exp and expm1 each time, ~4x slower. Unused
 * lanes hold x = tau = 0 (weight 0, never read).
 */

#define CHUNK 16

/* Optical depths above this are opaque in any precision (exp(-1e4) is 0 even
 * in float64), so the clamp changes no result but keeps tau finite: an
 * opaque +inf (or a sigma dt that overflows) cannot make the compensated sum
 * inf - inf = NaN. A NaN density stays NaN. */
#define OPTICAL_DEPTH_MAX ((real)1e4)

/* Neumaier's compensated summation of non-negative terms: after each call
 * *sum + *comp is the sum of the terms so far to about one rounding. */
inline void compensated_add(real *sum, real *comp, const real x)
{
    const real t = *sum + x;
    *comp += *sum >= x ? (*sum - t) + x : (x - t) + *sum;
    *sum = t;
}

#ifdef TRANSMITTANCE_STOP
/* Whether a ray whose optical depth so far is tau stops: T = exp(-tau) < T_stop. */
inline bool transmittance_negligible(const real tau)
{
    return tau > -log((real)TRANSMITTANCE_STOP);
}
#else
inline bool transmittance_negligible(const real tau)
{
    return false;
}
#endif

/* x = sigma dt, defined as 0 for an empty interval so that inf * 0 cannot
 * produce a NaN, and at most OPTICAL_DEPTH_MAX. */
inline real optical_depth(const real sigma, const real dt)
{
    const real x = dt > (real)0 ? sigma * dt : (real)0;
    return x > OPTICAL_DEPTH_MAX ? OPTICAL_DEPTH_MAX : x;
}

#ifdef DISTORTION
#if !defined(DISTORTION_NEAR) || !defined(DISTORTION_FAR) || !defined(DISTORTION_DISPARITY)
#error "DISTORTION needs DISTORTION_NEAR, DISTORTION_FAR and DISTORTION_DISPARITY"
#endif
/* s(t), the normalised ray distance of the distortion loss (file doc). */
inline real distortion_s(const real t)
{
    const real n = (real)DISTORTION_NEAR, f = (real)DISTORTION_FAR;
#if DISTORTION_DISPARITY
    return ((real)1 / n - (real)1 / t) / ((real)1 / n - (real)1 / f);
#else
    return (t - n) / (f - n);
#endif
}

inline real distortion_midpoint(const real t0, const real t1)
{
    return (real)0.5 * (distortion_s(t0) + distortion_s(t1));
}
#endif

/* Forward: one work-item per ray.
 * packed_info: int32 [R, 2] (start, count)
 * sigma, t_start, t_end: real [S];  rgb: real [S, 3]
 * background: real [R or 1, 3], read at r * bg_stride (bg_stride 3 or 0)
 * color: real [R, 3];  opacity, depth: real [R] */
__kernel void composite_forward(const int n_rays,
                                __global const int *packed_info,
                                __global const real *sigma,
                                __global const real *rgb,
                                __global const real *t_start,
                                __global const real *t_end,
                                __global const real *background,
                                const int bg_stride,
                                __global real *color,
                                __global real *opacity,
                                __global real *depth)
{
    const int r = get_global_id(0);
    if (r >= n_rays)
        return;
    const int start = packed_info[2 * r];
    const int end = start + packed_info[2 * r + 1];

    real tau_sum = 0, tau_comp = 0, c0 = 0, c1 = 0, c2 = 0, d = 0;
    bool stopped = false;
    for (int first = start; first < end && !stopped; first += CHUNK) {
        real x[CHUNK], tau[CHUNK], w[CHUNK];
        int kept = 0; /* samples first .. first + kept - 1 are composited */
        for (; kept < CHUNK && first + kept < end; ++kept) {
            const int i = first + kept;
            tau[kept] = tau_sum + tau_comp;
            if (transmittance_negligible(tau[kept])) {
                stopped = true;
                break;
            }
            x[kept] = optical_depth(sigma[i], t_end[i] - t_start[i]);
            compensated_add(&tau_sum, &tau_comp, x[kept]);
        }
        for (int l = kept; l < CHUNK; ++l)
            x[l] = tau[l] = 0;
        vstore16(exp(-vload16(0, tau)) * -expm1(-vload16(0, x)), 0, w);
        for (int l = 0; l < kept; ++l) {
            const int i = first + l;
            c0 += w[l] * rgb[3 * i];
            c1 += w[l] * rgb[3 * i + 1];
            c2 += w[l] * rgb[3 * i + 2];
            d += w[l] * (real)0.5 * (t_start[i] + t_end[i]);
        }
    }
    const real tau = tau_sum + tau_comp;
    const real t_left = exp(-tau);
    const __global real *bg = background + r * bg_stride;
    color[3 * r] = c0 + t_left * bg[0];
    color[3 * r + 1] = c1 + t_left * bg[1];
    color[3 * r + 2] = c2 + t_left * bg[2];
    opacity[r] = -expm1(-tau);
    depth[r] = d;
}

/* Backward: one work-item per ray.
 *
 * With the per-sample value g_i = dL/dcolor . c_i + dL/dopacity
 * + dL/ddepth m_i (m_i the interval midpoint) and the background value
 * g_bg = dL/dcolor . bg, the loss is L(sum_i w_i g_i + T_N g_bg) to first
 * order, and
 *   dL/dx_k   = T_{k+1} g_k - S_k,   S_k = sum_{i>k} w_i g_i + T_N g_bg,
 *   dL/dsigma_k = dt_k dL/dx_k,      dL/dc_k = w_k dL/dcolor,
 *   dL/dbg    = T_N dL/dcolor.
 * S_k is accumulated as a true suffix sum in a reverse sweep. The exclusive
 * prefix tau_k is needed in that reverse order, so a first forward sweep
 * writes it into dsigma (used as scratch), which the reverse sweep then
 * overwrites with the gradient. With early termination both sweeps end at
 * the ray's stop sample, and the samples from there on get zeros.
 *
 * dcolor: real [R, 3];  dopacity, ddepth: real [R]
 * dsigma: real [S];  drgb: real [S, 3]
 * dbackground: real [R, 3] per ray (the caller sums it for a shared
 * background), written only when dbg_out is nonzero. */
__kernel void composite_backward(const int n_rays,
                                 __global const int *packed_info,
                                 __global const real *sigma,
                                 __global const real *rgb,
                                 __global const real *t_start,
                                 __global const real *t_end,
                                 __global const real *background,
                                 const int bg_stride,
                                 __global const real *dcolor,
                                 __global const real *dopacity,
                                 __global const real *ddepth,
                                 __global real *dsigma,
                                 __global real *drgb,
                                 const int dbg_out,
                                 __global real *dbackground)
{
    const int r = get_global_id(0);
    if (r >= n_rays)
        return;
    const int start = packed_info[2 * r];
    const int end = start + packed_info[2 * r + 1];
    const real dc0 = dcolor[3 * r], dc1 = dcolor[3 * r + 1], dc2 = dcolor[3 * r + 2];
#ifdef COLOUR_LOSS_ONLY
    /* built for a loss on the colour alone: dL/dopacity = dL/ddepth = 0, and
     * neither buffer is read */
    const real dop = 0, ddep = 0;
#else
    const real dop = dopacity[r], ddep = ddepth[r];
#endif

    real tau_sum = 0, tau_comp = 0;
    int stop = end; /* the first sample dropped by early termination */
    for (int i = start; i < end; ++i) {
        if (transmittance_negligible(tau_sum + tau_comp)) {
            stop = i;
            break;
        }
        dsigma[i] = tau_sum + tau_comp;
        compensated_add(&tau_sum, &tau_comp, optical_depth(sigma[i], t_end[i] - t_start[i]));
    }
    const real tau = tau_sum + tau_comp;
    for (int i = stop; i < end; ++i) {
        dsigma[i] = 0;
        drgb[3 * i] = drgb[3 * i + 1] = drgb[3 * i + 2] = 0;
    }

#ifdef DISTORTION
    const real dist_scale = (real)DISTORTION / (real)n_rays;
    real p_total = 0, q_total = 0; /* P and Q of the file doc */
    for (int first = start; first < stop; first += CHUNK) {
        real x[CHUNK], tau[CHUNK], w[CHUNK];
        for (int l = 0; l < CHUNK; ++l) {
            const int i = first + l;
            x[l] = i < stop ? optical_depth(sigma[i], t_end[i] - t_start[i]) : (real)0;
            tau[l] = i < stop ? dsigma[i] : (real)0;
        }
        vstore16(exp(-vload16(0, tau)) * -expm1(-vload16(0, x)), 0, w);
        for (int l = 0; l < CHUNK && first + l < stop; ++l) {
            const int i = first + l;
            drgb[3 * i + 1] = p_total;
            drgb[3 * i + 2] = q_total;
            p_total += w[l];
            q_total += w[l] * distortion_midpoint(t_start[i], t_end[i]);
        }
    }
#endif

    const real t_left = exp(-tau);
    const __global real *bg = background + r * bg_stride;
    real suffix = t_left * (dc0 * bg[0] + dc1 * bg[1] + dc2 * bg[2]);
    /* the reverse sweep, CHUNK samples first .. last - 1 at a time */
    for (int last = stop; last > start; last -= CHUNK) {
        const int first = last - CHUNK > start ? last - CHUNK : start;
        real x[CHUNK], tau[CHUNK], w[CHUNK], t_next[CHUNK];
        for (int l = 0; l < CHUNK; ++l) {
            const int i = first + l;
            x[l] = i < last ? optical_depth(sigma[i], t_end[i] - t_start[i]) : (real)0;
            tau[l] = i < last ? dsigma[i] : (real)0;
        }
        const real16 xv = vload16(0, x), tv = vload16(0, tau);
        vstore16(exp(-tv) * -expm1(-xv), 0, w);
        vstore16(exp(-(tv + xv)), 0, t_next);
        for (int i = last - 1; i >= first; --i) {
            const int l = i - first;
            const real dt = t_end[i] - t_start[i];
            const real c0 = rgb[3 * i], c1 = rgb[3 * i + 1], c2 = rgb[3 * i + 2];
            real g = dc0 * c0 + dc1 * c1 + dc2 * c2 + dop
                     + ddep * (real)0.5 * (t_start[i] + t_end[i]);
#ifdef DISTORTION
            {
                const real m = distortion_midpoint(t_start[i], t_end[i]);
                const real ds = distortion_s(t_end[i]) - distortion_s(t_start[i]);
                const real p = drgb[3 * i + 1], q = drgb[3 * i + 2];
                g += dist_scale * ((real)2 * (m * ((real)2 * p - p_total) + q_total - (real)2 * q)
                                   + (real)(2.0 / 3.0) * w[l] * ds);
            }
#endif
            dsigma[i] = dt > (real)0 ? dt * (t_next[l] * g - suffix) : (real)0;
            drgb[3 * i] = w[l] * dc0;
            drgb[3 * i + 1] = w[l] * dc1;
            drgb[3 * i + 2] = w[l] * dc2;
            suffix += w[l] * g;
        }
    }
    if (dbg_out) {
        dbackground[3 * r] = t_left * dc0;
        dbackground[3 * r + 1] = t_left * dc1;
        dbackground[3 * r + 2] = t_left * dc2;
    }
}

/* adam.cl: one Adam step (Kingma & Ba 2015) over a flat parameter buffer, in
 * place, with torch.optim.Adam semantics. For element i at step t (1-based):
 *   g     = grad + weight_decay * param          (L2 penalty, as torch.optim.Adam)
 *   m     = beta1 m + (1 - beta1) g   = m + (1 - beta1) (g - m)
 *   v     = beta2 v + (1 - beta2) g^2 = v + (1 - beta2) (g^2 - v)
 *   param = param - lr (m / bias1) / (sqrt(v / bias2) + eps)
 *         = param - step_size m / (sqrt(v) + eps_hat)
 * with bias1 = 1 - beta1^t, bias2 = 1 - beta2^t, and (multiplying the
 * numerator and the denominator by sqrt(bias2))
 *   step_size = lr sqrt(bias2) / bias1,   eps_hat = eps sqrt(bias2),
 * the same for every element. The host computes 1 - beta, step_size and
 * eps_hat in double precision (1 - beta cancels badly in float32 for beta
 * near 1: 1 - 0.999f is 0.001 to only 1.3e-5) and passes them as arguments
 * each step. Per element that leaves one root and one division: the two
 * divisions by the bias corrections made the float32 kernel bound by the
 * divider instead of by memory.
 *
 * g is clamped to +-GRAD_MAX (2^60 in float32, 2^500 in float64) so that g^2
 * cannot overflow: unclamped, a float32 gradient above 1.8e19 made v = inf,
 * a zero step, and on the next step v + (1 - beta2) (g^2 - v) = inf - inf =
 * NaN in the parameter (tests/test_numerics_mlp_adam.py). Adam's step is
 * invariant to the scale of the gradients, so the clamp changes the result
 * only where gradients beyond 2^60 differ among themselves; an infinite
 * gradient becomes a step of at most lr. A NaN gradient stays NaN.
 *
 * guard[0] is the step's loss: when it is not finite the step is skipped
 * (nothing is written), so a diverged step leaves the parameters and moments
 * as they were before it, for the trainer to diagnose.
 *
 * Work layout. PoCL (3.0, LLVM 14) vectorizes explicit real16 arithmetic,
 * not a scalar kernel, and calls its builtins instead of inlining them: a
 * scalar kernel made calls to fabs, copysign and sqrt per element and moved
 * ~13 GB/s on 4M float32 elements; this one makes one sqrt call per 16
 * lanes, reads the guard once per work-item, and runs within ~10-20% of a
 * copy kernel with the same traffic. The buffer is read as n / 16 full
 * blocks of 16 elements and a tail of n % 16: work-item w updates the full
 * blocks [w ITEM_BLOCKS, (w + 1) ITEM_BLOCKS), and work-item 0 also the
 * tail, in a real16 of which only the first n % 16 lanes are read and
 * written.
 */

#ifdef REAL_IS_DOUBLE
#define GRAD_MAX 0x1p500
#else
#define GRAD_MAX 0x1p60f
#endif

#define INLINE inline __attribute__((always_inline))

/* One Adam step on 16 elements: p, m, v updated in place from grad. */
INLINE void adam_update(real16 *p, const real16 grad, real16 *m, real16 *v,
                        const real one_minus_beta1, const real one_minus_beta2,
                        const real weight_decay, const real step_size, const real eps_hat)
{
    const real16 g_raw = grad + weight_decay * *p, limit = (real16)(GRAD_MAX);
    /* comparisons with NaN are false: a NaN gradient passes unclamped */
    const real16 g = g_raw > limit ? limit : g_raw < -limit ? -limit : g_raw;
    *m += one_minus_beta1 * (g - *m);
    *v += one_minus_beta2 * (g * g - *v);
    *p -= step_size * *m / (sqrt(*v) + eps_hat);
}

/* param, grad, m, v: real [n], flat views of one parameter tensor, its
 * gradient and its two moment estimates, each at the start of its buffer (so
 * aligned for real16: OpenCL aligns buffers to at least the largest built-in
 * type, a long16); guard: real [>= 1].
 * Global size: at least ceil(n / (16 ITEM_BLOCKS)) work-items. */
__kernel void adam_step(const int n,
                        __global const real *guard,
                        __global real *param,
                        __global const real *grad,
                        __global real *m,
                        __global real *v,
                        const real one_minus_beta1, const real one_minus_beta2,
                        const real weight_decay, const real step_size, const real eps_hat)
{
    if (!isfinite(guard[0]))
        return;
    __global real16 *param16 = (__global real16 *)param, *m16 = (__global real16 *)m,
                    *v16 = (__global real16 *)v;
    __global const real16 *grad16 = (__global const real16 *)grad;
    const int full = n / BLOCK;
    const int first = get_global_id(0) * ITEM_BLOCKS;
    const int end = min(first + ITEM_BLOCKS, full);
    for (int b = first; b < end; ++b) {
        real16 p_b = param16[b], m_b = m16[b], v_b = v16[b];
        adam_update(&p_b, grad16[b], &m_b, &v_b, one_minus_beta1, one_minus_beta2,
                    weight_decay, step_size, eps_hat);
        param16[b] = p_b;
        m16[b] = m_b;
        v16[b] = v_b;
    }

    const int tail = n - full * BLOCK, base = full * BLOCK;
    if (get_global_id(0) != 0 || tail == 0)
        return;
    real16 p_t = 0, g_t = 0, m_t = 0, v_t = 0; /* lanes past the tail: zeros, unused */
    real *p_l = (real *)&p_t, *g_l = (real *)&g_t, *m_l = (real *)&m_t, *v_l = (real *)&v_t;
    for (int l = 0; l < tail; ++l) {
        p_l[l] = param[base + l];
        g_l[l] = grad[base + l];
        m_l[l] = m[base + l];
        v_l[l] = v[base + l];
    }
    adam_update(&p_t, g_t, &m_t, &v_t, one_minus_beta1, one_minus_beta2,
                weight_decay, step_size, eps_hat);
    for (int l = 0; l < tail; ++l) {
        param[base + l] = p_l[l];
        m[base + l] = m_l[l];
        v[base + l] = v_l[l];
    }
}

/* adam.cl: one Adam step (Kingma & Ba 2015) over a flat parameter buffer, in
 * place, with torch.optim.Adam semantics. For element i at step t (1-based):
 *   g     = grad + weight_decay * param          (L2 penalty, as torch.optim.Adam)
 *   m     = beta1 m + (1 - beta1) g   = m + (1 - beta1) (g - m)
 *   v     = beta2 v + (1 - beta2) g^2 = v + (1 - beta2) (g^2 - v)
 *   param = param - lr * (m / bias1) / (sqrt(v / bias2) + eps)
 * with bias1 = 1 - beta1^t, bias2 = 1 - beta2^t. The host computes 1 - beta
 * and the bias corrections in double precision (1 - beta cancels badly in
 * float32 for beta near 1: 1 - 0.999f is 0.001 to only 1.3e-5) and passes
 * them, the learning rate included, as arguments each step.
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
 */

#ifdef REAL_IS_DOUBLE
#define GRAD_MAX 0x1p500
#else
#define GRAD_MAX 0x1p60f
#endif

/* param, grad, m, v: real [n], flat views of one parameter tensor, its
 * gradient and its two moment estimates; guard: real [>= 1]. */
__kernel void adam_step(const int n,
                        __global const real *guard,
                        __global real *param,
                        __global const real *grad,
                        __global real *m,
                        __global real *v,
                        const real one_minus_beta1, const real one_minus_beta2,
                        const real eps, const real weight_decay,
                        const real lr, const real bias1, const real bias2)
{
    const int i = get_global_id(0);
    if (i >= n || !isfinite(guard[0]))
        return;
    const real g_raw = grad[i] + weight_decay * param[i];
    const real g = fabs(g_raw) > GRAD_MAX ? copysign((real)GRAD_MAX, g_raw) : g_raw;
    const real m_i = m[i] + one_minus_beta1 * (g - m[i]);
    const real v_i = v[i] + one_minus_beta2 * (g * g - v[i]);
    m[i] = m_i;
    v[i] = v_i;
    param[i] -= lr * (m_i / bias1) / (sqrt(v_i / bias2) + eps);
}

/* loss.cl: per-ray colour loss, its gradient, and a deterministic mean.
 *
 * Over the n = 3R elements of pred and target (real [R, 3], flat), with the
 * residual d = pred - target:
 *   loss  = (1/n) sum l(d)          mse = (1/n) sum d^2
 *   dpred = l'(d) / n               (gradient of the mean loss)
 * where, by build define,
 *   LOSS_MSE:    l(d) = d^2,                          l'(d) = 2 d
 *   LOSS_HUBER:  l(d) = d^2 / 2        if |d| < delta, l'(d) = clamp(d, -delta, delta)
 *                     = delta (|d| - delta / 2) else
 *                (the torch.nn.functional.huber_loss convention; delta = HUBER_DELTA),
 *                written branch-free as l(d) = c (|d| - c / 2), c = min(|d|, delta).
 *
 * The sums are reduced without atomics in a fixed order, so the result is the
 * same on every run: loss_partial sums each work-group of GROUP_SIZE
 * elements with a tree, loss_final (one work-group) sums the partials with a
 * strided loop per work-item followed by the same tree.
 *
 * Build defines: LOSS_MSE or LOSS_HUBER (with HUBER_DELTA), GROUP_SIZE (a
 * power of two, the local size of both kernels).
 */

#if defined(LOSS_MSE)
inline real element_loss(const real d) { return d * d; }
inline real element_grad(const real d) { return 2 * d; }
#elif defined(LOSS_HUBER)
inline real element_loss(const real d)
{
    const real c = fmin(fabs(d), (real)HUBER_DELTA);
    return c * (fabs(d) - c / 2);
}
inline real element_grad(const real d) { return clamp(d, -(real)HUBER_DELTA, (real)HUBER_DELTA); }
#else
#error "loss.cl: define LOSS_MSE or LOSS_HUBER"
#endif

/* Sum of x over the work-group, returned to every work-item. The pairing is
 * fixed by GROUP_SIZE, so the rounding is the same on every run. */
inline real2 group_sum(__local real2 *sums, const real2 x)
{
    const int lid = get_local_id(0);
    sums[lid] = x;
    for (int width = GROUP_SIZE / 2; width > 0; width /= 2) {
        barrier(CLK_LOCAL_MEM_FENCE);
        if (lid < width)
            sums[lid] += sums[lid + width];
    }
    barrier(CLK_LOCAL_MEM_FENCE);
    return sums[0];
}

/* One work-item per element.
 * pred, target: real [n] (flat [R, 3]);  dpred: real [n] = l'(d) / n
 * partials: real2 [ceil(n / GROUP_SIZE)], per work-group (sum l(d), sum d^2) */
__kernel __attribute__((reqd_work_group_size(GROUP_SIZE, 1, 1)))
void loss_partial(const int n,
                  __global const real *pred,
                  __global const real *target,
                  __global real *dpred,
                  __global real2 *partials)
{
    __local real2 sums[GROUP_SIZE];
    const int i = get_global_id(0);
    real2 terms = (real2)(0);
    if (i < n) {
        const real d = pred[i] - target[i];
        dpred[i] = element_grad(d) / (real)n;
        terms = (real2)(element_loss(d), d * d);
    }
    const real2 total = group_sum(sums, terms);
    if (get_local_id(0) == 0)
        partials[get_group_id(0)] = total;
}

/* Exactly one work-group.
 * partials: real2 [n_partials];  loss: real [2] = (mean loss, mean squared
 * error) over the n elements */
__kernel __attribute__((reqd_work_group_size(GROUP_SIZE, 1, 1)))
void loss_final(const int n,
                const int n_partials,
                __global const real2 *partials,
                __global real *loss)
{
    __local real2 sums[GROUP_SIZE];
    const int lid = get_local_id(0);
    real2 strided = (real2)(0);
    for (int k = lid; k < n_partials; k += GROUP_SIZE)
        strided += partials[k];
    const real2 total = group_sum(sums, strided);
    if (lid == 0)
        vstore2(total / (real)n, 0, loss);
}

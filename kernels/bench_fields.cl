/* bench_fields.cl: analytic density fields for the quadrature benchmark of
 * `clnerf bench`, evaluated at the midpoints of packed samples.
 *
 * Sample s < total[0] of ray r = ray_indices[s] sits at
 *   x = o_r + d_r (t_start_s + t_end_s) / 2        (world coordinates)
 * and gets sigma_s = sigma(x), rgb_s = c(x). The field is chosen at build
 * time; its parameters come in one flat buffer `params`:
 *   FIELD_BLOBS  (N_BLOBS blobs, 8 values each: centre xyz, std s, peak A,
 *                colour rgb): sigma_k = A_k exp(-|x - c_k|^2 / (2 s_k^2)),
 *                sigma = sum_k sigma_k, c = sum_k sigma_k colour_k / sigma
 *                (the mean colour where every sigma_k underflows);
 *   FIELD_SLAB   (normal xyz, offset p, width w, peak A, then a plane wave):
 *                sigma = A exp(-(x.n - p)^2 / (2 w^2));
 *   FIELD_SPHERE (centre xyz, radius, density A, then a plane wave):
 *                sigma = A where |x - centre| < radius, else 0.
 * Plane-wave colour (8 values: wave vector k xyz, phases xyz, mean a,
 * amplitude b): c_channel = a + b sin(k.x + phase_channel).
 *
 * t_starts, t_ends: real [S]; ray_indices: int32 [S]; origins, directions:
 * real [R, 3]; params: real [P]; sigma: real [S]; rgb: real [S, 3].
 */

inline real3 plane_wave_colour(const real3 x, __global const real *wave)
{
    const real phase = dot(load_real3(0, wave), x);
    const real3 phases = load_real3(1, wave);
    return wave[6] + wave[7] * sin(phase + phases);
}

inline void field_at(const real3 x, __global const real *params, real *sigma, real3 *rgb)
{
#if defined(FIELD_BLOBS)
    real total = 0;
    real3 weighted = 0, mean = 0;
    for (int k = 0; k < N_BLOBS; ++k) {
        __global const real *blob = params + 8 * k;
        const real3 offset = x - load_real3(0, blob);
        const real s = blob[3];
        const real sigma_k = blob[4] * exp(-dot(offset, offset) / (2 * s * s));
        const real3 colour = (real3)(blob[5], blob[6], blob[7]);
        total += sigma_k;
        weighted += sigma_k * colour;
        mean += colour / N_BLOBS;
    }
    *sigma = total;
    *rgb = total > 0 ? weighted / total : mean;
#elif defined(FIELD_SLAB)
    const real z = dot(load_real3(0, params), x) - params[3];
    const real w = params[4];
    *sigma = params[5] * exp(-z * z / (2 * w * w));
    *rgb = plane_wave_colour(x, params + 6);
#elif defined(FIELD_SPHERE)
    const real3 offset = x - load_real3(0, params);
    *sigma = dot(offset, offset) < params[3] * params[3] ? params[4] : (real)0;
    *rgb = plane_wave_colour(x, params + 5);
#else
#error "bench_fields.cl: define FIELD_BLOBS, FIELD_SLAB or FIELD_SPHERE"
#endif
}

__kernel void analytic_field(const int capacity, __global const int *total,
                             __global const real *t_starts, __global const real *t_ends,
                             __global const int *ray_indices,
                             __global const real *origins, __global const real *directions,
                             __global const real *params,
                             __global real *sigma, __global real *rgb)
{
    const int s = get_global_id(0);
    if (s >= capacity || s >= total[0])
        return;
    const int ray = ray_indices[s];
    const real t = (t_starts[s] + t_ends[s]) * (real)0.5;
    const real3 x = load_real3(ray, origins) + load_real3(ray, directions) * t;
    real sigma_s;
    real3 rgb_s;
    field_at(x, params, &sigma_s, &rgb_s);
    sigma[s] = sigma_s;
    store_real3(rgb_s, s, rgb);
}

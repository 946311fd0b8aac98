/* appearance.cl: per-image affine colour transforms of rendered ray colours.
 *
 * Ray r belongs to training image i = image_index[r]; its composited colour
 * c = color[r] (real [3]) becomes
 *   c' = A_i c + b_i,   A_i = I + D_i,
 * with transforms: real [N, 12], row i = (D_i row-major [9], b_i [3]): the
 * parameters are the offsets from the identity, so zeros are the identity.
 * Backward, with g = dout[r] = dL/dc':
 *   dcolor[r] = A_i^T g = g + D_i^T g                       (one work-item per ray)
 *   dD_i = sum_{r: image r = i} g c^T,  db_i = sum g         (one work-item per image)
 * The per-image sums walk the rays in order, so they are the same on every
 * run and need no atomics; each adds its rays in chunks of CHUNK_RAYS
 * (a partial sum per chunk, then the partials), so that a float32 sum of n
 * rays rounds like one of CHUNK_RAYS + n / CHUNK_RAYS terms rather than n.
 *
 * Build define: CHUNK_RAYS (a multiple of BLOCK).
 */

/* Row i of transforms: (D rows 0, 1, 2, b). */
inline void load_transform(__global const real *transforms, int i,
                           real3 *d0, real3 *d1, real3 *d2, real3 *b)
{
    const __global real *t = transforms + 12 * i;
    *d0 = load_real3(0, t);
    *d1 = load_real3(1, t);
    *d2 = load_real3(2, t);
    *b = load_real3(3, t);
}

/* image_index: int32 [R]; color, out: real [R, 3] (out may not alias color) */
__kernel void appearance_forward(const int n_rays,
                                 __global const real *transforms,
                                 __global const int *image_index,
                                 __global const real *color,
                                 __global real *out)
{
    const int r = get_global_id(0);
    if (r >= n_rays)
        return;
    real3 d0, d1, d2, b;
    load_transform(transforms, image_index[r], &d0, &d1, &d2, &b);
    const real3 c = load_real3(r, color);
    store_real3(c + ((real3)(dot(d0, c), dot(d1, c), dot(d2, c)) + b), r, out);
}

/* image_index: int32 [R]; dout, dcolor: real [R, 3] */
__kernel void appearance_backward_color(const int n_rays,
                                        __global const real *transforms,
                                        __global const int *image_index,
                                        __global const real *dout,
                                        __global real *dcolor)
{
    const int r = get_global_id(0);
    if (r >= n_rays)
        return;
    real3 d0, d1, d2, b;
    load_transform(transforms, image_index[r], &d0, &d1, &d2, &b);
    const real3 g = load_real3(r, dout);
    store_real3(g + (g.x * d0 + g.y * d1 + g.z * d2), r, dcolor);
}

/* The terms of ray r in the gradient of its image: rows of g c^T, and g. */
inline void add_ray(int r, __global const real *color, __global const real *dout,
                    real3 *p0, real3 *p1, real3 *p2, real3 *pb)
{
    const real3 c = load_real3(r, color), g = load_real3(r, dout);
    *p0 += g.x * c;
    *p1 += g.y * c;
    *p2 += g.z * c;
    *pb += g;
}

/* One work-item per image, n_images of them. The rays are scanned 16 at a
 * time (one int16 compare skips a block holding none of the image's rays),
 * the tail one by one.
 * image_index: int32 [R]; color, dout: real [R, 3];
 * dtransforms: real [N, 12] (overwritten: rows of dD, then db) */
__kernel void appearance_backward_transforms(const int n_rays,
                                             const int n_images,
                                             __global const int *image_index,
                                             __global const real *color,
                                             __global const real *dout,
                                             __global real *dtransforms)
{
    const int i = get_global_id(0);
    if (i >= n_images)
        return;
    real3 s0 = 0, s1 = 0, s2 = 0, sb = 0;  /* sums of the chunk partials */
    for (int start = 0; start < n_rays; start += CHUNK_RAYS) {
        const int stop = min(n_rays, start + CHUNK_RAYS);
        real3 p0 = 0, p1 = 0, p2 = 0, pb = 0;  /* the chunk's partial sums */
        int r = start;
        for (; r + BLOCK <= stop; r += BLOCK) {
            if (!any(vload16(0, image_index + r) == (int16)(i)))
                continue;
            for (int k = r; k < r + BLOCK; ++k)
                if (image_index[k] == i)
                    add_ray(k, color, dout, &p0, &p1, &p2, &pb);
        }
        for (; r < stop; ++r)
            if (image_index[r] == i)
                add_ray(r, color, dout, &p0, &p1, &p2, &pb);
        s0 += p0;
        s1 += p1;
        s2 += p2;
        sb += pb;
    }
    __global real *dt = dtransforms + 12 * i;
    store_real3(s0, 0, dt);
    store_real3(s1, 1, dt);
    store_real3(s2, 2, dt);
    store_real3(sb, 3, dt);
}

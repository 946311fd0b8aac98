/* rays.cl: camera rays of training pixels, and their clipping to the scene box.
 *
 * Cameras follow the Blender/OpenGL convention: a camera looks down its -z
 * axis with x to the right and y up; image rows v grow downward. The ray of
 * pixel (u, v) passes through the pixel centre:
 *   d_cam = ((u + 1/2 - cx) / fx, -(v + 1/2 - cy) / fy, -1),
 *   d = R d_cam / |R d_cam|,  o = t,  with cam_to_world = [R t; 0 1].
 * A pixel is addressed by (image, pixel) with pixel = v * width + u.
 */

/* Training pixel picks: ray r of a step reads one Philox draw keyed by the
 * seed at counter (r, 0, step, stream), a uniform flat index over all
 * n_images * pixels_per_image pixels (which must stay below 2^31).
 * image_index, pixel_index: int32 [R]. */
__kernel void pick_pixels(const int n_rays, const uint n_images,
                          const uint pixels_per_image, const uint2 key,
                          const uint step,
                          __global int* image_index, __global int* pixel_index)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    const uint4 bits = philox4x32_10(
        (uint4)(ray, 0, step, PHILOX_STREAM_PIXEL_PICK), key);
    const uint flat = philox_below(bits.xy, n_images * pixels_per_image);
    image_index[ray] = flat / pixels_per_image;
    pixel_index[ray] = flat % pixels_per_image;
}

/* rgb[r] = images[image_index[r], pixel_index[r]].
 * images: real [N_img, H * W, 3]; rgb: real [R, 3]. */
__kernel void gather_rgb(const int n_rays, const int pixels_per_image,
                         __global const int* image_index,
                         __global const int* pixel_index,
                         __global const real* images, __global real* rgb)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    const size_t pixel =
        (size_t)image_index[ray] * pixels_per_image + pixel_index[ray];
    vstore3(vload3(pixel, images), ray, rgb);
}

/* Origin and unit direction of each pixel's ray (see the top of the file).
 * cam_to_world: real [N_img, 4, 4]; intrinsics: real [N_img, 4] (fx, fy, cx,
 * cy); origins, directions: real [R, 3]. */
__kernel void rays_from_pixels(const int n_rays, const int width,
                               __global const int* image_index,
                               __global const int* pixel_index,
                               __global const real* cam_to_world,
                               __global const real* intrinsics,
                               __global real* origins,
                               __global real* directions)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    const int image = image_index[ray], pixel = pixel_index[ray];
    const real4 k = vload4(image, intrinsics);
    const real u = (real)(pixel % width) + (real)0.5;
    const real v = (real)(pixel / width) + (real)0.5;
    const real3 d_cam = (real3)((u - k.z) / k.x, -(v - k.w) / k.y, -1);
    __global const real* pose = cam_to_world + 16 * image;
    const real4 row0 = vload4(0, pose), row1 = vload4(1, pose),
                row2 = vload4(2, pose);
    const real3 d = (real3)(dot(row0.xyz, d_cam), dot(row1.xyz, d_cam),
                            dot(row2.xyz, d_cam));
    vstore3((real3)(row0.w, row1.w, row2.w), ray, origins);
    vstore3(normalize(d), ray, directions);
}

/* The interval of t in which o + t d lies in the slab lo <= x <= hi.
 * A direction parallel to the slab (1/d infinite) sees the whole line inside
 * the slab or none of it; testing that explicitly avoids 0 * inf = NaN. */
inline real2 slab_interval(real o, real d, real lo, real hi)
{
    const real inv = 1 / d;
    if (isinf(inv))
        return (o >= lo && o <= hi) ? (real2)(-INFINITY, INFINITY)
                                    : (real2)(INFINITY, -INFINITY);
    const real t_lo = (lo - o) * inv, t_hi = (hi - o) * inv;
    return (real2)(fmin(t_lo, t_hi), fmax(t_lo, t_hi));
}

/* Slab-method clipping of each ray to the box [box_min, box_max]:
 *   t_near = clamp(max_axis t_entry, near, far),
 *   t_far  = max(t_near, clamp(min_axis t_exit, near, far)),
 * so t_near <= t_far always, and t_near == t_far exactly when the ray misses
 * the box within [near, far]. A ray starting inside the box gets t_near =
 * near. origins, directions: real [R, 3]; t_near, t_far: real [R]. */
__kernel void clip_to_box(const int n_rays, __global const real* origins,
                          __global const real* directions,
                          const real3 box_min, const real3 box_max,
                          const real near, const real far,
                          __global real* t_near, __global real* t_far)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    const real3 o = vload3(ray, origins), d = vload3(ray, directions);
    const real2 x = slab_interval(o.x, d.x, box_min.x, box_max.x);
    const real2 y = slab_interval(o.y, d.y, box_min.y, box_max.y);
    const real2 z = slab_interval(o.z, d.z, box_min.z, box_max.z);
    const real entry = fmax(fmax(x.s0, y.s0), z.s0);
    const real exit = fmin(fmin(x.s1, y.s1), z.s1);
    const real t0 = clamp(entry, near, far);
    t_near[ray] = t0;
    t_far[ray] = fmax(t0, clamp(exit, near, far));
}

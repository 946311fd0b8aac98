/* rays.cl: camera rays of training pixels, and their clipping to the scene box.
 *
 * Cameras follow the Blender/OpenGL convention: a camera looks down its -z
 * axis with x to the right and y up; image rows v grow downward. The ray of
 * pixel (u, v) passes through the pixel centre:
 *   d_cam = ((u + 1/2 - cx) / fx, -(v + 1/2 - cy) / fy, -1),
 *   d = R d_cam / |R d_cam|,  o = t,  with cam_to_world = [R t; 0 1].
 * A pixel is addressed by (image, pixel) with pixel = v * width + u.
 *
 * Lens distortion (clnerf/data/lens.py has the models, the same inversion
 * in float64 and its convergence bound): built with -DLENS_OPENCV or
 * -DLENS_FISHEYE (and -DLENS_ITERATIONS=N), rays_from_pixels takes each
 * image's coefficients and inverts the lens per pixel by N Newton steps on
 * the distorted normalized coordinates x_d = ((u + 1/2 - cx) / fx,
 * (v + 1/2 - cy) / fy) (OpenCV's frame, y down). Without either define the
 * pinhole kernel is built, as above, with no distortion argument.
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
    store_real3(load_real3(pixel, images), ray, rgb);
}

/* Training colours on random backgrounds, for images with alpha: ray r
 * draws its own background b_r, uniform in [0, 1)^3 from one Philox draw
 * keyed by the seed at counter (r, 0, step, stream), and re-composites its
 * pixel onto it:
 *   rgb[r] = c + (1 - a) (b_r - bg) = a f + (1 - a) b_r,
 * with c = a f + (1 - a) bg the stored colour (composited onto the shared
 * background bg) and a the pixel's coverage. Rendered onto the same b_r,
 * the field cannot match a transparent pixel with a haze of bg's colour.
 * images: real [N_img, H * W, 3]; alpha: real [N_img, H * W];
 * background: real [3]; rgb, ray_background: real [R, 3]. */
__kernel void gather_rgb_on_random_background(
    const int n_rays, const int pixels_per_image, const uint2 key, const uint step,
    __global const int* image_index, __global const int* pixel_index,
    __global const real* images, __global const real* alpha,
    __global const real* background, __global real* rgb, __global real* ray_background)
{
    const int ray = get_global_id(0);
    if (ray >= n_rays)
        return;
    const size_t pixel =
        (size_t)image_index[ray] * pixels_per_image + pixel_index[ray];
    const uint4 bits = philox4x32_10(
        (uint4)(ray, 0, step, PHILOX_STREAM_BACKGROUND), key);
    const real3 drawn = (real3)(philox_uniform(bits.x), philox_uniform(bits.y),
                                philox_uniform(bits.z));
    const real3 shared = load_real3(0, background);
    store_real3(load_real3(pixel, images) + (1 - alpha[pixel]) * (drawn - shared), ray, rgb);
    store_real3(drawn, ray, ray_background);
}

#if defined(LENS_OPENCV)
#define LENS_COEFFICIENTS 5
/* The undistorted point x of the distorted one xd, D(x) = xd, for OpenCV's
 * radial-tangential model, c = (k1, k2, p1, p2, k3):
 *   r2 = x^2 + y^2, g = 1 + k1 r2 + k2 r2^2 + k3 r2^3,
 *   D(x) = (x g + 2 p1 x y + p2 (r2 + 2 x^2), y g + p1 (r2 + 2 y^2) + 2 p2 x y),
 * by Newton from x = xd with the (symmetric) Jacobian, g' = dg / d(r2):
 *   J_xx = g + 2 x^2 g' + 2 p1 y + 6 p2 x, J_yy = g + 2 y^2 g' + 6 p1 y + 2 p2 x,
 *   J_xy = 2 x y g' + 2 p1 x + 2 p2 y. */
inline real2 undistort_opencv(const real2 xd, __global const real* c)
{
    const real k1 = c[0], k2 = c[1], p1 = c[2], p2 = c[3], k3 = c[4];
    real x = xd.x, y = xd.y;
    for (int step = 0; step < LENS_ITERATIONS; ++step) {
        const real r2 = x * x + y * y;
        const real g = 1 + r2 * (k1 + r2 * (k2 + r2 * k3));
        const real dg = k1 + r2 * (2 * k2 + 3 * k3 * r2);
        const real fx = x * g + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd.x;
        const real fy = y * g + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xd.y;
        const real jxx = g + 2 * x * x * dg + 2 * p1 * y + 6 * p2 * x;
        const real jyy = g + 2 * y * y * dg + 6 * p1 * y + 2 * p2 * x;
        const real jxy = 2 * x * y * dg + 2 * p1 * x + 2 * p2 * y;
        const real det = jxx * jyy - jxy * jxy;
        x -= (jyy * fx - jxy * fy) / det;
        y -= (jxx * fy - jxy * fx) / det;
    }
    return (real2)(x, y);
}
#elif defined(LENS_FISHEYE)
#define LENS_COEFFICIENTS 4
/* The camera-frame direction (x right, y up, -z forward) of the distorted
 * point xd for OpenCV's fisheye model, c = (k1, k2, k3, k4): the angle theta
 * to the axis solves theta_d = |xd| = theta (1 + k1 t + k2 t^2 + k3 t^3 +
 * k4 t^4), t = theta^2, by Newton from theta = theta_d; the direction is
 * (sin(theta) xd.x / theta_d, -sin(theta) xd.y / theta_d, -cos(theta)). */
inline real3 fisheye_direction(const real2 xd, __global const real* c)
{
    const real k1 = c[0], k2 = c[1], k3 = c[2], k4 = c[3];
    const real theta_d = sqrt(xd.x * xd.x + xd.y * xd.y);
    real theta = theta_d;
    for (int step = 0; step < LENS_ITERATIONS; ++step) {
        const real t = theta * theta;
        const real f = theta * (1 + t * (k1 + t * (k2 + t * (k3 + t * k4)))) - theta_d;
        const real slope = 1 + t * (3 * k1 + t * (5 * k2 + t * (7 * k3 + t * 9 * k4)));
        theta -= f / slope;
    }
    const real s = theta_d > 0 ? sin(theta) / theta_d : (real)1;
    return (real3)(s * xd.x, -s * xd.y, -cos(theta));
}
#endif

/* Origin and unit direction of each pixel's ray (see the top of the file).
 * cam_to_world: real [N_img, 4, 4]; intrinsics: real [N_img, 4] (fx, fy, cx,
 * cy); distortion (lens builds only): real [N_img, LENS_COEFFICIENTS];
 * origins, directions: real [R, 3]. */
__kernel void rays_from_pixels(const int n_rays, const int width,
                               __global const int* image_index,
                               __global const int* pixel_index,
                               __global const real* cam_to_world,
                               __global const real* intrinsics,
#ifdef LENS_COEFFICIENTS
                               __global const real* distortion,
#endif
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
#if defined(LENS_OPENCV)
    const real2 x = undistort_opencv((real2)((u - k.z) / k.x, (v - k.w) / k.y),
                                     distortion + LENS_COEFFICIENTS * image);
    const real3 d_cam = (real3)(x.x, -x.y, -1);
#elif defined(LENS_FISHEYE)
    const real3 d_cam = fisheye_direction((real2)((u - k.z) / k.x, (v - k.w) / k.y),
                                          distortion + LENS_COEFFICIENTS * image);
#else
    const real3 d_cam = (real3)((u - k.z) / k.x, -(v - k.w) / k.y, -1);
#endif
    __global const real* pose = cam_to_world + 16 * image;
    const real4 row0 = vload4(0, pose), row1 = vload4(1, pose),
                row2 = vload4(2, pose);
    const real3 d = (real3)(dot(row0.xyz, d_cam), dot(row1.xyz, d_cam),
                            dot(row2.xyz, d_cam));
    store_real3((real3)(row0.w, row1.w, row2.w), ray, origins);
    store_real3(normalize(d), ray, directions);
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
    const real3 o = load_real3(ray, origins), d = load_real3(ray, directions);
    const real2 x = slab_interval(o.x, d.x, box_min.x, box_max.x);
    const real2 y = slab_interval(o.y, d.y, box_min.y, box_max.y);
    const real2 z = slab_interval(o.z, d.z, box_min.z, box_max.z);
    const real entry = fmax(fmax(x.s0, y.s0), z.s0);
    const real exit = fmin(fmin(x.s1, y.s1), z.s1);
    const real t0 = clamp(entry, near, far);
    t_near[ray] = t0;
    t_far[ray] = fmax(t0, clamp(exit, near, far));
}

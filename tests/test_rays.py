"""kernels/rays.cl against clnerf.oracle.reference: picks, colours, rays, box clipping.

Tolerances: float64 to 1e-10 (relative). float32: a ray direction passes
through about ten roundings (subtraction, division, a 3-term dot product,
normalisation) of O(1) numbers, each off by at most eps / 2 (eps = 2^-23),
so its components are within ~5 eps of the float64 reference computed from
the same float32 inputs; we allow 8 eps = 2^-20. A clipping parameter
t = (lo - o) / d takes three roundings, so we allow 8 eps relative to |t|.
"""

import numpy as np
import pytest
import torch
from mutation import mutated_source
from stats import uniform_chi2_pvalue

from clnerf.oracle import reference as ref
from clnerf.stages.rays import Rays

EPS32 = 2.0**-23
WIDTH, HEIGHT = 13, 7  # odd, so the centre pixel is centred exactly
BOX = (-1.0, -1.5, -0.5, 1.0, 0.5, 2.0)


def tolerance(dtype):
    return 1e-10 if dtype == np.float64 else 8 * EPS32


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_cameras(rng, n_images, dtype):
    """cam_to_world [N, 4, 4] and intrinsics [N, 4] (fx, fy, cx, cy)."""
    poses = np.tile(np.eye(4), (n_images, 1, 1))
    for pose in poses:
        pose[:3, :3] = random_rotation(rng)
        pose[:3, 3] = rng.normal(size=3) * 3
    focal = rng.uniform(5, 20, size=(n_images, 2))
    centre = np.array([WIDTH / 2, HEIGHT / 2]) + rng.uniform(-1, 1, size=(n_images, 2))
    return poses.astype(dtype), np.concatenate([focal, centre], 1).astype(dtype)


def random_pixels(rng, n_rays, n_images):
    return (rng.integers(0, n_images, n_rays).astype(np.int32),
            rng.integers(0, WIDTH * HEIGHT, n_rays).astype(np.int32))


def device_rays(rt, stage, images, pixels, poses, intrinsics):
    origins, directions = stage.from_pixels(
        rt.to_device(images), rt.to_device(pixels), rt.to_device(poses),
        rt.to_device(intrinsics), WIDTH)
    return origins.get(), directions.get()


@pytest.mark.parametrize("n_rays", [1, 67, 300])
def test_rays_match_reference(rt, dtype, rng, n_rays):
    poses, intrinsics = random_cameras(rng, 5, dtype)
    images, pixels = random_pixels(rng, n_rays, 5)
    origins, directions = device_rays(rt, Rays(rt, dtype), images, pixels, poses, intrinsics)
    want_o, want_d = ref.rays_from_pixels(
        torch.from_numpy(images).long(), torch.from_numpy(pixels).long(),
        torch.from_numpy(poses).double(), torch.from_numpy(intrinsics).double(), WIDTH)
    np.testing.assert_allclose(origins, want_o.numpy(), rtol=0, atol=0)
    np.testing.assert_allclose(directions, want_d.numpy(), rtol=0, atol=tolerance(dtype))
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1, atol=tolerance(dtype))


def test_centre_pixel_looks_down_minus_z(rt, dtype, rng):
    poses, intrinsics = random_cameras(rng, 4, dtype)
    intrinsics[:, 2:] = (WIDTH / 2, HEIGHT / 2)
    centre = (HEIGHT // 2) * WIDTH + WIDTH // 2
    images = np.arange(4, dtype=np.int32)
    pixels = np.full(4, centre, np.int32)
    origins, directions = device_rays(rt, Rays(rt, dtype), images, pixels, poses, intrinsics)
    np.testing.assert_allclose(directions, -poses[:, :3, 2], atol=tolerance(dtype))
    np.testing.assert_array_equal(origins, poses[:, :3, 3])


def test_image_axes_follow_opengl_convention(rt, dtype):
    """With the identity pose, x grows to the right and y upward (v down)."""
    poses = np.eye(4, dtype=dtype)[None]
    intrinsics = np.array([[10, 10, WIDTH / 2, HEIGHT / 2]], dtype)
    u, v = WIDTH // 2, HEIGHT // 2
    pixels = np.array([v * WIDTH + u + 1, (v - 1) * WIDTH + u], np.int32)
    _, (right, up) = device_rays(rt, Rays(rt, dtype), np.zeros(2, np.int32), pixels,
                                 poses, intrinsics)
    assert right[0] > 0 and abs(right[1]) < 1e-7 and right[2] < 0
    assert up[1] > 0 and abs(up[0]) < 1e-7 and up[2] < 0


def test_pick_pixels_match_reference_and_are_deterministic(rt):
    stage = Rays(rt, "float")
    n_images, per_image = 7, WIDTH * HEIGHT

    def picks(seed, step):
        image, pixel = stage.pick_pixels(999, n_images, per_image, seed, step)
        return image.get(), pixel.get()

    image, pixel = picks(seed=2**40 + 5, step=12)
    want_image, want_pixel = ref.pick_pixels(999, n_images, per_image, 2**40 + 5, 12)
    np.testing.assert_array_equal(image, want_image.numpy())
    np.testing.assert_array_equal(pixel, want_pixel.numpy())
    assert image.min() >= 0 and image.max() < n_images
    assert pixel.min() >= 0 and pixel.max() < per_image
    again = picks(seed=2**40 + 5, step=12)
    np.testing.assert_array_equal(again[1], pixel)
    assert np.mean(picks(seed=2**40 + 5, step=13)[1] != pixel) > 0.9
    assert np.mean(picks(seed=6, step=12)[1] != pixel) > 0.9


def test_pick_pixels_are_uniform(rt):
    """Chi-square over all 3 * 5 pixels from 60k picks."""
    image, pixel = Rays(rt, "float").pick_pixels(60_000, 3, 5, seed=1, step=0)
    counts = np.bincount(image.get() * 5 + pixel.get(), minlength=15)
    assert uniform_chi2_pvalue(counts) > 1e-3


def test_gather_rgb(rt, dtype, rng):
    images_rgb = rng.uniform(size=(4, HEIGHT, WIDTH, 3)).astype(dtype)
    images, pixels = random_pixels(rng, 53, 4)
    rgb = Rays(rt, dtype).gather_rgb(rt.to_device(images_rgb), rt.to_device(images),
                                     rt.to_device(pixels))
    want = images_rgb.reshape(4, -1, 3)[images, pixels]
    np.testing.assert_array_equal(rgb.get(), want)


def test_gather_rgb_on_random_background(rt, dtype, rng):
    """Each ray's pixel re-composited onto its own Philox colour b_r:
    c + (1 - a) (b_r - bg). The draws are exact in both precisions (24-bit
    uniforms); float32 colours take three roundings of O(1) numbers, within
    2 eps of the float64 value (we allow 4 eps)."""
    n_images, n_rays, seed, step = 4, 301, 2**33 + 7, 9
    images_rgb = rng.uniform(size=(n_images, HEIGHT, WIDTH, 3)).astype(dtype)
    alpha = rng.uniform(size=(n_images, HEIGHT, WIDTH))
    alpha[rng.uniform(size=alpha.shape) < 0.3] = 0.0  # transparent and opaque pixels too
    alpha[rng.uniform(size=alpha.shape) < 0.3] = 1.0
    alpha = alpha.astype(dtype)
    background = rng.uniform(size=3).astype(dtype)
    images, pixels = random_pixels(rng, n_rays, n_images)
    stage = Rays(rt, dtype)
    rgb, drawn = stage.gather_rgb_on_random_background(
        rt.to_device(images_rgb), rt.to_device(alpha), rt.to_device(background),
        rt.to_device(images), rt.to_device(pixels), seed, step)
    want_drawn = ref.random_backgrounds(n_rays, seed, step).numpy()
    np.testing.assert_array_equal(drawn.get(), want_drawn)
    colour = images_rgb.reshape(n_images, -1, 3)[images, pixels].astype(np.float64)
    cover = alpha.reshape(n_images, -1)[images, pixels, None].astype(np.float64)
    want = colour + (1 - cover) * (want_drawn - background.astype(np.float64))
    atol = 1e-14 if dtype == np.float64 else 4 * EPS32
    np.testing.assert_allclose(rgb.get(), want, rtol=0, atol=atol)
    opaque = cover[:, 0] == 1
    assert opaque.any() and (~opaque).any()
    np.testing.assert_array_equal(rgb.get()[opaque], colour[opaque])  # untouched
    _, other = stage.gather_rgb_on_random_background(
        rt.to_device(images_rgb), rt.to_device(alpha), rt.to_device(background),
        rt.to_device(images), rt.to_device(pixels), seed, step + 1)
    assert np.mean(other.get() != want_drawn) > 0.99


def test_random_backgrounds_are_uniform(rt):
    """Chi-square of each channel of 60k draws over 16 bins, and the channels
    uncorrelated."""
    n_rays = 60_000
    zeros = rt.to_device(np.zeros(n_rays, np.int32))
    stage = Rays(rt, "float")
    _, drawn = stage.gather_rgb_on_random_background(
        rt.to_device(np.zeros((1, 1, 1, 3), np.float32)),
        rt.to_device(np.zeros((1, 1, 1), np.float32)), rt.to_device(np.ones(3, np.float32)),
        zeros, zeros, seed=4, step=0)
    drawn = drawn.get()
    for channel in drawn.T:
        assert uniform_chi2_pvalue(np.bincount((channel * 16).astype(int), minlength=16)) > 1e-3
    assert np.abs(np.corrcoef(drawn.T) - np.eye(3)).max() < 0.03  # 7 sigma at n = 60k


def device_clip(rt, stage, origins, directions, near=0.0, far=100.0):
    t_near, t_far = stage.clip_to_box(rt.to_device(origins), rt.to_device(directions),
                                      BOX, near, far)
    return t_near.get(), t_far.get()


def reference_clip(origins, directions, near=0.0, far=100.0):
    t_near, t_far = ref.clip_to_box(torch.from_numpy(origins).double(),
                                    torch.from_numpy(directions).double(), BOX, near, far)
    return t_near.numpy(), t_far.numpy()


def aimed_rays(rng, n_rays, dtype):
    """Rays from around the box (some inside) aimed near it: hits and misses."""
    origins = rng.normal(size=(n_rays, 3)) * 3
    directions = rng.uniform(-1.5, 1.5, size=(n_rays, 3)) - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return origins.astype(dtype), directions.astype(dtype)


@pytest.mark.parametrize("n_rays", [1, 65, 257])
def test_clip_matches_reference(rt, dtype, rng, n_rays):
    origins, directions = aimed_rays(rng, n_rays, dtype)
    t_near, t_far = device_clip(rt, Rays(rt, dtype), origins, directions, 0.5, 9.0)
    want_near, want_far = reference_clip(origins, directions, 0.5, 9.0)
    if n_rays > 1:
        assert (want_far > want_near).any() and (want_far == want_near).any()
    rtol = 1e-10 if dtype == np.float64 else 8 * EPS32
    np.testing.assert_allclose(t_near, want_near, rtol=rtol)
    np.testing.assert_allclose(t_far, want_far, rtol=rtol)
    np.testing.assert_array_equal(t_far > t_near, want_far > want_near)


# origin, direction, (t_near, t_far) with near = 0, far = 100, box BOX
SPECIAL_RAYS = {
    "along +x": ((-3, 0, 0), (1, 0, 0), (2, 4)),
    "along -z with -0 components": ((0.5, -0.5, 5), (-0.0, -0.0, -1), (3, 5.5)),
    "along y, parallel slabs missed": ((2, -5, 0), (0, 1, 0), (100, 100)),
    "starting inside": ((0, 0, 0), (0, 0, 1), (0, 2)),
    "in a face plane, parallel to it": ((-1, -3, 0), (0, 1, 0), (1.5, 3.5)),
    "pointing away": ((0, 0, 5), (0, 0, 1), (0, 0)),
    "diagonal miss": ((3, 3, 0), (1, -1, 0), (2.5, 2.5)),
    "cut by far": ((-3, 0, 0), (1, 0, 0), (2, 3)),
}


@pytest.mark.parametrize("case", SPECIAL_RAYS)
def test_clip_special_rays(rt, dtype, case):
    origin, direction, want = SPECIAL_RAYS[case]
    far = 3.0 if case == "cut by far" else 100.0
    origins = np.array([origin], dtype)
    directions = np.array([direction], dtype)
    t_near, t_far = device_clip(rt, Rays(rt, dtype), origins, directions, 0.0, far)
    want_near, want_far = reference_clip(origins, directions, 0.0, far)
    np.testing.assert_allclose([t_near[0], t_far[0]], want, rtol=1e-6)
    np.testing.assert_allclose([want_near[0], want_far[0]], want, rtol=1e-12)


def rays_match(rt, stage, rng) -> bool:
    poses, intrinsics = random_cameras(rng, 2, np.float64)
    images, pixels = random_pixels(rng, 64, 2)
    _, directions = device_rays(rt, stage, images, pixels, poses, intrinsics)
    _, want = ref.rays_from_pixels(torch.from_numpy(images).long(),
                                   torch.from_numpy(pixels).long(),
                                   torch.from_numpy(poses), torch.from_numpy(intrinsics), WIDTH)
    return np.allclose(directions, want.numpy())


def clip_matches(rt, stage, rng) -> bool:
    origins, directions = aimed_rays(rng, 64, np.float64)
    got = device_clip(rt, stage, origins, directions)
    want = reference_clip(origins, directions)
    return all(np.allclose(a, b) for a, b in zip(got, want))


def backgrounds_match(rt, stage, rng) -> bool:
    """Re-composited colours of 64 rays against the float64 formula."""
    images_rgb, alpha = rng.uniform(size=(2, 3, 3, 3)), rng.uniform(size=(2, 3, 3))
    background = rng.uniform(size=3)
    images, pixels = (rng.integers(0, n, 64).astype(np.int32) for n in (2, 9))
    rgb, drawn = stage.gather_rgb_on_random_background(
        *(rt.to_device(a) for a in (images_rgb, alpha, background, images, pixels)), 1, 2)
    want_drawn = ref.random_backgrounds(64, 1, 2).numpy()
    cover = alpha.reshape(2, -1)[images, pixels, None]
    want = images_rgb.reshape(2, -1, 3)[images, pixels] + (1 - cover) * (want_drawn - background)
    return np.allclose(drawn.get(), want_drawn) and np.allclose(rgb.get(), want)


@pytest.mark.parametrize("old,new,matches", [
    ("-(v - k.w) / k.y", "(v - k.w) / k.y", rays_match),                  # y not flipped
    ("fmin(fmin(x.s1, y.s1), z.s1)", "fmin(x.s1, y.s1)", clip_matches),   # z exit missing
    ("(1 - alpha[pixel]) * (drawn - shared)", "(drawn - shared)", backgrounds_match),  # no alpha
    ("philox_uniform(bits.z)", "philox_uniform(bits.y)", backgrounds_match),  # blue = green
])
def test_mutations_are_caught(rt, rng, old, new, matches):
    assert matches(rt, Rays(rt, "double"), rng)
    assert not matches(rt, Rays(rt, "double", source=mutated_source("rays.cl", old, new)), rng)


def test_bad_inputs_are_refused(rt):
    stage = Rays(rt, "float")
    poses = rt.to_device(np.eye(4, dtype=np.float32)[None])
    intrinsics = rt.to_device(np.array([[10, 10, 6, 3]], np.float32))
    index = rt.to_device(np.zeros(3, np.int64))
    with pytest.raises(TypeError, match="int32"):
        stage.from_pixels(index, index, poses, intrinsics, WIDTH)
    with pytest.raises(TypeError, match="dtype"):
        stage.from_pixels(index, index, rt.to_device(np.eye(4)[None]), intrinsics, WIDTH)
    with pytest.raises(ValueError, match="2\\^31"):
        stage.pick_pixels(4, 2**16, 2**16, seed=0, step=0)
    images = rt.to_device(np.zeros((2, HEIGHT, WIDTH, 3), np.float32))
    white = rt.to_device(np.ones(3, np.float32))
    picks = rt.to_device(np.zeros(3, np.int32))
    with pytest.raises(ValueError, match="alpha has shape"):
        stage.gather_rgb_on_random_background(
            images, rt.to_device(np.zeros((2, WIDTH, HEIGHT), np.float32)), white, picks, picks,
            seed=0, step=0)

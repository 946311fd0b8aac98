"""Lens distortion: the ray kernel's inversion against OpenCV's
``undistortPoints`` (the oracle) and against clnerf.data.lens (its float64
twin), over every pixel of an image, corners of strong distortion included.

OpenCV iterates until its step is below 1e-14 px, so that it is itself
converged (its default of 5 fixed-point steps is off by pixels here). The
error of a ray is measured in pixels of the image: the kernel's ray, turned
back into the camera frame in float64, and OpenCV's undistorted point are
both mapped through the lens (the float64 forward model, itself checked
against OpenCV's projectPoints) and compared there.

Tolerances: float64 1e-8 px, on the undistorted points themselves too (the
inversion reaches round-off: ~1e-12 px measured). float32 1e-4 px, as the
issue asks, on a 320x240 image with f = 160 px. A float32 ray direction is
exact to a few float32 epsilons (eps = 2^-23), so its error in pixels is
about eps f (1 + |x|^2) at undistorted radius |x|; measured up to 6e-5 px
here. The same kernel on a 1920x1080 image with f = 1000 px is off by
about 3e-4 px, all of it float32 rounding: the pinhole rays there are off
by as much (test_float32_error_at_full_hd_is_rounding).
"""

import cv2
import numpy as np
import pytest
from mutation import mutated_source

from clnerf.data import lens as lenses
from clnerf.errors import DataError
from clnerf.stages.rays import Rays

WIDTH, HEIGHT, FOCAL = 320, 240, 160.0
CX, CY = WIDTH / 2 + 3.25, HEIGHT / 2 - 2.5  # off the image centre, as real lenses are
LENSES = {  # name: (model, coefficients); each displaces the corners by tens of pixels
    "barrel": ("opencv", (-0.28, 0.07, 1e-3, -5e-4, -0.005)),
    "pincushion": ("opencv", (0.12, 0.02, 2e-3, 1e-3, 0.004)),
    "fisheye": ("fisheye", (0.05, -0.01, 0.003, -5e-4)),
}
CONVERGED = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-14)
TOLERANCE_PX = {np.dtype("float64"): 1e-8, np.dtype("float32"): 1e-4}


def camera_matrix(fx, fy, cx, cy):
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def pixel_centres(width=WIDTH, height=HEIGHT):
    """(u, v) float64 [H * W] of every pixel centre, row by row."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return u.ravel(), v.ravel()


def opencv_undistorted(model, coefficients, intrinsics, width=WIDTH, height=HEIGHT):
    """OpenCV's undistorted normalized point (x, y) [H * W, 2] of every pixel centre."""
    u, v = pixel_centres(width, height)
    points = np.stack([u, v], axis=1)[:, None, :]
    k = camera_matrix(*intrinsics)
    if model == "fisheye":
        out = cv2.fisheye.undistortPoints(points, k, np.array(coefficients), criteria=CONVERGED)
    else:
        out = cv2.undistortPoints(points, k, np.array(coefficients), criteria=CONVERGED)
    return out[:, 0, :]


def kernel_directions(rt, dtype, model, coefficients, intrinsics, pose,
                      width=WIDTH, height=HEIGHT, source=None):
    """The kernel's world directions float64 [H * W, 3] of every pixel."""
    stage = Rays(rt, dtype, source=source, lens=model)
    n = width * height
    _, directions = stage.from_pixels(
        rt.to_device(np.zeros(n, np.int32)), rt.to_device(np.arange(n, dtype=np.int32)),
        rt.to_device(pose.astype(dtype)[None]),
        rt.to_device(np.asarray([intrinsics], dtype)),
        width, distortion=rt.to_device(np.asarray([coefficients], dtype)))
    return directions.get().astype(np.float64)


def undistorted(directions, pose):
    """Undistorted normalized point (x, y) [R, 2] of world directions seen
    from ``pose`` (float64): camera frame, OpenGL to OpenCV axes, divide."""
    camera = directions @ pose[:3, :3].astype(np.float64)  # R^T d, row-wise
    x, y, z = camera[:, 0], -camera[:, 1], -camera[:, 2]
    return np.stack([x / z, y / z], axis=1)


def image_px(model, coefficients, intrinsics, points):
    """Pixel (u, v) [R, 2] where the lens images undistorted points [R, 2]."""
    fx, fy, cx, cy = intrinsics
    x, y = lenses.distort(model, coefficients, points[:, 0], points[:, 1])
    return np.stack([fx * x + cx, fy * y + cy], axis=1)


def random_pose(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    pose = np.eye(4)
    pose[:3, :3] = q if np.linalg.det(q) > 0 else -q
    pose[:3, 3] = rng.normal(size=3)
    return pose


def errors_px(rt, dtype, model, coefficients, intrinsics, pose, **sizes):
    """Per pixel, in pixels of the image: |kernel ray - OpenCV's point|,
    both imaged through the lens -> float64 [H * W]."""
    got = undistorted(kernel_directions(rt, dtype, model, coefficients, intrinsics, pose,
                                        **sizes), pose)
    want = opencv_undistorted(model, coefficients, intrinsics, **sizes)
    return np.hypot(*(image_px(model, coefficients, intrinsics, got)
                      - image_px(model, coefficients, intrinsics, want)).T)


@pytest.mark.parametrize("name", LENSES)
def test_rays_match_opencv_over_the_whole_image(rt, dtype, rng, name):
    model, coefficients = LENSES[name]
    intrinsics = (FOCAL, FOCAL * 1.01, CX, CY)
    pose = random_pose(rng).astype(dtype).astype(np.float64)  # the pose the kernel sees
    want = opencv_undistorted(model, coefficients, intrinsics)
    u, v = pixel_centres()
    shift = np.hypot(*(want * [FOCAL, FOCAL * 1.01] + [CX, CY] - np.stack([u, v], 1)).T)
    assert shift[[0, WIDTH - 1, -WIDTH, -1]].min() > 15  # the corners are strongly distorted
    error = errors_px(rt, dtype, model, coefficients, intrinsics, pose)
    worst = np.unravel_index(error.argmax(), (HEIGHT, WIDTH))
    assert error.max() < TOLERANCE_PX[dtype], (error.max(), worst)


@pytest.mark.parametrize("name", LENSES)
def test_rays_match_the_float64_host_inversion(rt, rng, name):
    """The kernel in float64 and clnerf.data.lens agree to round-off (and
    the host inversion is OpenCV's, to round-off too)."""
    model, coefficients = LENSES[name]
    intrinsics = (FOCAL, FOCAL, CX, CY)
    pose = np.eye(4)
    got = kernel_directions(rt, np.float64, model, coefficients, intrinsics, pose)
    u, v = pixel_centres()
    host = lenses.camera_directions(model, coefficients, (u - CX) / FOCAL, (v - CY) / FOCAL)
    np.testing.assert_allclose(got, host, rtol=0, atol=1e-12)
    np.testing.assert_allclose(undistorted(host, pose) * FOCAL,
                               opencv_undistorted(model, coefficients, intrinsics) * FOCAL,
                               rtol=0, atol=1e-8)


@pytest.mark.parametrize("name", ["barrel", "fisheye"])
def test_float32_error_at_full_hd_is_rounding(rt, name):
    """At 1920x1080 the float32 error stays at the level of the pinhole
    rays' own float32 error (no convergence error on top of it)."""
    model, coefficients = LENSES[name]
    size = {"width": 1920, "height": 1080}
    intrinsics = (1000.0, 1000.0, 960.0, 540.0)
    pose = np.eye(4)
    distorted = errors_px(rt, np.float32, model, coefficients, intrinsics, pose, **size).max()
    pinhole = errors_px(rt, np.float32, "opencv", (0.0,) * 5, intrinsics, pose, **size).max()
    assert distorted < 5e-4 and distorted < 4 * pinhole, (distorted, pinhole)


def test_the_forward_models_are_opencvs(rng):
    """clnerf.data.lens.distort against cv2.projectPoints / fisheye.distortPoints."""
    points = rng.uniform(-1.2, 1.2, size=(500, 2))
    k = camera_matrix(1.0, 1.0, 0.0, 0.0)
    for model, coefficients in LENSES.values():
        x, y = lenses.distort(model, coefficients, points[:, 0], points[:, 1])
        if model == "fisheye":
            want = cv2.fisheye.distortPoints(points[:, None, :], k, np.array(coefficients))
        else:
            object_points = np.concatenate([points, np.ones((500, 1))], axis=1)
            want, _ = cv2.projectPoints(object_points, np.zeros(3), np.zeros(3), k,
                                        np.array(coefficients))
        np.testing.assert_allclose(np.stack([x, y], 1), want[:, 0, :], rtol=0, atol=1e-12)


def test_pinhole_build_has_no_distortion_argument(rt):
    """The pinhole kernel is built without any LENS define (as before lens
    support), and a lens stage refuses to run without coefficients."""
    assert Rays(rt, "float").defines == {}
    stage = Rays(rt, "float", lens="opencv")
    poses = rt.to_device(np.eye(4, dtype=np.float32)[None])
    intrinsics = rt.to_device(np.array([[10, 10, 6, 3]], np.float32))
    index = rt.to_device(np.zeros(3, np.int32))
    with pytest.raises(ValueError, match="needs distortion"):
        stage.from_pixels(index, index, poses, intrinsics, WIDTH)
    with pytest.raises(ValueError, match=r"expected \[1, 5\]"):
        stage.from_pixels(index, index, poses, intrinsics, WIDTH,
                          distortion=rt.to_device(np.zeros((1, 4), np.float32)))
    with pytest.raises(ValueError, match="pinhole"):
        Rays(rt, "float").from_pixels(index, index, poses, intrinsics, WIDTH,
                                      distortion=rt.to_device(np.zeros((1, 5), np.float32)))
    with pytest.raises(ValueError, match="unknown lens"):
        Rays(rt, "float", lens="fish")


def corners_match_opencv(rt, name, source) -> bool:
    model, coefficients = LENSES[name]
    intrinsics = (FOCAL, FOCAL, CX, CY)
    got = undistorted(kernel_directions(rt, np.float64, model, coefficients, intrinsics,
                                        np.eye(4), source=source), np.eye(4))
    return np.abs(got - opencv_undistorted(model, coefficients, intrinsics)).max() * FOCAL < 1e-4


@pytest.mark.parametrize("name,old,new", [
    ("barrel", "const real fx = x * g + 2 * p1", "const real fx = x * g + p1"),  # tangential term
    ("barrel", "x -= (jyy * fx - jxy * fy) / det;\n        y -= (jxx",
     "x -= (jyy * fx - jxy * fy) / det;\n        if (step == 3) break;\n        y -= (jxx"),
    ("barrel", "const real jxx = g + 2 * x * x * dg", "const real jxx = g"),  # wrong Jacobian
    ("fisheye", "theta -= f / slope;", "theta -= f / slope;\n        if (step == 0) break;"),
    ("fisheye", "-s * xd.y, -cos(theta)", "-s * xd.y, -cos(theta_d)"),
])
def test_mutations_are_caught(rt, name, old, new):
    assert corners_match_opencv(rt, name, None)
    assert not corners_match_opencv(rt, name, mutated_source("rays.cl", old, new))


def test_a_lens_that_folds_inside_the_image_is_refused():
    """k1 = -0.6: r (1 + k1 r^2) peaks at r_d = 0.50 < the corner's 1.25."""
    intrinsics = np.array([[FOCAL, FOCAL, CX, CY]])
    lenses.check_lens("opencv", np.array([LENSES["barrel"][1]]), intrinsics, WIDTH, HEIGHT, "ok")
    with pytest.raises(DataError, match="cams.json: the opencv lens .*k1 -0.6.* folds over"):
        lenses.check_lens("opencv", np.array([(-0.6, 0, 0, 0, 0)]), intrinsics, WIDTH, HEIGHT,
                          "cams.json")
    with pytest.raises(DataError, match="fisheye lens .* folds over"):
        lenses.check_lens("fisheye", np.array([(-0.5, 0, 0, 0)]), intrinsics, WIDTH, HEIGHT,
                          "cams.json")


def test_combined_lens_of_a_split():
    assert lenses.combined_lens([("pinhole", ()), ("opencv", (0,) * 5)], "x") == ("pinhole", None)
    model, rows = lenses.combined_lens([("pinhole", ()), ("opencv", (0.1, 0, 0, 0, 0))], "x")
    assert model == "opencv"
    np.testing.assert_array_equal(rows, np.float32([[0] * 5, [0.1, 0, 0, 0, 0]]))
    model, rows = lenses.combined_lens([("fisheye", (0,) * 4)] * 2, "x")  # equidistant
    assert model == "fisheye" and rows.shape == (2, 4)
    with pytest.raises(DataError, match="f.json: fisheye views mixed"):
        lenses.combined_lens([("fisheye", (0.1, 0, 0, 0)), ("opencv", (0,) * 5)], "f.json")

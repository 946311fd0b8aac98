"""Lens distortion: OpenCV's radial-tangential and fisheye models, their
forward maps, and their inversion by Newton's method, in float64 (the host's
twin of the ray kernel's, ``kernels/rays.cl``).

Coordinates are normalized image coordinates in OpenCV's camera frame (x
right, y down, z forward). The centre (u, v) of a pixel (u = column + 1/2,
v = row + 1/2) has the distorted coordinates x_d = ((u - cx) / fx,
(v - cy) / fy); the lens maps the undistorted point x (the ray's direction
(x, y, 1)) to it, x_d = D(x):

- ``opencv``, coefficients (k1, k2, p1, p2, k3) in OpenCV's order::

      r2 = x^2 + y^2,  g = 1 + k1 r2 + k2 r2^2 + k3 r2^3
      D(x) = (x g + 2 p1 x y + p2 (r2 + 2 x^2),  y g + p1 (r2 + 2 y^2) + 2 p2 x y)

- ``fisheye``, coefficients (k1, k2, k3, k4), with theta the angle of the
  ray to the optical axis (theta = atan |x|)::

      theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
      D(x) = theta_d x / |x|,  so |x_d| = theta_d

- ``pinhole``: D is the identity (no coefficients).

Inversion: LENS_ITERATIONS Newton steps from x_0 = x_d (for the fisheye,
on the scalar equation in theta from theta_0 = theta_d)::

    x_{k+1} = x_k - J(x_k)^-1 (D(x_k) - x_d),   J the Jacobian of D.

Convergence bound: with e_k = x_k - x*, Newton's error obeys
``|e_{k+1}| <= (M / 2m) |e_k|^2`` (m: the least singular value of J, M: a
bound of D's second derivatives, both on the segment from x_k to x*), so the
number of correct digits doubles each step once (M / 2m) |e_0| < 1. For a
radial profile h(r) = r g(r^2) that is increasing and of one convexity
(barrel: concave, pincushion: convex) between the principal point and the
image corner, the iterates approach the root monotonically from r_d without
overshooting (Fourier's condition), so they cannot jump to a fold of the
lens. Measured: a strong barrel lens (k1 = -0.28, corner displacement 0.4 in
normalized units, 120 px at f = 300) converges to float64 round-off in 5
steps; LENS_ITERATIONS = 8 leaves a margin. :func:`check_lens` verifies the
bound for every camera clnerf reads, in float64 on every border pixel and on
a grid of the image: after LENS_ITERATIONS steps the residual |D(x) - x_d|
is below LENS_TOLERANCE_PX, and the Jacobian determinant stays positive from
the principal point out to each solution (the solution is on the lens's
injective branch). A camera that fails is refused with a DataError.
"""

from __future__ import annotations

import numpy as np

from ..errors import DataError

PINHOLE, OPENCV, FISHEYE = "pinhole", "opencv", "fisheye"
LENS_MODELS = (PINHOLE, OPENCV, FISHEYE)
COEFFICIENTS = {PINHOLE: (), OPENCV: ("k1", "k2", "p1", "p2", "k3"),
                FISHEYE: ("k1", "k2", "k3", "k4")}
LENS_ITERATIONS = 8  # Newton steps of the inversion (kernel and host)
LENS_TOLERANCE_PX = 1e-6  # check_lens: largest float64 residual accepted, pixels
CHECK_GRID = 33  # check_lens: grid points per image side, besides every border pixel
BRANCH_SAMPLES = 16  # check_lens: points on each segment from the principal point


def distort(model: str, coefficients, x: np.ndarray, y: np.ndarray):
    """The distorted coordinates (x_d, y_d) of undistorted ones (x, y)
    (float64 arrays of one shape; coefficients: the model's, see the module
    docstring). For the fisheye, (x, y) = (X / Z, Y / Z) of the ray."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if model == PINHOLE:
        return x, y
    if model == OPENCV:
        k1, k2, p1, p2, k3 = coefficients
        r2 = x * x + y * y
        g = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return (x * g + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * g + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    r = np.hypot(x, y)
    theta = np.arctan(r)
    scale = np.divide(fisheye_theta_d(coefficients, theta), r, out=np.ones_like(r), where=r > 0)
    return x * scale, y * scale


def fisheye_theta_d(coefficients, theta: np.ndarray) -> np.ndarray:
    """theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""
    k1, k2, k3, k4 = coefficients
    t2 = theta * theta
    return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def undistort_opencv(coefficients, xd: np.ndarray, yd: np.ndarray,
                     iterations: int = LENS_ITERATIONS):
    """(x, y) with D(x, y) = (xd, yd) for the opencv model: Newton from x_d
    (the module docstring), with J's entries (J is symmetric)::

        g' = dg / d(r2) = k1 + 2 k2 r2 + 3 k3 r2^2
        J_xx = g + 2 x^2 g' + 2 p1 y + 6 p2 x,   J_yy = g + 2 y^2 g' + 6 p1 y + 2 p2 x
        J_xy = 2 x y g' + 2 p1 x + 2 p2 y
    """
    k1, k2, p1, p2, k3 = coefficients
    x, y = np.array(xd, np.float64), np.array(yd, np.float64)
    for _ in range(iterations):
        r2 = x * x + y * y
        g = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dg = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        fx = x * g + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        fy = y * g + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        jxx, jyy, jxy = _opencv_jacobian(coefficients, x, y, g, dg)
        det = jxx * jyy - jxy * jxy
        x, y = x - (jyy * fx - jxy * fy) / det, y - (jxx * fy - jxy * fx) / det
    return x, y


def _opencv_jacobian(coefficients, x, y, g, dg):
    k1, k2, p1, p2, k3 = coefficients
    return (g + 2 * x * x * dg + 2 * p1 * y + 6 * p2 * x,
            g + 2 * y * y * dg + 6 * p1 * y + 2 * p2 * x,
            2 * x * y * dg + 2 * p1 * x + 2 * p2 * y)


def undistort_fisheye(coefficients, theta_d: np.ndarray, iterations: int = LENS_ITERATIONS):
    """theta with fisheye_theta_d(theta) = theta_d: Newton from theta_d, with
    d theta_d / d theta = 1 + 3 k1 theta^2 + 5 k2 theta^4 + 7 k3 theta^6 + 9 k4 theta^8."""
    theta = np.array(theta_d, np.float64)
    for _ in range(iterations):
        theta = theta - (fisheye_theta_d(coefficients, theta) - theta_d) / _fisheye_slope(
            coefficients, theta)
    return theta


def _fisheye_slope(coefficients, theta):
    k1, k2, k3, k4 = coefficients
    t2 = theta * theta
    return 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))


def camera_directions(model: str, coefficients, xd: np.ndarray, yd: np.ndarray,
                      iterations: int = LENS_ITERATIONS) -> np.ndarray:
    """Unit ray directions float64 [..., 3] in clnerf's (OpenGL) camera
    frame, x right, y up, looking down -z, of the distorted normalized
    coordinates (xd, yd) (OpenCV's frame, y down), as the ray kernel makes
    them: pinhole and opencv (x, -y, -1) / |.|; fisheye
    (sin(theta) xd / theta_d, -sin(theta) yd / theta_d, -cos(theta))."""
    xd, yd = np.asarray(xd, np.float64), np.asarray(yd, np.float64)
    if model == FISHEYE:
        theta_d = np.hypot(xd, yd)
        theta = undistort_fisheye(coefficients, theta_d, iterations)
        scale = np.divide(np.sin(theta), theta_d, out=np.ones_like(theta_d), where=theta_d > 0)
        return np.stack([scale * xd, -scale * yd, -np.cos(theta)], axis=-1)
    x, y = (xd, yd) if model == PINHOLE else undistort_opencv(coefficients, xd, yd, iterations)
    directions = np.stack([x, -y, -np.ones_like(x)], axis=-1)
    return directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def combined_lens(lenses: list[tuple[str, tuple]], where: str) -> tuple[str, np.ndarray | None]:
    """One lens model for the views of a split, from each view's (model,
    coefficients): pinhole (and no coefficients) when no view has
    distortion (an opencv lens of zeros is a pinhole), else the distorting
    model with coefficients float32 [N, C] (a pinhole view among opencv ones
    gets zeros). DataError naming ``where`` for fisheye views mixed with
    others, which one kernel build cannot model."""
    kinds = [FISHEYE if model == FISHEYE else OPENCV if any(coefficients) else PINHOLE
             for model, coefficients in lenses]
    if FISHEYE in kinds and set(kinds) != {FISHEYE}:
        raise DataError(f"{where}: fisheye views mixed with perspective ones: expected one "
                        "lens model for all views")
    model = FISHEYE if FISHEYE in kinds else OPENCV if OPENCV in kinds else PINHOLE
    if model == PINHOLE:
        return PINHOLE, None
    width = len(COEFFICIENTS[model])
    rows = [coefficients if kind == model else (0.0,) * width
            for kind, (_, coefficients) in zip(kinds, lenses)]
    return model, np.asarray(rows, np.float32).reshape(len(lenses), width)


def check_lens(model: str, distortion: np.ndarray | None, intrinsics: np.ndarray,
               width: int, height: int, where: str) -> None:
    """DataError naming ``where`` unless the inversion converges (see the
    module docstring) over the whole ``width`` x ``height`` image for every
    view's coefficients (float [N, C]) and intrinsics (float [N, 4])."""
    if model == PINHOLE:
        return
    u, v = _check_points(width, height)
    cameras = np.unique(np.concatenate([np.asarray(distortion, np.float64),
                                        np.asarray(intrinsics, np.float64)], axis=1), axis=0)
    names = COEFFICIENTS[model]
    for camera in cameras:
        coefficients, (fx, fy, cx, cy) = tuple(camera[:len(names)]), camera[len(names):]
        xd, yd = (u - cx) / fx, (v - cy) / fy
        problem = _inversion_problem(model, coefficients, xd, yd, max(fx, fy))
        if problem:
            listed = ", ".join(f"{name} {value:g}" for name, value in zip(names, coefficients))
            raise DataError(f"{where}: the {model} lens distortion ({listed}) cannot be "
                            f"inverted over the {width}x{height} image: {problem}")


def _check_points(width: int, height: int):
    """Pixel centres (u, v) float64 [P]: every border pixel and a grid."""
    columns, rows = np.arange(width) + 0.5, np.arange(height) + 0.5
    grid_u, grid_v = np.meshgrid(np.linspace(0.5, width - 0.5, CHECK_GRID),
                                 np.linspace(0.5, height - 0.5, CHECK_GRID))
    u = np.concatenate([columns, columns, np.full(height, 0.5), np.full(height, width - 0.5),
                        grid_u.ravel()])
    v = np.concatenate([np.full(width, 0.5), np.full(width, height - 0.5), rows, rows,
                        grid_v.ravel()])
    return u, v


def _inversion_problem(model: str, coefficients, xd, yd, focal: float) -> str | None:
    """What goes wrong inverting the lens at (xd, yd), or None."""
    if model == FISHEYE:
        theta_d = np.hypot(xd, yd)
        theta = undistort_fisheye(coefficients, theta_d)
        residual = np.abs(fisheye_theta_d(coefficients, theta) - theta_d)
        along = theta[None] * np.linspace(0, 1, BRANCH_SAMPLES)[:, None]
        folded = (_fisheye_slope(coefficients, along) <= 0).any(axis=0) | (theta >= np.pi)
    else:
        x, y = undistort_opencv(coefficients, xd, yd)
        ex, ey = distort(model, coefficients, x, y)
        residual = np.hypot(ex - xd, ey - yd)
        s = np.linspace(0, 1, BRANCH_SAMPLES)[:, None]
        ax, ay = s * x[None], s * y[None]
        r2 = ax * ax + ay * ay
        k1, k2, _, _, k3 = coefficients
        g = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        jxx, jyy, jxy = _opencv_jacobian(coefficients, ax, ay, g, k1 + r2 * (2 * k2 + 3 * k3 * r2))
        folded = ((jxx * jyy - jxy * jxy <= 0) | (g <= 0)).any(axis=0)
    residual_px = np.where(np.isfinite(residual), residual, np.inf) * focal
    worst = int(np.argmax(np.where(folded, np.inf, residual_px)))
    at = f"(normalized distorted point ({xd[worst]:.4g}, {yd[worst]:.4g}))"
    if folded[worst]:
        return f"the lens folds over before the image edge {at}"
    if residual_px[worst] > LENS_TOLERANCE_PX:
        return (f"{LENS_ITERATIONS} Newton steps leave {residual_px[worst]:.3g} px {at}, "
                f"expected below {LENS_TOLERANCE_PX:g} px")
    return None

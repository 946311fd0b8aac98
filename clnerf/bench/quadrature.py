"""Quadrature work-precision: colour error of the compositing pipeline
against exact ray integrals of analytic density fields, as samples grow.

The exact colour of a ray through density sigma and colour c, over [t0, t1]
with background b, is::

    C = int_t0^t1 T(t) sigma(t) c(t) dt + T(t1) b,    T(t) = exp(-int_t0^t sigma)

The pipeline approximates it by compositing piecewise-constant samples
(``Sampler`` + ``kernels/bench_fields.cl`` + ``Composite``), which is exact
for piecewise-constant fields, so what is measured is the quadrature (model)
error, plus rounding. Fields, in the box [-1, 1]^3, rays crossing it along
-z (length about 2):

- ``gaussian_blobs``: three Gaussian blobs with a constant colour each
  (the colour field is the density-weighted mix); smooth, non-stiff.
- ``gaussian_slab``: a thin Gaussian slab, sigma = A exp(-(z - z0)^2 / 2w^2),
  with a plane-wave colour; A is set by the stiffness.
- ``sphere_step``: a constant density inside a sphere, zero outside (a
  surface), with the plane-wave colour.

``stiffness`` is the peak sigma * dt at 64 samples over the nominal length 2.
Exact colours: ``sphere_step`` in closed form (the integral of an exponential
times a sinusoid); the smooth fields by Gauss-Legendre quadrature, 16 nodes
on each of 256 panels per ray, with the optical depth at every node from the
panel's spectral integration matrix (exact for polynomials of degree < 16);
the tests check it against a closed form and against twice the panels.

Samplers: ``midpoint`` (``Sampler.stratified`` without jitter, the
evaluation grid), ``stratified`` (with jitter, the training sampler) and
``occupancy`` (``Sampler.march`` with a
fixed step ``2 / N`` from a jittered start, through an occupancy grid built
from the field's exact per-cell maximum, cells with sigma below 1e-7 left
out; its points are plotted at the mean number of samples kept per ray). Errors are the RMS
over rays and channels; ``seconds`` is the device time of one render of all
rays (sampling, field, compositing).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import legendre

from ..stages.composite import Composite
from ..stages.sampling import PackedSamples, Sampler
from .ceilings import local_size
from .profiling import time_device

FIELD_FILE = "bench_fields.cl"
BOX = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
NOMINAL_LENGTH = 2.0  # the rays' length inside the box (they cross it along -z)
STIFFNESS_SAMPLES = 64  # stiffness = peak sigma * NOMINAL_LENGTH / STIFFNESS_SAMPLES
BACKGROUND = np.array([0.2, 0.3, 0.4])
OCCUPANCY_RESOLUTION = 128
OCCUPANCY_SIGMA = 1e-7  # cells whose density stays below this are empty
GL_PANELS, GL_ORDER = 256, 16
FIT_POINTS = 4  # the order is the slope over the last points above the rounding floor
FLOOR_ULPS = 30  # the rounding floor: this many units of the dtype's epsilon


def sigma_for(stiffness: float) -> float:
    """Peak density with sigma * dt = stiffness at STIFFNESS_SAMPLES samples."""
    return stiffness * STIFFNESS_SAMPLES / NOMINAL_LENGTH


# -- rays ------------------------------------------------------------------------


@dataclass
class RayBatch:
    """Rays through the box, float64 host arrays."""

    origins: np.ndarray  # [R, 3]
    directions: np.ndarray  # [R, 3], unit
    t_near: np.ndarray  # [R]
    t_far: np.ndarray  # [R]

    @property
    def n_rays(self) -> int:
        return len(self.t_near)

    def part(self, rows: slice) -> "RayBatch":
        return RayBatch(self.origins[rows], self.directions[rows], self.t_near[rows],
                        self.t_far[rows])


def crossing_rays(n_rays: int, seed: int = 0) -> RayBatch:
    """Rays from z = 3 down through the box, spread over |x|, |y| < 0.6,
    slightly converging; clipped to the box exactly (slab method)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.6, 0.6, (n_rays, 2))
    origins = np.column_stack([xy, np.full(n_rays, 3.0)])
    directions = np.column_stack([-0.1 * xy, -np.ones(n_rays)])
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    lo, hi = np.array(BOX[:3]), np.array(BOX[3:])
    t_lo, t_hi = (lo - origins) / directions, (hi - origins) / directions
    t_near = np.minimum(t_lo, t_hi).max(1)
    t_far = np.maximum(t_lo, t_hi).min(1)
    return RayBatch(origins, directions, t_near, t_far)


def points_on(rays: RayBatch, t: np.ndarray) -> np.ndarray:
    """Positions [R, ..., 3] at ray parameters t [R, ...]."""
    shape = (-1,) + (1,) * (t.ndim - 1) + (3,)
    return rays.origins.reshape(shape) + rays.directions.reshape(shape) * t[..., None]


# -- fields ----------------------------------------------------------------------


@dataclass(frozen=True)
class PlaneWave:
    """Colour c_channel(x) = mean + amplitude sin(k.x + phase_channel)."""

    wave_vector: tuple = (2.0, 3.0, 5.0)
    phases: tuple = (0.0, 2.1, 4.2)
    mean: float = 0.5
    amplitude: float = 0.4

    def colour(self, x: np.ndarray) -> np.ndarray:
        """Colours [..., 3] at positions x [..., 3]."""
        phase = (x @ np.array(self.wave_vector))[..., None]
        return self.mean + self.amplitude * np.sin(phase + np.array(self.phases))

    def params(self) -> list[float]:
        return [*self.wave_vector, *self.phases, self.mean, self.amplitude]


def axis_gaps(coordinate: float, edges: np.ndarray) -> np.ndarray:
    """Distance [G] from a coordinate to each interval [edges_i, edges_i+1] (0 inside)."""
    return np.maximum(np.maximum(edges[:-1] - coordinate, coordinate - edges[1:]), 0)


def squared_cell_distance(point, edges: np.ndarray) -> np.ndarray:
    """Squared distance [G, G, G] from a point [3] to every cell of the grid
    with these cell edges [G + 1] along each axis (0 inside)."""
    gx, gy, gz = (axis_gaps(c, edges) ** 2 for c in point)
    return gx[:, None, None] + gy[None, :, None] + gz[None, None, :]


@dataclass(frozen=True)
class GaussianBlobs:
    """Three Gaussian blobs, constant colour each (see the module doc)."""

    # (centre, std, peak density, colour)
    blobs: tuple = (((-0.2, 0.1, 0.35), 0.2, 3.0, (0.9, 0.3, 0.2)),
                    ((0.2, -0.15, 0.0), 0.18, 3.5, (0.2, 0.8, 0.3)),
                    ((0.0, 0.2, -0.35), 0.22, 2.5, (0.25, 0.35, 0.9)))
    name = "gaussian_blobs"

    @property
    def stiffness(self) -> float:
        return max(b[2] for b in self.blobs) * NOMINAL_LENGTH / STIFFNESS_SAMPLES

    def defines(self) -> dict:
        return {"FIELD_BLOBS": True, "N_BLOBS": len(self.blobs)}

    def params(self) -> list[float]:
        return [v for centre, std, peak, colour in self.blobs
                for v in (*centre, std, peak, *colour)]

    def sigma_rgb(self, x: np.ndarray):
        """Density [...] and colour [..., 3] at positions x [..., 3]."""
        sigmas = np.stack([peak * np.exp(-((x - centre) ** 2).sum(-1) / (2 * std**2))
                           for centre, std, peak, _ in self.blobs], -1)
        colours = np.array([colour for *_, colour in self.blobs])
        total = sigmas.sum(-1)
        return total, (sigmas @ colours) / np.maximum(total, 1e-300)[..., None]

    def max_sigma(self, edges: np.ndarray) -> np.ndarray:
        """An upper bound [G, G, G] of the density in each cell of the grid
        with cell edges [G + 1] along each axis (per-blob maxima summed)."""
        return sum(peak * np.exp(-squared_cell_distance(centre, edges) / (2 * std**2))
                   for centre, std, peak, _ in self.blobs)

    def exact_colour(self, rays: RayBatch) -> np.ndarray:
        return gauss_legendre_colour(self.sigma_rgb, rays, BACKGROUND)


@dataclass(frozen=True)
class GaussianSlab:
    """sigma = A exp(-(z - z0)^2 / (2 w^2)), plane-wave colour."""

    stiffness: float
    offset: float = 0.1  # z0
    width: float = 0.08  # w
    wave: PlaneWave = PlaneWave()
    name = "gaussian_slab"

    def defines(self) -> dict:
        return {"FIELD_SLAB": True}

    def params(self) -> list[float]:
        return [0.0, 0.0, 1.0, self.offset, self.width, sigma_for(self.stiffness),
                *self.wave.params()]

    def sigma_rgb(self, x: np.ndarray):
        z = x[..., 2] - self.offset
        return sigma_for(self.stiffness) * np.exp(-z * z / (2 * self.width**2)), self.wave.colour(x)

    def max_sigma(self, edges: np.ndarray) -> np.ndarray:
        """The maximum density [G, G, G] in each cell (see GaussianBlobs)."""
        gap = axis_gaps(self.offset, edges)
        peak = sigma_for(self.stiffness) * np.exp(-gap**2 / (2 * self.width**2))
        return np.broadcast_to(peak[None, None, :], (len(gap),) * 3)

    def exact_colour(self, rays: RayBatch) -> np.ndarray:
        return gauss_legendre_colour(self.sigma_rgb, rays, BACKGROUND)


@dataclass(frozen=True)
class SphereStep:
    """Constant density inside a sphere, zero outside; plane-wave colour."""

    stiffness: float
    centre: tuple = (0.05, -0.05, 0.0)
    radius: float = 0.55
    wave: PlaneWave = PlaneWave()
    name = "sphere_step"

    def defines(self) -> dict:
        return {"FIELD_SPHERE": True}

    def params(self) -> list[float]:
        return [*self.centre, self.radius, sigma_for(self.stiffness), *self.wave.params()]

    def max_sigma(self, edges: np.ndarray) -> np.ndarray:
        """The maximum density [G, G, G] in each cell (see GaussianBlobs)."""
        inside = squared_cell_distance(self.centre, edges) < self.radius**2
        return np.where(inside, sigma_for(self.stiffness), 0.0)

    def exact_colour(self, rays: RayBatch) -> np.ndarray:
        """Closed form: on the chord [t_in, t_in + L] the colour is
        a + b sin(alpha t + beta) and T = exp(-sigma (t - t_in)), so
        ``C = a (1 - e^{-sigma L}) + b Im[sigma e^{i gamma} (1 - e^{(i alpha -
        sigma) L}) / (sigma - i alpha)] + e^{-sigma L} background`` with
        alpha = k.d, beta = k.o + phase, gamma = alpha t_in + beta."""
        sigma = sigma_for(self.stiffness)
        offset = rays.origins - np.array(self.centre)
        b = (offset * rays.directions).sum(1)
        disc = b**2 - ((offset**2).sum(1) - self.radius**2)
        root = np.sqrt(np.maximum(disc, 0))
        t_in = np.clip(-b - root, rays.t_near, rays.t_far)
        t_out = np.clip(-b + root, rays.t_near, rays.t_far)
        length = np.where(disc > 0, t_out - t_in, 0.0)[:, None]
        k = np.array(self.wave.wave_vector)
        alpha = (rays.directions @ k)[:, None]
        gamma = alpha * t_in[:, None] + (rays.origins @ k)[:, None] + np.array(self.wave.phases)
        wave = (sigma * np.exp(1j * gamma) * -np.expm1((1j * alpha - sigma) * length)
                / (sigma - 1j * alpha)).imag
        opacity = -np.expm1(-sigma * length)
        return (self.wave.mean * opacity + self.wave.amplitude * wave
                + (1 - opacity) * BACKGROUND)


def fields(stiff_values, step_values) -> list:
    """The benchmark's fields: the blobs, a slab per stiffness and a sphere
    step per stiffness."""
    return ([GaussianBlobs()] + [GaussianSlab(s) for s in stiff_values]
            + [SphereStep(s) for s in step_values])


# -- exact colours by quadrature ---------------------------------------------------


def gauss_legendre_rule(order: int):
    """Nodes u [Q] and weights [Q] of Gauss-Legendre on [0, 1], and the
    spectral integration matrix S [Q, Q]: int_0^{u_j} p = sum_k S_jk p(u_k)
    for every polynomial p of degree < Q."""
    x, w = legendre.leggauss(order)
    lagrange = np.linalg.inv(legendre.legvander(x, order - 1))  # column k: l_k's coefficients
    antiderivatives = legendre.legint(lagrange, lbnd=-1, axis=0)
    integration = legendre.legval(x, antiderivatives).T / 2  # [j, k]
    return (x + 1) / 2, w / 2, integration


def gauss_legendre_colour(sigma_rgb, rays: RayBatch, background, panels: int = GL_PANELS,
                          order: int = GL_ORDER, chunk: int = 64) -> np.ndarray:
    """Exact colours [R, 3] of a smooth field by composite Gauss-Legendre.

    Each ray's [t_near, t_far] is cut into ``panels`` equal panels of
    ``order`` nodes; the optical depth at a node is the depth at its panel's
    start (the sum of earlier panels' integrals) plus the panel's spectral
    integral up to the node, and ``C = sum w T sigma c + T_end background``.
    ``sigma_rgb(x [..., 3]) -> (sigma [...], rgb [..., 3])`` in float64.
    """
    nodes, weights, integration = gauss_legendre_rule(order)
    colour = np.empty((rays.n_rays, 3))
    for start in range(0, rays.n_rays, chunk):
        part = slice(start, start + chunk)
        sub = rays.part(part)
        h = ((sub.t_far - sub.t_near) / panels)[:, None, None]  # [r, 1, 1]
        t = sub.t_near[:, None, None] + h * (np.arange(panels)[None, :, None] + nodes)
        sigma, rgb = sigma_rgb(points_on(sub, t))  # [r, P, Q], [r, P, Q, 3]
        panel_depth = h[..., 0] * (sigma @ weights)  # [r, P]
        depth = (np.cumsum(panel_depth, 1) - panel_depth)[..., None] + h * (sigma @ integration.T)
        integrand = (np.exp(-depth) * sigma)[..., None] * rgb
        colour[part] = (h[:, 0] * np.einsum("rpqc,q->rpc", integrand, weights).sum(1)
                        + np.exp(-panel_depth.sum(1))[:, None] * background)
    return colour


# -- rendering through the pipeline ------------------------------------------------


def occupancy_bitfield(field, resolution: int) -> np.ndarray:
    """uint32 [ceil(G^3 / 32)] bits of the cells whose maximum density
    exceeds OCCUPANCY_SIGMA (layout of clnerf.stages.occupancy: cell (i, j, k), i
    along x, is bit c % 32 of word c / 32, c = (i G + j) G + k)."""
    edges = np.linspace(BOX[0], BOX[3], resolution + 1)  # the box is a cube
    occupied = (field.max_sigma(edges) > OCCUPANCY_SIGMA).reshape(-1)
    padded = np.zeros(-(-occupied.size // 32) * 32, np.uint8)
    padded[:occupied.size] = occupied
    return np.packbits(padded, bitorder="little").view("<u4").astype(np.uint32)


class AnalyticRenderer:
    """Renders a RayBatch through the sampler, an analytic field kernel and
    the compositing stage, on the device, in one dtype."""

    def __init__(self, rt, dtype, rays: RayBatch):
        self.rt, self.dtype, self.rays = rt, np.dtype(dtype), rays
        self.sampler = Sampler(rt, dtype)
        self.composite = Composite(rt, dtype)
        self.real = self.composite.real
        # origins, directions: real [R, 3]; t_near, t_far: real [R]; background: real [3]
        self.origins, self.directions, self.t_near, self.t_far, self.background = (
            rt.to_device(a.astype(self.dtype)) for a in
            (rays.origins, rays.directions, rays.t_near, rays.t_far, BACKGROUND))
        self.out = (rt.empty((rays.n_rays, 3), self.dtype), rt.empty(rays.n_rays, self.dtype),
                    rt.empty(rays.n_rays, self.dtype))

    def field(self, field):
        """(kernel, params buffer) evaluating ``field`` at sample midpoints."""
        kernel = self.rt.kernel(FIELD_FILE, "analytic_field", self.real, field.defines())
        return kernel, self.rt.to_device(np.asarray(field.params(), self.dtype))

    def grid(self, field):
        """An OccupancyGrid over the box whose bits are the field's exact occupancy."""
        from ..stages.occupancy import OccupancyGrid

        grid = OccupancyGrid(self.rt, self.dtype, BOX, OCCUPANCY_RESOLUTION)
        grid.bitfield.set(occupancy_bitfield(field, OCCUPANCY_RESOLUTION))
        return grid

    def render_call(self, field_kernel, params, sampler: str, n_samples: int, grid=None):
        """(call, samples): call() enqueues one render with n_samples per
        ray (occupancy: a march step of NOMINAL_LENGTH / n_samples)."""
        n_rays = self.rays.n_rays
        per_ray = 2 * n_samples if sampler == "occupancy" else n_samples
        samples = PackedSamples.empty(self.rt, n_rays, n_rays * per_ray, self.dtype)
        capacity = n_rays * per_ray
        sigma, rgb = self.rt.empty(capacity, self.dtype), self.rt.empty((capacity, 3), self.dtype)
        rays = (self.origins, self.directions, self.t_near, self.t_far)

        def call():
            if sampler == "occupancy":
                self.sampler.march(*rays, grid, NOMINAL_LENGTH / n_samples,
                                   max_samples=per_ray, jitter=True, out=samples)
            else:
                self.sampler.stratified(self.t_near, self.t_far, n_samples,
                                        jitter=sampler == "stratified", out=samples)
            # samples -> sigma real [C], rgb real [C, 3]
            self.rt.launch(field_kernel, capacity, local_size(self.rt), np.int32(capacity),
                           samples.total, samples.t_starts, samples.t_ends,
                           samples.ray_indices, self.origins, self.directions, params,
                           sigma, rgb)
            self.composite.forward(sigma, rgb, samples.t_starts, samples.t_ends,
                                   samples.packed_info, self.background, out=self.out)
        return call, samples


def observed_order(points: list[dict], dtype) -> tuple[float | None, list | None]:
    """-slope of log error against log samples over the last FIT_POINTS
    points whose error is above the dtype's rounding floor, and the samples
    range used; (None, None) with fewer than 3 such points."""
    floor = FLOOR_ULPS * np.finfo(dtype).eps
    above = [p for p in points if p["error"] > floor][-FIT_POINTS:]
    if len(above) < 3:
        return None, None
    n = np.log([p["mean_samples"] for p in above])
    slope = np.polyfit(n, np.log([p["error"] for p in above]), 1)[0]
    return float(-slope), [above[0]["samples_per_ray"], above[-1]["samples_per_ray"]]


def work_precision(rt, dtype, field_list, samplers, sample_counts, n_rays: int,
                   warmup: int, repeats: int, exact: dict | None = None) -> list[dict]:
    """One ``work_precision`` report entry per (field, sampler).

    ``exact`` caches the exact colours per field across calls (dtypes).
    """
    rays = crossing_rays(n_rays)
    renderer = AnalyticRenderer(rt, dtype, rays)
    exact = {} if exact is None else exact
    entries = []
    for field in field_list:
        if field not in exact:
            exact[field] = field.exact_colour(rays)
        kernel, params = renderer.field(field)
        for sampler in samplers:
            grid = renderer.grid(field) if sampler == "occupancy" else None
            points = [measure_point(renderer, kernel, params, sampler, n, grid, exact[field],
                                    warmup, repeats) for n in sample_counts]
            order, fit_range = observed_order(points, dtype)
            entries.append({"field": field.name, "stiffness": field.stiffness,
                            "sampler": sampler, "dtype": np.dtype(dtype).name, "rays": n_rays,
                            "reference": ("closed form" if isinstance(field, SphereStep) else
                                          f"Gauss-Legendre {GL_PANELS} panels x {GL_ORDER}"),
                            "order": order, "order_fit_samples": fit_range, "points": points})
    return entries


def measure_point(renderer, kernel, params, sampler, n_samples, grid, exact, warmup, repeats):
    """Error and device time of one render at n_samples per ray."""
    call, samples = renderer.render_call(kernel, params, sampler, n_samples, grid)
    call()
    colour = renderer.out[0].get().astype(np.float64)
    mean_samples = int(samples.total.get()[0]) / renderer.rays.n_rays
    timing, _ = time_device(renderer.rt, call, warmup, repeats)
    error = colour - exact
    return {"samples_per_ray": n_samples, "mean_samples": mean_samples,
            "seconds": timing.median_s, "error": float(np.sqrt(np.mean(error**2))),
            "max_error": float(np.abs(error).max())}

"""The built-in scene: a small still life that clnerf renders for itself.

A checkered sphere, a striped box and a banded cylinder stand on a round,
checkered table top in the middle of the [-1.5, 1.5]^3 box; nothing else is
in the scene, so the background is transparent. Shading: a fixed directional
light with hard shadows and Lambertian diffuse, one Blinn-Phong specular
highlight per solid (view-dependent, strongest on the sphere), and a little
ambient light. The seed places the solids and picks their colours; the
cameras do not depend on it.

Rendering is numpy ray casting with analytic ray-primitive intersections,
vectorised over the rays of a view; each pixel averages its 2x2 sub-pixels
(premultiplied, like the area downscale of image files). Cameras sit on a
Fibonacci spiral over the upper hemisphere at distance 4, looking at the
origin with NeRF-synthetic's field of view. Every 8th view is held out.
A lens (model and coefficients, :mod:`clnerf.data.lens`) renders the views
through that distortion instead of a pinhole, for tests of distorted cameras.

Vectors here are component-major float32 [3, R] (x, y, z rows over R rays or
points): numpy runs row-wise arithmetic on them several times faster than on
[R, 3].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import numpy as np

from .cameras import cube, focal_from_angle, look_at, near_far_for_box
from .dataset import (
    EVERY_8TH_HELD_OUT,
    SPLITS,
    Dataset,
    Downscale,
    Split,
    holdout_indices,
)
from .images import block_mean, composite
from .lens import PINHOLE, combined_lens
from .lens import camera_directions as lens_directions

NUM_VIEWS = 100
IMAGE_SIZE = 100  # pixels, square
SUPERSAMPLING = 2  # sub-pixels per pixel side
CAMERA_DISTANCE = 4.0
CAMERA_ANGLE = 0.6911112070083618  # NeRF-synthetic's camera_angle_x, radians
ELEVATION_RANGE = (math.radians(8.0), math.radians(72.0))
HALF_SIZE = 1.5  # the scene box is [-1.5, 1.5]^3
TABLE_TOP = -0.2  # z of the surface the solids stand on
TABLE_RADIUS = 1.25
TABLE_THICKNESS = 0.08
LIGHT_TOWARDS = (0.55, -0.45, 0.70)  # direction from the scene to the (distant) light
LIGHT = (np.float32(LIGHT_TOWARDS) / np.float32(np.linalg.norm(LIGHT_TOWARDS)))[:, None]  # [3, 1]
AMBIENT = 0.3
SURFACE_OFFSET = 1e-3  # shadow rays start this far off the surface
BACKDROP_RADIUS = 30.0  # the unbounded variant's backdrop: a sphere this far around the scene

Texture = Callable[[np.ndarray, np.ndarray], np.ndarray]  # points, normals [3, R] -> albedo [3, R]


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of [3, R] vectors (either may be [3, 1]) -> [R]."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@dataclass
class Sphere:
    centre: np.ndarray  # float32 [3, 1]
    radius: float

    def distance(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ray parameter t [R] of the first hit ahead of each ray (unit
        directions), inf for a miss; rays start outside."""
        b, discriminant = self._quadratic(origins, directions)
        with np.errstate(invalid="ignore"):
            t = -b - np.sqrt(discriminant)
        return np.where((discriminant > 0) & (t > 0), t, np.inf)

    def reaches(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Whether each ray passes through the sphere ahead of its origin,
        wherever the origin is (inside too), bool [R]."""
        b, discriminant = self._quadratic(origins, directions)
        return (discriminant > 0) & (b < np.sqrt(np.maximum(discriminant, 0)))

    def normals(self, points: np.ndarray) -> np.ndarray:
        return (points - self.centre) / self.radius

    def bounding_sphere(self) -> Sphere:
        return self

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [R] of ``points`` [3, R] to the surface (< 0 inside)."""
        offset = points - self.centre
        return np.sqrt(dot(offset, offset)) - self.radius

    def area(self) -> float:
        return 4 * math.pi * self.radius**2

    def sample_surface(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` points [3, n] uniformly distributed over the surface."""
        directions = rng.standard_normal((3, n))
        return self.centre + self.radius * directions / np.sqrt(dot(directions, directions))

    def _quadratic(self, origins, directions):
        """(b, b^2 - c) of t^2 + 2 b t + c = 0, the ray meeting the sphere."""
        offset = origins - self.centre
        b = dot(offset, directions)
        return b, b * b - (dot(offset, offset) - self.radius**2)


@dataclass
class Box:
    centre: np.ndarray  # float32 [3, 1]
    half_size: np.ndarray  # float32 [3, 1], along the box's own axes
    yaw: float  # rotation about the world z axis, radians

    @property
    def rotation(self) -> np.ndarray:
        """Box-to-world rotation float32 [3, 3]."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.float32([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def local(self, points: np.ndarray) -> np.ndarray:
        """World points [3, R] in the box's frame."""
        return self.rotation.T @ (points - self.centre)

    def distance(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Slab test in the box's frame; see :meth:`Sphere.distance`."""
        start, direction = self.local(origins), self.rotation.T @ directions
        with np.errstate(divide="ignore", invalid="ignore"):
            low = (-self.half_size - start) / direction
            high = (self.half_size - start) / direction
        entry = np.nanmax(np.minimum(low, high), axis=0)
        exit_ = np.nanmin(np.maximum(low, high), axis=0)
        return np.where((entry <= exit_) & (entry > 0), entry, np.inf)

    def normals(self, points: np.ndarray) -> np.ndarray:
        scaled = self.local(points) / self.half_size
        face = np.abs(scaled).argmax(axis=0)
        columns = np.arange(scaled.shape[1])
        local_normals = np.zeros_like(scaled)
        local_normals[face, columns] = np.sign(scaled[face, columns])
        return self.rotation @ local_normals

    def bounding_sphere(self) -> Sphere:
        return Sphere(self.centre, float(np.linalg.norm(self.half_size)))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """See :meth:`Sphere.signed_distance`: with q = |local point| - half
        size per axis, |max(q, 0)| + min(max_a q_a, 0)."""
        q = np.abs(self.local(points)) - self.half_size
        outside = np.maximum(q, 0)
        return np.sqrt(dot(outside, outside)) + np.minimum(q.max(axis=0), 0)

    def area(self) -> float:
        x, y, z = self.half_size[:, 0]
        return float(8 * (x * y + y * z + z * x))

    def sample_surface(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """See :meth:`Sphere.sample_surface`: a face picked by its area, then
        a uniform point on it."""
        half = self.half_size[:, 0].astype(float)
        face_areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
        axis = rng.choice(3, n, p=face_areas / face_areas.sum())  # the face's normal axis
        local = rng.uniform(-1, 1, (3, n)) * half[:, None]
        local[axis, np.arange(n)] = rng.choice([-1.0, 1.0], n) * half[axis]
        return self.rotation @ local + self.centre


@dataclass
class Cylinder:
    centre: np.ndarray  # float32 [3, 1]
    radius: float
    half_height: float  # the axis is the world z axis

    def distance(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """The nearer of the side and the cap facing the ray; see :meth:`Sphere.distance`."""
        offset = origins - self.centre
        return np.minimum(self._side(offset, directions), self._cap(offset, directions))

    def normals(self, points: np.ndarray) -> np.ndarray:
        offset = points - self.centre
        on_cap = np.abs(offset[2]) >= self.half_height * (1 - 1e-4)
        side = np.stack(
            [offset[0] / self.radius, offset[1] / self.radius, np.zeros_like(offset[2])]
        )
        cap = np.stack([np.zeros_like(offset[0]), np.zeros_like(offset[1]), np.sign(offset[2])])
        return np.where(on_cap, cap, side)

    def bounding_sphere(self) -> Sphere:
        return Sphere(self.centre, math.hypot(self.radius, self.half_height))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """See :meth:`Sphere.signed_distance`: with q = (distance from the
        axis - radius, |height| - half height), |max(q, 0)| + min(max q, 0)."""
        offset = points - self.centre
        q = np.stack([np.hypot(offset[0], offset[1]) - self.radius,
                      np.abs(offset[2]) - self.half_height])
        outside = np.maximum(q, 0)
        return np.hypot(outside[0], outside[1]) + np.minimum(q.max(axis=0), 0)

    def area(self) -> float:
        return 2 * math.pi * self.radius * (2 * self.half_height + self.radius)

    def sample_surface(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """See :meth:`Sphere.sample_surface`: the side or a cap by area."""
        side = 2 * self.half_height
        on_side = rng.uniform(0, side + self.radius, n) < side
        angle = rng.uniform(0, 2 * math.pi, n)
        radius = np.where(on_side, self.radius, self.radius * np.sqrt(rng.uniform(0, 1, n)))
        height = np.where(on_side, rng.uniform(-1, 1, n), rng.choice([-1.0, 1.0], n))
        return self.centre + np.stack([radius * np.cos(angle), radius * np.sin(angle),
                                       self.half_height * height])

    def _side(self, offset: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ray parameter of the entry into the infinite cylinder, where it
        lies between the caps."""
        a = directions[0] ** 2 + directions[1] ** 2
        b = offset[0] * directions[0] + offset[1] * directions[1]
        c = offset[0] ** 2 + offset[1] ** 2 - self.radius**2
        discriminant = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-b - np.sqrt(discriminant)) / a
        height = offset[2] + t * directions[2]
        hit = (discriminant > 0) & (t > 0) & (np.abs(height) <= self.half_height)
        return np.where(hit, t, np.inf)

    def _cap(self, offset: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ray parameter of the hit on the cap the ray meets first."""
        facing = -np.sign(directions[2]) * self.half_height  # z of that cap
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (facing - offset[2]) / directions[2]
        x, y = offset[0] + t * directions[0], offset[1] + t * directions[1]
        hit = (t > 0) & (x * x + y * y <= self.radius**2)
        return np.where(hit, t, np.inf)


@dataclass
class Solid:
    shape: Sphere | Box | Cylinder
    texture: Texture
    specular: float  # strength of the highlight
    shininess: float  # Blinn-Phong exponent: higher is a smaller, sharper highlight
    bound: Sphere = field(init=False)  # culls rays before the exact test

    def __post_init__(self):
        self.bound = self.shape.bounding_sphere()

    def distance(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ray parameter t [R] of the first hit ahead of each ray, inf for a
        miss; the exact test runs only on the rays that reach the bound."""
        t = np.full(np.broadcast_shapes(origins.shape, directions.shape)[1], np.inf, np.float32)
        rays = np.flatnonzero(self.bound.reaches(origins, directions))
        t[rays] = self.shape.distance(_columns(origins, rays), _columns(directions, rays))
        return t


def load_builtin(seed: int, scale: Downscale, background, splits,
                 backdrop: bool = False,
                 lens: tuple[str, tuple] = (PINHOLE, ())) -> Dataset:
    """The built-in scene for ``seed``: 100 views of 100x100 pixels (divided
    by the downscale), composited onto ``background``, seen through ``lens``
    (model, coefficients); only the views of ``splits`` are rendered. With
    ``backdrop``, the unbounded variant: the scene stands inside a textured
    sphere BACKDROP_RADIUS away, which every ray that misses the solids meets
    (no transparent pixels; the box is its foreground)."""
    downscale = scale.factor_for(IMAGE_SIZE, IMAGE_SIZE, "the built-in scene")
    solids = still_life(np.random.default_rng(seed))
    indices = holdout_indices(NUM_VIEWS, "the built-in scene")
    rendered = np.sort(np.concatenate([indices[split] for split in SPLITS if split in splits]))
    poses = hemisphere_cameras(NUM_VIEWS, CAMERA_DISTANCE)
    focal = focal_from_angle(CAMERA_ANGLE, IMAGE_SIZE)
    premultiplied, alpha = render(solids, poses[rendered], focal, IMAGE_SIZE,
                                  SUPERSAMPLING * downscale, backdrop, lens)
    intrinsics = np.float32([focal, focal, IMAGE_SIZE / 2, IMAGE_SIZE / 2]) / downscale
    lens_model, distortion = combined_lens([lens] * rendered.size, "the built-in scene")
    views = Split(
        images=np.stack(
            [composite(colour, cover, background) for colour, cover in zip(premultiplied, alpha)]
        ),
        alpha=alpha,
        poses=poses[rendered],
        intrinsics=np.tile(intrinsics, (rendered.size, 1)),
        names=[f"view_{index:03d}" for index in rendered],
        lens=lens_model,
        distortion=distortion,
    )
    aabb_min, aabb_max = cube(np.zeros(3), HALF_SIZE)
    near, far = near_far_for_box(poses, aabb_min, aabb_max)
    return Dataset(
        name="builtin-backdrop" if backdrop else "builtin",
        source=f"built-in scene (seed {seed}{', with a backdrop' if backdrop else ''})",
        **{split: views.select(np.searchsorted(rendered, indices[split]))
           if split in splits else None for split in SPLITS},
        split_rule=EVERY_8TH_HELD_OUT,
        aabb_min=aabb_min,
        aabb_max=aabb_max,
        near=near,
        far=far,
        background=np.asarray(background, np.float32),
        unbounded=backdrop,
    )


def still_life(rng: np.random.Generator) -> list[Solid]:
    """The table top and three solids standing on it, 120 degrees apart
    (jittered) around its centre, placed, sized and coloured by ``rng``."""
    hue = rng.uniform()
    angles = rng.uniform(0, 2 * math.pi) + np.arange(3) * 2 * math.pi / 3
    angles += rng.uniform(-0.3, 0.3, 3)
    # where each solid stands, [3, 2], and its hue (a third of a turn apart)
    spots = 0.6 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    hues = hue + np.arange(3) / 3 + rng.uniform(-0.05, 0.05, 3)
    return [
        checkered_table(hue + 0.5),
        checkered_sphere(rng, spots[0], hues[0]),
        striped_box(rng, spots[1], hues[1]),
        banded_cylinder(rng, spots[2], hues[2]),
    ]


def checkered_table(hue: float) -> Solid:
    """The round table top, a thin cylinder whose top is at TABLE_TOP."""
    shape = Cylinder(
        _point(0, 0, TABLE_TOP - TABLE_THICKNESS / 2), TABLE_RADIUS, TABLE_THICKNESS / 2
    )
    colours = (hsv(hue, 0.12, 0.9), hsv(hue, 0.3, 0.45))
    texture = partial(floor_checker, colours=colours, cell=0.25)
    return Solid(shape, texture, specular=0.15, shininess=20.0)


def checkered_sphere(rng: np.random.Generator, spot: np.ndarray, hue: float) -> Solid:
    """A glossy sphere resting on the table at ``spot`` (x, y)."""
    radius = rng.uniform(0.36, 0.44)
    shape = Sphere(_point(*spot, TABLE_TOP + radius), radius)
    colours = (hsv(hue, 0.85, 0.9), hsv(hue + 0.5, 0.45, 0.95))
    return Solid(shape, partial(lat_long_checker, colours=colours), specular=0.7, shininess=60.0)


def striped_box(rng: np.random.Generator, spot: np.ndarray, hue: float) -> Solid:
    """A box standing on the table at ``spot``, turned about the vertical."""
    half_size = rng.uniform(0.22, 0.32, 3).astype(np.float32)[:, None]
    shape = Box(_point(*spot, TABLE_TOP + half_size[2, 0]), half_size, rng.uniform(0, math.pi / 2))
    colours = (hsv(hue, 0.75, 1.0), hsv(hue + 0.1, 0.25, 1.0))
    texture = partial(diagonal_stripes, colours=colours, box=shape, width=0.12)
    return Solid(shape, texture, specular=0.3, shininess=25.0)


def banded_cylinder(rng: np.random.Generator, spot: np.ndarray, hue: float) -> Solid:
    """An upright cylinder standing on the table at ``spot``."""
    half_height = rng.uniform(0.3, 0.45)
    shape = Cylinder(_point(*spot, TABLE_TOP + half_height), rng.uniform(0.18, 0.25), half_height)
    texture = partial(hue_bands, hue=hue, cylinder=shape)
    return Solid(shape, texture, specular=0.4, shininess=40.0)


def hemisphere_cameras(num_views: int, distance: float) -> np.ndarray:
    """Poses float32 [N, 4, 4] on a Fibonacci spiral over the upper
    hemisphere (rising from the lowest elevation to the highest), looking at
    the origin."""
    steps = (np.arange(num_views) + 0.5) / num_views
    low, high = np.sin(ELEVATION_RANGE)
    elevation = np.arcsin(low + (high - low) * steps)
    azimuth = np.arange(num_views) * math.pi * (3 - math.sqrt(5))  # the golden angle
    eyes = distance * np.stack(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ],
        axis=1,
    )
    return look_at(eyes, np.zeros(3))


def render(solids: list[Solid], poses: np.ndarray, focal: float, size: int, factor: int,
           backdrop: bool = False, lens: tuple[str, tuple] = (PINHOLE, ())):
    """Premultiplied colour float32 [N, s, s, 3] and alpha [N, s, s] of
    ``size`` x ``size`` views, s = size * SUPERSAMPLING / factor: rays through
    the centres of the sub-pixels (and the ``lens``), averaged over factor x
    factor blocks."""
    fine = size * SUPERSAMPLING
    camera_rays = camera_directions(focal * SUPERSAMPLING, fine, lens)  # [3, fine * fine]
    colours, alphas = [], []
    for pose in poses:
        colour, alpha = shade(solids, pose[:3, 3:], pose[:3, :3] @ camera_rays, backdrop)
        colours.append(block_mean(colour.T.reshape(fine, fine, 3), factor))
        alphas.append(block_mean(alpha.reshape(fine, fine), factor))
    return np.stack(colours), np.stack(alphas)


def camera_directions(focal: float, size: int, lens: tuple[str, tuple] = (PINHOLE, ())):
    """Unit ray directions float32 [3, size * size] in the camera frame
    through the pixel centres of a size x size image, row by row, through
    ``lens`` (model, coefficients)."""
    centres = (np.arange(size) + 0.5 - size / 2) / focal
    x, y = np.meshgrid(centres, centres)  # distorted normalized coordinates, y down
    return lens_directions(*lens, x.ravel(), y.ravel()).T.astype(np.float32)


def shade(solids: list[Solid], origin: np.ndarray, directions: np.ndarray,
          backdrop: bool = False):
    """Colour float32 [3, R] (0 where nothing is hit) and coverage [R] of the
    rays from ``origin`` [3, 1] along ``directions`` [3, R]; with
    ``backdrop``, the rays that miss every solid meet the backdrop sphere."""
    distances = np.stack([solid.distance(origin, directions) for solid in solids])  # [S, R]
    nearest = distances.argmin(axis=0)
    t = distances.min(axis=0)
    hit = np.isfinite(t)
    colour = np.zeros(directions.shape, np.float32)
    for index, solid in enumerate(solids):
        rays = np.flatnonzero(hit & (nearest == index))
        seen_along = _columns(directions, rays)
        colour[:, rays] = lit_colour(solids, solid, origin + t[rays] * seen_along, seen_along)
    if backdrop:
        rays = np.flatnonzero(~hit)
        colour[:, rays] = backdrop_colour(origin, _columns(directions, rays))
        hit[:] = True
    return colour, hit.astype(np.float32)


def backdrop_colour(origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Colour [3, R] where rays from ``origin`` (inside it) meet the backdrop,
    the sphere of radius BACKDROP_RADIUS around the scene: a sky-to-ground
    gradient under a coarse latitude-longitude checker, unlit."""
    b = dot(origin, directions)
    t = -b + np.sqrt(b * b - (dot(origin, origin) - BACKDROP_RADIUS**2))  # the far root
    points = origin + t * directions
    height = points[2] / BACKDROP_RADIUS  # -1 .. 1
    sky, ground = np.float32([[0.45], [0.62], [0.85]]), np.float32([[0.55], [0.45], [0.3]])
    gradient = ground + (sky - ground) * np.clip(0.5 + height, 0, 1)
    checker = lat_long_checker(points, points / BACKDROP_RADIUS,
                               (np.float32([1, 1, 1]), np.float32([0.7, 0.7, 0.7])), cells=12)
    return (gradient * checker).astype(np.float32)


def lit_colour(
    solids: list[Solid], solid: Solid, points: np.ndarray, directions: np.ndarray
) -> np.ndarray:
    """Colour [3, R] of ``solid`` at ``points`` seen along ``directions``:
    ambient + shadowed diffuse + shadowed Blinn-Phong highlight, clipped to 1."""
    normals = solid.shape.normals(points)
    lit = np.clip(dot(normals, LIGHT), 0.0, None)
    lit[in_shadow(solids, points + SURFACE_OFFSET * normals)] = 0.0
    halfway = LIGHT - directions
    halfway /= np.sqrt(dot(halfway, halfway))
    highlight = solid.specular * np.clip(dot(normals, halfway), 0.0, None) ** solid.shininess
    albedo = solid.texture(points, normals)
    return np.clip(albedo * (AMBIENT + (1 - AMBIENT) * lit) + highlight * (lit > 0), 0.0, 1.0)


def in_shadow(solids: list[Solid], points: np.ndarray) -> np.ndarray:
    """Whether any solid lies between ``points`` [3, R] and the light, bool [R]."""
    return np.isfinite(np.min([solid.distance(points, LIGHT) for solid in solids], axis=0))


def surface_distance(solids: list[Solid], points: np.ndarray) -> np.ndarray:
    """Distance [R] of ``points`` [3, R] to the scene's surfaces, |min_s
    signed_distance_s|: exact outside the solids (the distance to the
    boundary of their union), to the nearest solid's own surface inside."""
    return np.abs(np.min([solid.shape.signed_distance(points) for solid in solids], axis=0))


def surface_samples(solids: list[Solid], n: int, rng: np.random.Generator) -> np.ndarray:
    """About ``n`` points [3, M] uniformly distributed over the boundary of
    the union of the solids: each solid's surface sampled in proportion to
    its area, less the points inside or on another solid (where a solid
    stands on the table, neither touching face is a surface)."""
    areas = np.array([solid.shape.area() for solid in solids])
    counts = np.round(n * areas / areas.sum()).astype(int)
    kept = []
    for index, (solid, count) in enumerate(zip(solids, counts)):
        points = solid.shape.sample_surface(rng, count)
        others = [s.shape.signed_distance(points) for k, s in enumerate(solids) if k != index]
        kept.append(points[:, np.min(others, axis=0) > SURFACE_OFFSET])
    return np.concatenate(kept, axis=1).astype(np.float32)


def seen_from(solids: list[Solid], points: np.ndarray, poses: np.ndarray, focal: float,
              size: int) -> np.ndarray:
    """Whether each of ``points`` [3, R] (on the surfaces) is seen by at least
    one of the cameras ``poses`` [N, 4, 4] (``size`` x ``size`` pixels,
    focal length ``focal``): inside its image and the first thing its ray
    meets (within SURFACE_OFFSET). bool [R]."""
    seen = np.zeros(points.shape[1], bool)
    for pose in poses:
        eye = pose[:3, 3:].astype(np.float32)
        offsets = points - eye
        distance = np.sqrt(dot(offsets, offsets))
        in_camera = pose[:3, :3].T @ offsets  # the camera looks down its -z axis
        depth = -in_camera[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            in_image = ((depth > 0) & (np.abs(in_camera[0] / depth) * focal < size / 2)
                        & (np.abs(in_camera[1] / depth) * focal < size / 2))
        rays = np.flatnonzero(in_image & ~seen)
        directions = offsets[:, rays] / distance[rays]
        first_hit = np.min([solid.distance(eye, directions) for solid in solids], axis=0)
        seen[rays] = first_hit > distance[rays] - SURFACE_OFFSET
    return seen


def floor_checker(points, normals, colours, cell: float) -> np.ndarray:
    """Squares of side ``cell`` in the world xy plane, alternating ``colours``."""
    parity = (np.floor(points[0] / cell) + np.floor(points[1] / cell)) % 2
    return _mix(colours, parity)


def lat_long_checker(points, normals, colours, cells: int = 8) -> np.ndarray:
    """``cells`` bands of latitude by 2 * ``cells`` of longitude, alternating
    ``colours`` (for a sphere: its normals give the angles)."""
    longitude = np.arctan2(normals[1], normals[0])
    latitude = np.arccos(np.clip(normals[2], -1.0, 1.0))
    parity = (np.floor(longitude / math.pi * cells) + np.floor(latitude / math.pi * cells)) % 2
    return _mix(colours, parity)


def diagonal_stripes(points, normals, colours, box: Box, width: float) -> np.ndarray:
    """Stripes of ``width`` running diagonally across every face of ``box``."""
    parity = np.floor(box.local(points).sum(axis=0) / width) % 2
    return _mix(colours, parity)


def hue_bands(
    points, normals, hue: float, cylinder: Cylinder, bands: int = 5, bricks: int = 10
) -> np.ndarray:
    """Horizontal bands whose hue steps up ``cylinder``, each split into
    ``bricks`` light and dark bricks around it, staggered from band to band."""
    offset = points - cylinder.centre
    level = np.clip((offset[2] / cylinder.half_height + 1) / 2, 0.0, 1.0 - 1e-6)
    band = np.floor(level * bands)
    turns = np.arctan2(offset[1], offset[0]) / (2 * math.pi)
    dark = np.floor(turns * bricks + band / 2) % 2
    return hsv(hue + 0.1 * band, 0.75, 0.95 - 0.4 * dark)


def hsv(hue, saturation, value) -> np.ndarray:
    """RGB float32 [3, ...] of colours given in HSV (arrays broadcast), hue
    in turns (wrapped), saturation and value in [0, 1]."""
    hue, saturation, value = (np.asarray(x, np.float32) for x in (hue, saturation, value))
    offsets = np.float32([5.0, 3.0, 1.0]).reshape((3,) + (1,) * hue.ndim)
    channel = (offsets + (hue % 1.0) * 6) % 6
    return value - value * saturation * np.clip(np.minimum(channel, 4 - channel), 0, 1)


def _mix(colours, parity: np.ndarray) -> np.ndarray:
    """``colours[0]`` where ``parity`` is 0, ``colours[1]`` where it is 1 -> [3, R]."""
    first, second = (colour.reshape(3, 1) for colour in colours)
    return np.where(parity > 0.5, second, first)


def _point(x: float, y: float, z: float) -> np.ndarray:
    return np.float32([[x], [y], [z]])


def _columns(vectors: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """The columns ``rays`` of ``vectors`` [3, R]; a single column [3, 1]
    (shared by every ray) stays as it is."""
    return vectors if vectors.shape[1] == 1 else vectors[:, rays]

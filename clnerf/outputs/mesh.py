"""A mesh of a trained field: ``clnerf export mesh``.

    density sigma on a lattice of spacing h over the occupied part of the box
        (the field on the device, in chunks, at the lattice points' field
        coordinates, through the contraction in an unbounded scene; 0 outside
        occupied cells, where the renderer never samples)
    --marching cubes (scikit-image) at sigma = threshold--> triangles,
        outward normals (the density falls across the surface)
    --keep what the training views see: vertices on or in front of the
        surface of some view's rendered depth map (the inside of solids and
        what stands unseen below them go)-->
    --colour: what a camera sees looking at each vertex along its normal-->
        a ray from v + h n along -n, rendered by the run's own renderer
        (occupancy grid, compositing) on black, divided by its opacity

The box is ``--box`` or the scene box (an unbounded scene's foreground
box; :mod:`clnerf.outputs.region`); the rendered rays are cut to it, so
what lies outside neither hides nor colours what is inside. The lattice has ``resolution`` points
along the longest side of the occupied part of the box and as many along
the others as keep the spacing (nearly) the same, from face to face; it is
padded with a layer of zeros, so the surface is closed, on the box's faces,
where the box cuts through matter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from ..errors import UsageError
from ..models.renderer import render_image, render_rays
from ..run.step import march_step_size
from ..stages.blocked import to_blocked
from ..stages.sampling import field_coordinates
from .depth_maps import seen_points, z_depth
from .region import export_box, format_box, occupied_cells, occupied_part

DEFAULT_RESOLUTION = 256
# The default surface: the density at which one march step (the box
# diagonal / 512) is 10% opaque, 10.4 per unit for a box of side 3. Measured
# on the built-in scene (5-minute model, resolution 256, seen surface): the
# true surfaces' 95th-percentile distance to the mesh was 0.34% of the
# diagonal at density 10, 0.49% at 30, 1.0% at 100, the mesh's to the true
# surfaces 0.85%, 0.73% and 0.70%; on lego (5 minutes, 200x200) the
# rendered points' distance to the whole level set 0.53% at 10, 0.61% at 20,
# 1.07% at 100. Lower densities mesh fog, higher ones open holes.
DEFAULT_STEP_OPACITY = 0.1
# How far behind a view's rendered depth (in march steps, 0.02 for a box of
# side 3) a vertex still counts as seen: measured as above, the mesh's 95th
# percentile distance to the true surfaces was 0.85% of the diagonal at 2
# steps, 1.13% at 4 and 1.66% at 8, the surfaces' to the mesh 0.34% for all.
SEEN_TOLERANCE_STEPS = 2
LATTICE_CHUNK = 1 << 17  # lattice points per field call
MESH_FORMATS = (".ply", ".obj")


@dataclass
class Lattice:
    """Points ``origin + spacing * (i, j, k)``, 0 <= (i, j, k) < shape,
    world units."""

    origin: np.ndarray  # float [3]
    spacing: np.ndarray  # float [3]
    shape: tuple  # (n_x, n_y, n_z)

    @classmethod
    def over(cls, box: np.ndarray, resolution: int) -> "Lattice":
        """``resolution`` points along the longest side of ``box`` (float
        [6]) and as many along the others as keep the spacing (nearly) the
        same, from face to face."""
        size = box[3:] - box[:3]
        shape = np.maximum(np.round(size / size.max() * (resolution - 1)).astype(int) + 1, 2)
        return cls(box[:3].copy(), size / (shape - 1), tuple(int(n) for n in shape))

    def axis(self, a: int) -> np.ndarray:
        return self.origin[a] + self.spacing[a] * np.arange(self.shape[a])


def lattice_in_occupied(lattice: Lattice, aabb, occupied, contraction: bool = False):
    """Flat indices, int [P], of the points of ``lattice`` whose field
    coordinates f (:func:`clnerf.stages.sampling.field_coordinates`,
    through the contraction with ``contraction``) fall in an occupied cell
    of ``occupied`` (bool [G, G, G]; None: every cell): the cell the march
    looks up, q = floor((f + 1) G / 2); a point whose q leaves the grid
    (outside a bounded scene's box) is in none. Slab by slab along x."""
    g = 1 if occupied is None else occupied.shape[0]
    inside = np.ones((g, g, g), bool) if occupied is None else occupied
    yz = np.stack(np.meshgrid(lattice.axis(1), lattice.axis(2), indexing="ij"), -1).reshape(-1, 2)
    found = []
    for i, x in enumerate(lattice.axis(0)):
        world = np.column_stack([np.full(len(yz), x), yz])
        q = np.floor((field_coordinates(world, aabb, contraction) + 1) * (g / 2)).astype(int)
        if contraction:  # every point is in the grid (up to rounding, as the march clamps)
            q = np.clip(q, 0, g - 1)
        in_grid = np.flatnonzero(((q >= 0) & (q < g)).all(axis=1))
        q = q[in_grid]
        found.append(i * len(yz) + in_grid[inside[q[:, 0], q[:, 1], q[:, 2]]])
    return np.concatenate(found)


def density_lattice(field, lattice: Lattice, aabb, occupied, contraction: bool = False,
                    progress: bool = True) -> np.ndarray:
    """The field's density sigma, float32 [n_x, n_y, n_z], at the points of
    ``lattice`` that lie in occupied cells (bool [G, G, G] over the scene
    box ``aabb``, contracted beyond it with ``contraction``; None: every
    cell; :func:`lattice_in_occupied`), 0 at the others.

    ``field.density(positions, n)`` takes blocked positions real
    [NB, 3, 16] in field coordinates; it runs on LATTICE_CHUNK points at a
    time.
    """
    rt, dtype = field.rt, field.dtype
    evaluated = lattice_in_occupied(lattice, aabb, occupied, contraction)
    sigma = np.zeros(lattice.shape, np.float32)
    with tqdm(total=evaluated.size, unit="point", unit_scale=True, disable=not progress,
              leave=False, desc="density lattice") as bar:
        for start in range(0, evaluated.size, LATTICE_CHUNK):
            points = evaluated[start:start + LATTICE_CHUNK]
            n = points.size
            ijk = np.stack(np.unravel_index(points, lattice.shape), axis=1)
            world = lattice.origin + lattice.spacing * ijk
            # positions: real [NB, 3, 16], field coordinates
            f = field_coordinates(world, aabb, contraction).astype(dtype)
            positions = rt.to_device(to_blocked(f))
            values = field.density(positions, n)
            sigma.reshape(-1)[points] = values[:n].get()
            bar.update(n)
    return sigma


def surface(sigma: np.ndarray, lattice: Lattice, threshold: float):
    """Marching cubes (scikit-image) of the ``threshold`` level of ``sigma``
    on ``lattice``, padded with zeros: (vertices float [V, 3] world units,
    inside the lattice's box, faces int [F, 3], outward unit normals float
    [V, 3]).

    UsageError when no lattice point's density reaches the threshold.
    """
    from skimage.measure import marching_cubes

    top = float(sigma.max())
    if not top > threshold:
        raise UsageError(f"no density above --threshold {threshold:g} in the box (the "
                         f"largest on the lattice is {top:.4g}): give a lower threshold")
    h = lattice.spacing
    # "ascent": the density rises into the matter, so the faces wind
    # counter-clockwise seen from outside; the normals point down the gradient
    vertices, faces, normals, _ = marching_cubes(np.pad(sigma, 1), threshold, spacing=tuple(h),
                                                 gradient_direction="ascent",
                                                 allow_degenerate=False)
    # where the box cuts through matter, the surface closes over the padding:
    # put it on the box's face
    lo = lattice.origin
    hi = lo + h * (np.array(lattice.shape) - 1)
    return np.clip(vertices + lo - h, lo, hi), faces, normals


def vertex_colours(renderer, vertices: np.ndarray, normals: np.ndarray, spacing: float):
    """RGB float [V, 3] in [0, 1]: what a camera at ``vertices + spacing
    normals`` (``spacing``: the lattice's) looking along ``-normals`` sees,
    rendered on black by ``renderer`` (its near plane well inside
    ``spacing``: the rays start inside the box) and divided by the ray's
    opacity; black where nothing stops the ray."""
    image = render_rays(renderer, vertices + spacing * normals, -normals, np.zeros(3))
    opacity = image["opacity"][:, None]
    return np.clip(image["color"] / np.maximum(opacity, 1e-6), 0, 1)


def seen_vertices(renderer, views, vertices: np.ndarray, tolerance: float,
                  background, progress: bool = True) -> np.ndarray:
    """Whether any of the views ``views`` (a clnerf.data Split) sees each
    vertex (float [V, 3]): it lies at most ``tolerance`` behind the surface
    that view's rendered depth map shows at its pixel. bool [V]."""
    seen = np.zeros(len(vertices), bool)
    for v in tqdm(range(views.num_views), unit="view", disable=not progress, leave=False,
                  desc="seen surface"):
        pose, intrinsics = views.poses[v], views.intrinsics[v]
        image = render_image(renderer, pose, intrinsics, views.height, views.width, background)
        seen |= seen_points(vertices, z_depth(image, pose), pose, intrinsics, tolerance)
    return seen


def keep_vertices(keep: np.ndarray, faces: np.ndarray, *per_vertex):
    """The faces (int [F, 3]) all of whose vertices ``keep`` (bool [V])
    keeps, renumbered, and each array of ``per_vertex`` ([V, ...]) cut to the
    vertices those faces use."""
    faces = faces[keep[faces].all(axis=1)]
    used = np.unique(faces)
    number = np.full(keep.size, -1)
    number[used] = np.arange(used.size)
    return (number[faces], *(a[used] for a in per_vertex))


def export_mesh(model, outs, resolution: int = DEFAULT_RESOLUTION,
                threshold: float | None = None, box=None, seen_by=None,
                progress: bool = True) -> dict:
    """Write the mesh of the saved model ``model`` (clnerf.run.saved) to
    each path of ``outs`` (.ply: binary PLY, .obj), with vertex colours and
    normals; returns what the command prints.

    ``threshold``: the surface's density (default :func:`default_threshold`);
    ``box``: the export box (``--box``); ``seen_by``: views (a clnerf.data
    Split, e.g. the training views) of which the mesh keeps only what they
    see (the faces whose vertices lie on or in front of the surface of some
    view's rendered depth map, within SEEN_TOLERANCE_STEPS march steps);
    None keeps the whole, closed, level set.
    """
    import trimesh

    threshold = default_threshold(model) if threshold is None else threshold
    bounds = model.bounds
    wanted = export_box(bounds, box)
    occupied = None if model.grid is None else occupied_cells(model.grid)
    region = occupied_part(wanted, bounds.aabb, occupied, bounds.contraction)
    if region is None:
        raise UsageError(f"the box {format_box(wanted)} holds no occupied cell of the run's "
                         "occupancy grid: nothing to mesh")
    lattice = Lattice.over(region, resolution)
    sigma = density_lattice(model.field, lattice, bounds.aabb, occupied, bounds.contraction,
                            progress)
    vertices, faces, normals = surface(sigma, lattice, threshold)
    level_set_triangles = int(faces.shape[0])
    if seen_by is not None:
        tolerance = SEEN_TOLERANCE_STEPS * march_step_size(model.bounds, model.config)
        seen = seen_vertices(model.renderer(crop=wanted), seen_by, vertices, tolerance,
                             model.background, progress)
        faces, vertices, normals = keep_vertices(seen, faces, vertices, normals)
        if faces.shape[0] == 0:
            raise UsageError("no part of the surface is seen by the views: nothing to write "
                             "(--keep-hidden writes the whole surface)")
    h = float(lattice.spacing.max())
    # near > 0: a contracted scene without a grid spaces its samples by 1 / t
    colours = vertex_colours(model.renderer(near=0.1 * h, crop=wanted), vertices, normals, h)
    mesh = trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False,
                           vertex_colors=np.round(colours * 255).astype(np.uint8))
    for out in outs:
        mesh.export(out)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return {"triangles": int(faces.shape[0]), "vertices": int(vertices.shape[0]),
            "level_set_triangles": level_set_triangles,
            "bounding_box": [round(float(v), 5) for v in (*lo, *hi)],
            "threshold": round(threshold, 6), "lattice": list(lattice.shape),
            "spacing": [round(float(h), 6) for h in lattice.spacing],
            "out": [str(out) for out in outs]}


def default_threshold(model) -> float:
    """The density at which one march step of the run (the box diagonal /
    march_steps_per_diagonal, 512) is DEFAULT_STEP_OPACITY opaque: -ln(1 -
    0.1) / step, 10.4 per unit for the built-in scene and lego (the
    occupancy grid keeps cells down to 1% per step)."""
    return -math.log1p(-DEFAULT_STEP_OPACITY) / march_step_size(model.bounds, model.config)

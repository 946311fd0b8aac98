"""A mesh of a trained field: ``clnerf export mesh``.

    density sigma on a lattice of spacing h over the occupied part of the box
        (the field on the device, in chunks; 0 outside occupied cells, where
        the renderer never samples)
    --marching cubes (scikit-image) at sigma = threshold--> triangles,
        outward normals (the density falls across the surface)
    --colour: what a camera sees looking at each vertex along its normal-->
        a ray from v + h n along -n, rendered by the run's own renderer
        (occupancy grid, compositing) on black, divided by its opacity

The lattice has ``resolution`` points along the longest side of the
occupied box and as many along the others as keep the spacing (nearly) the
same, from face to face of the box; it is padded with a layer of zeros, so
the surface is closed, on the box's faces, where the box cuts through
matter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from ..errors import UsageError
from ..models.renderer import render_rays
from ..stages.blocked import to_blocked
from ..stages.sampling import box_to_unit_cube
from .region import export_box, format_box, occupied_cells, occupied_part

DEFAULT_RESOLUTION = 256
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


def density_lattice(field, lattice: Lattice, aabb, occupied, progress: bool = True) -> np.ndarray:
    """The field's density sigma, float32 [n_x, n_y, n_z], at the points of
    ``lattice`` that lie in occupied cells (bool [G, G, G] over the scene
    box ``aabb``, None: every cell), 0 at the others.

    ``field.forward(positions, directions, n)`` takes blocked positions
    real [NB, 3, 16] in [-1, 1]^3 (the scene box mapped to the unit cube);
    it runs on LATTICE_CHUNK points at a time.
    """
    aabb = np.asarray(aabb, float)
    rt, dtype = field.rt, field.dtype
    # per axis: the cell of each lattice coordinate, -1 outside the box
    g = 1 if occupied is None else occupied.shape[0]
    cells = []
    for a in range(3):
        c = np.floor((lattice.axis(a) - aabb[a]) / (aabb[a + 3] - aabb[a]) * g).astype(int)
        cells.append(np.where((c >= 0) & (c < g), c, -1))
    inside = np.ones((g, g, g), bool) if occupied is None else occupied
    # a layer of empty cells at index -1 (np.pad puts it at both ends)
    padded = np.pad(inside, ((0, 1),) * 3)
    evaluated = np.flatnonzero(padded[np.ix_(*cells)])
    sigma = np.zeros(lattice.shape, np.float32)
    centre, scale = box_to_unit_cube(aabb)
    up = np.zeros((LATTICE_CHUNK, 3), dtype)
    up[:, 2] = 1  # the density does not depend on the direction
    directions = rt.to_device(to_blocked(up))
    with tqdm(total=evaluated.size, unit="point", unit_scale=True, disable=not progress,
              leave=False, desc="density lattice") as bar:
        for start in range(0, evaluated.size, LATTICE_CHUNK):
            points = evaluated[start:start + LATTICE_CHUNK]
            n = points.size
            ijk = np.stack(np.unravel_index(points, lattice.shape), axis=1)
            world = lattice.origin + lattice.spacing * ijk
            # positions: real [NB, 3, 16] in [-1, 1]^3
            positions = rt.to_device(to_blocked(((world - centre) * scale).astype(dtype)))
            values, _ = field.forward(positions, directions[:positions.shape[0]], n)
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
    normals`` (``spacing``: the lattice's) looking along ``-normals`` sees, rendered on black by
    ``renderer`` (its near plane at 0: the rays start inside the box) and
    divided by the ray's opacity; black where nothing stops the ray."""
    image = render_rays(renderer, vertices + spacing * normals, -normals, np.zeros(3))
    opacity = image["opacity"][:, None]
    return np.clip(image["color"] / np.maximum(opacity, 1e-6), 0, 1)


def export_mesh(model, outs, resolution: int = DEFAULT_RESOLUTION,
                threshold: float | None = None, box=None, progress: bool = True) -> dict:
    """Write the mesh of the saved model ``model`` (clnerf.run.saved) to
    each path of ``outs`` (.ply: binary PLY, .obj), with vertex colours and
    normals; returns what the command prints."""
    import trimesh

    threshold = default_threshold(model) if threshold is None else threshold
    aabb = np.asarray(model.bounds.aabb, float)
    wanted = export_box(model.scene, box)
    occupied = None if model.grid is None else occupied_cells(model.grid)
    region = occupied_part(wanted, aabb, occupied)
    if region is None:
        raise UsageError(f"the box {format_box(wanted)} holds no occupied cell of the run's "
                         "occupancy grid: nothing to mesh")
    lattice = Lattice.over(region, resolution)
    sigma = density_lattice(model.field, lattice, aabb, occupied, progress)
    vertices, faces, normals = surface(sigma, lattice, threshold)
    colours = vertex_colours(model.renderer(near=0.0), vertices, normals,
                             float(lattice.spacing.max()))
    mesh = trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False,
                           vertex_colors=np.round(colours * 255).astype(np.uint8))
    for out in outs:
        mesh.export(out)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return {"triangles": int(faces.shape[0]), "vertices": int(vertices.shape[0]),
            "bounding_box": [round(float(v), 5) for v in (*lo, *hi)],
            "threshold": threshold, "lattice": list(lattice.shape),
            "spacing": [round(float(h), 6) for h in lattice.spacing], "out": [str(out) for out in outs]}


def default_threshold(model) -> float:
    """The density a surface is taken at by default: see DEFAULT_OPACITY."""
    raise NotImplementedError

"""Geometry out of a field: the density lattice, marching-cubes meshes with
vertex colours, depth maps and point clouds (clnerf/outputs/), against a
field whose surface is known (an analytic sphere), and the built-in scene's
analytic surfaces (clnerf/data/builtin.py) that measure a trained model's
mesh.

Tolerances, where they are not exact: marching cubes interpolates the
density linearly between lattice points, so on a smooth sphere the vertices
lie within a small fraction of the lattice spacing h of the true level set
(0.1 h measured at h = 0.03); rendered depths and colours average over the
density ramp of the sphere's surface (width 0.02).
"""

import json
import math
import sys

import imageio.v3 as iio
import numpy as np
import pytest
from host_field import HostField

from clnerf.cli import main
from clnerf.data import builtin
from clnerf.data.cameras import look_at
from clnerf.data.dataset import Split
from clnerf.errors import UsageError
from clnerf.models.renderer import SceneBounds, render_image
from clnerf.outputs.depth_maps import (
    depth_png,
    depth_preview,
    opacity_png,
    ray_distance,
    seen_points,
    view_points,
    z_depth,
)
from clnerf.outputs.mesh import Lattice, density_lattice, export_mesh
from clnerf.outputs.points import view_indices
from clnerf.outputs.region import export_box, occupied_cells, occupied_part
from clnerf.outputs.surface_error import builtin_surface_error
from clnerf.run.saved import SavedModel
from clnerf.run.step import TrainConfig
from clnerf.stages.occupancy import OccupancyGrid
from clnerf.stages.sampling import box_to_unit_cube

trimesh = pytest.importorskip("trimesh")  # the export extra (installed by the test extra)

BOX = (-1.5, -1.0, -0.5, 1.5, 1.0, 1.5)  # not a cube: axes cannot be swapped unnoticed
CENTRE = np.array([0.3, -0.2, 0.4])  # the sphere, world units
RADIUS = 0.6
PEAK, WIDTH = 200.0, 0.02  # density inside, width of its ramp


def sphere_density(world):
    """PEAK / (1 + exp((|x - CENTRE| - RADIUS) / WIDTH)): its level s lies
    at radius RADIUS + WIDTH ln(PEAK / s - 1)."""
    r = np.linalg.norm(world - CENTRE, axis=1)
    return PEAK / (1 + np.exp((r - RADIUS) / WIDTH))


def level_radius(threshold):
    return RADIUS + WIDTH * math.log(PEAK / threshold - 1)


def sphere_colour(world, directions=None):
    """A colour that varies over the sphere but not along its radii: green
    with the direction's z, blue with its x; red 0.8 seen along
    ``directions`` from outside (d . radial < 0; None: so seen), 0.2 from
    inside."""
    offset = world - CENTRE
    u = offset / np.linalg.norm(offset, axis=1, keepdims=True)
    red = np.full(len(world), 0.8)
    if directions is not None:
        red = np.where(np.sum(directions * u, axis=1) < 0, 0.8, 0.2)
    return np.stack([red, 0.5 + 0.4 * u[:, 2], 0.5 + 0.4 * u[:, 0]], axis=1)


def to_world(x, contraction=False):
    """World points of field coordinates x [n, 3]: in a contracted scene
    the inverse of the contraction, c = 2 x, m = |c|_inf, y = c for m <= 1
    and c / (m (2 - m)) beyond; then the box's unit cube back to the world."""
    centre, scale = box_to_unit_cube(BOX)
    if contraction:
        c = 2 * x
        m = np.maximum(np.abs(c).max(axis=-1, keepdims=True), 1)
        x = c / (m * (2 - m))
    return x / scale + centre


def to_field(world, contraction=False):
    """Field coordinates of world points (the inverse of to_world)."""
    centre, scale = box_to_unit_cube(BOX)
    y = (world - centre) * scale
    if not contraction:
        return y
    n = np.abs(y).max(axis=-1, keepdims=True)
    return np.where(n <= 1, y / 2, (1 - 0.5 / n) * y / n)


def sphere_model(rt, grid=None, contraction=False, centre=CENTRE) -> SavedModel:
    """A SavedModel whose field is the analytic sphere around ``centre``
    (float32), rendered with 512 stratified samples per ray (no grid) or
    through ``grid``; with ``contraction``, BOX is the foreground of an
    unbounded scene."""
    offset = centre - CENTRE
    field = HostField(rt, np.float32,
                      lambda x: sphere_density(to_world(x, contraction) - offset),
                      lambda x, d: sphere_colour(to_world(x, contraction) - offset, d),
                      view_dependent=True)
    config = TrainConfig(n_samples=512)
    bounds = SceneBounds(BOX, 0.5, 8.0, contraction)
    run = {"scene": {"aabb": list(BOX), "contraction": contraction,
                     "background": [1.0, 1.0, 1.0]}}
    return SavedModel("sphere", run, config, field, grid, bounds, transforms=None)


def sphere_grid(rt, occupied):
    grid = OccupancyGrid(rt, np.float32, BOX, occupied.shape[0])
    grid.set_occupancy(occupied)
    return grid


def field_cells(world, g, contraction=False):
    """Whether world points [n, 3] lie in the grid, and the cell (int [n,
    3]) of a G^3 grid over the field coordinates that holds each."""
    cell = np.floor((to_field(world, contraction) + 1) * g / 2).astype(int)
    return ((cell >= 0) & (cell < g)).all(axis=1), np.clip(cell, 0, g - 1)


# -- the lattice --------------------------------------------------------------


def test_lattice_covers_the_box_with_equal_spacing():
    lattice = Lattice.over(np.array(BOX, float), 31)
    np.testing.assert_allclose(lattice.spacing, 3.0 / 30)
    assert lattice.shape == (31, 21, 21)
    for a in range(3):
        axis = lattice.axis(a)
        assert axis[0] == BOX[a] and axis[-1] == pytest.approx(BOX[a + 3])
    flat = Lattice.over(np.array([0, 0, 0, 1, 0.343, 0.001]), 101)
    assert flat.shape == (101, 35, 2)  # at least two points along every side
    np.testing.assert_allclose(flat.spacing, [0.01, 0.343 / 34, 0.001])


@pytest.mark.parametrize("contraction", [False, True])
def test_density_lattice_is_the_field_in_occupied_cells_and_zero_elsewhere(rt, rng,
                                                                           contraction):
    """Bounded, the lattice covers BOX; contracted, a box twice its size,
    half beyond the foreground: the field is sampled at the contracted
    coordinates and the grid looked up there."""
    g = 8
    occupied = rng.uniform(size=(g, g, g)) < 0.3
    model = sphere_model(rt, contraction=contraction)
    lo, hi = np.array(BOX[:3]), np.array(BOX[3:])
    box = np.concatenate([1.5 * lo - 0.5 * hi, 1.5 * hi - 0.5 * lo]) if contraction else \
        np.array(BOX, float)
    lattice = Lattice.over(box, 40)
    sigma = density_lattice(model.field, lattice, BOX, occupied, contraction, progress=False)
    # the reference: every lattice point, its cell looked up one by one
    points = np.stack(np.meshgrid(*[lattice.axis(a) for a in range(3)], indexing="ij"), -1)
    points = points.reshape(-1, 3)
    inside, cell = field_cells(points, g, contraction)
    in_occupied = inside & occupied[tuple(cell.T)]
    expected = np.where(in_occupied, sphere_density(points), 0.0).reshape(lattice.shape)
    assert in_occupied.any() and (~in_occupied).any()
    assert (expected > 100).sum() > 40  # the sphere is in the lattice, partly occupied
    np.testing.assert_allclose(sigma, expected, rtol=1e-4, atol=1e-3)


def test_occupied_part_is_the_box_around_occupied_cells():
    occupied = np.zeros((4, 4, 4), bool)
    occupied[1, 2, 0] = occupied[2, 2, 1] = True  # cells are 0.75 x 0.5 x 0.5
    box = np.array(BOX, float)
    np.testing.assert_allclose(occupied_part(box, BOX, occupied),
                               [-0.75, 0.0, -0.5, 0.75, 0.5, 0.5])
    cut = np.array([-0.2, -1.0, -0.5, 1.5, 1.0, 0.1])
    np.testing.assert_allclose(occupied_part(cut, BOX, occupied), [-0.2, 0.0, -0.5, 0.75, 0.5, 0.1])
    assert occupied_part(np.array([1.0, -1.0, -0.5, 1.5, 1.0, 1.5]), BOX, occupied) is None
    assert occupied_part(box, BOX, None) is box


def test_occupied_part_of_a_contracted_grid_holds_its_cells(rng):
    """A contracted grid covers all of space: a cell in its middle half is
    a box in the foreground, one beyond it a curved region, which the box
    holds (checked on 20k points in it) without much room to spare."""
    g = 16
    for cell in [(5, 6, 9), (13, 7, 2), (2, 1, 14)]:  # in the foreground, beyond, a corner
        occupied = np.zeros((g, g, g), bool)
        occupied[cell] = True
        part = occupied_part(np.array([-1e9] * 3 + [1e9] * 3), BOX, occupied, contraction=True)
        inside = to_world(-1 + 2 * (np.array(cell) + rng.uniform(size=(20000, 3))) / g, True)
        lo, hi = inside.min(axis=0), inside.max(axis=0)
        assert (part[:3] <= lo).all() and (part[3:] >= hi).all()
        assert (part[3:] - part[:3] < 1.2 * (hi - lo) + 1e-9).all(), (cell, part, lo, hi)
    occupied[:] = False
    occupied[15, 8, 8] = True  # the outermost shell reaches to infinity
    part = occupied_part(np.array([-10.0] * 3 + [10.0] * 3), BOX, occupied, contraction=True)
    assert part[3] == 10 and part[0] > 1.5
    assert occupied_part(np.array(BOX, float), BOX, occupied, contraction=True) is None


def test_occupied_cells_read_the_bitfield_in_cell_order(rt, rng):
    occupied = rng.uniform(size=(6, 6, 6)) < 0.5
    np.testing.assert_array_equal(occupied_cells(sphere_grid(rt, occupied)), occupied)


def test_export_box_is_cut_to_the_scene_box():
    bounds = SceneBounds(BOX, 0.5, 8.0)
    np.testing.assert_array_equal(export_box(bounds), BOX)
    np.testing.assert_array_equal(export_box(bounds, [-9, 0, 0, 9, 0.5, 9]),
                                  [-1.5, 0, 0, 1.5, 0.5, 1.5])
    with pytest.raises(UsageError, match="each min below its max"):
        export_box(bounds, [0, 0, 0, 1, -1, 1])
    with pytest.raises(UsageError, match="outside the scene box"):
        export_box(bounds, [2, 0, 0, 3, 1, 1])


def test_an_unbounded_scene_exports_its_foreground_or_the_box_given():
    bounds = SceneBounds(BOX, 0.5, 8.0, contraction=True)
    np.testing.assert_array_equal(export_box(bounds), BOX)
    np.testing.assert_array_equal(export_box(bounds, [-9, 0, 0, 9, 0.5, 9]), [-9, 0, 0, 9, 0.5, 9])
    with pytest.raises(UsageError, match="each min below its max"):
        export_box(bounds, [0, 0, 0, 1, -1, 1])


# -- meshes ------------------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_mesh(rt, tmp_path_factory):
    """The analytic sphere meshed through a grid whose occupied cells hold its surface."""
    g = 16
    lo, size = np.array(BOX[:3]), np.subtract(BOX[3:], BOX[:3])
    centres = lo + (np.stack(np.indices((g, g, g)), -1) + 0.5) * size / g
    diagonal = float(np.linalg.norm(size / g))
    distance = np.linalg.norm(centres - CENTRE, axis=-1) - RADIUS
    grid = sphere_grid(rt, np.abs(distance) < diagonal)  # a shell: the inside is empty
    model = sphere_model(rt, grid)
    folder = tmp_path_factory.mktemp("sphere")
    outs = [folder / "sphere.ply", folder / "sphere.obj"]
    result = export_mesh(model, outs, resolution=97, threshold=20.0, progress=False)
    part = occupied_part(np.array(BOX, float), BOX, occupied_cells(grid))
    assert (part[3:] - part[:3]).max() < 0.8 * 3  # the lattice covers less than the box
    return result, outs, part, model


def test_mesh_vertices_lie_on_the_level_set(sphere_mesh):
    result, outs, part, _ = sphere_mesh
    mesh = trimesh.load(outs[0], process=False)
    size = part[3:] - part[:3]
    h = result["spacing"][size.argmax()]
    assert h == pytest.approx(size.max() / 96, rel=1e-4)
    radius = np.linalg.norm(mesh.vertices - CENTRE, axis=1)
    outer = radius > RADIUS  # the shell's inside is empty: an inner surface too
    assert outer.mean() > 0.5
    error = np.abs(radius[outer] - level_radius(20.0))
    assert error.max() < 0.15 * h, error.max() / h
    assert result["triangles"] == len(mesh.faces) and result["vertices"] == len(mesh.vertices)
    np.testing.assert_allclose(result["bounding_box"], [*mesh.vertices.min(0),
                                                        *mesh.vertices.max(0)], atol=1e-5)


def test_mesh_is_closed_with_outward_normals_and_faces(sphere_mesh):
    _, outs, _, _ = sphere_mesh
    mesh = trimesh.load(outs[0], process=False)
    assert mesh.is_watertight
    offset = mesh.vertices - CENTRE
    radius = np.linalg.norm(offset, axis=1)
    outside = radius > RADIUS
    radial = np.sum(mesh.vertex_normals * offset, axis=1) / radius
    # outward: away from the matter (marching cubes' normals come from
    # finite differences of the lattice: 0.987 measured at h = 0.9 WIDTH)
    assert (radial[outside] > 0.98).all()
    # the inner surface (where the empty cells cut the matter) faces the centre
    assert (radial[~outside] < 0).mean() > 0.9
    # faces wound counter-clockwise from outside: the volume of the shell is positive
    assert 0 < mesh.volume < 4 / 3 * math.pi * level_radius(20.0) ** 3


def test_vertex_colours_are_what_a_camera_along_the_normal_sees(sphere_mesh):
    _, outs, _, _ = sphere_mesh
    for out in outs:
        mesh = trimesh.load(out, process=False)
        outside = np.linalg.norm(mesh.vertices - CENTRE, axis=1) > RADIUS
        colours = mesh.visual.vertex_colors[outside, :3] / 255
        expected = sphere_colour(mesh.vertices[outside])
        assert np.abs(colours - expected).max() < 0.01, out


def sphere_views(n: int, size: int = 32) -> Split:
    """n views of size x size pixels from all around the sphere (a
    Fibonacci spiral of directions), 3 units from it."""
    z = 0.9 * (1 - 2 * (np.arange(n) + 0.5) / n)  # none straight above or below
    azimuth = np.arange(n) * math.pi * (3 - math.sqrt(5))
    rim = np.sqrt(1 - z**2)
    eyes = CENTRE + 3 * np.stack([rim * np.cos(azimuth), rim * np.sin(azimuth), z], 1)
    f = size / 2 / 0.3  # the sphere fills about two thirds of the view
    return Split(images=np.zeros((n, size, size, 3), np.float32), alpha=None,
                 poses=look_at(eyes, CENTRE), names=[f"view_{k}" for k in range(n)],
                 intrinsics=np.tile(np.float32([f, f, size / 2, size / 2]), (n, 1)))


def test_only_what_the_views_see_is_kept(sphere_mesh, tmp_path):
    """The shell's inner surface (where its empty inside cuts the matter) is
    seen by no view from outside: it goes, the outer surface stays whole."""
    result, outs, _, model = sphere_mesh
    whole = trimesh.load(outs[0], process=False)
    outer = np.linalg.norm(whole.vertices - CENTRE, axis=1) > RADIUS
    out = tmp_path / "seen.ply"
    seen = export_mesh(model, [out], resolution=97, threshold=20.0, seen_by=sphere_views(20),
                       progress=False)
    mesh = trimesh.load(out, process=False)
    assert seen["level_set_triangles"] == result["triangles"]
    assert (np.linalg.norm(mesh.vertices - CENTRE, axis=1) > RADIUS).all()
    assert len(mesh.vertices) == outer.sum()
    assert mesh.is_watertight


def test_seen_points_are_those_in_front_of_the_depth_map():
    pose = np.eye(4)  # at the origin, looking down -z
    depth = np.full((4, 6), 2.0)
    depth[0, 0] = np.nan  # no surface at the top left pixel
    intrinsics = (2.0, 2.0, 3.0, 2.0)
    points = np.array([[0.0, 0.0, -1.9],   # in front of the surface at pixel (3, 2)
                       [0.0, 0.0, -2.05],  # behind it, within 0.1
                       [0.0, 0.0, -2.2],   # behind it, beyond 0.1
                       [0.1, 0.1, 3.0],    # behind the camera
                       [-2.9, 1.9, -2.0],  # at pixel (0, 0), which has no surface
                       [-2.9, -1.9, -2.0], # at pixel (0, 3)
                       [4.0, 0.0, -2.0]])  # outside the image
    seen = seen_points(points, depth, pose, intrinsics, 0.1)
    assert seen.tolist() == [True, True, False, False, False, True, False]


@pytest.mark.parametrize("seen", [False, True])
def test_a_box_through_the_matter_closes_the_surface(rt, tmp_path, seen):
    """Whole, or as the views see it: their rays are cut to the box, so
    those from below see the cut face (uncut, they would see the lower half
    of the sphere in front of it)."""
    model = sphere_model(rt)
    out = tmp_path / "half.ply"
    box = [-1.5, -1.0, 0.4, 1.5, 1.0, 1.5]  # the upper half of the sphere
    export_mesh(model, [out], resolution=64, threshold=20.0, box=box,
                seen_by=sphere_views(20) if seen else None, progress=False)
    mesh = trimesh.load(out, process=False)
    assert mesh.is_watertight
    assert mesh.vertices[:, 2].min() >= 0.4 - 1e-6
    half = 2 / 3 * math.pi * level_radius(20.0) ** 3
    assert mesh.volume == pytest.approx(half, rel=0.03)


def test_a_sphere_beyond_an_unbounded_scenes_foreground_is_meshed_through_the_contraction(
        rt, tmp_path):
    """The sphere stands beyond the foreground box, where the contraction
    is not linear; a grid over the contracted space marks a shell of cells
    around it, and the lattice over the --box given samples the field
    through the contraction: the vertices lie on the level set, in the
    sphere's colours."""
    centre = np.array([2.4, 0.1, 0.5])  # |y|_inf = 1.6: beyond BOX along x
    g = 64
    with np.errstate(divide="ignore", invalid="ignore"):  # the outermost corners: at infinity
        corners = to_world(-1 + 2 * np.stack(np.indices((g + 1,) * 3), -1) / g, True)
        distance = np.linalg.norm(corners - centre, axis=-1) - RADIUS
        diagonal = np.linalg.norm(corners[1:, 1:, 1:] - corners[:-1, :-1, :-1], axis=-1)
    # a cell holds the surface if a corner of it lies within its diagonal of
    # it (cells near the sphere are 0.2 to 0.4 across; far ones, larger than 1, are empty)
    nearest = np.min([np.abs(distance[i:i + g, j:j + g, k:k + g])
                      for i in (0, 1) for j in (0, 1) for k in (0, 1)], axis=0)
    occupied = (nearest < diagonal) & (diagonal < 1)
    assert 0.0005 < occupied.mean() < 0.03  # a shell, not all of space
    model = sphere_model(rt, sphere_grid(rt, occupied), contraction=True, centre=centre)
    out = tmp_path / "far.ply"
    box = [1.5, -2.0, -1.5, 4.5, 2.0, 2.5]  # beyond the foreground (x < 1.5)
    result = export_mesh(model, [out], resolution=120, threshold=20.0, box=box, progress=False)
    mesh = trimesh.load(out, process=False)
    radius = np.linalg.norm(mesh.vertices - centre, axis=1)
    outer = radius > RADIUS
    assert outer.mean() > 0.5
    h = max(result["spacing"])
    assert np.abs(radius[outer] - level_radius(20.0)).max() < 0.15 * h
    # the outer surface is whole: its area is the sphere's
    outer_faces = mesh.faces[outer[mesh.faces].all(axis=1)]
    area = trimesh.Trimesh(mesh.vertices, outer_faces, process=False).area
    assert area == pytest.approx(4 * math.pi * level_radius(20.0) ** 2, rel=0.03)
    # the lattice covers the occupied cells in the box, less than the box
    covered = np.multiply(result["spacing"], np.subtract(result["lattice"], 1))
    assert (covered < 0.8 * np.subtract(box[3:], box[:3])).all(), covered
    colours = mesh.visual.vertex_colors[outer, :3] / 255
    assert np.abs(colours - sphere_colour(mesh.vertices[outer] - centre + CENTRE)).max() < 0.02


def test_a_threshold_above_every_density_is_a_usage_error(rt, tmp_path):
    with pytest.raises(UsageError, match="no density above --threshold 500"):
        export_mesh(sphere_model(rt), [tmp_path / "m.ply"], resolution=16, threshold=500.0,
                    progress=False)


# -- depth and points ---------------------------------------------------------


@pytest.fixture(scope="module")
def sphere_view(rt):
    """A 40 x 32 view of the sphere from 3 units away along +y, tilted."""
    eye = CENTRE + np.array([0.5, -2.8, 1.0])
    pose = look_at(eye[None], CENTRE)[0]
    intrinsics = (40.0, 40.0, 20.0, 16.0)
    model = sphere_model(rt)
    image = render_image(model.renderer(), pose, intrinsics, 32, 40, model.background)
    return model, pose, image


def half_opaque_radius():
    """The radius at which a radial ray's optical depth reaches ln 2 (its
    transmittance 1/2): PEAK WIDTH ln(1 + exp(-(r - RADIUS) / WIDTH)) = ln 2."""
    return RADIUS - WIDTH * math.log(math.expm1(math.log(2) / (PEAK * WIDTH)))


def sphere_hits(pose, directions, radius):
    """Ray parameter [H, W] of each ray's hit on the sphere of ``radius``
    (NaN for a miss) and the ray's closest approach to the centre."""
    offset = pose[:3, 3] - CENTRE
    b = directions @ offset
    closest = np.sqrt(np.maximum(offset @ offset - b**2, 0))
    with np.errstate(invalid="ignore"):
        return -b - np.sqrt(radius**2 - closest**2), closest


def test_depth_is_the_distance_to_the_surface(sphere_view):
    _, pose, image = sphere_view
    t = ray_distance(image)
    r_half = half_opaque_radius()
    expected, closest = sphere_hits(pose, image["directions"], r_half)
    opaque = np.isfinite(t)
    assert opaque[closest < RADIUS - WIDTH].all() and not opaque[closest > RADIUS + 5 * WIDTH].any()
    assert opaque.sum() > 200 and (~opaque).sum() > 200
    # An oblique ray gathers its optical depth over a longer path and stops
    # farther out; near the normal it stops at r_half (measured: within
    # 0.009 = 0.45 WIDTH where the incidence cosine is above 0.8, the
    # expected depth of the termination distribution against its median).
    facing = opaque & (closest < 0.6 * r_half)
    assert facing.sum() > 50
    assert np.abs(t[facing] - expected[facing]).max() < 0.6 * WIDTH
    assert (t[opaque & np.isfinite(expected)] < expected[opaque & np.isfinite(expected)]).all()
    z = z_depth(image, pose)
    forward = -pose[:3, 2]
    np.testing.assert_allclose(z[opaque], t[opaque] * (image["directions"][opaque] @ forward))
    assert np.isnan(z[~opaque]).all()


def test_points_of_a_view_lie_on_the_surface_in_its_colours(sphere_view):
    model, pose, image = sphere_view
    points, colours = view_points(image, pose, model.background)
    assert len(points) == np.isfinite(ray_distance(image)).sum()
    radius = np.linalg.norm(points - CENTRE, axis=1)
    # measured 0.637 .. 0.684: from r_half = 0.633 to where grazing rays stop
    assert radius.min() > half_opaque_radius() and radius.max() < RADIUS + 5 * WIDTH
    # green and blue are constant along the sphere's radii; a ray crosses a
    # little of the angle in the ramp (measured: 0.005)
    directions = image["directions"][np.isfinite(ray_distance(image))]
    expected = sphere_colour(points, directions)
    assert np.abs(colours - expected)[:, 1:].max() < 0.02
    # red is 0.8 seen from outside: a grazing ray also sees the ramp's far
    # side, which looks red 0.2 (measured: up to 0.23 off); facing rays do not
    radial = (points - CENTRE) / radius[:, None]
    facing = np.sum(directions * radial, axis=1) < -0.5
    assert facing.mean() > 0.5
    assert np.abs(colours - expected)[facing, 0].max() < 0.02


def test_depth_and_opacity_images():
    depth = np.array([[1.2345, np.nan], [70.0, 0.0]])
    counts, saturated = depth_png(depth, 1000.0)
    assert counts.dtype == np.uint16 and saturated == 1
    np.testing.assert_array_equal(counts, [[1234, 0], [65535, 0]])
    preview = depth_preview(depth, 0.0, 2.0)
    assert preview.shape == (2, 2, 3) and preview.dtype == np.uint8
    assert (preview[0, 1] == 255).all()  # no surface: white
    assert preview[1, 1, 0] > preview[1, 1, 2] and preview[1, 0, 2] > preview[1, 0, 0]
    np.testing.assert_array_equal(opacity_png(np.array([0.0, 0.5, 1.0, 1.2])), [0, 128, 255, 255])


@pytest.mark.parametrize("spec, expected", [
    (None, list(range(10))), ("3", [3]), ("0,4,9", [0, 4, 9]), ("::4", [0, 4, 8]),
    ("8:", [8, 9]), ("1:6:2,0", [0, 1, 3, 5]), ("2,2", [2])])
def test_view_indices(spec, expected):
    assert view_indices(spec, 10).tolist() == expected


@pytest.mark.parametrize("spec, fragment", [
    ("10", "view 10 does not exist"), ("a", "expected comma-separated"),
    ("1:2:3:4", "expected comma-separated"), ("5:2", "picks none"), ("-1", "does not exist")])
def test_bad_view_indices(spec, fragment):
    with pytest.raises(UsageError, match=fragment):
        view_indices(spec, 10)


# -- the built-in scene's true surfaces ----------------------------------------


def test_builtin_signed_distances_vanish_at_ray_hits(rng):
    solids = builtin.still_life(np.random.default_rng(3))
    eye = np.float32([[3.0], [-2.0], [2.5]])
    for solid in solids:
        target = solid.shape.centre + rng.uniform(-0.1, 0.1, (3, 1)).astype(np.float32)
        directions = target - eye + rng.normal(0, 0.1, (3, 500)).astype(np.float32)
        directions /= np.linalg.norm(directions, axis=0)
        t = solid.distance(eye, directions)
        hit = np.isfinite(t)
        assert hit.mean() > 0.3
        points = eye + t[hit] * directions[:, hit]
        assert np.abs(solid.shape.signed_distance(points)).max() < 1e-5
        assert solid.shape.signed_distance(solid.shape.centre)[0] < 0
        on_surface = solid.shape.sample_surface(rng, 1000)
        assert np.abs(solid.shape.signed_distance(on_surface)).max() < 1e-5


def test_builtin_surface_samples_are_uniform_by_area(rng):
    box = builtin.Box(np.float32([[0.1], [0.2], [0.3]]), np.float32([[0.3], [0.2], [0.1]]), 0.7)
    points = box.local(box.sample_surface(rng, 60000))
    on_face = np.abs(np.abs(points) - box.half_size) < 1e-5  # [3, n]: the axis of its face
    x, y, z = box.half_size[:, 0]
    shares = np.array([y * z, x * z, x * y]) / (x * y + y * z + x * z)
    np.testing.assert_allclose(on_face.mean(axis=1), shares, atol=0.01)
    cylinder = builtin.Cylinder(np.float32([[0], [0], [0]]), 0.5, 0.25)
    points = cylinder.sample_surface(rng, 60000)
    on_cap = np.abs(np.abs(points[2]) - 0.25) < 1e-6
    assert on_cap.mean() == pytest.approx(0.5 / (0.5 + 0.5), abs=0.01)
    caps = points[:, on_cap]
    assert (np.hypot(caps[0], caps[1]) < 0.25).mean() == pytest.approx(0.25, abs=0.01)
    assert cylinder.area() == pytest.approx(2 * math.pi * 0.5 * 0.5 + 2 * math.pi * 0.25)


def test_builtin_surface_distance_is_the_distance_to_the_nearest_surface(rng):
    solids = builtin.still_life(np.random.default_rng(5))
    surface = builtin.surface_samples(solids, 400_000, rng)
    points = rng.uniform(-1.3, 1.3, (3, 2000)).astype(np.float32)
    points[2] = rng.uniform(-0.2, 0.6, 2000)  # above the table: outside every solid
    outside = np.min([s.shape.signed_distance(points) for s in solids], axis=0) > 0
    from scipy.spatial import cKDTree

    nearest, _ = cKDTree(surface.T).query(points[:, outside].T)
    exact = builtin.surface_distance(solids, points[:, outside])
    # the samples lie about 0.005 apart: the nearest one is at most that much farther
    assert (nearest >= exact - 1e-5).all()
    assert (nearest - exact).max() < 0.01


# -- a trained run, end to end -------------------------------------------------

TRAIN_STEPS = 300  # model ngp on the built-in scene (2^15 samples a step)
MESH_RESOLUTION = 128
SEEN_VIEWS = "::4"  # every 4th training view decides what is seen (22 of 87)
# Bounds, as fractions of the box diagonal, 1.5x what 150 steps of 2^16
# samples measured (19.4 dB): mesh vertices to the true surfaces 0.023 (95th
# percentile), true surfaces to the mesh 0.028, points 0.024; depth maps:
# silhouettes agreeing on 98.1% of the pixels, depth errors 0.012 (median)
# and 0.063 (90th percentile). The same samples in 300 steps of 2^15 (the
# built-in scene's default since the samples a step follow the table; 150
# of them left the silhouettes agreeing on 95.6%, below the bound) measure
# 20.8 dB, 0.013, 0.010, 0.012, 98.6%, 0.0087 and 0.029. A 5-minute model
# reaches 0.0085 and 0.0033 for the mesh (README). A misplaced lattice or
# mesh (an axis swapped or flipped, a wrong scale) is off by a tenth of the
# diagonal or more.
ACCURACY_P95, COMPLETENESS_P95, POINTS_P95 = 0.035, 0.042, 0.036
MASK_AGREEMENT, DEPTH_MEDIAN, DEPTH_P90 = 0.96, 0.018, 0.095


def run_cli(capsys, *argv) -> dict:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out.strip().splitlines()[-1])


def fails(capsys, argv, fragment: str):
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err, err


@pytest.fixture(scope="module")
def builtin_run(tmp_path_factory):
    """A short ngp run on the built-in scene (seed 0), shared by the tests below."""
    out = tmp_path_factory.mktemp("builtin")
    assert main(["train", "--out", str(out), "--steps", str(TRAIN_STEPS), "--eval-views", "13",
                 "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def builtin_mesh(builtin_run, tmp_path_factory):
    folder = tmp_path_factory.mktemp("builtin_mesh")
    argv = ["export", "mesh", builtin_run, "--out", folder / "scene.ply", "--out",
            folder / "scene.obj", "--resolution", MESH_RESOLUTION, "--views", SEEN_VIEWS,
            "--quiet"]
    assert main([str(a) for a in argv]) == 0
    return folder


def test_mesh_of_a_trained_run_lies_on_the_true_surfaces(builtin_mesh):
    mesh = trimesh.load(builtin_mesh / "scene.ply", process=False)
    error = builtin_surface_error(mesh.vertices, mesh.faces, seed=0, true_samples=50_000,
                                  mesh_samples=200_000)
    print(f"\n{TRAIN_STEPS} steps, resolution {MESH_RESOLUTION}: {error}")
    assert error["accuracy"]["p95"] < ACCURACY_P95
    assert error["completeness"]["p95"] < COMPLETENESS_P95
    obj = trimesh.load(builtin_mesh / "scene.obj", process=False)
    assert len(obj.faces) == len(mesh.faces)
    np.testing.assert_array_equal(obj.visual.vertex_colors, mesh.visual.vertex_colors)


def test_points_of_a_trained_run_lie_on_the_true_surfaces(builtin_run, tmp_path, capsys):
    out = tmp_path / "points.ply"
    result = run_cli(capsys, "export", "points", builtin_run, "--out", out, "--views", "0,40",
                     "--max-points", 3000, "--quiet")
    assert result["views"] == 2 and result["points"] == 3000 < result["opaque_in_box"]
    cloud = trimesh.load(out, process=False)
    assert len(cloud.vertices) == 3000 and np.asarray(cloud.colors).shape == (3000, 4)
    solids = builtin.still_life(np.random.default_rng(0))
    diagonal = 3 * math.sqrt(3)
    error = builtin.surface_distance(solids, cloud.vertices.T.astype(np.float32)) / diagonal
    print(f"\npoints after {TRAIN_STEPS} steps: mean {error.mean():.4f}, "
          f"p95 {np.percentile(error, 95):.4f} of the diagonal")
    assert np.percentile(error, 95) < POINTS_P95


def test_rendered_depth_maps_of_a_trained_run_hold_the_true_depth(builtin_run, tmp_path, capsys):
    view = 1  # a training view
    pose = builtin.hemisphere_cameras(builtin.NUM_VIEWS, builtin.CAMERA_DISTANCE)[view]
    transforms = tmp_path / "transforms.json"
    transforms.write_text(json.dumps({"frames": [{"transform_matrix": pose.tolist()}]}))
    result = run_cli(capsys, "render", builtin_run, "--poses", transforms, "--out",
                     tmp_path / "views", "--depth-scale", 2000, "--quiet")
    assert result["depth_scale"] == 2000
    depth = iio.imread(tmp_path / "views" / "0000_depth.png")
    opacity = iio.imread(tmp_path / "views" / "0000_opacity.png")
    assert depth.dtype == np.uint16 and depth.shape == (100, 100)
    # the truth: the first hit of each pixel's ray, as z-depth
    focal = builtin.focal_from_angle(builtin.CAMERA_ANGLE, builtin.IMAGE_SIZE)
    directions = pose[:3, :3] @ builtin.camera_directions(focal, builtin.IMAGE_SIZE)
    solids = builtin.still_life(np.random.default_rng(0))
    t = np.min([s.distance(pose[:3, 3:], directions) for s in solids], axis=0)
    true_z = (t * (-pose[:3, 2] @ directions)).reshape(100, 100)
    hit, opaque = np.isfinite(true_z), depth > 0
    assert np.array_equal(opaque, opacity >= 128)  # opacity > 1/2
    assert (hit == opaque).mean() > MASK_AGREEMENT
    both = hit & opaque
    error = np.abs(depth[both] / 2000 - true_z[both]) / (3 * math.sqrt(3))
    print(f"\ndepth after {TRAIN_STEPS} steps: masks agree on {(hit == opaque).mean():.4f}, "
          f"median {np.median(error):.5f}, p90 {np.percentile(error, 90):.5f} of the diagonal")
    assert np.median(error) < DEPTH_MEDIAN and np.percentile(error, 90) < DEPTH_P90


@pytest.mark.parametrize("argv, fragment", [
    (["--threshold", "1e9", "--resolution", "8", "--keep-hidden"], "no density above --threshold"),
    (["--box", "2", "2", "2", "3", "3", "3"], "outside the scene box"),
    (["--views", "87"], "view 87 does not exist"),
])
def test_bad_export_arguments(builtin_run, tmp_path, capsys, argv, fragment):
    fails(capsys, ["export", "mesh", builtin_run, "--out", tmp_path / "m.ply", *argv], fragment)


def test_export_without_its_libraries_names_the_extra(builtin_run, tmp_path, capsys,
                                                       monkeypatch):
    monkeypatch.setitem(sys.modules, "skimage", None)  # find_spec: not installed
    assert main(["export", "mesh", str(builtin_run), "--out", str(tmp_path / "m.ply")]) == 1
    err = capsys.readouterr().err
    assert "needs scikit-image" in err and "pip install 'clnerf[export]'" in err

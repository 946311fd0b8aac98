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

import math

import numpy as np
import pytest
from host_field import HostField

from clnerf.data import builtin
from clnerf.data.cameras import look_at
from clnerf.errors import UsageError
from clnerf.models.renderer import SceneBounds, render_image
from clnerf.outputs.depth_maps import (
    depth_png,
    depth_preview,
    opacity_png,
    ray_distance,
    view_points,
    z_depth,
)
from clnerf.outputs.mesh import Lattice, density_lattice, export_mesh
from clnerf.outputs.points import view_indices
from clnerf.outputs.region import export_box, occupied_cells, occupied_part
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


def sphere_colour(world):
    """A colour that varies over the sphere but not along its radii: red
    fixed, green with the direction's z, blue with its x."""
    offset = world - CENTRE
    u = offset / np.linalg.norm(offset, axis=1, keepdims=True)
    return np.stack([np.full(len(world), 0.8), 0.5 + 0.4 * u[:, 2], 0.5 + 0.4 * u[:, 0]], axis=1)


def to_world(x):
    centre, scale = box_to_unit_cube(BOX)
    return x / scale + centre


def sphere_model(rt, grid=None) -> SavedModel:
    """A SavedModel whose field is the analytic sphere (float32), rendered
    with 512 stratified samples per ray (no grid) or through ``grid``."""
    field = HostField(rt, np.float32, lambda x: sphere_density(to_world(x)),
                      lambda x: sphere_colour(to_world(x)))
    config = TrainConfig(n_samples=512)
    run = {"scene": {"aabb": list(BOX), "background": [1.0, 1.0, 1.0]}}
    return SavedModel("sphere", run, config, field, grid, SceneBounds(BOX, 0.5, 8.0))


def sphere_grid(rt, occupied):
    grid = OccupancyGrid(rt, np.float32, BOX, occupied.shape[0])
    grid.set_occupancy(occupied)
    return grid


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


def test_density_lattice_is_the_field_in_occupied_cells_and_zero_elsewhere(rt, rng):
    g = 8
    occupied = rng.uniform(size=(g, g, g)) < 0.3
    model = sphere_model(rt)
    lattice = Lattice.over(np.array(BOX, float), 40)
    sigma = density_lattice(model.field, lattice, BOX, occupied, progress=False)
    # the reference: every lattice point, its cell looked up one by one
    points = np.stack(np.meshgrid(*[lattice.axis(a) for a in range(3)], indexing="ij"), -1)
    points = points.reshape(-1, 3)
    lo, size = np.array(BOX[:3]), np.subtract(BOX[3:], BOX[:3])
    cell = np.floor((points - lo) / size * g).astype(int)
    inside = ((cell >= 0) & (cell < g)).all(axis=1)
    in_occupied = np.zeros(len(points), bool)
    in_occupied[inside] = occupied[tuple(cell[inside].T)]
    expected = np.where(in_occupied, sphere_density(points), 0.0).reshape(lattice.shape)
    assert in_occupied.any() and (~in_occupied).any()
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


def test_occupied_cells_read_the_bitfield_in_cell_order(rt, rng):
    occupied = rng.uniform(size=(6, 6, 6)) < 0.5
    np.testing.assert_array_equal(occupied_cells(sphere_grid(rt, occupied)), occupied)


def test_export_box_is_cut_to_the_scene_box():
    scene = {"aabb": list(BOX)}
    np.testing.assert_array_equal(export_box(scene), BOX)
    np.testing.assert_array_equal(export_box(scene, [-9, 0, 0, 9, 0.5, 9]),
                                  [-1.5, 0, 0, 1.5, 0.5, 1.5])
    with pytest.raises(UsageError, match="each min below its max"):
        export_box(scene, [0, 0, 0, 1, -1, 1])
    with pytest.raises(UsageError, match="outside the scene box"):
        export_box(scene, [2, 0, 0, 3, 1, 1])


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
    return result, outs, part


def test_mesh_vertices_lie_on_the_level_set(sphere_mesh):
    result, outs, part = sphere_mesh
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
    _, outs, _ = sphere_mesh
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
    _, outs, _ = sphere_mesh
    for out in outs:
        mesh = trimesh.load(out, process=False)
        outside = np.linalg.norm(mesh.vertices - CENTRE, axis=1) > RADIUS
        colours = mesh.visual.vertex_colors[outside, :3] / 255
        expected = sphere_colour(mesh.vertices[outside])
        assert np.abs(colours - expected).max() < 0.01, out


def test_a_box_through_the_matter_closes_the_surface(rt, tmp_path):
    model = sphere_model(rt)
    out = tmp_path / "half.ply"
    box = [-1.5, -1.0, 0.4, 1.5, 1.0, 1.5]  # the upper half of the sphere
    export_mesh(model, [out], resolution=64, threshold=20.0, box=box, progress=False)
    mesh = trimesh.load(out, process=False)
    assert mesh.is_watertight
    assert mesh.vertices[:, 2].min() >= 0.4 - 1e-6
    half = 2 / 3 * math.pi * level_radius(20.0) ** 3
    assert mesh.volume == pytest.approx(half, rel=0.03)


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
    # the colour is constant along the sphere's radii; a ray crosses a
    # little of the angle in the ramp (measured: 0.005)
    assert np.abs(colours - sphere_colour(points)).max() < 0.02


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

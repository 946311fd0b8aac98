"""Scenes without bounds, and settings derived from the data.

The unbounded variant of the built-in scene stands inside a textured
backdrop sphere 20 box half-sizes away: every pixel is covered, and a
bounded model has nowhere to put the backdrop. Trained with the scene
contraction it learns it; its checkpoint renders it again. The resolution of
model ngp follows the images' pixel footprint (clnerf.run.defaults).
"""

import json
import types

import numpy as np
import pytest

from clnerf.cli import main
from clnerf.data import load_dataset
from clnerf.data.builtin import load_builtin, still_life, surface_distance
from clnerf.data.cameras import look_at
from clnerf.data.dataset import Downscale
from clnerf.metrics import psnr
from clnerf.models.renderer import SceneBounds, render_image
from clnerf.outputs.mesh import export_mesh
from clnerf.outputs.points import export_points
from clnerf.outputs.surface_error import builtin_surface_error
from clnerf.run.defaults import box_cells, data_defaults, samples_per_step
from clnerf.run.loop import UNBOUNDED_FAR, Run, RunOptions, scene_bounds
from clnerf.run.saved import load_saved_model
from clnerf.run.step import TrainConfig

STEPS = 150
EXPORT_BOUNDS = (1.0, 1.0, 1.0)  # mesh to truth, truth to mesh, points to truth: p95 / diagonal


@pytest.fixture(scope="module")
def backdrop_scene():
    return load_builtin(0, Downscale(4), np.ones(3, np.float32), ("train", "test"),
                        backdrop=True)


@pytest.fixture(scope="module")
def unbounded_run(rt, backdrop_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("unbounded")
    run = Run(rt, backdrop_scene, TrainConfig.for_model("ngp"), out,
              {"path": None, "downscale": 4, "background": [1.0, 1.0, 1.0],
               "split_rule": backdrop_scene.split_rule})
    final = run.train(RunOptions(steps=STEPS, progress=False))
    return run, final, out


def test_the_backdrop_scene_is_unbounded_and_fully_covered(backdrop_scene):
    assert backdrop_scene.unbounded and backdrop_scene.train.alpha.min() == 1.0
    bounds = scene_bounds(backdrop_scene, TrainConfig.for_model("ngp"))
    assert bounds.contraction and bounds.clip_box[0] == -np.inf
    diagonal = np.linalg.norm(np.subtract(bounds.aabb[3:], bounds.aabb[:3]))
    assert bounds.far == pytest.approx(UNBOUNDED_FAR * diagonal)
    bounded = scene_bounds(backdrop_scene, TrainConfig.for_model("ngp", scene="bounded"))
    assert not bounded.contraction and bounded.clip_box == bounded.aabb


def test_a_contracted_scene_learns_its_backdrop(unbounded_run, backdrop_scene):
    """After STEPS steps the held-out views beat a constant backdrop colour
    (the mean of the held-out images) by a wide margin, backdrop included."""
    run, final, _ = unbounded_run
    test = backdrop_scene.test
    constant = float(np.mean([psnr(np.broadcast_to(image.mean((0, 1)), image.shape), image)
                              for image in test.images]))
    assert final["psnr"] > constant + 1.5, (final["psnr"], constant)
    record = run.run_record()["scene"]
    assert record["contraction"] and record["far"] == run.bounds.far


def test_a_contracted_checkpoint_renders_what_the_run_did(rt, unbounded_run, backdrop_scene):
    run, final, out = unbounded_run
    model = load_saved_model(rt, out)
    assert model.bounds == run.bounds
    test = backdrop_scene.test
    image = render_image(model.renderer(), test.poses[0], test.intrinsics[0], test.height,
                         test.width, model.background)["color"]
    assert psnr(image, test.images[0]) == pytest.approx(final["views"][test.names[0]], abs=1e-3)


def test_a_contracted_run_exports_its_foreground(rt, unbounded_run, backdrop_scene, tmp_path):
    """By default the mesh and the points of a contracted run cover its
    foreground box, the backdrop left out; the lattice samples the field
    through the contraction, so the mesh lies near the true surfaces
    (bounds EXPORT_BOUNDS: 1.5x what STEPS steps measured)."""
    trimesh = pytest.importorskip("trimesh")  # the export extra (the test extra has it)
    model = load_saved_model(rt, out := unbounded_run[2])
    views = backdrop_scene.train.select(np.arange(0, backdrop_scene.train.num_views, 4))
    export_mesh(model, [tmp_path / "mesh.ply"], resolution=96, seen_by=views, progress=False)
    mesh = trimesh.load(tmp_path / "mesh.ply", process=False)
    box = np.asarray(model.bounds.aabb)
    assert (mesh.vertices >= box[:3] - 1e-6).all() and (mesh.vertices <= box[3:] + 1e-6).all()
    error = builtin_surface_error(mesh.vertices, mesh.faces, seed=0, true_samples=50_000,
                                  mesh_samples=200_000)
    points = export_points(model, views, tmp_path / "points.ply", max_points=3000,
                           progress=False)
    cloud = trimesh.load(tmp_path / "points.ply", process=False).vertices
    assert points["points"] == len(cloud) == 3000 < points["opaque_in_box"]
    assert (cloud >= box[:3] - 1e-6).all() and (cloud <= box[3:] + 1e-6).all()
    solids = still_life(np.random.default_rng(0))
    to_truth = surface_distance(solids, cloud.T.astype(np.float32)) / error["diagonal"]
    measured = (error["accuracy"]["p95"], error["completeness"]["p95"],
                float(np.percentile(to_truth, 95)))
    print(f"\n{out}: mesh to truth, truth to mesh, points to truth (p95): {measured}")
    assert all(m < bound for m, bound in zip(measured, EXPORT_BOUNDS)), measured


def test_scene_kind_is_printed_and_can_be_overridden(capsys, tmp_path):
    assert main(["train", "--model", "tiny", "--steps", "1", "--batch-rays", "64",
                 "--samples", "8", "--scene", "unbounded", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "scene unbounded" in err and "--scene unbounded" in err and "--scene bounded" in err
    record = json.loads((tmp_path / "config.json").read_text())
    assert record["scene"]["contraction"] and record["train_config"]["scene"] == "unbounded"


def lego_like(size: int, n_views: int = 20):
    """Cameras of NeRF-synthetic lego (radius 4.03, camera_angle_x 0.6911)
    at size x size pixels, as a Split-like object."""
    angle = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    eyes = np.stack([np.cos(angle), np.sin(angle), np.full(n_views, 0.5)], 1)
    eyes *= 4.03 / np.linalg.norm(eyes, axis=1, keepdims=True)
    focal = size / 2 / np.tan(0.6911 / 2)
    return types.SimpleNamespace(poses=look_at(eyes, np.zeros(3)),
                                 intrinsics=np.tile([focal, focal, size / 2, size / 2],
                                                    (n_views, 1)))


LEGO_BOX = (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5)


CPU_CACHE = 32 << 20  # what PoCL reports for the AMD EPYC here: 2^18 rows fit it


# samples: a step's, about 3 corner reads of each table row (1.5 M rows for
# 2^17 and 256, 1.6 M for 2^17 and 1024, 2.9 M / 3.1 M for 2^18 and 512 / 1024,
# 6.1 M for 2^19 and 2048)
@pytest.mark.parametrize("size, cache, finest, table, grid, steps, samples", [
    (100, None, 256, 17, 64, 512, 1 << 15),      # the values tuned on lego 100x100
    (200, None, 512, 18, 64, 512, 1 << 16),
    (800, None, 2048, 19, 128, 1024, 1 << 17),   # instant-ngp's for NeRF-synthetic
    (100, CPU_CACHE, 256, 17, 64, 512, 1 << 15),
    (200, CPU_CACHE, 512, 18, 64, 512, 1 << 16),
    (800, CPU_CACHE, 1024, 18, 64, 512, 1 << 16),  # what the 2^18-row table holds
    (800, 16 << 20, 1024, 17, 64, 512, 1 << 15),   # half the cache: 2^17 rows
    (800, 1 << 20, 1024, 17, 64, 512, 1 << 15),    # a core's L2: the table stays at 2^17
    (800, 256 << 20, 2048, 19, 128, 1024, 1 << 17),  # a cache that holds the 2^19 rows
])
def test_resolution_follows_the_pixel_footprint_and_the_cache(size, cache, finest, table,
                                                              grid, steps, samples):
    train = lego_like(size)
    bounds = SceneBounds(LEGO_BOX, 2.0, 6.0)
    assert box_cells(train, bounds) == pytest.approx(size * 1.034, rel=0.01)  # 3 / footprint
    derived = data_defaults("ngp", train, bounds, cache)
    assert derived == {"model_config": {"max_resolution": finest, "log2_table_size": table},
                       "grid_resolution": grid, "march_steps_per_diagonal": steps,
                       "target_samples": samples}
    contracted = data_defaults("ngp", train, SceneBounds(LEGO_BOX, 2.0, 6.0, contraction=True),
                               cache)
    # twice what the images resolve, within what the table holds
    assert contracted["model_config"]["max_resolution"] == min(
        2 * finest, 1 << (contracted["model_config"]["log2_table_size"] + 3) // 2)
    assert data_defaults("tiny", train, bounds) == {}


def test_samples_per_step_follow_the_table_rows_within_bounds():
    levels = 16
    # 3 reads of each row by the 8 corners on each level of the samples
    assert samples_per_step(8 * levels * (1 << 16) // 3, levels) == 1 << 16
    assert samples_per_step(8 * levels * (1 << 17) // 3, levels) == 1 << 17
    # the nearest power of two in log2: 2^16.4 -> 2^16, 2^16.6 -> 2^17
    assert samples_per_step(int(8 * levels * 2 ** 16.4 / 3), levels) == 1 << 16
    assert samples_per_step(int(8 * levels * 2 ** 16.6 / 3), levels) == 1 << 17
    assert samples_per_step(1000, levels) == 1 << 15  # never below: launches dominate
    assert samples_per_step(1, levels) == 1 << 15
    assert samples_per_step(1 << 40, levels) == 1 << 18


def test_a_table_set_by_hand_bounds_the_finest_level():
    train, bounds = lego_like(800), SceneBounds(LEGO_BOX, 2.0, 6.0)
    derived = data_defaults("ngp", train, bounds, None, {"log2_table_size": 15})
    assert derived["model_config"] == {"max_resolution": 512, "log2_table_size": 15}
    assert derived["grid_resolution"] == 64
    derived = data_defaults("ngp", train, bounds, CPU_CACHE, {"max_resolution": 4096})
    assert derived["model_config"]["max_resolution"] == 4096


def test_options_and_config_files_win_over_the_data(capsys, tmp_path):
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"model_config": {"max_resolution": 64}}))
    assert main(["train", "--config", str(path), "--print-config", "--quiet"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["model_config"]["max_resolution"] == 64  # the file's
    assert printed["model_config"]["log2_table_size"] == 17  # the data's (100x100)
    scene = load_dataset(None, progress=False)
    assert box_cells(scene.train, SceneBounds(tuple(scene.aabb_min) + tuple(scene.aabb_max),
                                              scene.near, scene.far)) < 128

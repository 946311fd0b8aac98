"""Training through a distorted camera: the built-in scene rendered by
clnerf through a strong barrel lens, trained with and without its lens
model, and compared on held-out views.

A model trained as if the lens were a pinhole learns a warped scene that
still fits the distorted photos nearly as well (measured 21.3 against 21.5
dB after the 200 steps here), so the decisive comparison is with the scene
itself: the same held-out cameras rendered through a pinhole against the
pinhole ground truth, where ignoring the lens costs 2.7 dB (measured 18.35
against 21.07 dB; 18.8 against 22.3 after 300 steps), while the model
trained through the lens is about as good through a pinhole as through the
lens (0.4 dB apart).
"""

import dataclasses
import json

import imageio.v3 as iio
import numpy as np
import pytest

from clnerf.cli import main
from clnerf.data.builtin import hemisphere_cameras, load_builtin
from clnerf.data.dataset import Downscale
from clnerf.metrics import psnr
from clnerf.models.renderer import render_image
from clnerf.run.checkpoint import load_checkpoint
from clnerf.run.evaluation import evaluate_views
from clnerf.run.loop import scene_bounds
from clnerf.run.step import TrainConfig, Trainer, view_renderer

# corners displaced by 5.5 px at 50x50 (11% of the image)
LENS = ("opencv", (-0.5, 0.15, 0.004, -0.003, 0.0))
DOWNSCALE = 2
STEPS = 200
BACKGROUND = (1.0, 1.0, 1.0)


def trained(rt, split, dataset):
    config = TrainConfig.for_model("ngp", seed=3, target_samples=16384)
    trainer = Trainer(rt, split, scene_bounds(dataset, config), dataset.background, config)
    for _ in range(STEPS):
        trainer.step()
    trainer.last_loss()
    return trainer, view_renderer(rt, trainer.field, scene_bounds(dataset, config), config, trainer.grid)


def pinhole(split):
    """The same views, their lens ignored."""
    return dataclasses.replace(split, lens="pinhole", distortion=None)


@pytest.fixture(scope="module")
def scenes():
    splits = ("train", "test")
    return (load_builtin(0, Downscale(DOWNSCALE), BACKGROUND, splits, lens=LENS),
            load_builtin(0, Downscale(DOWNSCALE), BACKGROUND, ("test",)))


def test_training_through_the_lens_beats_ignoring_it(rt, scenes):
    distorted, undistorted = scenes
    assert distorted.train.lens == "opencv" and distorted.train.distortion.shape == (87, 5)
    views = np.arange(0, distorted.test.num_views, 2)
    scores = {}
    for name, split in (("lens", distorted.train), ("pinhole", pinhole(distorted.train))):
        _, renderer = trained(rt, split, distorted)
        held_out = distorted.test if name == "lens" else pinhole(distorted.test)
        scores[name] = evaluate_views(renderer, held_out, views, distorted.background)["psnr"]
        # the geometry learnt, seen through a pinhole: the undistorted ground truth
        scores[f"{name}, pinhole views"] = np.mean([
            psnr(render_image(renderer, undistorted.test.poses[v], undistorted.test.intrinsics[v],
                              undistorted.height, undistorted.width,
                              undistorted.background)["color"],
                 undistorted.test.images[v]) for v in views])
    print("held-out PSNR (dB):", {name: round(value, 2) for name, value in scores.items()})
    assert scores["lens, pinhole views"] > scores["pinhole, pinhole views"] + 1.5, scores
    assert abs(scores["lens, pinhole views"] - scores["lens"]) < 1.0, scores
    assert scores["lens"] > scores["pinhole"], scores


def test_a_run_keeps_its_lens_and_eval_and_render_use_it(tmp_path, rng, capsys):
    """clnerf train, eval and render --poses on an instant-ngp capture with
    lens distortion: the run record keeps the lens; eval reproduces the
    run's final PSNR through it."""
    folder = tmp_path / "capture"
    (folder / "images").mkdir(parents=True)
    frames = []
    for index, pose in enumerate(hemisphere_cameras(9, 4.0)):
        iio.imwrite(folder / "images" / f"{index}.png",
                    rng.integers(0, 256, (12, 16, 3), dtype=np.uint8))
        frames.append({"file_path": f"images/{index}.png", "transform_matrix": pose.tolist()})
    lens = {"k1": -0.2, "k2": 0.05, "p1": 1e-3, "p2": -1e-3}
    (folder / "transforms.json").write_text(json.dumps({"fl_x": 14.0, **lens, "frames": frames}))
    run = tmp_path / "run"
    fast = ["--model", "tiny", "--batch-rays", "64", "--samples", "8", "--quiet"]
    assert main(["train", str(folder), "--out", str(run), "--steps", "3", *fast]) == 0
    camera = load_checkpoint(run)["run"]["scene"]["camera"]
    assert camera["lens"] == "opencv"
    np.testing.assert_allclose(camera["distortion"], [-0.2, 0.05, 1e-3, -1e-3, 0.0], rtol=1e-6)
    final = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()][-1]
    capsys.readouterr()
    assert main(["eval", str(run), "--quiet"]) == 0
    evaluated = json.loads(capsys.readouterr().out)
    assert final["kind"] == "eval" and evaluated["psnr"] == pytest.approx(final["psnr"], abs=1e-4)
    assert main(["render", str(run), "--poses", str(folder / "transforms.json"), "--out",
                 str(tmp_path / "frames"), "--quiet"]) == 0
    assert len(list((tmp_path / "frames").glob("[0-9][0-9][0-9][0-9].png"))) == 9

"""Training through a distorted camera: the built-in scene rendered by
clnerf through a strong barrel lens, trained with and without its lens
model, and compared on held-out views.

A model trained as if the lens were a pinhole learns a warped scene that
still fits the distorted photos nearly as well (measured 22.2 against 22.7
dB after 300 steps), so the decisive comparison is with the scene itself:
the same held-out cameras rendered through a pinhole against the pinhole
ground truth, where ignoring the lens costs 2-3.5 dB (measured 18.0 against
20.0 dB after 200 steps, 18.8 against 22.3 after 300), while the model
trained through the lens is as good through a pinhole as through the lens
(within 0.5 dB).
"""

import dataclasses

import numpy as np
import pytest

from clnerf.data.builtin import load_builtin
from clnerf.data.dataset import Downscale
from clnerf.metrics import psnr
from clnerf.models.renderer import render_image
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
    trainer = Trainer(rt, split, scene_bounds(dataset), dataset.background, config)
    for _ in range(STEPS):
        trainer.step()
    trainer.last_loss()
    return trainer, view_renderer(rt, trainer.field, scene_bounds(dataset), config, trainer.grid)


def pinhole(split):
    """The same views, their lens ignored."""
    return dataclasses.replace(split, lens="pinhole", distortion=None)


@pytest.fixture(scope="module")
def scenes():
    splits = ("train", "test")
    return (load_builtin(0, Downscale(DOWNSCALE), BACKGROUND, splits, LENS),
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

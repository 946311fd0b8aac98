"""Training with per-image appearance on photos whose exposure and white
balance drift: the built-in scene with each training image's colours changed
by a known affine transform (an exposure gain in [0.6, 1.4], a white-balance
tint of up to 10% per channel, a little cross-talk and a black-level offset
of up to 0.05, shifted so that they average to the identity), trained with
and without colour transforms and scored on the held-out views against the
unchanged truth, which is what the mean transform renders.

Measured after STEPS steps of model ngp at 25x25 (seed 3): appearance on
22.80 dB, off 20.36 dB, the unchanged photos 23.02 dB; the learnt gains
follow the applied ones (correlation 0.97 or more per channel). Other seeds
gave on - off = +1.2 and +2.7 dB. An exposure gain in [0.7, 1.3] with a 5%
tint hurt training without transforms less and less reliably (on - off from
+0.1 to +1.5 dB over three seeds), too little to test for.
"""

import dataclasses
import json

import numpy as np
import pytest

from clnerf.cli import main
from clnerf.data.builtin import load_builtin
from clnerf.data.dataset import Downscale
from clnerf.models.renderer import render_image
from clnerf.run.evaluation import evaluate_views
from clnerf.run.loop import scene_bounds
from clnerf.run.step import TrainConfig, Trainer, resolved_auto, view_renderer
from clnerf.stages.appearance import held_out_transform, matrices

DOWNSCALE = 4
STEPS = 200


def drifting_transforms(rng, n_images):
    """A [N, 3, 3] and b [N, 3] of each photo: exposure x tint on the
    diagonal, a little cross-talk, an offset; their means are the identity
    and zero."""
    exposure = rng.uniform(0.6, 1.4, n_images)
    tint = rng.uniform(0.9, 1.1, (n_images, 3))
    a = exposure[:, None, None] * (tint[:, :, None] * np.eye(3)
                                   + rng.normal(0, 0.02, (n_images, 3, 3)))
    b = rng.uniform(-0.05, 0.05, (n_images, 3))
    a += np.eye(3) - a.mean(0)  # the mean photo is the truth
    b -= b.mean(0)
    return a, b


@pytest.fixture(scope="module")
def drifting_scene():
    """(the built-in scene with drifting training photos, the applied A, b)."""
    scene = load_builtin(0, Downscale(DOWNSCALE), np.ones(3, np.float32), ("train", "test"))
    a, b = drifting_transforms(np.random.default_rng(7), scene.train.num_views)
    images = np.einsum("nij,nhwj->nhwi", a, scene.train.images) + b[:, None, None, :]
    train = dataclasses.replace(scene.train, images=images.astype(np.float32))
    return dataclasses.replace(scene, train=train, exposure_varies=True), a, b


def trained(rt, scene, appearance: str):
    """(held-out PSNR, the learnt transforms or None, a renderer without them)."""
    # on the data's own background, as the figures above were measured
    config = resolved_auto(TrainConfig.for_model("ngp", seed=3, target_samples=8192,
                                                 appearance=appearance,
                                                 random_background="off"), scene)
    bounds = scene_bounds(scene, config)
    trainer = Trainer(rt, scene.train, bounds, scene.background, config)
    for _ in range(STEPS):
        trainer.step()
    transforms = None if trainer.transforms is None else trainer.transforms.get()
    renderer = view_renderer(rt, trainer.field, bounds, config, trainer.grid, transforms)
    views = np.arange(scene.test.num_views)
    return (evaluate_views(renderer, scene.test, views, scene.background)["psnr"], transforms,
            view_renderer(rt, trainer.field, bounds, config, trainer.grid))


def render_view(renderer, split, view: int) -> np.ndarray:
    return render_image(renderer, split.poses[view], split.intrinsics[view], split.height,
                        split.width, np.ones(3, np.float32))["color"]


@pytest.fixture(scope="module")
def both_runs(rt, drifting_scene):
    scene = drifting_scene[0]
    return trained(rt, scene, "auto"), trained(rt, scene, "off")  # exposure varies: auto is on


def test_colour_transforms_undo_drifting_exposure(both_runs, drifting_scene):
    _, applied_a, _ = drifting_scene
    (on, transforms, _), (off, none, _) = both_runs
    assert transforms is not None and none is None
    learnt_a, _ = matrices(transforms)
    gains = [np.corrcoef(learnt_a[:, c, c], applied_a[:, c, c])[0, 1] for c in range(3)]
    print(f"held-out PSNR: appearance on {on:.2f} dB, off {off:.2f} dB; "
          f"correlation of the gains {np.round(gains, 3)}")
    assert on > off + 1.2, (on, off)
    assert min(gains) > 0.9, gains


def test_held_out_views_are_rendered_with_the_mean_transform(both_runs, drifting_scene):
    """A view renderer given transforms maps each pixel of its plain render
    by their mean."""
    scene = drifting_scene[0]
    renderer = both_runs[0][2]
    transforms = np.random.default_rng(2).normal(0, 0.2, (5, 12)).astype(np.float32)
    a, b = matrices(held_out_transform(transforms))
    plain_image = render_view(renderer, scene.test, 1)
    renderer.set_held_out_transform(transforms)
    np.testing.assert_allclose(render_view(renderer, scene.test, 1),
                               plain_image @ a[0].T + b[0], rtol=0, atol=1e-6)


# ------------------------------------------------------------ the option

TINY = ["--model", "tiny", "--batch-rays", "64", "--samples", "8", "--downscale", "4"]


def printed_appearance(capsys, *argv) -> str:
    assert main(["train", *map(str, argv), "--downscale", "4", "--print-config",
                 "--quiet"]) == 0
    return json.loads(capsys.readouterr().out)["train_config"]["appearance"]


def test_auto_is_resolved_from_the_data_and_config_files_set_it(capsys, tmp_path):
    builtin = load_builtin(0, Downscale(4), np.ones(3, np.float32), ("test",))
    assert not builtin.exposure_varies
    assert printed_appearance(capsys) == "off"  # the built-in scene: renders
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"train_config": {"appearance": "on"}}))
    assert printed_appearance(capsys, "--config", config) == "on"
    assert printed_appearance(capsys, "--config", config, "--appearance", "auto") == "off"


def test_the_choice_is_logged_recorded_and_kept_on_resume(capsys, tmp_path):
    assert main(["train", *TINY, "--steps", "2", "--appearance", "on", "--eval-views", "13",
                 "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "appearance on" in err and "--appearance off to change" in err
    record = json.loads((tmp_path / "config.json").read_text())
    assert record["train_config"]["appearance"] == "on"
    assert main(["train", "--resume", str(tmp_path), "--steps", "4", "--appearance", "off",
                 "--quiet"]) == 2
    assert "--appearance off (the run has on)" in capsys.readouterr().err
    assert main(["train", "--resume", str(tmp_path), "--steps", "4", "--eval-views", "13",
                 "--quiet"]) == 0

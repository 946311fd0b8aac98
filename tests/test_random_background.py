"""Training on random backgrounds (TrainConfig.random_background): each
training ray sees its pixel in front of a colour of its own and is rendered
onto the same, so a transparent pixel is matched only by empty space.

The kernel (rays.cl gather_rgb_on_random_background) is checked against the
float64 formula in tests/test_rays.py; here: which data turns it on, that a
step renders its rays onto their own backgrounds, and what it is for.
"""

import dataclasses

import numpy as np
import pytest

from clnerf.data.builtin import load_builtin
from clnerf.data.dataset import Downscale
from clnerf.models.renderer import render_image
from clnerf.oracle import reference as ref
from clnerf.run.loop import scene_bounds
from clnerf.run.step import TrainConfig, Trainer, resolved_auto, view_renderer

WHITE = np.ones(3, np.float32)


def builtin(downscale: int, **options):
    return load_builtin(0, Downscale(downscale), WHITE, ("train", "test"), **options)


def test_auto_is_on_for_images_with_transparent_pixels():
    config = TrainConfig.for_model("ngp")
    assert resolved_auto(config, builtin(4)).random_background == "on"
    opaque = builtin(4, backdrop=True)  # a backdrop behind everything: alpha 1 everywhere
    assert resolved_auto(config, opaque).random_background == "off"
    photos = dataclasses.replace(opaque, train=dataclasses.replace(opaque.train, alpha=None))
    assert resolved_auto(config, photos).random_background == "off"
    chosen = dataclasses.replace(config, random_background="off")
    assert resolved_auto(chosen, builtin(4)).random_background == "off"


def test_on_without_alpha_is_refused(rt):
    scene = builtin(4, backdrop=True)
    train = dataclasses.replace(scene.train, alpha=None)
    config = TrainConfig.for_model("ngp", random_background="on")
    with pytest.raises(ValueError, match="alpha"):
        Trainer(rt, train, scene_bounds(scene, config), scene.background, config)


def test_a_step_renders_its_rays_onto_their_own_backgrounds(rt):
    scene = builtin(4)
    config = TrainConfig.for_model("ngp", seed=5, random_background="on", target_samples=0,
                                   batch_rays=256)
    trainer = Trainer(rt, scene.train, scene_bounds(scene, config), scene.background, config)
    seen = []
    render = trainer.renderer.render

    def spy(rays, background):
        seen.append(background.get())
        return render(rays, background)

    trainer.renderer.render = spy
    trainer.step()
    trainer.step()
    for step, background in enumerate(seen):
        np.testing.assert_array_equal(background, ref.random_backgrounds(256, 5, step).numpy())


def held_out_errors(rt, scene, random_background: str, steps: int) -> tuple[float, float]:
    """(mean |opacity - alpha|, PSNR on a black background) over the
    held-out views of ``scene`` (the built-in one) after ``steps`` steps of
    model ngp trained on its white background."""
    config = TrainConfig.for_model("ngp", seed=3, target_samples=8192,
                                   random_background=random_background)
    bounds = scene_bounds(scene, config)
    trainer = Trainer(rt, scene.train, bounds, scene.background, config)
    for _ in range(steps):
        trainer.step()
    renderer = view_renderer(rt, trainer.field, bounds, config, trainer.grid)
    test, black = scene.test, np.zeros(3, np.float32)
    opacity_errors, squared_errors = [], []
    for v in range(test.num_views):
        image = render_image(renderer, test.poses[v], test.intrinsics[v], test.height,
                             test.width, black)
        on_black = test.images[v] - (1 - test.alpha[v])[..., None] * WHITE
        opacity_errors.append(np.abs(image["opacity"] - test.alpha[v]).mean())
        squared_errors.append(np.mean((image["color"] - on_black) ** 2))
    return float(np.mean(opacity_errors)), float(-10 * np.log10(np.mean(squared_errors)))


def test_random_backgrounds_learn_the_coverage(rt):
    """Trained on white, white haze in front of the white background costs
    nothing; on random backgrounds it does, so the field learns the coverage
    and renders onto any background. Measured after 200 steps, (opacity
    error, PSNR on black) off / on: seed 3 (0.042, 19.1 dB) / (0.026,
    23.1 dB); seed 4 (0.038, 19.9) / (0.024, 24.3); seed 5 (0.044, 19.4) /
    (0.026, 23.1): a ratio of 0.60-0.62 and 3.7-4.4 dB, asserted as 0.75
    and 2 dB."""
    scene = builtin(4)  # 25x25
    off, on = held_out_errors(rt, scene, "off", 200), held_out_errors(rt, scene, "on", 200)
    assert on[0] < 0.75 * off[0] and on[1] > off[1] + 2.0, (on, off)

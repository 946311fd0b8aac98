"""Training on stiff scenes stays finite, and a divergence is caught by the
NaN guard with the stage named and the last good checkpoint kept."""

import numpy as np
import pytest

from clnerf.data.cameras import look_at
from clnerf.data.dataset import EVERY_8TH_HELD_OUT, Dataset, Split
from clnerf.errors import NumericalError
from clnerf.models.renderer import SceneBounds
from clnerf.run.checkpoint import load_checkpoint
from clnerf.run.loop import Run, RunOptions
from clnerf.run.step import TrainConfig, Trainer

SIZE, FOCAL, VIEWS = 24, 30.0, 16


def pixel_rays(pose):
    """Origins and unit directions [SIZE * SIZE, 3] of a camera (OpenGL)."""
    v, u = np.mgrid[:SIZE, :SIZE] + 0.5
    d = np.stack([(u - SIZE / 2) / FOCAL, -(v - SIZE / 2) / FOCAL, -np.ones_like(u)], -1)
    d = d.reshape(-1, 3) @ pose[:3, :3].T
    return np.broadcast_to(pose[:3, 3], d.shape), d / np.linalg.norm(d, axis=1, keepdims=True)


def sphere_crossings(o, d, radius):
    """Number of times each ray crosses a sphere of ``radius`` at the origin."""
    b = np.einsum("ij,ij->i", o, d)
    disc = b * b - (np.einsum("ij,ij->i", o, o) - radius**2)
    return np.where(disc > 0, 2, 0)


def scene(kind: str) -> Dataset:
    """An opaque red ball, or a thin shell crossed twice at alpha 0.5 each,
    on white, seen by VIEWS cameras on a ring."""
    angles = np.linspace(0, 2 * np.pi, VIEWS, endpoint=False)
    eyes = 3.0 * np.stack([np.cos(angles), np.sin(angles), 0.5 * np.ones(VIEWS)], 1)
    poses = look_at(eyes, np.zeros(3))
    red, white = np.array([0.9, 0.1, 0.1]), np.ones(3)
    images = []
    for pose in poses:
        o, d = pixel_rays(pose)
        hits = sphere_crossings(o, d, 0.8) > 0
        a = 1.0 if kind == "opaque" else 0.5
        colour = np.where(hits[:, None], a * red + (1 - a) * (a * red + (1 - a) * white), white)
        images.append(colour.reshape(SIZE, SIZE, 3))
    split = Split(np.float32(images), None, poses,
                  np.tile(np.float32([FOCAL, FOCAL, SIZE / 2, SIZE / 2]), (VIEWS, 1)),
                  [f"view_{k}" for k in range(VIEWS)])
    train, test = np.arange(VIEWS) % 8 != 0, np.arange(VIEWS) % 8 == 0
    return Dataset(kind, kind, split.select(np.flatnonzero(train)),
                   split.select(np.flatnonzero(test)), EVERY_8TH_HELD_OUT,
                   np.float32([-1.2] * 3), np.float32([1.2] * 3), 1.0, 5.0,
                   np.float32([1, 1, 1]))


STIFF = dict(batch_rays=128, n_samples=24, lr=1e-2, lr_final=1e-3, decay_steps=2000,
             # raw density starts near 8: sigma ~ 3000, sigma * dt ~ 300 everywhere
             model_config={"width": 32, "depth": 2, "pos_freqs": 4, "density_bias": 8.0})


@pytest.mark.parametrize("kind,density", [("opaque", "trunc_exp"), ("shell", "softplus")])
def test_two_thousand_stiff_steps_stay_finite(rt, kind, density):
    data = scene(kind)
    config = TrainConfig(**{**STIFF, "model_config": {**STIFF["model_config"],
                                                      "density": density}})
    bounds = SceneBounds((-1.2,) * 3 + (1.2,) * 3, data.near, data.far)
    trainer = Trainer(rt, data.train, bounds, data.background, config)
    losses = []
    for _ in range(2000):
        trainer.step()
        if trainer.step_count % 50 == 0:
            losses.append(trainer.last_loss()[0])
    assert np.isfinite(losses).all()
    assert all(np.isfinite(p.get()).all() for p, _ in trainer.field.parameters())
    # From a fog of sigma * dt ~ 300 the model must carve the empty space out
    # first, so it learns slowly: this asserts that it learns, not how fast.
    assert np.mean(losses[-4:]) < 0.75 * np.mean(losses[:2]), losses


def poisoned_run(rt, tmp_path, parameter: int):
    """A run of 5 good steps (checkpointed), then a NaN in one entry of a
    parameter; returns the run and its good checkpoint."""
    run = Run(rt, scene("opaque"), TrainConfig(**STIFF), tmp_path,
              {"path": None, "downscale": 1, "background": [1, 1, 1], "split_rule": ""})
    run.train(RunOptions(steps=5, progress=False))
    buffer = run.trainer.field.parameters()[parameter][0]
    values = buffer.get()
    values.reshape(-1)[0] = np.nan
    buffer.set(values)
    return run, load_checkpoint(tmp_path / "checkpoint.npz")


def assert_good_checkpoint_kept(tmp_path, good):
    kept = load_checkpoint(tmp_path / "checkpoint.npz")
    assert kept["run"]["step"] == good["run"]["step"] == 5
    assert all(np.isfinite(p).all() for p in kept["params"])


def test_divergence_names_the_stage_and_keeps_the_last_checkpoint(rt, tmp_path):
    run, good = poisoned_run(rt, tmp_path, parameter=5)  # the output layer's bias
    with pytest.raises(NumericalError, match="by step 10.*parameter 5 \\(before the step\\)"):
        run.train(RunOptions(steps=10, progress=False))
    assert_good_checkpoint_kept(tmp_path, good)


def test_a_non_finite_parameter_is_never_checkpointed(rt, tmp_path):
    run, good = poisoned_run(rt, tmp_path, parameter=0)
    with pytest.raises(NumericalError, match="parameter 0 holds non-finite"):
        run.save()
    assert_good_checkpoint_kept(tmp_path, good)

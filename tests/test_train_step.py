"""End to end without torch: the pure-kernel training step learns."""

import numpy as np

from clnerf.data import load_dataset
from clnerf.models.renderer import SceneBounds
from clnerf.run.step import TrainConfig, Trainer


def test_fifty_kernel_steps_reduce_the_loss(rt):
    scene = load_dataset(None, progress=False)
    bounds = SceneBounds(tuple(scene.aabb_min) + tuple(scene.aabb_max), scene.near, scene.far)
    config = TrainConfig(batch_rays=512, n_samples=32, lr=1e-2, lr_final=1e-3, decay_steps=50,
                         model_config={"width": 64, "depth": 2, "pos_freqs": 6})
    trainer = Trainer(rt, scene.train, bounds, scene.background, config)
    losses = []
    for _ in range(50):
        trainer.step()
        losses.append(trainer.last_loss()[0])
    assert np.isfinite(losses).all()
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.6 * first, (first, last)

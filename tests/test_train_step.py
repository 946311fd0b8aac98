"""End to end without torch: the pure-kernel training step learns."""

import numpy as np
import pyopencl.array as cla

from clnerf.data import load_dataset
from clnerf.models.renderer import SceneBounds
from clnerf.run.step import TrainConfig, Trainer
from clnerf.runtime import PendingRead, Runtime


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


def test_a_step_waits_only_for_what_the_step_before_sent(rt, monkeypatch):
    """No host read in the steady-state step (issue 15): with the ngp recipe
    (occupancy grid, marching, adapted batch; grid updates every 4 steps),
    16 steps after a warm-up make no blocking read and never finish the
    queue; each enqueues one read without waiting (the next step's sample
    total), each grid update one more (the next update's cell count), and a
    step waits only for reads an earlier step enqueued, which the device
    reaches before that earlier step's network work."""
    scene = load_dataset(None, progress=False)
    bounds = SceneBounds(tuple(scene.aabb_min) + tuple(scene.aabb_max), scene.near, scene.far)
    config = TrainConfig.for_model("ngp", batch_rays=512, target_samples=1 << 13,
                                   grid_resolution=32, grid_update_every=4,
                                   model_config={"log2_table_size": 12, "n_levels": 4})
    trainer = Trainer(rt, scene.train, bounds, scene.background, config)
    for _ in range(12):  # past the grid's warm-up; the buffers have grown
        trainer.step()
    rt.finish()

    events = []
    read_later, result = Runtime.read_later, PendingRead.result

    def logged_read_later(self, array):
        pending = read_later(self, array)
        pending.enqueued_in = trainer.step_count
        events.append(("read", trainer.step_count))
        return pending

    def logged_result(self):
        events.append(("wait", trainer.step_count, getattr(self, "enqueued_in", -1)))
        return result(self)

    def refused(name):
        def call(*args, **kwargs):
            events.append((name, trainer.step_count))
            raise AssertionError(f"a training step called {name}")
        return call

    monkeypatch.setattr(Runtime, "read_later", logged_read_later)
    monkeypatch.setattr(PendingRead, "result", logged_result)
    monkeypatch.setattr(cla.Array, "get", refused("Array.get"))
    monkeypatch.setattr(Runtime, "finish", refused("Runtime.finish"))
    first, steps = trainer.step_count, 16
    for _ in range(steps):
        trainer.step()
    monkeypatch.undo()

    reads = [e for e in events if e[0] == "read"]
    waits = [e for e in events if e[0] == "wait"]
    assert len(events) == len(reads) + len(waits), events  # nothing else
    updates = sum(1 for s in range(first, first + steps) if s % config.grid_update_every == 0)
    assert len(reads) == steps + updates == 20, events
    assert all(step > enqueued_in for _, step, enqueued_in in waits), waits
    assert len(waits) == steps + updates, waits
    loss, _ = trainer.last_loss()
    assert np.isfinite(loss)

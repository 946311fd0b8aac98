"""End to end without torch: the pure-kernel training step learns."""

import numpy as np
import pytest
import pyopencl.array as cla

from clnerf.data import load_dataset
from clnerf.models.renderer import SceneBounds
from clnerf.run import step as step_module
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


def small_ngp_trainer(rt, monkeypatch, cut: bool) -> Trainer:
    """The ngp recipe on the built-in scene, small (a 2^12-row table of 4
    levels, a 32^3 grid updated every 4 steps), its batch cut every step
    (cut) or only at step 0."""
    scene = load_dataset(None, progress=False)
    bounds = SceneBounds(tuple(scene.aabb_min) + tuple(scene.aabb_max), scene.near, scene.far)
    config = TrainConfig.for_model("ngp", batch_rays=512, target_samples=1 << 13,
                                   grid_resolution=32, grid_update_every=4,
                                   model_config={"log2_table_size": 12, "n_levels": 4})
    monkeypatch.setattr(step_module, "CUT_PAYS", 1.0 if cut else 0.0)
    monkeypatch.setattr(step_module, "CUT_RECHECK", 10**9)  # step 0 is still cut
    return Trainer(rt, scene.train, bounds, scene.background, config)


@pytest.mark.parametrize("cut", [True, False])
def test_a_step_waits_only_for_what_the_step_before_sent(rt, monkeypatch, cut):
    """No host read in the steady-state step (issue 15): with the ngp recipe
    (occupancy grid, marching, samples cut behind opaque fronts, adapted
    batch; grid updates every 4 steps), 16 steps after a warm-up make no
    blocking read and never finish the queue; each enqueues three reads
    without waiting (the next step's marched total, its own cut's kept
    count and the sizes of its rounds, counted once they arrive), each grid
    update one more (the next update's cell count), and a step waits only
    for two reads an earlier step enqueued (the marched total and the kept
    count), which the device reaches before that earlier step's network
    work. Without a cut (a scene
    that keeps most of its samples is cut only every CUT_RECHECK steps; here
    every step is cut, or none) a step enqueues and waits for one read."""
    trainer = small_ngp_trainer(rt, monkeypatch, cut)
    config = trainer.config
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
    assert config.cut_transmittance > 0
    assert trainer.cuts == (12 + steps if cut else 1), trainer.cuts
    assert len(reads) == (3 if cut else 1) * steps + updates == (52 if cut else 20), events
    assert all(step > enqueued_in for _, step, enqueued_in in waits), waits
    assert len(waits) == (2 if cut else 1) * steps + updates, waits
    assert trainer.cut_overflows == 0
    loss, _ = trainer.last_loss()
    assert np.isfinite(loss)


@pytest.mark.parametrize("cut", [True, False])
def test_samples_seen_counts_samples_not_padding(rt, monkeypatch, cut):
    """samples_seen adds a cut step's kept samples, not the slots its
    network pass runs over (CUT_ROOM times the expected count, rounded up to
    whole blocks), and an uncut step's marched samples, not its slots
    rounded up to a block: once the queue is done it holds every step's."""
    trainer = small_ngp_trainer(rt, monkeypatch, cut)
    samples, slots = [], []
    for _ in range(20):
        trainer.step()
        rays = trainer._current.rays
        slots.append(rays.slots)
        samples.append(int((rays.kept if rays.kept is not None else rays.total).result()[0]))
    trainer.last_loss()  # the queue is done
    assert trainer.cuts == (20 if cut else 1)
    counted = sum(map(min, samples, slots))
    assert trainer.samples_seen == counted < sum(slots), (samples, slots)
    # the density passes left out samples behind the fronts, never the kept ones
    if cut:
        assert sum(samples) <= trainer.samples_evaluated < trainer.samples_marched
    # what diagnose reads of the last step: a cut one's samples, not the padding
    # after them (uncut, the network ran over its slots)
    outputs = dict(trainer.renderer.stage_outputs())
    assert outputs["field colour rgb"].shape[0] == (min(samples[-1], slots[-1]) if cut
                                                    else slots[-1])
    assert np.isfinite(outputs["field colour rgb"].get()).all()

"""Where a training step's time goes: one step of each model, by stage.

Each model (``clnerf.models.MODELS``) trains with the settings ``clnerf
train`` picks for the data (its own, with the data's and the device's
defaults: :func:`clnerf.run.loop.chosen_config`; a quick run makes the
networks smaller) for ``warmup`` steps, so that its occupancy grid (if it has
one) has settled, its rays per step have adapted and its batches are cut
behind their opaque fronts if the scene pays for it;
then ``steps`` more steps run back to back (no host wait between them) with
every kernel's OpenCL profiling event recorded. A stage is one kernel file
(``kernels/<stage>.cl``): its device time is the sum of its events' ``end -
start``, and so is each of its kernels' (``kernels``: name -> ms per step).
Per step:

- ``wall_ms``: host wall time of a step (steps are enqueued back to back and
  the queue is waited for once at the end);
- ``kernel_ms``: summed device time of its kernels; ``idle_ms = wall_ms -
  kernel_ms``: what the device spends waiting for the host (enqueueing,
  host reads such as the sample total, Python between launches). On this
  in-order queue kernels never overlap, so the two add up to the wall time.

Rates, where a stage has a work model: ``mlp`` counts flops (2 per
multiply-add; a backward counts twice its forward: dW and dx), against the
float32 FMA ceiling; ``encoding_hash`` counts the table values it gathers
(forward) and scatters (backward), against the copy ceiling. Both count
the samples the density pass of a step whose batch is cut behind its
opaque fronts (``TrainConfig.cut_transmittance``) evaluates (in rounds, most
of those behind the fronts never: ``evaluated_per_step`` of
``marched_per_step``) besides the network samples' forward and backward.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict

import numpy as np

from ..models import MODELS
from ..run.loop import chosen_config, scene_bounds
from ..run.step import TrainConfig, Trainer
from ..stages.encoding_hash import HashEncoding
from ..stages.mlp import MLP


COMPILE_STEPS = 3


@dataclasses.dataclass
class StepPlan:
    """How many steps settle each model and how many are recorded."""

    warmup: int  # unrecorded steps first: a model with an occupancy grid settles it and
    # adapts its rays per step; one without needs only COMPILE_STEPS (its first launches compile)
    steps: int  # recorded steps
    model_overrides: dict = dataclasses.field(default_factory=dict)  # name -> model config
    models: tuple = tuple(MODELS)  # the models broken down


def _parts(field, kind) -> list:
    """The field's parts of a class (its MLPs, its hash encodings)."""
    return [part for part in vars(field).values() if isinstance(part, kind)]


def forward_flops(networks) -> float:
    """Flops of one sample through the forward of ``networks`` (MLPs)."""
    return sum(2.0 * (i + s) * o for net in networks for i, s, o in net.config.layer_sizes())


def work_per_sample(field, itemsize: int) -> dict:
    """stage -> (metric, work of one network sample through forward and
    backward, work of one sample through the density pass of a cut:
    the hash encoding and ``field.DENSITY_NETWORKS`` forward): mlp flops,
    encoding_hash bytes of table values moved."""
    work = {}
    networks = _parts(field, MLP)
    if networks:
        density = [getattr(field, name) for name in field.DENSITY_NETWORKS]
        work["mlp"] = ("gflops", 3.0 * forward_flops(networks), forward_flops(density))
    encodings = _parts(field, HashEncoding)
    if encodings:
        values = sum(e.config.n_levels * 8 * e.config.n_features for e in encodings)
        work["encoding_hash"] = ("gbps", 2.0 * values * itemsize, values * itemsize)
    return work


def stage_of(kernel: str, kernel_files: dict) -> str:
    """The stage (kernel file without .cl) a kernel name belongs to."""
    return kernel_files.get(kernel, "?").removesuffix(".cl")


def break_down(rt, dataset, model: str, plan: StepPlan, ceilings) -> dict:
    """One model's step by stage on ``rt`` (a ProfiledRuntime); see the module."""
    given = plan.model_overrides.get(model)
    overrides = {"model_config": given} if given else {}
    config = chosen_config(TrainConfig.for_model(model, **overrides), overrides, dataset,
                           rt.device)
    trainer = Trainer(rt, dataset.train, scene_bounds(dataset, config), dataset.background,
                      config)
    warmup = plan.warmup if trainer.grid is not None else min(plan.warmup, COMPILE_STEPS)
    for _ in range(warmup):
        trainer.step()
    rt.finish()
    samples_before, slots_before, marched_before, evaluated_before, cuts_before = (
        trainer.samples_seen, trainer.network_slots, trainer.samples_marched,
        trainer.samples_evaluated, trainer.cuts)
    start = time.perf_counter()
    with rt.recording() as events:
        for _ in range(plan.steps):
            trainer.step()
        rt.finish()
    wall = time.perf_counter() - start
    samples = (trainer.samples_seen - samples_before) / plan.steps
    slots = (trainer.network_slots - slots_before) / plan.steps  # the launches' sizes
    marched = (trainer.samples_marched - marched_before) / plan.steps  # of the cut steps
    evaluated = (trainer.samples_evaluated - evaluated_before) / plan.steps  # by their density
    cut_steps = trainer.cuts - cuts_before
    seconds: dict[str, float] = defaultdict(float)
    launches: dict[str, int] = defaultdict(int)
    kernels: dict[str, dict] = defaultdict(lambda: defaultdict(float))  # stage -> kernel -> s
    for event, kernel in zip(events, events.kernels):
        stage = stage_of(kernel, rt.kernel_files)
        kernel_seconds = (event.profile.end - event.profile.start) * 1e-9 / plan.steps
        seconds[stage] += kernel_seconds
        launches[stage] += 1
        kernels[stage][kernel] += kernel_seconds
    kernel_s, wall_s = sum(seconds.values()), wall / plan.steps
    work = work_per_sample(trainer.field, np.dtype(config.dtype).itemsize)
    ceiling = {"gflops": ceilings.peak_gflops.get(config.dtype), "gbps": ceilings.copy_gbps}
    stages = []
    for stage in sorted(seconds, key=seconds.get, reverse=True):
        entry = {"stage": stage, "ms": 1e3 * seconds[stage], "share": seconds[stage] / wall_s,
                 "launches": launches[stage] / plan.steps,
                 "kernels": {name: 1e3 * t for name, t in sorted(kernels[stage].items(),
                                                                 key=lambda kv: -kv[1])}}
        if stage in work:
            metric, per_sample, per_marched = work[stage]
            # a cut step's network pass runs over its samples, not the padding
            # slots after them (kernels/common.h, "Bounded kernels")
            rate = (per_sample * samples + per_marched * evaluated) / seconds[stage] * 1e-9
            entry.update(metric=metric, rate=rate,
                         fraction_of_ceiling=rate / ceiling[metric] if ceiling[metric] else None)
        stages.append(entry)
    return {"model": model, "dataset": dataset.name, "height": dataset.height,
            "width": dataset.width, "dtype": config.dtype, "warmup_steps": warmup,
            "steps": plan.steps, "rays_per_step": trainer.batch_rays,
            "samples_per_step": samples, "slots_per_step": slots, "marched_per_step": marched,
            "evaluated_per_step": evaluated,
            "cut_steps": cut_steps,
            "samples_per_s": samples / wall_s,
            "wall_ms": 1e3 * wall_s, "kernel_ms": 1e3 * kernel_s,
            "idle_ms": 1e3 * (wall_s - kernel_s), "stages": stages}


def step_entries(rt, dataset, plan: StepPlan, ceilings, log=lambda message: None) -> list:
    """The ``step`` section: every planned model broken down."""
    entries = []
    for model in plan.models:
        log(f"step of {model} on {dataset.name} {dataset.height}x{dataset.width}: "
            f"up to {plan.warmup} steps, then {plan.steps} recorded")
        entries.append(break_down(rt, dataset, model, plan, ceilings))
    return entries

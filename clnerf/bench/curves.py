"""Training: held-out PSNR against training wall time, OpenCL and torch.

Each clnerf model (``clnerf.models.MODELS``) is trained on the device with
:class:`clnerf.run.step.Trainer`, and, where :mod:`clnerf.bench.torch_models`
has one, its torch version with the same recipe on the same data, in the
same run, for the same wall time. Only the steps count as training time
(each step waits for its result, torch's and clnerf's alike; ``clnerf
train`` waits only when it logs, so it runs a little faster); held-out PSNR is
measured at 0 s and on a geometric schedule of training seconds, and at the
end, by rendering the first ``eval_views`` held-out views with midpoint
samples.

Every model trains with its own settings (``TrainConfig.for_model``) and
the torch version with the same ones. A backend offers ``backend`` (its
name), ``steps``, ``samples`` (network samples trained so far), ``step()``
(one training step, finished when it returns) and ``render(pose,
intrinsics, height, width) -> float [H, W, 3]``.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..metrics import psnr
from ..models import MODELS
from ..models.renderer import render_image
from ..run.loop import scene_bounds
from ..run.step import TrainConfig, Trainer, view_renderer
from .profiling import fastest_torch_threads, time_host

EVAL_CHUNK = 4096  # rays per evaluation batch
EVAL_GROWTH = 2.0  # each evaluation after this factor more training time


@dataclasses.dataclass
class TrainingPlan:
    """What every backend trains, and for how long."""

    seconds: float  # training wall time per model and backend
    min_steps: int  # steps every backend takes, however long they take (a slow machine)
    first_eval_s: float  # training seconds of the first evaluation after 0 s
    eval_views: int | None  # held-out views rendered per evaluation (None: all)
    train_overrides: dict  # TrainConfig fields set for every model (over its own settings)
    model_overrides: dict  # model name -> overrides of that model's default config


class OpenCLBackend:
    """A clnerf model trained by the kernels; held-out views are rendered as
    ``clnerf train`` renders them (through its occupancy grid, if any)."""

    backend = "opencl"

    def __init__(self, rt, dataset, config: TrainConfig):
        bounds = scene_bounds(dataset, config)
        self.trainer = Trainer(rt, dataset.train, bounds, dataset.background, config)
        self.renderer = view_renderer(rt, self.trainer.field, bounds, config, self.trainer.grid)
        self.background = dataset.background

    @property
    def steps(self) -> int:
        return self.trainer.step_count

    @property
    def samples(self) -> int:
        """Network samples of all steps so far (:attr:`Trainer.samples_seen`:
        exact here, each step having been waited for)."""
        return self.trainer.samples_seen

    def step(self, progress: float | None = None):
        """One step, waited for; ``progress`` as :meth:`Trainer.step` takes it
        (the share of a budget spent; None: the schedule of decay_steps)."""
        self.trainer.step(progress)
        loss, _ = self.trainer.last_loss()  # waits for the step
        if not np.isfinite(loss):
            raise FloatingPointError(f"opencl training loss became {loss} at step {self.steps}")

    def render(self, pose, intrinsics, height, width) -> np.ndarray:
        return render_image(self.renderer, pose, intrinsics, height, width, self.background,
                            EVAL_CHUNK)["color"]


def eval_view_count(test, eval_views: int | None) -> int:
    """Held-out views an evaluation renders: the first eval_views (None: all)."""
    return test.num_views if eval_views is None else min(eval_views, test.num_views)


def held_out_psnr(backend, test, eval_views: int | None) -> float:
    """Mean PSNR over the first eval_views held-out views."""
    views = range(eval_view_count(test, eval_views))
    return float(np.mean([psnr(backend.render(test.poses[v], test.intrinsics[v], test.height,
                                              test.width), test.images[v]) for v in views]))


def train_curve(backend, test, plan: TrainingPlan) -> tuple[list[dict], float]:
    """Train for plan.seconds and at least plan.min_steps steps; returns the
    PSNR curve and the training seconds. The curve has a point at 0 s, after
    the first step, on the geometric schedule and at the end: at least three
    points whenever min_steps >= 2, however slow the machine."""
    seconds, next_eval = 0.0, plan.first_eval_s

    def point():
        return {"seconds": seconds, "step": backend.steps,
                "psnr": held_out_psnr(backend, test, plan.eval_views)}

    def done():
        return seconds >= plan.seconds and backend.steps >= plan.min_steps

    curve = [point()]
    while not done():
        start = time.perf_counter()
        backend.step()
        seconds += time.perf_counter() - start
        if backend.steps == 1 or seconds >= next_eval or done():
            curve.append(point())
            while next_eval <= seconds:
                next_eval *= EVAL_GROWTH
    return curve, seconds


def training_entry(model: str, backend, dataset, config: TrainConfig, model_config,
                   plan: TrainingPlan) -> dict:
    curve, seconds = train_curve(backend, dataset.test, plan)
    return {"model": model, "backend": backend.backend, "dataset": dataset.name,
            "resolution": [dataset.height, dataset.width],
            "train_views": dataset.train.num_views,
            "eval_views": eval_view_count(dataset.test, plan.eval_views),
            "train_config": dataclasses.asdict(config),
            "model_config": dataclasses.asdict(model_config),
            "steps": backend.steps, "seconds": seconds,
            "samples_per_s": backend.samples / max(seconds, 1e-9),
            "final_psnr": curve[-1]["psnr"], "curve": curve}


def training_comparison(rt, dataset, plan: TrainingPlan, with_torch: bool,
                        notes: list[str]) -> list[dict]:
    """A ``training`` report entry per model and backend (see the module doc);
    without torch, the OpenCL ones only."""
    entries = []
    for model in sorted(MODELS):
        model_config = MODELS[model].config(**plan.model_overrides.get(model, {}))
        config = TrainConfig.for_model(model, model_config=dataclasses.asdict(model_config),
                                       **plan.train_overrides)
        entries.append(training_entry(model, OpenCLBackend(rt, dataset, config), dataset,
                                      config, model_config, plan))
        if not with_torch:
            continue
        from .torch_models import TORCH_MODELS, TorchBackend  # imports torch

        if model not in TORCH_MODELS:
            notes.append(f"training: no torch version of model {model!r} in "
                         "clnerf.bench.torch_models; its torch curve is missing")
            continue
        threads = torch_training_threads(TorchBackend, TORCH_MODELS[model], dataset, config,
                                         model_config)
        torch_backend = TorchBackend(TORCH_MODELS[model], dataset, config, model_config)
        entry = training_entry(model, torch_backend, dataset, config, model_config, plan)
        entries.append({**entry, "torch_threads": threads})
    return entries


def torch_training_threads(backend_cls, *args) -> int:
    """torch's faster thread count for training steps, measured on a
    throwaway backend (one warm-up and three timed steps per count)."""
    probe = backend_cls(*args)
    threads, _ = fastest_torch_threads(lambda: time_host(probe.step, 1, 3))
    return threads

"""One training step of a radiance field, entirely on the device.

    pick random pixels of all training images -> their target colours
    -> rays -> render (clip, sample, [cut behind the opaque fronts,] field, composite)
    [-> each ray's image's colour transform (appearance on)] -> colour loss
    -> backward through [the colour transform,] compositing and the field -> Adam

The host enqueues kernels only; it reads the loss back when it logs. The
reads of a step, the number of samples its rays were marched to (which
sizes the network's launches) and, with ``cut_transmittance``, the number
the step before's cut kept (which sizes this step's cut), were enqueued
during the step before, ahead of that step's network work
(:meth:`Trainer.step`): waiting for them never empties the queue.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import DataError
from ..models import MODELS
from ..models.renderer import Renderer, SceneBounds
from ..stages.adam import Adam, ExponentialDecay
from ..stages.appearance import Appearance, identity_transforms
from ..stages.loss import ColourLoss
from ..stages.rays import Rays
from .checkpoint import restore_appearance, restore_grid, restore_parameters

SWITCH_CHOICES = ("auto", "on", "off")  # of appearance and random_background
DECAY_CHOICES = ("budget", "steps")  # what the learning rate decays over


@dataclass
class TrainConfig:
    """Everything that decides a training run (JSON-able).

    ``TrainConfig.for_model(name)`` starts from the settings that model trains
    best with; the plain defaults below are those of the tiny model.
    """

    model: str = "tiny"  # a name in clnerf.models.MODELS
    model_config: dict = field(default_factory=dict)  # overrides of the model's defaults
    batch_rays: int = 1024  # rays per step (the first step's, with target_samples)
    n_samples: int = 64  # stratified samples per ray in the box (without a grid)
    loss: str = "mse"  # colour loss: mse or huber
    lr: float = 5e-3  # initial Adam learning rate
    lr_final: float = 5e-4  # learning rate reached at the end of the decay, held after
    # the exponential decay from lr to lr_final runs over: "budget", the run's
    # (clnerf.run.loop.Run: its minutes or steps, whichever ends first) but
    # over at least decay_steps steps, or "steps", decay_steps steps
    decay: str = "budget"
    decay_steps: int = 3000  # the shortest decay (steps)
    warmup_steps: int = 0  # linear learning-rate warm-up
    adam_eps: float = 1e-8  # Adam's epsilon
    adam_beta2: float = 0.999  # Adam's second-moment decay
    grid_resolution: int = 0  # occupancy grid cells per axis; 0: no grid, stratified samples
    grid_update_every: int = 16  # steps between occupancy grid updates
    march_steps_per_diagonal: int = 512  # march step = box diagonal / this (with a grid)
    scene: str = "auto"  # bounded, unbounded (contracted beyond the box) or auto: from the data
    # per-image colour transforms (clnerf.stages.appearance): on, off, or auto:
    # on where the data's exposure may vary, else off (resolved_auto)
    appearance: str = "auto"
    # each training ray's pixel composited onto a random colour of its own
    # (images with alpha), and rendered onto the same: on, off, or auto: on
    # where the training images have transparent pixels, else off (resolved_auto)
    random_background: str = "auto"
    # weight of mip-NeRF 360's distortion loss (clnerf.stages.composite); 0: none
    distortion: float = 0.0
    # with a grid: train only the samples in front of the point where a ray's
    # transmittance falls below this (Renderer.cut_behind); 0: every marched sample
    cut_transmittance: float = 0.0
    target_samples: int = 0  # adapt rays per step to about this many samples; 0: fixed
    max_batch_rays: int = 1 << 15  # upper bound of the adapted rays per step
    seed: int = 0  # parameter initialisation and ray/sample draws
    dtype: str = "float32"  # float32 for speed; float64 for checking

    @classmethod
    def for_model(cls, model: str, **overrides) -> "TrainConfig":
        if model not in MODELS:
            raise ValueError(f"unknown model {model!r}: choose from {sorted(MODELS)}")
        return cls(model=model, **{**MODELS[model].training, **overrides})


class Trainer:
    """Holds the device copy of the training split, the model and its optimizer.

    With ``config.appearance`` "on", each training image also has a colour
    transform (:mod:`clnerf.stages.appearance`), trained by the same Adam
    after the field's parameters. With ``config.random_background`` "on",
    each training ray sees its pixel in front of a random colour and is
    rendered onto the same (:meth:`Rays.gather_rgb_on_random_background`).
    "auto" must have been resolved from the data first
    (:func:`resolved_auto`, as a Run does): a Trainer trains without
    transforms and on the data's background unless told "on".

    Args:
        rt: the runtime.
        train: a :class:`clnerf.data.Split` (images, poses, intrinsics, lens).
        bounds: the scene box and ray range.
        background: the colour the images were composited onto, float [3].
        config: a :class:`TrainConfig`.
    """

    def __init__(self, rt, train, bounds: SceneBounds, background, config: TrainConfig):
        if config.model not in MODELS:
            raise ValueError(f"unknown model {config.model!r}: choose from {sorted(MODELS)}")
        self.rt, self.config = rt, config
        self.dtype = dtype = np.dtype(config.dtype)
        spec = MODELS[config.model]
        self.model_config = spec.config(**config.model_config)
        self.field = spec.field(rt, dtype, self.model_config, seed=config.seed)
        self.grid = make_grid(rt, dtype, bounds, config)
        self.renderer = Renderer(rt, dtype, self.field, bounds, config.n_samples, self.grid,
                                 distortion=config.distortion)
        self.loss_stage = ColourLoss(rt, dtype, config.loss)
        self.n_images, self.height, self.width = train.images.shape[:3]
        # transforms, dtransforms: real [N, 12] (clnerf.stages.appearance), or None
        self.transforms = self.dtransforms = None
        if config.appearance == "on":
            self.appearance = Appearance(rt, dtype)
            self.transforms = rt.to_device(identity_transforms(self.n_images, dtype))
            self.dtransforms = rt.zeros(self.transforms.shape, dtype)
        self.optimizer = Adam(self.parameters(), rt, betas=(0.9, config.adam_beta2),
                              eps=config.adam_eps)
        self.schedule = ExponentialDecay(config.lr, config.lr_final, config.decay_steps,
                                         config.warmup_steps)
        self.lr = config.lr  # the learning rate of the last step
        # images: real [N, H, W, 3]; poses: real [N, 4, 4]; intrinsics: real [N, 4]
        self.images = rt.to_device(train.images.astype(dtype))
        self.poses = rt.to_device(train.poses.astype(dtype))
        self.intrinsics = rt.to_device(train.intrinsics.astype(dtype))
        # distortion: real [N, C], the lens coefficients (None for a pinhole)
        self.camera_rays = Rays(rt, dtype, lens=train.lens)
        self.distortion = (None if train.distortion is None
                           else rt.to_device(train.distortion.astype(dtype)))
        self.background = rt.to_device(np.asarray(background, dtype))
        # alpha: real [N, H, W], the coverage of the training pixels (random backgrounds)
        self.alpha = None
        if config.random_background == "on":
            if train.alpha is None:
                raise ValueError("random_background 'on' needs training images with alpha")
            self.alpha = rt.to_device(train.alpha.astype(dtype))
        self.step_count = 0
        self._samples_counted = 0  # network samples of the steps counted (samples_seen)
        self._uncounted = []  # the RayBatch and slots of cut steps not counted yet
        self.network_slots = 0  # slots the network passes were launched for (with padding)
        self.samples_marched = 0  # marched samples of all cut steps (the density pass)
        self._evaluated = 0  # of those, the ones the density passes counted so far evaluated
        self.samples_per_ray = float(config.n_samples)  # running mean, for the batch size
        self.kept_share = 1.0  # of the marched samples, by the last cut (1: none yet)
        self.cuts = 0  # steps whose batch was cut
        self.cut_overflows = 0  # cuts whose kept samples did not all fit their slots
        self._loss = rt.zeros(2, dtype)  # real [2] (loss, mse)
        self.batch_rays = config.batch_rays  # rays of the next step
        self._slots = [None, None]  # the StepBuffers of even and odd steps
        self._next = self._current = None  # the marched StepBatch of the next step, this one's

    def parameters(self) -> list:
        """(param, grad) pairs in the optimizer's order: the field's, then
        the colour transforms (appearance on)."""
        own = [] if self.transforms is None else [(self.transforms, self.dtransforms)]
        return self.field.parameters() + own

    def _start_batch(self, step: int) -> "StepBatch":
        """Pick the pixels of training step ``step``, gather their colours,
        make their rays and march them (:meth:`Renderer.march`) into the
        buffers of slot step % 2; returns at once."""
        cfg, slot = self.config, step % 2
        buffers = self._slots[slot]
        if buffers is None or buffers.batch_rays != self.batch_rays:
            buffers = self._slots[slot] = StepBuffers(self.rt, self.dtype, self.batch_rays,
                                                      self.transforms is not None,
                                                      self.alpha is not None)
        image_index, pixel_index = self.renderer.rays.pick_pixels(
            self.batch_rays, self.n_images, self.height * self.width, cfg.seed, step,
            out=buffers.picks)
        if self.alpha is None:
            target = self.renderer.rays.gather_rgb(self.images, image_index, pixel_index,
                                                   out=buffers.target)
            background = self.background
        else:
            target, background = self.renderer.rays.gather_rgb_on_random_background(
                self.images, self.alpha, self.background, image_index, pixel_index, cfg.seed,
                step, out=(buffers.target, buffers.background))
        origins, directions = self.camera_rays.from_pixels(
            image_index, pixel_index, self.poses, self.intrinsics, self.width,
            distortion=self.distortion, out=buffers.rays)
        rays = self.renderer.march(origins, directions, cfg.seed, step, jitter=True, slot=slot)
        return StepBatch(image_index, target, rays, background, buffers)

    def step(self, progress: float | None = None):
        """Enqueue one training step, its learning rate decayed by
        ``progress``, the share of the run's budget already spent (with decay
        "budget", no faster than over decay_steps; None: over decay_steps).
        It waits only for the sample total of its own rays, marched and sent
        on its way during the step before (the first step of a Trainer
        marches its own), and, cutting its batch behind the rays' opaque
        fronts (``cut_transmittance``), for the number the step before's cut
        kept (which sizes this one's: :meth:`_cut`); then it marches the next
        step's rays ahead of its own network work: the queue it leaves holds
        a whole step. The occupancy grid's update at step s serves the
        marches of steps s + 1 on."""
        cfg = self.config
        if self._next is None:
            self._next = self._start_batch(self.step_count)
        previous, batch = self._current, self._next
        self._current = batch
        n = self.renderer.evaluated_slots(batch.rays)
        if self.grid is not None and self.step_count % cfg.grid_update_every == 0:
            self.grid.update(self.field)
        if self.grid is not None and cfg.cut_transmittance:
            self._learn_kept_share(previous)
            if self.kept_share <= CUT_PAYS or self.step_count % CUT_RECHECK == 0:
                n = self._cut(batch.rays)
        if self.grid is not None and cfg.target_samples:
            self.batch_rays, self.samples_per_ray = adapted_batch_rays(
                cfg, batch.buffers.batch_rays, self.samples_per_ray, n)
        self._next = self._start_batch(self.step_count + 1)
        color, _, _ = self.renderer.render(batch.rays, batch.background)
        shown, b = color, batch.buffers
        if self.transforms is not None:
            shown = self.appearance.forward(self.transforms, color, batch.image_index,
                                            out=b.shown)
        _, dcolor = self.loss_stage.forward(shown, batch.target, b.dcolor, self._loss)
        if self.transforms is not None:
            dcolor = self.appearance.backward(self.transforms, color, batch.image_index, dcolor,
                                              self.dtransforms, dcolor=b.drendered)
        self.renderer.backward(dcolor)
        self._count_samples(batch.rays, n)
        self.network_slots += n
        # skipped on the device if the loss is not finite (see diagnose)
        self.lr = self.schedule(self.step_count, progress if cfg.decay == "budget" else None)
        self.optimizer.step(self.lr, guard=self._loss)
        self.rt.flush()
        self.step_count += 1

    @property
    def samples_seen(self) -> int:
        """Network samples trained so far (forward, backward and Adam): every
        marched sample of an uncut step, the kept ones of a cut step, not the
        padding slots its network launches are sized for (CUT_ROOM; the
        kernels stop at the kept ones, kernels/common.h). A cut's
        kept count is a device count: it is added once its copy to the host
        has arrived, never waited for, so until the queue reaches the last
        cut this lags by that step's samples (:meth:`last_loss` waits for the
        queue)."""
        self._count_arrived()
        return self._samples_counted

    def _count_samples(self, rays, slots: int):
        """Count a step's network samples: the marched ones of ``rays`` (known
        to the host already) if uncut, else its kept count, once it arrives."""
        if rays.kept is not None:
            self._uncounted.append((rays, slots))
        else:
            marched = rays.marched_samples
            self._samples_counted += slots if marched is None else marched
        self._count_arrived()

    @property
    def samples_evaluated(self) -> int:
        """Samples the cut steps' density passes evaluated (of their marched
        ones: the rounds leave out most of those behind the opaque fronts,
        clnerf.stages.sampling.CutRounds); a device count, lagging as
        :attr:`samples_seen` does."""
        self._count_arrived()
        return self._evaluated

    def _count_arrived(self):
        """Add the kept and evaluated counts of the cuts whose copies have
        reached the host (in step order)."""
        while self._uncounted:
            rays, slots = self._uncounted[0]
            kept, evaluated = rays.kept.arrived(), rays.evaluated.arrived()
            if kept is None or evaluated is None:
                return
            self._samples_counted += min(int(kept[0]), slots)
            self._evaluated += int(evaluated.sum())
            self._uncounted.pop(0)

    def _learn_kept_share(self, previous):
        """The share of its marched samples the cut of the step before
        (``previous``, a StepBatch or None) kept, if it was cut: read a step
        late (it was sent before that step's network work). A cut that
        overflowed its slots (its last rays lost samples) is counted in
        ``cut_overflows``."""
        if previous is not None and previous.rays.kept is not None:
            kept = int(previous.rays.kept.result()[0])
            self.cut_overflows += kept > previous.rays.slots
            self.kept_share = kept_share(kept, previous.rays.marched)

    def _cut(self, rays) -> int:
        """Cut the marched ``rays`` behind their opaque fronts
        (:meth:`Renderer.cut_behind`) into CUT_ROOM times the slots the last
        kept share asks for; returns the slots the network runs over. A
        scene that keeps more than CUT_PAYS of its samples (a fog the grid
        cannot prune, as in fern) is cut only every CUT_RECHECK steps, to
        see whether that changed: there the density pass costs more than it
        saves."""
        self.cuts += 1
        marched = self.renderer.evaluated_slots(rays)
        self.samples_marched += marched
        self.renderer.cut_behind(rays, self.config.cut_transmittance,
                                 math.ceil(CUT_ROOM * self.kept_share * marched))
        return rays.slots

    def progress(self) -> dict:
        """What resuming needs beyond the arrays (JSON-able): the step (which
        also keys every random draw), the adapted rays per step, the running
        mean of samples per ray that adapts them, and the share of the
        marched samples the last cut kept (which sizes the next one)."""
        return {"step": self.step_count, "batch_rays": self.batch_rays,
                "samples_per_ray": self.samples_per_ray, "kept_share": self._next_kept_share()}

    def _next_kept_share(self) -> float:
        """The kept share the next step's cut is sized by: that of this
        step's cut (waits for its count), else the last one known."""
        rays = None if self._current is None else self._current.rays
        if rays is None or rays.kept is None:
            return self.kept_share
        return kept_share(int(rays.kept.result()[0]), rays.marched)

    def state_arrays(self) -> dict:
        """Host copies of the parameters, Adam's state, the occupancy grid's
        and the colour transforms (None without them), as
        :func:`save_checkpoint` takes them."""
        return {"params": [p.get() for p, _ in self.field.parameters()],
                "adam_state": self.optimizer.state_dict(),
                "grid_state": None if self.grid is None else self.grid.state(),
                "transforms": None if self.transforms is None else self.transforms.get()}

    def restore(self, checkpoint: dict):
        """Continue from a checkpoint (:func:`clnerf.run.saved.read_run_checkpoint`)
        exactly where it was taken: the next step is the one the run would
        have taken next."""
        source, run = checkpoint["path"], checkpoint["run"]
        restore_parameters(self.field, checkpoint["params"], source)
        restore_appearance(self.transforms, checkpoint["transforms"], source)
        try:
            self.optimizer.load_state_dict(checkpoint["adam"])
        except ValueError as exc:
            raise DataError(f"{source}: optimizer state does not fit: {exc}") from None
        restore_grid(self.grid, checkpoint["grid"], source)
        self.step_count = int(run["step"])
        self.samples_per_ray = float(run["samples_per_ray"])
        self.kept_share = float(run["kept_share"])
        self.batch_rays = int(run["batch_rays"])
        self._next = None  # marched from the restored grid at the next step

    def diagnose(self) -> str:
        """Name the first stage of the last step whose output is not finite.

        Reads back (waits for the queue) the buffers the step left behind, in
        the order the step made them: parameters (as before the step: Adam
        skips a step whose loss is not finite), sample positions, field
        density and colour, rendered colour, loss, parameter gradients.
        """
        params = self.parameters()
        checks = [(f"parameter {k} (before the step)", p) for k, (p, _) in enumerate(params)]
        checks += self.renderer.stage_outputs()
        if self.transforms is not None:
            checks.append(("transformed colour (appearance)", self._current.buffers.shown))
        checks.append(("loss", self._loss))
        checks += [(f"gradient of parameter {k} (backward)", g) for k, (_, g) in enumerate(params)]
        for name, buffer in checks:
            values = buffer.get()
            if not np.isfinite(values).all():
                bad = int(np.size(values) - np.isfinite(values).sum())
                return f"{name}: {bad} of {np.size(values)} values are not finite"
        return "every buffer of the step is finite"

    def last_loss(self) -> tuple[float, float]:
        """(loss, mse) of the last step (waits for the queue)."""
        loss, mse = self._loss.get()
        return float(loss), float(mse)


class StepBuffers:
    """The per-step device buffers of a batch of B rays: picks int32 [B] x2;
    target, origins, directions, dcolor real [B, 3] (with appearance, also
    the transformed colours and the gradient of the rendered ones; with
    random backgrounds, the rays' backgrounds)."""

    def __init__(self, rt, dtype, batch_rays: int, appearance: bool, random_background: bool):
        b, self.batch_rays = batch_rays, batch_rays
        self.picks = (rt.empty(b, np.int32), rt.empty(b, np.int32))
        self.target = rt.empty((b, 3), dtype)
        self.rays = (rt.empty((b, 3), dtype), rt.empty((b, 3), dtype))
        self.dcolor = rt.empty((b, 3), dtype)
        if appearance:
            self.shown, self.drendered = rt.empty((b, 3), dtype), rt.empty((b, 3), dtype)
        if random_background:
            self.background = rt.empty((b, 3), dtype)


@dataclass
class StepBatch:
    """A training step's rays, marched ahead (:meth:`Trainer._start_batch`)."""

    image_index: object  # int32 [B], the image of each ray
    target: object  # real [B, 3], the pixels' colours
    rays: object  # the renderer's RayBatch
    background: object  # real [3] (shared) or [B, 3] (per ray), behind the pixels
    buffers: StepBuffers


def kept_share(kept: int, marched: int) -> float:
    """The share of ``marched`` samples a cut kept, in (0, 1]."""
    return min(1.0, max(kept, 1) / max(marched, 1))


def adapted_batch_rays(config: TrainConfig, batch_rays: int, samples_per_ray: float,
                       n_evaluated: int) -> tuple[int, float]:
    """(rays of the next step, running mean of samples per ray) after a step
    of batch_rays rays that evaluated n_evaluated samples: the mean moves
    ``m <- 0.9 m + 0.1 n_evaluated / batch_rays``, and the rays become
    ``target_samples / m`` in multiples of 64 (within [256,
    max_batch_rays]) once that differs from batch_rays by more than 10%.
    Multiples of 256 were too coarse where rays take ~200 samples each: on
    fern early in training 320 rays were wanted and 256 taken."""
    samples_per_ray = 0.9 * samples_per_ray + 0.1 * n_evaluated / batch_rays
    wanted = config.target_samples / max(samples_per_ray, 1e-3)
    b = int(np.clip(round(wanted / 64) * 64, 256, config.max_batch_rays))
    return (b if abs(b - batch_rays) > 0.1 * batch_rays else batch_rays), samples_per_ray


def resolved_auto(config: TrainConfig, dataset) -> TrainConfig:
    """``config`` with its "auto" choices decided by the data: appearance
    "on" for photos whose exposure and white balance may drift from shot to
    shot (:attr:`clnerf.data.Dataset.exposure_varies`: COLMAP models,
    instant-ngp / nerfstudio photos without alpha), "off" for renders and
    LLFF captures; random_background "on" where the training images have
    transparent pixels (renders of an object), "off" for photos."""
    decided = {}
    if config.appearance == "auto":
        decided["appearance"] = "on" if dataset.exposure_varies else "off"
    if config.random_background == "auto":
        alpha = dataset.train.alpha
        decided["random_background"] = "on" if alpha is not None and (alpha < 1).any() else "off"
    return dataclasses.replace(config, **decided)


RENDER_TRANSMITTANCE_STOP = 1e-4  # early ray termination when rendering views
# slots of a training cut over those the last cut's kept share asks for (the
# share moves from step to step; a cut that overflows drops its last rays'
# samples). Lego 800x800, 1058 cuts in 1500 steps: the kept samples over the
# share times the marched ones had median 1.00, 99th percentile 1.06, most 1.106
CUT_ROOM = 1.12
# the largest kept share at which cutting pays: the density pass over a marched
# sample costs ~15% of a network sample's forward and backward (fern, which keeps
# nearly all, ran 15% fewer steps cutting every step), and the network runs over
# CUT_ROOM times the kept samples, so a cut pays below (1 - 0.15) / 1.12 = 0.76;
# 0.65 (measured with 25% room) leaves a margin for that estimate
CUT_PAYS = 0.65
CUT_RECHECK = 64  # steps between the cuts that re-measure a share above CUT_PAYS


def view_renderer(rt, field, bounds: SceneBounds, config: TrainConfig, grid,
                  transforms=None) -> Renderer:
    """A renderer for whole views through the field's occupancy grid (None
    for a model without one), with early ray termination (colour error below
    RENDER_TRANSMITTANCE_STOP); given the training images' colour
    ``transforms`` (real [N, 12], host), it renders with their mean
    (:meth:`Renderer.set_held_out_transform`)."""
    renderer = Renderer(rt, np.dtype(config.dtype), field, bounds, config.n_samples, grid,
                        transmittance_stop=RENDER_TRANSMITTANCE_STOP)
    if transforms is not None:
        renderer.set_held_out_transform(transforms)
    return renderer


def make_grid(rt, dtype, bounds: SceneBounds, config: TrainConfig):
    """The occupancy grid the config asks for, or None."""
    if not config.grid_resolution:
        return None
    from ..stages.occupancy import OccupancyGrid

    return OccupancyGrid(rt, dtype, bounds.aabb, config.grid_resolution,
                         step_size=march_step_size(bounds, config), seed=config.seed)


def march_step_size(bounds: SceneBounds, config: TrainConfig) -> float:
    """The march step through an occupancy grid: the box diagonal /
    march_steps_per_diagonal (world units)."""
    diagonal = float(np.linalg.norm(np.subtract(bounds.aabb[3:], bounds.aabb[:3])))
    return diagonal / config.march_steps_per_diagonal

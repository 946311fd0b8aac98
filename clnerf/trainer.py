"""One training step of a radiance field, entirely on the device.

    pick random pixels of all training images -> their target colours
    -> rays -> render (clip, sample, field, composite) -> colour loss
    -> backward through compositing and the field -> Adam

The host enqueues kernels only; it reads the loss back when it logs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from .adam import Adam, ExponentialDecay
from .loss import ColourLoss
from .models import MODELS
from .renderer import Renderer, SceneBounds


@dataclass
class TrainConfig:
    """Everything that decides a training run (JSON-able)."""

    model: str = "tiny"  # a name in clnerf.models.MODELS
    model_config: dict = field(default_factory=dict)  # overrides of the model's defaults
    batch_rays: int = 1024  # rays per step, drawn uniformly over all training pixels
    n_samples: int = 64  # stratified samples per ray inside the scene box
    loss: str = "mse"  # colour loss: mse or huber
    lr: float = 5e-3  # initial Adam learning rate
    lr_final: float = 5e-4  # learning rate reached at decay_steps, held after
    decay_steps: int = 3000  # length of the exponential learning-rate decay
    warmup_steps: int = 0  # linear learning-rate warm-up
    seed: int = 0  # parameter initialisation and ray/sample draws
    dtype: str = "float32"  # float32 for speed; float64 for checking


class Trainer:
    """Holds the device copy of the training split, the model and its optimizer.

    Args:
        rt: the runtime.
        train: a :class:`clnerf.data.Split` (images, poses, intrinsics).
        bounds: the scene box and ray range.
        background: the colour the images were composited onto, float [3].
        config: a :class:`TrainConfig`.
    """

    def __init__(self, rt, train, bounds: SceneBounds, background, config: TrainConfig):
        if config.model not in MODELS:
            raise ValueError(f"unknown model {config.model!r}: choose from {sorted(MODELS)}")
        self.rt, self.config = rt, config
        dtype = np.dtype(config.dtype)
        config_cls, field_cls = MODELS[config.model]
        self.model_config = config_cls(**config.model_config)
        self.field = field_cls(rt, dtype, self.model_config, seed=config.seed)
        self.renderer = Renderer(rt, dtype, self.field, bounds, config.n_samples)
        self.loss_stage = ColourLoss(rt, dtype, config.loss)
        self.optimizer = Adam(self.field.parameters(), rt)
        self.schedule = ExponentialDecay(config.lr, config.lr_final, config.decay_steps,
                                         config.warmup_steps)
        # images: real [N, H, W, 3]; poses: real [N, 4, 4]; intrinsics: real [N, 4]
        self.images = rt.to_device(train.images.astype(dtype))
        self.poses = rt.to_device(train.poses.astype(dtype))
        self.intrinsics = rt.to_device(train.intrinsics.astype(dtype))
        self.background = rt.to_device(np.asarray(background, dtype))
        self.n_images, self.height, self.width = train.images.shape[:3]
        self.step_count = 0
        # per-step buffers, allocated once: picks int32 [B] x2; target, origins,
        # directions, dcolor real [B, 3]; loss real [2] (loss, mse)
        b = config.batch_rays
        self._picks = (rt.empty(b, np.int32), rt.empty(b, np.int32))
        self._target = rt.empty((b, 3), dtype)
        self._rays = (rt.empty((b, 3), dtype), rt.empty((b, 3), dtype))
        self._dcolor = rt.empty((b, 3), dtype)
        self._loss = rt.zeros(2, dtype)

    def step(self):
        """Enqueue one training step (returns at once)."""
        cfg, rays = self.config, self.renderer.rays
        image_index, pixel_index = rays.pick_pixels(
            cfg.batch_rays, self.n_images, self.height * self.width, cfg.seed,
            self.step_count, out=self._picks)
        target = rays.gather_rgb(self.images, image_index, pixel_index, out=self._target)
        origins, directions = rays.from_pixels(image_index, pixel_index, self.poses,
                                               self.intrinsics, self.width, out=self._rays)
        color, _, _ = self.renderer.forward(origins, directions, self.background,
                                            cfg.seed, self.step_count, jitter=True)
        _, dcolor = self.loss_stage.forward(color, target, self._dcolor, self._loss)
        self.renderer.backward(dcolor)
        self.optimizer.step(self.schedule(self.step_count))
        self.step_count += 1

    def diagnose(self) -> str:
        """Name the first stage of the last step whose output is not finite.

        Reads back (waits for the queue) the buffers the step left behind, in
        the order the step made them: parameters, sample positions, field
        density and colour, rendered colour, loss, parameter gradients.
        """
        params = self.field.parameters()
        checks = [(f"parameter {k} (before the step)", p) for k, (p, _) in enumerate(params)]
        renderer = self.renderer
        sigma, rgb = renderer._saved[:2]
        checks += [("sample positions (sampling)", renderer._points[0]),
                   ("field density sigma", sigma), ("field colour rgb", rgb),
                   ("rendered colour (compositing)", renderer._outputs[0]),
                   ("loss", self._loss)]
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


def config_dict(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)

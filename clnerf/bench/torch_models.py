"""Torch versions of clnerf's models, for the training comparison.

Same architecture, initialisation distribution, renderer and training recipe
as the OpenCL model, written to be fast in plain torch (not a strawman):
every pixel's ray is computed once up front, a step draws a batch of them
and renders it as one [R, N] tensor batch (stratified samples with the same
jitter rule, the whole network on all samples at once, vectorised
compositing), then MSE, autograd and ``torch.optim.Adam(foreach=True)``
with the same learning-rate schedule.
"""

from __future__ import annotations

import numpy as np
import torch

from .. import reference
from ..adam import ExponentialDecay
from ..mlp import MLPConfig
from ..models.tiny import TinyConfig
from ..sampling import box_to_unit_cube
from ..trainer import TrainConfig
from ..training import scene_bounds
from .cases import composite_dense
from .curves import EVAL_CHUNK


class TorchTiny(torch.nn.Module):
    """clnerf's "tiny" model: frequency encoding -> ReLU MLP (optional skip)
    -> trunc_exp density and sigmoid colour (no view dependence)."""

    def __init__(self, config: TinyConfig):
        super().__init__()
        self.config = config
        n_in = 3 * (1 + 2 * config.pos_freqs)
        mlp = MLPConfig(n_in, config.width, config.depth, 4, config.skip)
        # torch's Linear init is clnerf's: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        self.layers = torch.nn.ModuleList(torch.nn.Linear(i + s, o)
                                          for i, s, o in mlp.layer_sizes())
        self.density = reference.DENSITY_ACTIVATIONS[config.density]

    def forward(self, x):
        """x [..., 3] in [-1, 1]^3 -> (sigma [...], rgb [..., 3])."""
        encoded = reference.frequency_encode(x, self.config.pos_freqs)
        h = encoded
        for index, layer in enumerate(self.layers):
            if index == self.config.skip:
                h = torch.cat([h, encoded], -1)
            h = layer(h)
            if index < self.config.depth:
                h = torch.relu(h)
        return self.density(h[..., 0] + self.config.density_bias), torch.sigmoid(h[..., 1:])


TORCH_MODELS = {"tiny": TorchTiny}  # clnerf model name -> torch module class


class TorchRenderer:
    """Stratified-sample volume rendering of ray batches through a torch field."""

    def __init__(self, field, bounds, n_samples: int, background):
        self.field, self.bounds, self.n_samples = field, bounds, n_samples
        centre, scale = box_to_unit_cube(bounds.aabb)
        self.centre = torch.tensor(centre, dtype=torch.float32)
        self.scale = torch.tensor(scale, dtype=torch.float32)
        self.background = torch.as_tensor(np.asarray(background), dtype=torch.float32)

    def render(self, origins, directions, jitter: bool, generator=None):
        """Colours [R, 3] of rays [R, 3]: the edges of n strata of the clipped
        ray, inner edges jittered by U[-1/2, 1/2) strata in training (the
        rule of ``Sampler.stratified``), the field at interval midpoints."""
        b = self.bounds
        t_near, t_far = reference.clip_to_box(origins, directions, b.aabb, b.near, b.far)
        n = self.n_samples
        k = torch.arange(n + 1, dtype=torch.float32)
        if jitter:
            k = k + torch.rand(len(t_near), n + 1, generator=generator) - 0.5
        edges = t_near[:, None] + k * ((t_far - t_near) / n)[:, None]
        edges[:, 0], edges[:, -1] = t_near, t_far
        t_start, t_end = edges[:, :-1], edges[:, 1:]
        middle = 0.5 * (t_start + t_end)
        x = origins[:, None] + directions[:, None] * middle[..., None]
        sigma, rgb = self.field((x - self.centre) * self.scale)
        color, _, _ = composite_dense(sigma, rgb, t_start, t_end, self.background)
        return color


def pixel_rays(poses, intrinsics, height: int, width: int):
    """Origins and directions float32 [V H W, 3] of every pixel of V views
    (poses float [V, 4, 4], intrinsics float [V, 4]), view-major."""
    views = len(poses)
    image = torch.arange(views).repeat_interleave(height * width)
    pixel = torch.arange(height * width).repeat(views)
    with torch.no_grad():
        return reference.rays_from_pixels(
            image, pixel, torch.from_numpy(np.asarray(poses, np.float32)),
            torch.from_numpy(np.asarray(intrinsics, np.float32)), width)


class TorchBackend:
    """A torch model trained with clnerf's recipe (see clnerf.bench.curves)."""

    backend = "torch"

    def __init__(self, module_cls, dataset, config: TrainConfig, model_config):
        torch.manual_seed(config.seed)
        self.field = module_cls(model_config)
        self.renderer = TorchRenderer(self.field, scene_bounds(dataset), config.n_samples,
                                      dataset.background)
        if config.grid_resolution or config.target_samples:
            raise ValueError("the torch models sample every ray uniformly: no occupancy grid "
                             "or adaptive batch (grid_resolution = target_samples = 0)")
        self.config, self.steps, self.samples = config, 0, 0
        self.schedule = ExponentialDecay(config.lr, config.lr_final, config.decay_steps,
                                         config.warmup_steps)
        self.optimizer = torch.optim.Adam(self.field.parameters(), lr=config.lr,
                                          betas=(0.9, config.adam_beta2), eps=config.adam_eps,
                                          foreach=True)
        self.generator = torch.Generator().manual_seed(config.seed)
        train = dataset.train
        # every training pixel's ray once: origins, directions, targets [N H W, 3]
        self.origins, self.directions = pixel_rays(train.poses, train.intrinsics, train.height,
                                                   train.width)
        self.targets = torch.from_numpy(train.images.reshape(-1, 3))

    def step(self):
        batch = torch.randint(len(self.targets), (self.config.batch_rays,),
                              generator=self.generator)
        color = self.renderer.render(self.origins[batch], self.directions[batch], jitter=True,
                                     generator=self.generator)
        loss = torch.mean((color - self.targets[batch]) ** 2)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for group in self.optimizer.param_groups:
            group["lr"] = self.schedule(self.steps)
        self.optimizer.step()
        self.steps += 1
        self.samples += self.config.batch_rays * self.config.n_samples
        if not torch.isfinite(loss):
            raise FloatingPointError(f"torch training loss became {loss.item()} "
                                     f"at step {self.steps}")

    def render(self, pose, intrinsics, height: int, width: int) -> np.ndarray:
        """One view, float [H, W, 3], with midpoint samples."""
        origins, directions = pixel_rays([pose], [intrinsics], height, width)
        with torch.no_grad():
            color = torch.cat([self.renderer.render(origins[s:s + EVAL_CHUNK],
                                                    directions[s:s + EVAL_CHUNK], jitter=False)
                               for s in range(0, len(origins), EVAL_CHUNK)])
        return color.numpy().reshape(height, width, 3)

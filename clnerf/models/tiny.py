"""Model "tiny": the tiny-NeRF family built from the core kernels.

    sigma, rgb = head(MLP(frequency_encode(x)))

positions ``x`` mapped from the scene box to [-1, 1]^3, a ReLU MLP with an
optional skip connection that feeds the encoded input again into a later
layer, ``trunc_exp`` density and sigmoid colour. No view dependence: the
tiny-NeRF notebook has none and it halves nothing but quality on glossy
surfaces, which this model is too small to fit in minutes anyway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..stages.blocked import BLOCK, n_blocks
from ..stages.encoding_frequency import MAX_FREQS, FrequencyEncoding
from ..stages.field_head import DENSITY_DEFINES, RAW_FEATURES, FieldHead
from ..stages.mlp import MLP, MLPConfig
from .checks import refuse_invalid

# Training settings (clnerf.run.step.TrainConfig fields) this model learns
# fastest with on 100x100 lego on two cores (the README has the figures).
TINY_TRAINING = dict(batch_rays=1024, n_samples=64, lr=5e-3, lr_final=5e-4,
                     decay_steps=3000, grid_resolution=0)


@dataclass(frozen=True)
class TinyConfig:
    """Hyper-parameters of the tiny model (JSON-able)."""

    pos_freqs: int = 8  # L, octaves of the position encoding (the seed used 10)
    width: int = 128  # features of each hidden layer
    depth: int = 4  # hidden layers
    skip: int | None = None  # hidden layer whose input is [h, encoded x] again
    density: str = "trunc_exp"  # density activation: trunc_exp, softplus or relu
    density_bias: float = 0.0  # added to the raw density before the activation

    def __post_init__(self):
        """Refuse values the field cannot be built with (ValueError)."""
        refuse_invalid(self, (
            (0 <= self.pos_freqs <= MAX_FREQS, f"pos_freqs must be in [0, {MAX_FREQS}]"),
            (self.width >= 1, "width must be >= 1"),
            (self.depth >= 1, "depth must be >= 1"),
            (self.skip is None or 1 <= self.skip <= self.depth,
             "skip must be None or in [1, depth]"),
            (self.density in DENSITY_DEFINES, f"density must be one of {sorted(DENSITY_DEFINES)}"),
            (math.isfinite(self.density_bias), "density_bias must be finite"),
        ))


class TinyField:
    """Frequency encoding -> MLP -> (sigma, rgb), forward and backward."""

    DENSITY_NETWORKS = ("mlp",)  # the networks density() runs

    def __init__(self, rt, dtype, config: TinyConfig, seed: int = 0):
        self.config = config
        self.encoding = FrequencyEncoding(rt, dtype, config.pos_freqs, include_input=True)
        n_in = self.encoding.n_outputs(3)
        self.mlp = MLP(rt, dtype, MLPConfig(n_in, config.width, config.depth, RAW_FEATURES,
                                            skip=config.skip), seed)
        self.head = FieldHead(rt, dtype, config.density, config.density_bias)
        self.rt, self.dtype = self.mlp.rt, self.mlp.dtype
        self._capacity = -1

    def _grow(self, n: int):
        """Encoding, head and gradient buffers for at least n samples."""
        if n <= self._capacity:
            return
        nb = n_blocks(n)
        # encoded: real [NB, F, 16]; raw gradient: real [NB, 4, 16]
        self._encoded = self.rt.empty((nb, self.mlp.config.n_in, BLOCK), self.dtype)
        self._draw = self.rt.empty((nb, RAW_FEATURES, BLOCK), self.dtype)
        # sigma: real [S]; rgb: real [S, 3]
        self._sigma = self.rt.empty(n, self.dtype)
        self._rgb = self.rt.empty((n, 3), self.dtype)
        self._capacity = n

    def forward(self, positions, directions, n: int, kept=None):
        """Density and colour of n samples.

        Args:
            positions: real [NB, 3, 16] blocked, in [-1, 1]^3.
            directions: real [NB, 3, 16] blocked (unused by this model).
            kept: as for NGPField.forward; unused: the frequency encoding
                is recomputed from the positions (a few sines a sample).
        Returns:
            (sigma real [n], rgb real [n, 3]), owned by the field.
        """
        self._grow(n)
        nb = n_blocks(n)
        encoded = self.encoding.forward(positions, n, out=self._encoded[:nb])
        self._raw = self.mlp.forward(encoded, n)
        return self.head.forward(self._raw, n, self._sigma[:n], self._rgb[:n])

    def density(self, positions, n: int, limit=None, first: int = 0):
        """Density alone of n samples (the one network computes the colour
        too; only the density activation is applied). positions: real
        [NB, 3, 16] blocked, in [-1, 1]^3; limit: int32 [1] device bound on
        n, or None; first: unused (a forward encodes its positions again,
        see ``kept``). Returns sigma real [n], owned by the field
        (overwrites what the last forward saved for its backward)."""
        self._grow(n)
        encoded = self.encoding.forward(positions, n, out=self._encoded[:n_blocks(n)])
        raw = self.mlp.forward(encoded, n, limit=limit)
        return self.head.forward_density(raw, n, self._sigma[:n], limit=limit)

    def backward(self, dsigma, drgb, n: int):
        """Parameter gradients from dsigma real [n] and drgb real [n, 3] of
        the last forward (no gradient flows into the positions)."""
        draw = self.head.backward(self._raw, dsigma, drgb, self._draw[:n_blocks(n)])
        self.mlp.backward(draw, n, need_dx=False)

    def parameters(self):
        return self.mlp.parameters()

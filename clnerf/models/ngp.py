"""Model "ngp": the Instant-NGP field (Müller et al. 2022) from the kernels.

    h        = hash_encode(x)                        [L F features]
    g        = density_net(h)                        [geo_features], g_0 = raw density
    raw_rgb  = colour_net([g, sh_encode(d)])         [3]
    sigma    = trunc_exp(g_0),   rgb = sigmoid(raw_rgb)

Positions ``x`` are mapped from the scene box to [-1, 1]^3 (the hash grid
covers that cube), directions ``d`` are the unit ray directions, encoded by
real spherical harmonics up to degree 4. All of ``g`` (density included)
feeds the colour network, as in instant-ngp; so the density gradient is added
into feature 0 of the colour network's input gradient before the density
network's backward. No gradient flows into positions or directions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..stages.blocked import BLOCK, n_blocks
from ..stages.encoding_hash import HashEncoding, HashEncodingConfig
from ..stages.encoding_sh import N_OUTPUTS as SH_FEATURES
from ..stages.encoding_sh import SphericalHarmonicsEncoding
from ..stages.field_head import DENSITY_DEFINES, FieldHead
from ..stages.mlp import MLP, MLPConfig
from .checks import refuse_invalid

# Training settings (clnerf.run.step.TrainConfig fields) this model learns
# fastest with on 100x100 lego on two cores (the README has the figures).
NGP_TRAINING = dict(batch_rays=2048, n_samples=32, lr=1e-2, lr_final=1e-3, decay_steps=2000,
                    adam_eps=1e-15, adam_beta2=0.99, grid_resolution=64,
                    grid_update_every=16, target_samples=1 << 16, cut_transmittance=1e-4)


@dataclass(frozen=True)
class NGPConfig:
    """Hyper-parameters of the ngp model (JSON-able)."""

    n_levels: int = 16  # hash grid levels
    n_features: int = 2  # features per level
    log2_table_size: int = 17  # at most 2^T table rows per level
    min_resolution: int = 16  # cells per axis of the coarsest level
    max_resolution: int = 256  # cells per axis of the finest level (lego 100x100: 256
    # reached 32.4 dB in 120 s where 512 reached 31.5; 128 did as well as 256)
    # Smaller networks than instant-ngp's (64 wide, two hidden colour layers):
    # on a CPU those took half of a training step's time, and the steps the
    # smaller ones free learn more than the width did. Lego, PSNR after 30 /
    # 60 / 120 s (README, "Smaller networks"): 100x100 31.18 / 32.18 / 32.45 dB
    # against 30.55 / 31.60 / 32.07, 800x800 25.61 / 27.78 / 29.28 against
    # 23.98 / 26.66 / 28.60.
    density_width: int = 32  # hidden width of the density network (one hidden layer)
    geo_features: int = 16  # density network outputs; feature 0 is the raw density
    colour_width: int = 64  # hidden width of the colour network
    colour_depth: int = 1  # hidden layers of the colour network
    density: str = "trunc_exp"  # density activation: trunc_exp, softplus or relu
    density_bias: float = 0.0  # added to the raw density before the activation

    def __post_init__(self):
        """Refuse values the field cannot be built with (ValueError)."""
        self.hash_config()  # checks the grid's fields
        refuse_invalid(self, (
            (self.density_width >= 1, "density_width must be >= 1"),
            (self.geo_features >= 1, "geo_features must be >= 1"),
            (self.colour_width >= 1, "colour_width must be >= 1"),
            (self.colour_depth >= 1, "colour_depth must be >= 1"),
            (self.density in DENSITY_DEFINES, f"density must be one of {sorted(DENSITY_DEFINES)}"),
            (math.isfinite(self.density_bias), "density_bias must be finite"),
        ))

    def hash_config(self) -> HashEncodingConfig:
        return HashEncodingConfig(self.n_levels, self.n_features, self.log2_table_size,
                                  self.min_resolution, self.max_resolution)


class NGPField:
    """Hash grid -> density MLP -> colour MLP on SH directions, forward and backward."""

    DENSITY_NETWORKS = ("density_net",)  # the networks density() runs

    def __init__(self, rt, dtype, config: NGPConfig, seed: int = 0):
        self.config = config
        self.encoding = HashEncoding(rt, dtype, config.hash_config())
        self.rt, self.dtype = self.encoding.rt, self.encoding.dtype
        self.table = self.encoding.init_table(seed)
        self.table_grad = self.rt.empty(self.table.shape, self.dtype)
        self.directions = SphericalHarmonicsEncoding(rt, dtype)
        n_hash = config.hash_config().n_outputs
        self.density_net = MLP(rt, dtype, MLPConfig(n_hash, config.density_width, 1,
                                                    config.geo_features), seed + 1)
        self.colour_net = MLP(rt, dtype, MLPConfig(config.geo_features, config.colour_width,
                                                   config.colour_depth, 3,
                                                   n_extra=SH_FEATURES), seed + 2)
        self.head = FieldHead(rt, dtype, config.density, config.density_bias)
        self._capacity = -1
        self._limit = None  # the device bound of the last forward (kept count) or None
        # hash features of the density pass, a part for each slot a density() call
        # wrote from (its first): real [NB', L F, 16] each, grown on demand
        self._density_parts = {}
        self._pass = []  # the firsts of the current pass (since the last first 0)

    def _grow(self, n: int):
        """Encoding, head and gradient buffers for at least n samples."""
        if n <= self._capacity:
            return
        nb = n_blocks(n)
        empty = self.rt.empty
        # hash features: real [NB, L F, 16]; SH: real [NB, 16, 16]
        self._encoded = empty((nb, self.density_net.config.n_in, BLOCK), self.dtype)
        self._sh = empty((nb, SH_FEATURES, BLOCK), self.dtype)
        # raw colour gradient: real [NB, 3, 16]
        self._d_raw_colour = empty((nb, 3, BLOCK), self.dtype)
        # sigma: real [S]; rgb: real [S, 3]
        self._sigma, self._rgb = empty(n, self.dtype), empty((n, 3), self.dtype)
        self._capacity = n

    def forward(self, positions, directions, n: int, kept=None):
        """Density and colour of n samples.

        Args:
            positions: real [NB, 3, 16] blocked, in [-1, 1]^3.
            directions: real [NB, 3, 16] blocked unit directions.
            kept: None, or (sources int32 [>= n], count int32 [1]) when the
                samples are ones the density pass evaluated (the
                :meth:`density` calls of a cut batch's rounds): sample s <
                count[0] is the pass's slot sources[s], the rest are
                padding. Their hash features are then copied from the pass
                (:meth:`HashEncoding.gather`) instead of
                encoded again, and the rest of this forward and its backward
                are bounded by count (kernels/common.h, "Bounded kernels"):
                the padding, about a tenth of the slots (CUT_ROOM in
                clnerf.run.step), costs no work; its outputs are left as
                they were.
        Returns:
            (sigma real [n], rgb real [n, 3]), owned by the field.
        """
        self._grow(n)
        nb = n_blocks(n)
        self._positions = positions
        if kept is None:
            encoded = self.encoding.forward(positions, self.table, n, out=self._encoded[:nb])
            self._limit = None
        else:
            encoded = self._encoded[:nb]
            parts = [(first, self._density_parts[first]) for first in self._pass]
            self.encoding.gather(parts, *kept, n, out=encoded)
            self._limit = kept[1]
        limit = self._limit
        self._geo = self.density_net.forward(encoded, n, limit=limit)
        sh = self.directions.forward(directions, n, out=self._sh[:nb], limit=limit)
        self._raw_colour = self.colour_net.forward(self._geo, n, extra=sh, limit=limit)
        return self.head.forward(self._geo, n, self._sigma[:n], self._rgb[:n],
                                 raw_colour=self._raw_colour, limit=limit)

    def density(self, positions, n: int, limit=None, first: int = 0):
        """Density alone of n samples: the hash encoding, the density network
        (its output 0, none of its activations stored) and the density
        activation (the colour network, a third of the field's forward
        work, is left out).

        Args:
            positions: real [NB, 3, 16] blocked, in [-1, 1]^3.
            limit: int32 [1] device bound on n, or None (a cut's round:
                the samples past it are neither read nor written).
            first: the slot of the density pass's hash features these
                samples' go to (0 starts a pass; a cut's rounds follow with
                theirs, clnerf.stages.sampling.CutRounds), for a forward of
                some of them (see ``kept``).
        Returns:
            sigma real [n], owned by the field (overwrites what the last
            forward saved for its backward and the last density call's).
        """
        self._grow(n)
        nb = n_blocks(n)
        encoded = self.encoding.forward(positions, self.table, n, limit=limit,
                                        out=self._density_features(first, nb))
        raw = self.density_net.forward(encoded, n, limit=limit, outputs=1)  # the raw density
        return self.head.forward_density(raw, n, self._sigma[:n], limit=limit)

    def _density_features(self, first: int, nb: int):
        """The part of the density pass's hash features from slot ``first``
        on, nb blocks, real [nb, L F, 16]; first 0 starts a new pass. A part
        allocated (or grown) frees those the current pass has not used: an
        earlier capacity's, whose rounds started at other slots."""
        if first == 0:
            self._pass = []
        if first not in self._pass:
            self._pass.append(first)
        part = self._density_parts.get(first)
        if part is None or part.shape[0] < nb:
            self._density_parts = {f: p for f, p in self._density_parts.items()
                                   if f in self._pass}
            part = self._density_parts[first] = self.rt.empty(
                (nb, self.density_net.config.n_in, BLOCK), self.dtype)
        return part[:nb]

    def backward(self, dsigma, drgb, n: int):
        """Parameter gradients from dsigma real [n] and drgb real [n, 3] of the
        last forward."""
        limit = self._limit
        d_raw_colour = self.head.backward_colour(self._raw_colour, drgb,
                                                 self._d_raw_colour[:n_blocks(n)], limit=limit)
        d_geo = self.colour_net.backward(d_raw_colour, n, need_dx=True)
        self.head.backward_density(self._geo, dsigma, d_geo, accumulate=True, limit=limit)
        d_encoded = self.density_net.backward(d_geo, n, need_dx=True)
        self.encoding.backward(self._positions, d_encoded, n, out=self.table_grad, limit=limit)

    def parameters(self):
        return ([(self.table, self.table_grad)] + self.density_net.parameters()
                + self.colour_net.parameters())

"""Torch versions of clnerf's models, for the training comparison.

Same architecture, initial parameters (the draws the OpenCL model starts
from), renderer and training recipe as the OpenCL model, written to be fast
in plain torch (not a strawman):
every pixel's ray is computed once up front, a step draws a batch of them
and renders it as whole tensors, then MSE, autograd and
``torch.optim.Adam(foreach=True)`` with the same learning-rate schedule.

Rendering follows the config as clnerf's renderer does:

- without an occupancy grid (tiny): n stratified samples per ray with the
  jitter rule of ``Sampler.stratified``, one [R, N] batch, vectorised
  compositing (:func:`clnerf.bench.cases.composite_dense`);
- with one (ngp): the grid's update rule (:class:`TorchOccupancyGrid`),
  fixed-step marching that keeps only samples in occupied cells
  (:func:`march`), compositing of the packed samples by prefix sums
  (:func:`composite_packed`), and the rays per step adapted to the same
  samples-per-step target (``clnerf.run.step.adapted_batch_rays``).

Random draws (pixels, jitter, grid cells) come from a seeded torch
generator instead of clnerf's Philox streams: the same distributions, not
the same numbers.
"""

from __future__ import annotations

import ctypes

import numpy as np
import torch

from ..models.ngp import NGPConfig
from ..models.tiny import TinyConfig
from ..oracle import reference
from ..run.loop import scene_bounds
from ..run.step import TrainConfig, adapted_batch_rays, march_step_size
from ..stages.adam import ExponentialDecay
from ..stages.encoding_hash import HashEncodingConfig
from ..stages.encoding_sh import N_OUTPUTS as SH_FEATURES
from ..stages.mlp import MLP, MLPConfig
from ..stages.occupancy import DECAY, FRACTION, OPACITY_THRESHOLD, WARMUP_UPDATES
from ..stages.sampling import box_to_unit_cube
from .cases import composite_dense
from .curves import EVAL_CHUNK

GRID_CHUNK = 1 << 16  # cells per field call of a grid update (bounds the memory)
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc mallopt parameters (malloc.h)


def keep_freed_memory():
    """Make glibc's malloc keep freed memory for reuse (no mmap, no trim), as
    torch's CPU tuning guide advises with a caching allocator (jemalloc,
    tcmalloc): otherwise every large tensor of a step is a fresh mapping
    that pays a page fault per 4 KiB on first touch, 15-35% of an ngp step
    on 2 cores. Process-wide; nothing happens where malloc is not glibc's."""
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is not None:
        mallopt(M_MMAP_MAX, 0)
        mallopt(M_TRIM_THRESHOLD, 2**31 - 1)


def linear_layers(config: MLPConfig, seed: int) -> torch.nn.ModuleList:
    """The dense layers of an MLPConfig, starting from the draws clnerf's
    ``MLP(config, seed)`` starts from (``MLP.initial_parameters``)."""
    layers = torch.nn.ModuleList(torch.nn.Linear(i + s, o) for i, s, o in config.layer_sizes())
    with torch.no_grad():
        for param, value in zip(layers.parameters(), MLP.initial_parameters(config, seed),
                                strict=True):
            param.copy_(torch.from_numpy(value))
    return layers


def relu_mlp(layers, h, skip: int | None = None):
    """ReLU after every layer but the last; layer ``skip`` reads [h, input]."""
    inputs = h
    for index, layer in enumerate(layers):
        if index == skip:
            h = torch.cat([h, inputs], -1)
        h = layer(h)
        if index < len(layers) - 1:
            h = torch.relu_(h)
    return h


class TorchTiny(torch.nn.Module):
    """clnerf's "tiny" model: frequency encoding -> ReLU MLP (optional skip)
    -> trunc_exp density and sigmoid colour (no view dependence)."""

    def __init__(self, config: TinyConfig, seed: int = 0):
        super().__init__()
        self.config = config
        n_in = 3 * (1 + 2 * config.pos_freqs)
        self.layers = linear_layers(MLPConfig(n_in, config.width, config.depth, 4, config.skip),
                                    seed)
        self.activation = reference.DENSITY_ACTIVATIONS[config.density]

    def forward(self, x, directions=None):
        """x [S, 3] in [-1, 1]^3 -> (sigma [S], rgb [S, 3]); directions unused."""
        h = relu_mlp(self.layers, reference.frequency_encode(x, self.config.pos_freqs),
                     self.config.skip)
        return self.activation(h[..., 0] + self.config.density_bias), torch.sigmoid(h[..., 1:])

    def density(self, x):
        """sigma [S] at x [S, 3] (the whole network)."""
        return self(x)[0]


class _CornerSum(torch.autograd.Function):
    """``y[i] = sum_k weight[i, k] table[rows[i, k]]`` for bags i of K rows:
    ``embedding_bag``'s fused gather forward; the backward ``d table[r] +=
    weight[i, k] dy[i]`` for every (i, k) with rows[i, k] = r is one
    ``index_add_`` per column (torch's own embedding_bag backward sorts the
    indices first, ~10x slower here). Column pairs (2j, 2j + 1) travel as one
    complex number where F is even: one scatter moves two features."""

    @staticmethod
    def forward(ctx, table, rows, weights):
        ctx.save_for_backward(rows, weights)
        ctx.n_rows = len(table)
        return torch.nn.functional.embedding_bag(rows, table, per_sample_weights=weights,
                                                 mode="sum")

    @staticmethod
    def backward(ctx, dy):
        rows, weights = ctx.saved_tensors
        grad = dy.new_zeros(ctx.n_rows, dy.shape[1])
        for column, d in zip(paired_columns(grad), paired_columns(dy.contiguous())):
            column.index_add_(0, rows.view(-1), (weights * d[:, None]).view(-1))
        return grad, None, None


def paired_columns(t):
    """The columns of t [n, F] as 1-D views: complex pairs for even F."""
    n, features = t.shape
    return (torch.view_as_complex(t.view(n, features // 2, 2)) if features % 2 == 0
            else t).unbind(1)


class TorchHashGrid(torch.nn.Module):
    """clnerf's multiresolution hash encoding (``clnerf.stages.encoding_hash``).

    Per level l and axis, ``p = clamp((x + 1) / 2, 0, 1) N_l``, lower vertex
    ``c = min(floor(p), N_l - 1)``, fraction ``w = p - c``; the feature is
    the trilinear blend of the cell's 8 vertices ``c + b``.

    Levels grow, so the dense ones come first. They share one parameter
    [L_d, F, V, V, V], level l's (N_l + 1)^3 vertices in its corner (z, y, x)
    and zeros beyond (V = the largest N_l + 1). Their blend is one
    ``grid_sample(align_corners=True)`` over the batch of levels at
    coordinates ``(x + 1) N_l / (V - 1) - 1``, i.e. at vertex coordinates
    ``u N_l``: a point at u = 1 takes vertex N_l with weight 1 and the zero
    beyond it with weight 0 (an ulp of weight, in float32 rounding), as the
    kernels take cell N_l - 1 at fraction 1.

    The hashed levels share one parameter [L_h 2^T, F], level l's rows from
    ``(l - L_d) 2^T``; vertex v is row ``t_x ^ t_y ^ t_z`` of its level with
    ``t_a = v_a (P_a mod 2^T) mod 2^T``, P = (1, 2654435761, 805459861) (the
    low T bits of a product depend only on those of its factors: the
    kernels' 32-bit hash mod 2^T, in int32 where ``(N_max + 1) 2^T <
    2^31``). Their rows and weights ``prod_axes (b ? w : 1 - w)`` are built
    corner-major ([8, L_h, S], every broadcast along S) and transposed into
    bags of 8 for :class:`_CornerSum`.

    :meth:`load_table` and :meth:`flat_table` convert from and to clnerf's
    flat table [rows, F] (level l's rows from offset_l); the grid starts
    from the table clnerf's starts from (``HashEncodingConfig.init_table``).
    """

    def __init__(self, config: HashEncodingConfig, seed: int = 0):
        super().__init__()
        self.config = config
        bits, features = config.log2_table_size, config.n_features
        self.n_dense = config.hashed.count(False)
        dense_levels = config.resolutions[:self.n_dense]
        hashed_levels = config.resolutions[self.n_dense:]
        side = max(dense_levels, default=0) + 1
        self.dense = torch.nn.Parameter(torch.zeros(len(dense_levels), features, side, side,
                                                    side))
        self.hashed = torch.nn.Parameter(torch.zeros(len(hashed_levels) << bits, features))
        self.load_table(torch.from_numpy(config.init_table(seed)))
        self.dense_scale = 1 / max(side - 1, 1)
        self.mask = (1 << bits) - 1
        self.index_dtype = (torch.int32 if (config.max_resolution + 1) << bits < 1 << 31
                            else torch.int64)
        index = dict(dtype=self.index_dtype)
        primes = [prime & self.mask for prime in reference.HASH_PRIMES]
        # dense_resolution [L_d, 1, 1]; resolution [L_h, 1]; multiplier [3, L_h, 1];
        # level_rows [L_h, 1]; vertex_bit [2, 1, 1, 1] (b = 0, 1); the weight rule
        # w_b = (1 - b) + (2 b - 1) w: weight_base, weight_slope [2, 1, 1, 1]
        self.register_buffer("dense_resolution", torch.tensor(dense_levels).view(-1, 1, 1)
                             .float())
        self.register_buffer("resolution", torch.tensor(hashed_levels).view(-1, 1).float())
        self.register_buffer("multiplier", torch.tensor(primes, **index).view(3, 1, 1)
                             .expand(3, len(hashed_levels), 1).contiguous())
        self.register_buffer("level_rows", (torch.arange(len(hashed_levels)) << bits)
                             .view(-1, 1).to(**index))
        self.register_buffer("vertex_bit", torch.arange(2, **index).view(2, 1, 1, 1))
        self.register_buffer("weight_base", torch.tensor([1.0, 0.0]).view(2, 1, 1, 1))
        self.register_buffer("weight_slope", torch.tensor([-1.0, 1.0]).view(2, 1, 1, 1))

    def _dense_blocks(self, volumes):
        """Level l's vertices [F, N_l + 1, N_l + 1, N_l + 1] of [L_d, F, V, V, V]."""
        return [volumes[level, :, :n + 1, :n + 1, :n + 1]
                for level, n in enumerate(self.config.resolutions[:self.n_dense])]

    def flat_table(self, dense, hashed):
        """clnerf's flat table [rows, F] of tensors shaped like the two
        parameters (the parameters, or their gradients)."""
        features = self.config.n_features
        return torch.cat([block.permute(1, 2, 3, 0).reshape(-1, features)
                          for block in self._dense_blocks(dense)] + [hashed])

    @torch.no_grad()
    def load_table(self, table):
        """Set every vertex from clnerf's flat table [rows, F]."""
        for block, offset in zip(self._dense_blocks(self.dense), self.config.level_offsets):
            side = block.shape[-1]
            block.copy_(table[offset:offset + side**3].reshape(side, side, side, -1)
                        .permute(3, 0, 1, 2))
        self.hashed.copy_(table[len(table) - len(self.hashed):])

    def hashed_corners(self, x):
        """Rows (of the hashed parameter) int [S L_h, 8] and weights [S L_h,
        8] of the cell corners of positions x [S, 3]: bag s L_h + l, corner
        b = b_x + 2 b_y + 4 b_z."""
        levels, n = len(self.resolution), len(x)
        p = ((x.T.contiguous() + 1) / 2).clamp(0, 1)[:, None] * self.resolution  # [3, L_h, S]
        cell = torch.minimum(p.floor(), self.resolution - 1)
        terms = ((cell.to(self.index_dtype) + self.vertex_bit) * self.multiplier) & self.mask
        terms[:, 0] |= self.level_rows  # [b, axis, L_h, S]
        rows = (terms[:, None, None, 2] ^ terms[None, :, None, 1]) ^ terms[None, None, :, 0]
        w = torch.addcmul(self.weight_base, self.weight_slope, p - cell)  # [b, axis, L_h, S]
        weights = (w[:, None, None, 2] * w[None, :, None, 1]) * w[None, None, :, 0]
        return (rows.view(8, levels, n).permute(2, 1, 0).reshape(n * levels, 8),
                weights.view(8, levels, n).permute(2, 1, 0).reshape(n * levels, 8))

    def forward(self, x):
        """x [S, 3] in [-1, 1]^3 -> features [S, L F], level-major."""
        n, (n_dense, features) = len(x), self.dense.shape[:2]
        grid = (x.clamp(-1, 1) + 1) * self.dense_resolution * self.dense_scale - 1  # [L_d, S, 3]
        dense = torch.nn.functional.grid_sample(self.dense, grid.view(n_dense, 1, 1, n, 3),
                                                align_corners=True)  # [L_d, F, 1, 1, S]
        rows, weights = self.hashed_corners(x)
        hashed = _CornerSum.apply(self.hashed, rows, weights)  # [S L_h, F]
        return torch.cat([dense.view(n_dense * features, n).T,
                          hashed.view(n, len(self.resolution) * features)], 1)


class TorchNGP(torch.nn.Module):
    """clnerf's "ngp" model (``clnerf.models.ngp``): hash grid -> density
    network ``g`` (g_0 = raw density) -> colour network on ``[g, SH(d)]``
    (degree-4 spherical harmonics of the unit direction) ->
    ``sigma = density(g_0 + bias)`` (trunc_exp by default), ``rgb =
    sigmoid(raw colour)``; from the parameters ``NGPField(seed)`` starts
    from."""

    def __init__(self, config: NGPConfig, seed: int = 0):
        super().__init__()
        self.config = config
        self.encoding = TorchHashGrid(config.hash_config(), seed)
        self.density_net = linear_layers(MLPConfig(self.encoding.config.n_outputs,
                                                   config.density_width, 1,
                                                   config.geo_features), seed + 1)
        self.colour_net = linear_layers(MLPConfig(config.geo_features, config.colour_width,
                                                  config.colour_depth, 3,
                                                  n_extra=SH_FEATURES), seed + 2)
        self.activation = reference.DENSITY_ACTIVATIONS[config.density]

    def _sigma(self, geo):
        return self.activation(geo[:, 0] + self.config.density_bias)

    def forward(self, x, directions):
        """x [S, 3] in [-1, 1]^3, unit directions [S, 3] -> (sigma [S], rgb [S, 3])."""
        geo = relu_mlp(self.density_net, self.encoding(x))
        raw = relu_mlp(self.colour_net, torch.cat([geo, reference.sh_encode(directions)], -1))
        return self._sigma(geo), torch.sigmoid(raw)

    def density(self, x):
        """sigma [S] at x [S, 3], without the colour network."""
        return self._sigma(relu_mlp(self.density_net, self.encoding(x)))


TORCH_MODELS = {"tiny": TorchTiny, "ngp": TorchNGP}  # clnerf model name -> torch module class


class RendererBase:
    """What both renderers hold: the field, the scene bounds, the map
    ``(x - centre) scale`` of the box to the field's [-1, 1]^3, the background."""

    def __init__(self, field, bounds, background):
        self.field, self.bounds = field, bounds
        centre, scale = box_to_unit_cube(bounds.aabb)
        self.centre = torch.tensor(centre, dtype=torch.float32)
        self.scale = torch.tensor(scale, dtype=torch.float32)
        self.background = torch.as_tensor(np.asarray(background), dtype=torch.float32)


class TorchRenderer(RendererBase):
    """Stratified-sample volume rendering of ray batches through a torch field."""

    def __init__(self, field, bounds, n_samples: int, background):
        super().__init__(field, bounds, background)
        self.n_samples = n_samples

    def render(self, origins, directions, jitter: bool, generator=None):
        """(colours [R, 3], network samples) of rays [R, 3]: the edges of n
        strata of the clipped ray, inner edges jittered by U[-1/2, 1/2)
        strata in training (the rule of ``Sampler.stratified``), the field at
        interval midpoints."""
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
        sigma, rgb = self.field(((x - self.centre) * self.scale).view(-1, 3),
                                directions[:, None].expand(-1, n, 3).reshape(-1, 3))
        color, _, _ = composite_dense(sigma.view(-1, n), rgb.view(-1, n, 3), t_start, t_end,
                                      self.background)
        return color, sigma.numel()


class TorchOccupancyGrid:
    """clnerf's occupancy grid (``clnerf.stages.occupancy``) in torch: G^3 cells of
    the box, cell (i, j, k) (i along x) flat ``(i G + j) G + k``. An update
    evaluates sigma at one uniform point of each picked cell (all cells in
    the first WARMUP_UPDATES updates, then the occupied ones and each other
    with probability FRACTION), sets ``density_c = fmax(density_c DECAY,
    sigma_c)``, and marks a cell occupied iff ``density_c > min(mean
    density, OPACITY_THRESHOLD / step_size)``. All cells start occupied."""

    def __init__(self, aabb, resolution: int, step_size: float, generator):
        self.resolution, self.step_size, self.generator = resolution, step_size, generator
        lo, hi = np.asarray(aabb[:3], float), np.asarray(aabb[3:], float)
        self.box_min = torch.tensor(lo)  # float64, cast to the points' dtype
        self.cells_per_unit = torch.tensor(resolution / (hi - lo))
        self.density_threshold = OPACITY_THRESHOLD / step_size
        self.density = torch.zeros(resolution**3)
        self.occupied = torch.ones(resolution**3, dtype=torch.bool)
        self.updates = 0

    def cell_of(self, points):
        """Flat cells int64 [P] of world points [P, 3], clamped into the grid."""
        g = self.resolution
        q = ((points - self.box_min.to(points.dtype)) * self.cells_per_unit.to(points.dtype))
        q = q.floor().clamp(0, g - 1).long()
        return (q[:, 0] * g + q[:, 1]) * g + q[:, 2]

    @torch.no_grad()
    def update(self, field):
        """Refresh the grid from ``field.density`` (positions in [-1, 1]^3)."""
        g, n = self.resolution, self.resolution**3
        if self.updates < WARMUP_UPDATES:
            cells = torch.arange(n)
        else:
            cells = torch.nonzero(self.occupied | (torch.rand(n, generator=self.generator)
                                                   < FRACTION))[:, 0]
        ijk = torch.stack([cells // (g * g), cells // g % g, cells % g], 1)
        x = (ijk + torch.rand(len(cells), 3, generator=self.generator)) * (2 / g) - 1
        sigma = torch.cat([field.density(x[s:s + GRID_CHUNK])
                           for s in range(0, len(cells), GRID_CHUNK)])
        self.density[cells] = torch.fmax(self.density[cells] * DECAY, sigma)
        threshold = min(float(self.density.mean()), self.density_threshold)
        self.occupied = self.density > threshold
        self.updates += 1


def march(origins, directions, t_near, t_far, grid: TorchOccupancyGrid, jitter: bool,
          generator=None):
    """Samples of ``Sampler.march``'s rule: ray r's candidate k is the
    interval ``[t0 + k dt, t0 + (k + 1) dt]`` (dt = grid.step_size) while it
    ends by t_far, ``t0 = t_near + u dt`` with u ~ U[0, 1) in training (0
    otherwise), kept when the grid cell of its midpoint is occupied. Every
    candidate is tested at once (the same samples as the kernel's march with
    its empty-block jumps). Returns (ray int64 [S], ascending, and midpoint
    t [S])."""
    step = grid.step_size
    t0 = t_near + torch.rand(len(t_near), generator=generator) * step if jitter else t_near
    counts = ((t_far - t0) / step).floor().clamp(min=0).long()
    ray = torch.repeat_interleave(counts)
    k = torch.arange(len(ray)) - (torch.cumsum(counts, 0) - counts)[ray]
    t_mid = t0[ray] + (k.to(t0.dtype) + 0.5) * step
    keep = grid.occupied[grid.cell_of(origins[ray] + directions[ray] * t_mid[:, None])]
    return ray[keep], t_mid[keep]


def composite_packed(sigma, rgb, dt: float, ray, n_rays: int, background):
    """Colours [R, 3] of samples packed per ray (ray [S] ascending), every
    interval dt long: ``T_s = exp(-sum_{s' < s in the ray} sigma dt)``,
    ``w_s = T_s (1 - exp(-sigma_s dt))``, ``color = sum w rgb + T_end
    background`` (``reference.composite``). Sums within rays come from
    float64 prefix sums over the batch, ``P_s = sum_{s' < s}``: a ray's
    samples [a, e) sum to ``P_e - P_a``."""
    counts = torch.bincount(ray, minlength=n_rays)
    ends = torch.cumsum(counts, 0)
    starts = ends - counts
    x = sigma * dt
    optical = torch.nn.functional.pad(torch.cumsum(x.double(), 0), (1, 0))  # [S + 1]
    tau = (optical[:-1] - optical[starts][ray]).to(x.dtype)
    w = torch.exp(-tau) * -torch.expm1(-x)
    light = torch.nn.functional.pad(torch.cumsum((w[:, None] * rgb).double(), 0), (0, 0, 1, 0))
    left = torch.exp(-(optical[ends] - optical[starts])).to(x.dtype)
    return (light[ends] - light[starts]).to(x.dtype) + left[:, None] * background


class TorchMarcher(RendererBase):
    """Volume rendering through an occupancy grid: :func:`march`, the field
    at the kept midpoints, :func:`composite_packed`."""

    def __init__(self, field, bounds, grid: TorchOccupancyGrid, background):
        super().__init__(field, bounds, background)
        self.grid = grid

    def render(self, origins, directions, jitter: bool, generator=None):
        """(colours [R, 3], network samples) of rays [R, 3]."""
        b = self.bounds
        t_near, t_far = reference.clip_to_box(origins, directions, b.aabb, b.near, b.far)
        ray, t_mid = march(origins, directions, t_near, t_far, self.grid, jitter, generator)
        d = directions[ray]
        sigma, rgb = self.field((origins[ray] + d * t_mid[:, None] - self.centre) * self.scale, d)
        return (composite_packed(sigma, rgb, self.grid.step_size, ray, len(origins),
                                 self.background), len(ray))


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
        keep_freed_memory()
        self.field = module_cls(model_config, config.seed)
        self.generator = torch.Generator().manual_seed(config.seed)
        bounds = scene_bounds(dataset, config)
        self.grid = None
        if config.grid_resolution:
            self.grid = TorchOccupancyGrid(bounds.aabb, config.grid_resolution,
                                           march_step_size(bounds, config), self.generator)
            self.renderer = TorchMarcher(self.field, bounds, self.grid, dataset.background)
        else:
            self.renderer = TorchRenderer(self.field, bounds, config.n_samples,
                                          dataset.background)
        self.config, self.steps, self.samples = config, 0, 0
        self.batch_rays, self.samples_per_ray = config.batch_rays, float(config.n_samples)
        self.schedule = ExponentialDecay(config.lr, config.lr_final, config.decay_steps,
                                         config.warmup_steps)
        self.optimizer = torch.optim.Adam(self.field.parameters(), lr=config.lr,
                                          betas=(0.9, config.adam_beta2), eps=config.adam_eps,
                                          foreach=True)
        train = dataset.train
        # every training pixel's ray once: origins, directions, targets [N H W, 3]
        self.origins, self.directions = pixel_rays(train.poses, train.intrinsics, train.height,
                                                   train.width)
        self.targets = torch.from_numpy(train.images.reshape(-1, 3))

    def step(self):
        """One step as ``Trainer.step``: grid update every grid_update_every
        steps, render, MSE, backward, Adam; then the rays of the next step."""
        cfg = self.config
        if self.grid is not None and self.steps % cfg.grid_update_every == 0:
            self.grid.update(self.field)
        batch = torch.randint(len(self.targets), (self.batch_rays,), generator=self.generator)
        color, n = self.renderer.render(self.origins[batch], self.directions[batch],
                                        jitter=True, generator=self.generator)
        loss = torch.mean((color - self.targets[batch]) ** 2)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for group in self.optimizer.param_groups:
            group["lr"] = self.schedule(self.steps)
        self.optimizer.step()
        self.steps += 1
        self.samples += n
        if not torch.isfinite(loss):
            raise FloatingPointError(f"torch training loss became {loss.item()} "
                                     f"at step {self.steps}")
        if self.grid is not None and cfg.target_samples:
            self.batch_rays, self.samples_per_ray = adapted_batch_rays(
                cfg, self.batch_rays, self.samples_per_ray, n)

    def render(self, pose, intrinsics, height: int, width: int) -> np.ndarray:
        """One view, float [H, W, 3], with midpoint samples (from t_near
        through a grid)."""
        origins, directions = pixel_rays([pose], [intrinsics], height, width)
        with torch.no_grad():
            color = torch.cat([self.renderer.render(origins[s:s + EVAL_CHUNK],
                                                    directions[s:s + EVAL_CHUNK],
                                                    jitter=False)[0]
                               for s in range(0, len(origins), EVAL_CHUNK)])
        return color.numpy().reshape(height, width, 3)

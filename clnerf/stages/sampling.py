"""Sampling stage: stratified samples along clipped rays, or fixed-step
samples in the occupied cells of an occupancy grid (:meth:`Sampler.march`),
packed per ray (``kernels/sampling.cl``).

The samples of ray r are entries ``start_r .. start_r + count_r - 1`` of the
per-sample arrays, ``packed_info[r] = (start_r, count_r)`` (the nerfacc
convention). A ray that hits the box (t_far > t_near) gets n samples, the
intervals between the n + 1 edges::

    e_0 = t_near,  e_n = t_far,
    e_k = t_near + (k + offset_k) w,   w = (t_far - t_near) / n,

with offset_k = 0 for evaluation (uniform midpoint grid) and, for training,
offset_k uniform in [-1/2, 1/2) from Philox4x32-10 keyed by the seed at
counter (k, ray, step, stream). The intervals tile [t_near, t_far] exactly
and sample i's midpoint stays in its stratum [t_near + i w, t_near + (i+1) w].
A ray that misses gets no samples.

Packing (counts -> exclusive scan -> write) runs on the device; the total S
lands in an int32 [1] device buffer that the host may read once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl.array as cla

from .blocked import BLOCK, n_blocks
from .buffers import output
from .rays import philox_key, real3
from .stage import Stage

LOCAL_SIZE = 64   # work-group size of the element-wise kernels
FAR_STEPS_PER_CELL = 4  # contracted march: steps per grid cell beyond the foreground
SCAN_GROUP = 128  # work-group size of the scan kernels (a build define)


@dataclass
class PackedSamples:
    """Samples packed per ray; the first ``total[0]`` entries are written."""

    packed_info: cla.Array  # int32 [R, 2] (start, count)
    t_starts: cla.Array     # real [C], C >= S the capacity
    t_ends: cla.Array       # real [C]
    ray_indices: cla.Array  # int32 [C]
    total: cla.Array        # int32 [1]: S = sum of the counts
    sources: cla.Array | None = None  # int32 [C]: a cut's, the marched slot of each sample

    @classmethod
    def empty(cls, rt, n_rays: int, capacity: int, dtype,
              sources: bool = False) -> "PackedSamples":
        """Unwritten buffers; with ``sources`` for the output of :meth:`Sampler.cut`."""
        return cls(rt.empty((n_rays, 2), np.int32), rt.empty(capacity, dtype),
                   rt.empty(capacity, dtype), rt.empty(capacity, np.int32),
                   rt.empty(1, np.int32), rt.empty(capacity, np.int32) if sources else None)

    def first(self, n: int) -> "PackedSamples":
        """The same samples with capacity n (the first n slots; n >= total)."""
        return PackedSamples(self.packed_info, self.t_starts[:n], self.t_ends[:n],
                             self.ray_indices[:n], self.total,
                             None if self.sources is None else self.sources[:n])


INT_MAX = np.iinfo(np.int32).max


@dataclass
class CutRounds:
    """The per-ray state of :meth:`Sampler.cut` and the buffers its rounds
    reuse: ``n_rounds`` rounds of the next ``round_samples`` samples of each
    ray still open, then one of all the samples left (``n_rounds`` 0: one
    density pass over every marched sample).

    The density pass's outputs (a field's hash features, kept for the
    network pass) number round j's samples from slot j * :attr:`region` on.
    """

    n_rounds: int
    round_samples: int
    ray_state: cla.Array     # int32 [R, 2]: (consumed, claimed) samples of each ray
    ray_tau: cla.Array       # real [R]: optical depth of the consumed samples
    round_starts: cla.Array  # int32 [n_rounds + 1, R]: each ray's first slot in a round
    totals: list             # n_rounds + 2 of int32 [1]: each round's samples (the bound
    # of its density launches), the last one the closing call's (unused)
    counts: cla.Array        # int32 [n_rounds + 1]: the rounds' sizes, for the host (their
    # sum: the samples the cut evaluated)
    positions: cla.Array     # real [NB, 3, 16]: a round's sample positions (C slots)

    @classmethod
    def empty(cls, rt, n_rays: int, capacity: int, dtype, n_rounds: int = 0,
              round_samples: int = 16) -> "CutRounds":
        """Buffers for cutting R = n_rays rays of at most C = capacity
        marched samples."""
        if n_rounds < 0 or round_samples < 1:
            raise ValueError(f"cut rounds: need n_rounds >= 0 and round_samples >= 1, got "
                             f"{n_rounds} and {round_samples}")
        return cls(n_rounds, round_samples, rt.empty((n_rays, 2), np.int32),
                   rt.empty(n_rays, dtype), rt.empty((n_rounds + 1, n_rays), np.int32),
                   [rt.empty(1, np.int32) for _ in range(n_rounds + 2)],
                   rt.empty(n_rounds + 1, np.int32),
                   # zeros first: the lanes of a round's last block past its samples
                   # hold zeros or an earlier round's positions (the encoding reads
                   # them and masks their features)
                   rt.zeros((n_blocks(capacity), 3, BLOCK), dtype))

    @property
    def n_rays(self) -> int:
        return self.ray_tau.shape[0]

    @property
    def capacity(self) -> int:
        return self.positions.shape[0] * BLOCK

    @property
    def region(self) -> int:
        """Slots between two rounds' first outputs in the density pass (the
        capacity: no round has more samples)."""
        return self.capacity


class Sampler(Stage):
    """Kernels of ``sampling.cl``: packing scan, stratified and marched
    samples, points."""

    kernel_file = "sampling.cl"

    def __init__(self, rt=None, dtype="float", source=None, contraction: bool = False):
        """``contraction`` builds the kernels for a scene contraction (an
        unbounded scene; ``kernels/sampling.cl``, field_coordinates): points
        in contracted field coordinates, stratified samples uniform in
        disparity, marching with steps that grow with distance."""
        super().__init__(rt, dtype, source, SCAN_GROUP=SCAN_GROUP,
                         SCENE_CONTRACTION=contraction)
        self.contraction = contraction
        self._block_totals = self._block_starts = None  # int32 [>= n_blocks], grown on demand

    def stratified(self, t_near, t_far, n_samples: int, seed: int = 0,
                   step: int = 0, jitter: bool = True, out=None) -> PackedSamples:
        """n_samples stratified samples per hitting ray (see the module doc).

        t_near, t_far: real [R] from :meth:`Rays.clip_to_box`; ``out``: a
        :class:`PackedSamples` of capacity >= R * n_samples to reuse.
        """
        self.check_dtype(t_near=t_near, t_far=t_far)
        n_rays = t_near.shape[0]
        if n_samples < 1 or n_rays * (n_samples + 1) >= 2**31:
            raise ValueError(f"stratified: need 1 <= n_samples and R (n_samples + 1) < 2^31, "
                             f"got R={n_rays}, n_samples={n_samples}")
        capacity = n_rays * n_samples
        samples = out or PackedSamples.empty(self.rt, n_rays, capacity, self.dtype)
        if samples.packed_info.shape != (n_rays, 2) or samples.t_starts.shape[0] < capacity:
            raise ValueError(f"stratified: out needs packed_info [{n_rays}, 2] and "
                             f"capacity >= {capacity}")
        self.rt.launch(self.kernel("stratified_counts"), n_rays, LOCAL_SIZE,
                       np.int32(n_rays), np.int32(n_samples), t_near, t_far,
                       samples.packed_info)
        self.pack(samples.packed_info, samples.total)
        edges = n_rays * (n_samples + 1)  # one work-item per (ray, edge)
        self.rt.launch(self.kernel("stratified_samples"), edges, LOCAL_SIZE,
                       np.int32(n_rays), np.int32(n_samples), np.int32(jitter),
                       philox_key(seed), np.uint32(step), t_near, t_far,
                       samples.packed_info, samples.t_starts, samples.t_ends,
                       samples.ray_indices)
        return samples

    def march(self, origins, directions, t_near, t_far, grid, step_size: float,
              max_samples: int = 1024, seed: int = 0, step: int = 0, jitter: bool = True,
              out=None) -> PackedSamples:
        """Fixed-step samples of each ray in the occupied cells of ``grid``.

        Ray r marches from ``t0 = t_near + u * step_size`` (u uniform in
        [0, 1) from Philox keyed by ``seed`` at counter (r, 0, step, stream);
        u = 0 without jitter). Candidate k is the interval::

            [t0 + k step_size, t0 + (k + 1) step_size],   taken while it ends by t_far,

        and it is kept when the grid cell of its midpoint is occupied. Empty
        blocks of the grid's coarse level are jumped over (a DDA step to the
        block's exit, less one step of margin, which keeps exactly the samples
        of testing every k); inside occupied blocks candidates are tested one
        by one (cheaper than a DDA with a few steps per cell). A fixed
        step, not one growing with distance (a cone-angle step): the scene box
        of NeRF-synthetic scenes is small enough that rays need at most
        ``diagonal / step_size`` steps.

        Caps: a ray keeps its first (nearest) ``max_samples`` samples. Slots
        end at the capacity C of ``out`` (default R * max_samples, which no
        ray set can pass): a ray whose samples would go past slot C keeps
        those below it, later rays keep none, and ``packed_info`` and
        ``total[0] = min(S, C)`` say what was kept.

        Counts pass -> :meth:`pack` -> the same march again writing the
        samples; nothing is read back.

        Built with ``contraction``, the grid covers the contracted field
        coordinates of all of space (its ``aabb`` is the foreground box), and
        candidate k + 1 starts where k ends, ``t_(k+1) = t_k + dt_k``: dt =
        step_size in the foreground and, beyond it, the step that moves the
        contracted point by 1 / FAR_STEPS_PER_CELL of a grid cell (``kernels/
        sampling.cl``, contracted_step), so a ray takes about
        ``FAR_STEPS_PER_CELL G / 4`` candidates from the foreground's edge to
        infinity. Every candidate is tested.

        origins, directions: real [R, 3] (world units); t_near, t_far: real
        [R] from :meth:`Rays.clip_to_box`; grid: an
        :class:`clnerf.stages.occupancy.OccupancyGrid` (its ``aabb``, ``resolution``,
        ``cells_per_unit``, ``block_resolution``, ``block_size``, ``bitfield``:
        uint32 [ceil(G^3 / 32)], ``block_bitfield``: uint32 [ceil(B^3 / 32)]
        and ``occupied_box``: int32 [6]).
        """
        self.check_dtype(origins=origins, directions=directions, t_near=t_near, t_far=t_far)
        n_rays = t_near.shape[0]
        diagonal = float(np.linalg.norm(np.subtract(grid.aabb[3:], grid.aabb[:3])))
        if not (step_size > 0 and diagonal / step_size < 2**30) or max_samples < 1:
            raise ValueError(f"march: need 0 < step_size, box diagonal / step_size < 2^30 "
                             f"and max_samples >= 1, got step_size={step_size}, "
                             f"max_samples={max_samples}")
        if out is None and n_rays * max_samples >= 2**31:
            raise ValueError("march: R * max_samples slots would pass 2^31; pass out=")
        samples = out or PackedSamples.empty(self.rt, n_rays, n_rays * max_samples, self.dtype)
        if samples.packed_info.shape != (n_rays, 2):
            raise ValueError(f"march: out needs packed_info [{n_rays}, 2]")
        capacity = samples.t_starts.shape[0]
        centre, scale = box_to_unit_cube(grid.aabb)
        # dt = 2 n^2 df / scale moves the contracted point (slope 1 / (2 n^2))
        # by df = (2 / G) / FAR_STEPS_PER_CELL along the fastest axis
        far_step = 2 * (2 / grid.resolution / FAR_STEPS_PER_CELL) / float(np.max(scale))
        real = self.dtype.type
        args = (np.int32(n_rays), origins, directions, t_near, t_far,
                real3(grid.aabb[:3], self.real), real3(grid.cells_per_unit, self.real),
                real3(grid.block_size, self.real), np.int32(grid.resolution),
                np.int32(grid.block_resolution), real(step_size), real3(centre, self.real),
                real3(scale, self.real), real(far_step), np.int32(max_samples), np.int32(jitter), philox_key(seed), np.uint32(step),
                grid.bitfield, grid.block_bitfield, grid.occupied_box)
        self.rt.launch(self.kernel("march_counts"), n_rays, LOCAL_SIZE, *args,
                       samples.packed_info)
        self.pack(samples.packed_info, samples.total)
        self.rt.launch(self.kernel("march_samples"), n_rays, LOCAL_SIZE, *args,
                       np.int32(capacity), samples.packed_info, samples.t_starts,
                       samples.t_ends, samples.ray_indices, samples.total)
        return samples

    def cut(self, samples: PackedSamples, origins, directions, aabb, density,
            transmittance: float, rounds: "CutRounds", out: PackedSamples,
            kept_total) -> PackedSamples:
        """The samples of each ray in front of the point where its
        transmittance falls below ``transmittance``, copied and packed into
        ``out``, at most its capacity C (``kernels/sampling.cl``, "cutting a
        marched batch"): sample s of a ray is kept iff

            sum_{q < s} sigma_q (t_end_q - t_start_q) < -log(transmittance)

        over the ray's earlier samples q (a prefix of the ray). A ray that
        would pass slot C keeps those below it, later rays none, and
        ``out.total[0] = min(K, C)`` with K the number kept.

        The densities come from ``density`` in the rounds of ``rounds``
        (:class:`CutRounds`): ``density(positions, n, limit, first)`` takes
        the positions real [NB, 3, 16] of a round's samples (as
        :meth:`points` makes them), at most n of them, their number the
        device count ``limit`` (int32 [1]), and returns their densities
        real [>= n] (a field's ``density``; ``first`` is the round's slot in
        the field's density-pass outputs; it may return one buffer every
        round: the next round's kernel reads it before the next call is
        enqueued). The cut does not depend on the rounds: a sample's density
        does not depend on its round or slot.

        samples: the marched samples (C' = their capacity, >= S); origins,
        directions: real [R, 3]; aabb: the field's box (:meth:`points`);
        out: a PackedSamples with packed_info [R, 2] and sources
        (``out.sources[k]`` receives the slot of kept sample k among the
        density pass's outputs, round j's at j * rounds.region + its slot
        in the round); kept_total: int32 [1], receives K (uncapped).
        Returns out.
        """
        self.check_dtype(origins=origins, t_starts=samples.t_starts, cut_t_starts=out.t_starts)
        n_rays = samples.packed_info.shape[0]
        if (out.packed_info.shape != (n_rays, 2) or out.sources is None
                or not 0 < transmittance < 1 or rounds.n_rays != n_rays):
            raise ValueError(f"cut: need out.packed_info [{n_rays}, 2], out.sources, rounds for "
                             f"{n_rays} rays and 0 < transmittance < 1, got "
                             f"{list(out.packed_info.shape)}, "
                             f"{'no ' if out.sources is None else ''}sources, rounds for "
                             f"{rounds.n_rays} and {transmittance}")
        marched = samples.t_starts.shape[0]
        if marched > rounds.capacity:
            raise ValueError(f"cut: {marched} marched slots, rounds for at most "
                             f"{rounds.capacity}")
        region = rounds.region
        centre, scale = box_to_unit_cube(aabb)
        geometry = (samples.packed_info, samples.t_starts, samples.t_ends, origins, directions,
                    real3(centre, self.real), real3(scale, self.real))
        tau_cut = self.dtype.type(-np.log(transmittance))
        totals = rounds.totals
        self.rt.clear(totals[0])
        sigma = rounds.ray_tau  # unread by round 0
        for j in range(rounds.n_rounds + 2):
            closing = j == rounds.n_rounds + 1
            # the last round takes every sample left; the closing call none
            take = rounds.round_samples if j < rounds.n_rounds else (0 if closing else INT_MAX)
            size = marched if j >= rounds.n_rounds else min(
                marched, n_blocks(n_rays * rounds.round_samples) * BLOCK)
            positions = rounds.positions[:n_blocks(size)]
            # -> ray_state, ray_tau, round_starts, counts[j - 1], totals[j], cut
            # counts; positions real [NB, 3, 16] of round j's samples
            self.rt.launch(self.kernel("cut_round"), n_rays, LOCAL_SIZE, np.int32(n_rays),
                           np.int32(j), np.int32(take), tau_cut, *geometry, sigma,
                           rounds.ray_state, rounds.ray_tau, rounds.round_starts,
                           totals[max(j - 1, 0)], rounds.counts, totals[j],
                           totals[min(j + 1, len(totals) - 1)], out.packed_info, positions)
            if not closing:
                sigma = density(positions, size, totals[j], j * region)
        self.pack(out.packed_info, kept_total)
        # the kept samples: real [C] t_starts, t_ends; int32 [C] ray_indices, sources;
        # int32 [1] total
        self.rt.launch(self.kernel("cut_samples"), n_rays, LOCAL_SIZE, np.int32(n_rays),
                       np.int32(out.t_starts.shape[0]), np.int32(rounds.n_rounds),
                       np.int32(rounds.round_samples), np.int32(region),
                       samples.packed_info, samples.t_starts, samples.t_ends,
                       samples.ray_indices, kept_total, rounds.round_starts, out.packed_info,
                       out.t_starts, out.t_ends, out.ray_indices, out.sources, out.total)
        return out

    def pack(self, packed_info, total):
        """Fill the start column of packed_info from its count column.

        start_r = sum_{q < r} count_q (exclusive scan) and total[0] = sum_r
        count_r, by a two-level work-group scan (block sums, one work-group
        scanning them, block offsets added back).
        packed_info: int32 [R, 2] (start, count); total: int32 [1].
        """
        n_rays = packed_info.shape[0]
        blocks = -(-n_rays // SCAN_GROUP)
        block_totals, block_starts = self._scan_workspace(blocks)
        self.rt.launch(self.kernel("scan_block_totals"), n_rays, SCAN_GROUP,
                       np.int32(n_rays), packed_info, block_totals)
        self.rt.launch(self.kernel("scan_block_starts"), SCAN_GROUP, SCAN_GROUP,
                       np.int32(blocks), block_totals, block_starts, total)
        self.rt.launch(self.kernel("scan_write_starts"), n_rays, SCAN_GROUP,
                       np.int32(n_rays), block_starts, packed_info)

    def _scan_workspace(self, blocks: int):
        """Two int32 [>= blocks] buffers (block totals, block starts), kept
        between calls so that a training step allocates nothing."""
        if self._block_totals is None or self._block_totals.shape[0] < blocks:
            self._block_totals = self.rt.empty(max(blocks, 1), np.int32)
            self._block_starts = self.rt.empty(max(blocks, 1), np.int32)
        return self._block_totals, self._block_starts

    def points(self, samples: PackedSamples, origins, directions, aabb=None,
               out=None):
        """Midpoint positions and directions of the samples, blocked.

        x_s = o_r + d_r (t_start_s + t_end_s) / 2 for r = ray_indices[s],
        mapped by the box ``aabb`` = (xmin, ymin, zmin, xmax, ymax, zmax) to
        [-1, 1]^3 as (x - centre) * 2 / (max - min) (and then contracted,
        built with ``contraction``), or left in world coordinates when aabb
        is None. Slots past total[0] hold zeros.
        origins, directions: real [R, 3]. Returns (positions, directions),
        real [NB, 3, 16] each, NB = ceil(capacity / 16).
        """
        self.check_dtype(origins=origins, directions=directions)
        padded = n_blocks(samples.t_starts.shape[0]) * BLOCK
        centre, scale = box_to_unit_cube(aabb)
        positions, sample_directions = out or (None, None)
        # positions, sample_directions: real [NB, 3, 16]
        shape = (padded // BLOCK, 3, BLOCK)
        positions = output(self.rt, positions, shape, self.dtype, "positions")
        sample_directions = output(self.rt, sample_directions, shape, self.dtype,
                                   "sample_directions")
        self.rt.launch(self.kernel("sample_points"), padded, LOCAL_SIZE,
                       np.int32(padded), samples.total, samples.t_starts,
                       samples.t_ends, samples.ray_indices, origins, directions,
                       real3(centre, self.real), real3(scale, self.real),
                       positions, sample_directions)
        return positions, sample_directions


def box_to_unit_cube(aabb):
    """(centre, scale) of the affine map (x - centre) * scale taking the box
    to [-1, 1]^3; the identity (0, 1) for aabb None."""
    if aabb is None:
        return np.zeros(3), np.ones(3)
    lo, hi = np.asarray(aabb[:3], float), np.asarray(aabb[3:], float)
    return (lo + hi) / 2, 2 / (hi - lo)


def field_coordinates(x, aabb, contraction: bool = False) -> np.ndarray:
    """``kernels/sampling.cl``'s field_coordinates on the host, float64:
    world points x [..., 3] to the field's coordinates in [-1, 1]^3, y =
    (x - centre) * scale (the box to [-1, 1]^3), and with ``contraction``
    (an unbounded scene) y / 2 for |y|_inf <= 1 and (2 - 1 / n) y / n / 2
    beyond, n = |y|_inf."""
    centre, scale = box_to_unit_cube(aabb)
    y = (np.asarray(x, float) - centre) * scale
    if not contraction:
        return y
    n = np.abs(y).max(axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        beyond = (2 - 1 / n) * (y / n)
    return np.where(n <= 1, y, beyond) * 0.5

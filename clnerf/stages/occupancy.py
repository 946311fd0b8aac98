"""Occupancy grid: which cells of the scene box hold anything, refreshed from
the density field (``kernels/occupancy.cl``), for :meth:`Sampler.march` to
leave empty space out (instant-NGP; nerfacc's ``OccGridEstimator``).

A G^3 grid of cells over the box holds a density estimate per cell,
``density: real [G^3]``, and the bitfield of occupied cells, ``bitfield:
uint32 [ceil(G^3 / 32)]`` (cell (i, j, k), i along x, is c = (i G + j) G + k;
its bit is bit c % 32 of word c / 32), and a coarse level of B^3 blocks of
8^3 cells, B = ceil(G / 8), ``block_bitfield: uint32 [ceil(B^3 / 32)]`` in
the same layout, a block occupied iff any of its cells is (the marcher jumps
over empty blocks), and the box of the occupied cells, ``occupied_box: int32
[6]``, cells [first, end) per axis (the marcher clips its rays to it).
Update u (the grid's u-th, from 0):

1. picks cells: all of them in the first ``warmup_updates`` updates, then the
   occupied ones and each other cell with probability ``fraction`` (Philox
   keyed by the seed at counter (c, 0, u, stream), so an update is a pure
   function of the seed, u, the bitfield before it and the field);
2. evaluates the field's density sigma_c at one uniformly jittered point of
   each picked cell (in [-1, 1]^3, the field's coordinates);
3. decays and refreshes the picked cells: ``density_c = max(density_c decay,
   sigma_c)`` (nerfacc: cells not picked keep their value);
4. thresholds: a cell is occupied iff ``density_c > min(mean_c density_c,
   opacity_threshold / step_size)``. A cell below ``opacity_threshold /
   step_size`` gives a march step of length step_size an opacity
   ``1 - exp(-sigma step_size) < opacity_threshold`` (0.01: instant-NGP's
   minimum optical thickness); the mean takes over while the field is still
   faint everywhere (early training), keeping the denser half or so;
5. rebuilds the coarse level and the occupied box from the bitfield.

Everything runs on the device; the one host read is the number of picked
cells (one int), which sizes the field's evaluation. The picks depend on the
bitfield only, so each update picks the next one's cells as it ends and
sends their number on its way (:meth:`Runtime.read_later`): by the next
update it has long arrived, and waiting for it never empties the queue
(the first update of a grid picks its own cells).
Before the first update
the grid is all occupied (``density`` 0), so marching then is uniform
marching. Densities are per world unit, like those the renderer composites.
"""

from __future__ import annotations

import math

import numpy as np

from .blocked import BLOCK, n_blocks
from .rays import philox_key
from .sampling import Sampler
from .stage import Stage

LOCAL_SIZE = 64  # work-group size of the per-cell kernels
REDUCE_GROUP = 128  # work-group size of the reductions (a build define)
REDUCE_GROUPS = 64  # work-groups of the first reduction pass (<= REDUCE_GROUP)
STEPS_PER_DIAGONAL = 1024  # default march step: the box diagonal / this
OCCUPANCY_BLOCK = 8  # cells along a side of a coarse block (kernels/common.h)
# The update rule's defaults (see OccupancyGrid's arguments)
DECAY = 0.95
OPACITY_THRESHOLD = 0.01
FRACTION = 0.25
WARMUP_UPDATES = 2


def default_step_size(aabb) -> float:
    """The march step in world units: the box diagonal / 1024 (instant-NGP's
    sqrt(3) / 1024 for its unit cube), at most 1024 samples per ray."""
    lo, hi = np.asarray(aabb[:3], float), np.asarray(aabb[3:], float)
    return float(np.linalg.norm(hi - lo)) / STEPS_PER_DIAGONAL


class OccupancyGrid(Stage):
    """Occupancy grid over the box ``aabb`` (see the module docstring).

    Args:
        rt: the runtime.
        dtype: float32 or float64 (of the densities and of the field).
        aabb: the scene box (xmin, ymin, zmin, xmax, ymax, zmax), world units.
        resolution: G, cells along each axis.
        step_size: the march step the threshold is meant for, world units
            (default :func:`default_step_size`); the renderer marches with it.
        decay: factor on a refreshed cell's old density.
        opacity_threshold: the largest opacity of one step in an empty cell.
        fraction: share of the unoccupied cells refreshed by each update
            after the warm-up.
        warmup_updates: first updates that refresh every cell (each one is
            G^3 field evaluations: 2M at G = 128).
        chunk: cells evaluated by one field call (bounds the field's memory).
        seed: key of the cell picks and jitter.
        source: replacement text of ``kernels/occupancy.cl`` (mutation tests).
    """

    kernel_file = "occupancy.cl"

    def __init__(self, rt, dtype, aabb, resolution: int = 128, step_size: float | None = None,
                 decay: float = DECAY, opacity_threshold: float = OPACITY_THRESHOLD,
                 fraction: float = FRACTION, warmup_updates: int = WARMUP_UPDATES,
                 chunk: int = 1 << 16, seed: int = 0,
                 source: str | None = None):
        if not 1 <= resolution <= 1024 or chunk < 1:
            raise ValueError(f"occupancy grid: need 1 <= resolution <= 1024 and chunk >= 1, "
                             f"got resolution={resolution}, chunk={chunk}")
        super().__init__(rt, dtype, source, REDUCE_GROUP=REDUCE_GROUP)
        self.aabb = tuple(float(v) for v in aabb)
        self.resolution = resolution
        self.step_size = float(step_size) if step_size else default_step_size(aabb)
        self.density_threshold = opacity_threshold / self.step_size
        self.decay, self.fraction, self.warmup_updates = decay, fraction, warmup_updates
        self.chunk, self.seed = chunk, seed
        self.n_cells = resolution**3
        self.block_resolution = -(-resolution // OCCUPANCY_BLOCK)
        size = np.subtract(self.aabb[3:], self.aabb[:3])
        self.cells_per_unit = resolution / size  # per world unit, per axis
        self.block_size = OCCUPANCY_BLOCK * size / resolution  # world units, per axis
        self.updates = 0
        # density: real [G^3]; bitfield: uint32 [ceil(G^3 / 32)]; block_bitfield:
        # uint32 [ceil(B^3 / 32)]; occupied_box: int32 [6]; threshold: real [1]
        self.density = rt.zeros(self.n_cells, self.dtype)
        self.bitfield = rt.to_device(all_occupied(self.n_cells))
        self.block_bitfield = rt.to_device(all_occupied(self.block_resolution**3))
        self.occupied_box = rt.to_device(np.array([0, 0, 0] + [resolution] * 3, np.int32))
        self.threshold = rt.zeros(1, self.dtype)
        # picks: int32 [G^3, 2] (start, count); cells: int32 [G^3]; picked: int32 [1]
        self._picks = rt.empty((self.n_cells, 2), np.int32)
        self._cells = rt.empty(self.n_cells, np.int32)
        self._picked = rt.empty(1, np.int32)
        # partial sums: real [REDUCE_GROUPS]
        self._partials = rt.empty(REDUCE_GROUPS, self.dtype)
        # the field's input: real [NB, 3, 16], NB = ceil(chunk / 16)
        self._positions = rt.empty((n_blocks(chunk), 3, BLOCK), self.dtype)
        self._sampler = Sampler(rt, self.dtype)
        self._n_picked = None  # the next update's pick count on its way, once an update made it

    def update(self, field):
        """Refresh the grid from ``field`` (see the module docstring).

        ``field.density(positions, n) -> sigma real [n]`` with blocked
        positions real [NB, 3, 16] in [-1, 1]^3; the update
        calls it chunk by chunk, so call this between training steps (it
        overwrites what the field saved for its backward). Waits for the
        number of cells the last update picked for it as it ended (the
        first update of a grid, or the first after :meth:`load_state` or
        :meth:`set_occupancy`, picks them itself and waits for the queue).
        """
        n_picked = int((self._n_picked or self._pick_cells()).result()[0])
        for first in range(0, n_picked, self.chunk):
            self._refresh_cells(field, first, min(self.chunk, n_picked - first))
        self._rebuild_bitfield()
        self.updates += 1
        self._n_picked = self._pick_cells()

    def state(self) -> dict:
        """What a checkpoint keeps of the grid, as host arrays: ``density``
        real [G^3], ``bitfield`` uint32 [ceil(G^3 / 32)] and ``updates`` (an
        int: the next update is a warm-up one while it is below
        ``warmup_updates``). The coarse level and the threshold are derived."""
        return {"density": self.density.get(), "bitfield": self.bitfield.get(),
                "updates": self.updates}

    def load_state(self, density: np.ndarray, bitfield: np.ndarray, updates: int):
        """Restore what :meth:`state` gave (ValueError naming the array that
        does not fit this grid) and rebuild the coarse level."""
        for name, array, shape, kind in (("density", density, self.density.shape, "f"),
                                         ("bitfield", bitfield, self.bitfield.shape, "u")):
            if array.shape != shape or array.dtype.kind != kind:
                raise ValueError(f"grid {name} is {array.dtype} {list(array.shape)}, this "
                                 f"grid's is {self.density.dtype if kind == 'f' else 'uint32'} "
                                 f"{list(shape)}")
        if not np.isfinite(density).all() or (density < 0).any():
            raise ValueError("grid density holds negative or non-finite values")
        self.density.set(np.ascontiguousarray(density, self.dtype))
        self.bitfield.set(np.ascontiguousarray(bitfield, np.uint32))
        self.updates = int(updates)
        self._rebuild_blocks()
        self._n_picked = None  # picked again from this bitfield

    def set_occupancy(self, occupied):
        """Mark the cells occupied by a host array (bool [G^3] in the flat cell
        order, or [G, G, G] indexed (i, j, k)) and rebuild the coarse level;
        the densities stay as they are."""
        self.bitfield.set(pack_bits(np.asarray(occupied, bool).reshape(-1)))
        self._rebuild_blocks()
        self._n_picked = None  # picked again from this bitfield

    def occupied_fraction(self) -> float:
        """Share of the cells marked occupied (reads the bitfield back)."""
        return int(np.bitwise_count(self.bitfield.get()).sum()) / self.n_cells

    def _pick_cells(self):
        """List the cells the next update refreshes in self._cells; returns
        their number on its way to the host (a PendingRead of int32 [1])."""
        n = self.n_cells
        self.rt.launch(self.kernel("occupancy_select"), n, LOCAL_SIZE, np.int32(n),
                       np.int32(self.updates < self.warmup_updates),
                       self.dtype.type(self.fraction), philox_key(self.seed),
                       np.uint32(self.updates), self.bitfield, self._picks)
        self._sampler.pack(self._picks, self._picked)
        self.rt.launch(self.kernel("occupancy_compact"), n, LOCAL_SIZE, np.int32(n),
                       self._picks, self._cells)
        return self.rt.read_later(self._picked)  # the update's one host read

    def _refresh_cells(self, field, first: int, n: int):
        """Evaluate the field in listed cells first .. first + n - 1 and
        fold the densities in."""
        blocks = n_blocks(n)
        positions = self._positions[:blocks]
        self.rt.launch(self.kernel("occupancy_cell_points"), blocks * BLOCK, LOCAL_SIZE,
                       np.int32(first), np.int32(n), np.int32(blocks * BLOCK),
                       np.int32(self.resolution), self.dtype.type(2 / self.resolution),
                       philox_key(self.seed), np.uint32(self.updates), self._cells, positions)
        sigma = field.density(positions, n)
        self.rt.launch(self.kernel("occupancy_decay_max"), n, LOCAL_SIZE, np.int32(first),
                       np.int32(n), self.dtype.type(self.decay), self._cells, sigma,
                       self.density)

    def _rebuild_bitfield(self):
        """threshold = min(mean density, density_threshold); bit c = density_c > it."""
        n = self.n_cells
        self.rt.launch(self.kernel("occupancy_partial_sums"), REDUCE_GROUPS * REDUCE_GROUP,
                       REDUCE_GROUP, np.int32(n), self.density, self._partials)
        self.rt.launch(self.kernel("occupancy_threshold"), REDUCE_GROUP, REDUCE_GROUP,
                       np.int32(REDUCE_GROUPS), np.int32(n),
                       self.dtype.type(self.density_threshold), self._partials,
                       self.threshold)
        words = self.bitfield.shape[0]
        self.rt.launch(self.kernel("occupancy_bitfield"), words, LOCAL_SIZE, np.int32(words),
                       np.int32(n), self.density, self.threshold, self.bitfield)
        self._rebuild_blocks()

    def _rebuild_blocks(self):
        """block_bitfield from bitfield (a block is occupied iff a cell of it
        is) and occupied_box, the box of the occupied cells."""
        words = self.block_bitfield.shape[0]
        self.rt.launch(self.kernel("occupancy_blocks"), words, LOCAL_SIZE, np.int32(words),
                       np.int32(self.resolution), np.int32(self.block_resolution),
                       self.bitfield, self.block_bitfield)
        self.rt.launch(self.kernel("occupancy_box"), REDUCE_GROUP, REDUCE_GROUP,
                       np.int32(self.bitfield.shape[0]), np.int32(self.resolution),
                       self.bitfield, self.occupied_box)


def pack_bits(occupied: np.ndarray) -> np.ndarray:
    """The bitfield (uint32 [ceil(n / 32)]) of bool [n]: bit c % 32 of word c / 32."""
    bits = np.zeros(math.ceil(occupied.size / 32) * 32, np.uint8)
    bits[:occupied.size] = occupied
    return np.packbits(bits, bitorder="little").view("<u4").astype(np.uint32)


def all_occupied(n_cells: int) -> np.ndarray:
    """The bitfield with the bits of cells 0 .. n-1 set."""
    return pack_bits(np.ones(n_cells, bool))

"""Multiresolution hash encoding (Mueller et al. 2022), ``kernels/encoding_hash.cl``.

L levels of F trainable features each. Level l is a grid of ``N_l`` cells per
axis, ``N_l = floor(N_min b^l)`` with ``b = exp((ln N_max - ln N_min) /
(L - 1))``. A position ``x in [-1, 1]^3`` maps to ``u = (x + 1) / 2``, clamped
to ``[0, 1]^3`` (positions outside the box take the value at the nearest
point of its surface), and to ``p = u N_l``; the cell's lower vertex is
``c = min(floor(p), N_l - 1)`` and the fraction ``w = p - c``. Vertex ``v``
is row ``offset_l + index_l(v)`` of one flat table ``real [rows, F]``::

    dense  ((N_l + 1)^3 <= 2^T):  index = v_x + (N_l + 1) (v_y + (N_l + 1) v_z)
    hashed (otherwise):           index = (v_x ^ 2654435761 v_y ^ 805459861 v_z) mod 2^T

(32-bit wrapping products), so a level has ``min((N_l + 1)^3, 2^T)`` rows.
Features are trilinear blends of the cell's 8 vertices::

    y[l F + f] = sum_{b in {0,1}^3} prod_axes (b ? w : 1 - w) table[row(c + b), f]

The backward adds ``weight_b dy[l F + f]`` into row ``row(c + b)`` for every
sample and corner; rows shared through hash collisions sum their
contributions. No gradient flows into the positions (nothing needs it).

Accumulation. Core OpenCL has no floating-point atomic add; two portable
ways are built (``accumulate``):

- ``"serial"``: one work-item owns a level and walks every sample block,
  adding plainly; levels have disjoint rows, so nothing races and no atomics
  are needed. L-way parallel: plenty for a CPU, far too little for a GPU.
  Lane by lane, the 8 corners of a lane together, a row's F features as one
  vector for F in {2, 4, 8, 16} (the kernel file has the measurements). The
  work-item zeros its level's rows first, so its adds find them in the
  cache (faster than clearing the table before the launch).
- ``"atomic"``: one work-item per (sample block, level), adding with a
  compare-and-swap loop on the value's bits (int32 for float32; int64,
  ``cl_khr_int64_base_atomics``, for float64), into the table cleared
  before the launch. Parallel in every sample: the choice for a GPU (not
  measured here: no GPU was at hand).

``"auto"`` takes serial on CPU devices and atomic elsewhere. Measured on PoCL
(2 cores, S = 262144, L = 16, F = 2, T = 19, float32, the 49 MB gradient
zeroed first in both): serial 52 ms, atomic ~340 ms for uniform positions
(46 and ~310 ms for samples along rays). A locked compare-and-swap costs
~20 cycles and serialises the core's memory traffic, so the atomic kernel
cannot overlap its cache misses; contention is not the issue on 2 cores.
Per-work-group partial tables were not built: each group would need its own
49 MB copy plus a reduction over all copies (a GPU has hundreds of groups),
and the serial kernel is the one-copy, no-reduction limit of that scheme.
Sorting (row, value) pairs would move ~67M pairs (0.5 GB) per step, several
times the whole serial backward.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pyopencl as cl

from .blocked import BLOCK, n_blocks
from .buffers import output
from .stage import Stage, vector_argument

FORWARD_LOCAL = (16, 1)  # (sample blocks, levels) per work-group; fixed: no recompiles
ATOMIC_LOCAL = (16, 1)   # work-items per group of the atomic backward
SERIAL_LOCAL = (1, 1)    # one work-item per level: the serial backward
GATHER_LOCAL = 4        # sample blocks per work-group of the gather (16: 2x slower on
                        # PoCL, 3.0 against 1.5 ms); fixed: no recompiles
GATHER_PARTS = 4         # parts a gather launch reads (kernels/encoding_hash.cl)
ACCUMULATE_MODES = ("auto", "serial", "atomic")
INIT_SCALE = 1e-4        # table entries start U(-1e-4, 1e-4) (the paper's choice)
MAX_LOG2_TABLE_SIZE = 24
MAX_RESOLUTION = 1 << 20  # vertex indices stay exact in float32 (< 2^24)


@dataclasses.dataclass(frozen=True)
class HashEncodingConfig:
    """Configuration of a hash grid (JSON-able: ``HashEncodingConfig(**d)``)."""

    n_levels: int = 16         # L, grid levels (coarse to fine)
    n_features: int = 2        # F, features stored per table row
    log2_table_size: int = 19  # T, a level has at most 2^T rows
    min_resolution: int = 16   # N_min, cells per axis of the coarsest level
    max_resolution: int = 2048  # N_max, cells per axis of the finest level

    def __post_init__(self):
        if self.n_levels < 1 or self.n_features < 1:
            raise ValueError(f"hash encoding: n_levels and n_features must be >= 1, "
                             f"got {self.n_levels} and {self.n_features}")
        if not 1 <= self.log2_table_size <= MAX_LOG2_TABLE_SIZE:
            raise ValueError(f"hash encoding: log2_table_size must be in "
                             f"1..{MAX_LOG2_TABLE_SIZE}, got {self.log2_table_size}")
        if not 1 <= self.min_resolution <= self.max_resolution <= MAX_RESOLUTION:
            raise ValueError(f"hash encoding: need 1 <= min_resolution <= max_resolution "
                             f"<= {MAX_RESOLUTION}, got {self.min_resolution} and "
                             f"{self.max_resolution}")
        if self.n_levels == 1 and self.min_resolution != self.max_resolution:
            raise ValueError("hash encoding: one level needs min_resolution == max_resolution")
        if self.n_rows * self.n_features >= 1 << 31:
            raise ValueError("hash encoding: the table must have fewer than 2^31 elements")

    @property
    def growth_factor(self) -> float:
        """b = exp((ln N_max - ln N_min) / (L - 1)); 1 for one level."""
        if self.n_levels == 1:
            return 1.0
        return math.exp((math.log(self.max_resolution) - math.log(self.min_resolution))
                        / (self.n_levels - 1))

    @property
    def resolutions(self) -> list[int]:
        """N_l = floor(N_min b^l), where a value within 1e-9 (relative) of an
        integer counts as that integer, so that the finest level gets exactly
        N_max despite the rounding of b^l (16 b^15 = 4095.99999999999 for
        N_min = 16, N_max = 4096)."""
        out = []
        for level in range(self.n_levels):
            value = self.min_resolution * self.growth_factor**level
            nearest = round(value)
            out.append(nearest if abs(value - nearest) <= 1e-9 * value else math.floor(value))
        return out

    @property
    def hashed(self) -> list[bool]:
        """Whether level l is hashed: its (N_l + 1)^3 vertices exceed 2^T rows."""
        return [(n + 1) ** 3 > 1 << self.log2_table_size for n in self.resolutions]

    @property
    def level_rows(self) -> list[int]:
        """Rows of level l: min((N_l + 1)^3, 2^T)."""
        return [min((n + 1) ** 3, 1 << self.log2_table_size) for n in self.resolutions]

    @property
    def level_offsets(self) -> list[int]:
        """First table row of each level."""
        return [sum(self.level_rows[:level]) for level in range(self.n_levels)]

    @functools.cached_property
    def n_rows(self) -> int:
        """Rows of the table (cached: every launch checks the table's shape)."""
        return sum(self.level_rows)

    @property
    def n_outputs(self) -> int:
        """L F output features, level-major."""
        return self.n_levels * self.n_features

    def init_table(self, seed: int, dtype=np.float32) -> np.ndarray:
        """real [rows, F], U(-1e-4, 1e-4) from numpy's generator seeded with ``seed``."""
        rng = np.random.default_rng(seed)
        shape = (self.n_rows, self.n_features)
        return rng.uniform(-INIT_SCALE, INIT_SCALE, shape).astype(dtype)

    def defines(self) -> dict:
        """Build defines of kernels/encoding_hash.cl (the per-level lists as C
        initialisers)."""
        def c_list(values):
            return ",".join(str(int(v)) for v in values)

        return dict(N_LEVELS=self.n_levels, N_FEATURES=self.n_features,
                    LOG2_TABLE_SIZE=self.log2_table_size,
                    LEVEL_RESOLUTIONS=c_list(self.resolutions),
                    LEVEL_OFFSETS=c_list(self.level_offsets + [self.n_rows]),
                    LEVEL_HASHED=c_list(self.hashed))


def choose_accumulate(accumulate: str, device, real: str) -> str:
    """The backward's accumulation on a device: "serial" or "atomic".

    "auto" is serial on CPUs and atomic elsewhere (see the module doc).
    Atomic float64 needs cl_khr_int64_base_atomics; without it the serial
    kernel, which needs no atomics, is used.
    """
    if accumulate not in ACCUMULATE_MODES:
        raise ValueError(f"hash encoding: accumulate must be one of {ACCUMULATE_MODES}, "
                         f"got {accumulate!r}")
    if accumulate == "auto":
        accumulate = "serial" if device.type & cl.device_type.CPU else "atomic"
    if (accumulate == "atomic" and real == "double"
            and "cl_khr_int64_base_atomics" not in device.extensions):
        accumulate = "serial"
    return accumulate


class HashEncoding(Stage):
    """Forward and backward (into the table) of the hash encoding, blocked.

    Args:
        rt: the runtime; dtype: float32 or float64.
        config: a :class:`HashEncodingConfig` (L, F, T are build defines).
        accumulate: "auto", "serial" or "atomic" (see the module doc).
        source: replacement text of kernels/encoding_hash.cl (mutation tests).
    """

    kernel_file = "encoding_hash.cl"

    def __init__(self, rt=None, dtype="float", config: HashEncodingConfig | None = None,
                 accumulate: str = "auto", source=None):
        config = config or HashEncodingConfig()
        super().__init__(rt, dtype, source, **config.defines())
        self.config = config
        self.accumulate = choose_accumulate(accumulate, self.rt.device, self.real)
        self.defines["GRAD_ATOMIC"] = int(self.accumulate == "atomic")
        self._forward_kernel = self.kernel("hash_encode_forward")
        self._backward_kernel = self.kernel("hash_encode_backward")
        self._gather_kernel = self.kernel("hash_encode_gather")

    def init_table(self, seed: int):
        """A fresh table on the device: real [rows, F], U(-1e-4, 1e-4)."""
        return self.rt.to_device(self.config.init_table(seed, self.dtype))

    def _check(self, name: str, array, shape):
        self.check_dtype(**{name: array})
        if tuple(array.shape) != tuple(shape):
            raise ValueError(f"hash encoding: {name} must have shape {list(shape)}, "
                             f"got {list(array.shape)}")

    def forward(self, x, table, n_samples: int, out=None, limit=None):
        """Features of the first n_samples positions; padded samples give 0.

        x: real [NB, 3, 16] in [-1, 1]; table: real [rows, F]; limit: int32
        [1] device bound on n_samples, or None (:meth:`Stage.bound`).
        Returns y: real [NB, L F, 16].
        """
        blocks = n_blocks(n_samples)
        self._check("x", x, (blocks, 3, BLOCK))
        self._check("table", table, (self.config.n_rows, self.config.n_features))
        # y: real [NB, L F, 16]
        y = output(self.rt, out, (blocks, self.config.n_outputs, BLOCK), self.dtype, "y")
        self.rt.launch(self._forward_kernel, (blocks, self.config.n_levels), FORWARD_LOCAL,
                       np.int32(n_samples), self.bound(limit), x, table, y)
        return y

    def gather(self, parts, sources, count, n_samples: int, out=None):
        """Features that :meth:`forward` computed already, rearranged:
        ``y[s] = y_from[sources[s] - first]`` for each ``s < count[0]``, from
        the part ``(first, y_from)`` whose M slots from ``first`` on hold
        ``sources[s]``; 0 for the slots from count[0] up to n_samples;
        samples no part holds keep what ``out`` holds (the network pass of
        a cut batch takes its density pass's features, a part for each
        round: ~1 ms where encoding 65k samples again takes ~16 ms at
        800x800 on two cores).

        parts: [(first, y_from real [ceil(M / 16), L F, 16])], their slot
        ranges disjoint; sources: int32 [>= n_samples], slots of the
        density pass (read below count[0] only); count: int32 [1] (on the
        device). Returns y: real [NB, L F, 16].
        """
        blocks = n_blocks(n_samples)
        for _, y_from in parts:
            self.check_dtype(y_from=y_from)
        if sources.dtype != np.int32 or count.dtype != np.int32 or sources.shape[0] < n_samples:
            raise ValueError(f"hash encoding gather: need int32 sources [>= {n_samples}] and "
                             f"count [1], got {sources.dtype} {list(sources.shape)} and "
                             f"{count.dtype}")
        # y: real [NB, L F, 16]
        y = output(self.rt, out, (blocks, self.config.n_outputs, BLOCK), self.dtype, "y")
        for group in range(0, max(len(parts), 1), GATHER_PARTS):
            chosen = list(parts[group:group + GATHER_PARTS])
            unused = GATHER_PARTS - len(chosen)  # size 0: never read
            firsts = [first for first, _ in chosen] + [0] * unused
            sizes = [y_from.shape[0] * BLOCK for _, y_from in chosen] + [0] * unused
            buffers = [y_from for _, y_from in chosen] + [y] * unused
            self.rt.launch(self._gather_kernel, blocks, GATHER_LOCAL, np.int32(n_samples),
                           sources, count, vector_argument("int4", firsts),
                           vector_argument("int4", sizes), *buffers, y)
        return y

    def backward(self, x, dy, n_samples: int, out=None, limit=None):
        """d loss / d table from dy; rows no sample touches get 0.

        x: real [NB, 3, 16]; dy: real [NB, L F, 16]; limit: int32 [1] device
        bound on n_samples, or None (:meth:`Stage.bound`).
        Returns grad_table: real [rows, F] (``out`` is overwritten).
        """
        blocks = n_blocks(n_samples)
        self._check("x", x, (blocks, 3, BLOCK))
        self._check("dy", dy, (blocks, self.config.n_outputs, BLOCK))
        # grad_table: real [rows, F]
        grad = output(self.rt, out, (self.config.n_rows, self.config.n_features),
                      self.dtype, "grad_table")
        if self.accumulate == "atomic":
            self.rt.clear(grad)  # the serial kernel clears each level's rows itself
            items, per_item, local = blocks, 1, ATOMIC_LOCAL
        else:
            items, per_item, local = 1, max(blocks, 1), SERIAL_LOCAL
        self.rt.launch(self._backward_kernel, (items, self.config.n_levels), local,
                       np.int32(n_samples), np.int32(per_item), self.bound(limit), x, dy, grad)
        return grad

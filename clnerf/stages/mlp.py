"""Dense layers and MLPs on blocked activations (kernels/mlp.cl).

A :class:`DenseLayer` computes, for n samples in the blocked layout
``real [NB, F, 16]`` (:mod:`clnerf.stages.blocked`)::

    z = x W^T + b,    y = act(z),    act in {none, relu, sigmoid}

with ``W`` row-major ``[O, I]`` (torch's Linear convention). A skip layer
reads a second input ``x_skip`` whose features follow those of ``x``:
``z = x W1^T + x_skip W2^T + b`` with ``W = [W1 | W2]``, no concatenation
copy. With ``dz = dy * act'(z)`` taken from the saved output
(``relu' = [y > 0]``, ``sigmoid' = y (1 - y)``), the backward is::

    dx = dz W1,   dx_skip = dz W2,   dW = dz^T [x | x_skip],   db = sum_n dz

One backward kernel runs one work-group per chunk of sample blocks: it
stages the chunk's dz and inputs in local memory (reading dy, y and x once
for all three products), computes the chunk's dx and dx_skip and writes its
partial sums of dW and db; a second kernel adds the chunks, so the reduction
over the samples needs no atomics. An :class:`MLP` chains dense layers built from
an :class:`MLPConfig` and owns their parameters, gradients and activations.

A small network (no skip, at most FUSED_MAX_LAYERS layers, every width at
most FUSED_MAX_WIDTH) runs fused: one forward kernel carries a sample block
through every layer in private memory, one backward kernel stages a chunk of
blocks once and runs the whole chain ``dz_{l-1} = (dz_l W_l) * act'(y_{l-1})``
with every layer's partial ``dW_l``, ``db_l`` in local memory. The per-layer
path runs the others (and any network when asked to).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

from .blocked import BLOCK, n_blocks
from .buffers import output
from .stage import Stage

ACTIVATIONS = {"none": 0, "relu": 1, "sigmoid": 2}  # ACT_* in kernels/mlp.cl

# Register blocks (build-time defines of kernels/mlp.cl): a work-item keeps
# FWD_OUTPUTS x FWD_BLOCKS (forward: outputs x sample blocks), DX_INPUTS x
# DX_BLOCKS (dx) or DW_OUTPUTS x DW_INPUTS (dW tile) real16 accumulators,
# which must stay in vector registers. With 512-bit vectors (AVX-512: 32
# registers, a float real16 in one) the wide blocks (16 accumulators) ran
# best; with 256-bit vectors (AVX2: 16 registers, a float real16 in two)
# they spill, and the narrow blocks (4 accumulators, 8 registers) ran ngp's
# fused networks 1.8x and 256-wide layers 2.2x faster (AMD EPYC with AVX2,
# PoCL 3.0; (2..8) x (1..2) blocks measured). See register_blocks.
WIDE_REGISTER_BLOCKS = dict(FWD_OUTPUTS=8, FWD_BLOCKS=2, DX_INPUTS=8, DX_BLOCKS=2,
                            DW_OUTPUTS=4, DW_INPUTS=4)
NARROW_REGISTER_BLOCKS = dict(FWD_OUTPUTS=4, FWD_BLOCKS=1, DX_INPUTS=4, DX_BLOCKS=1,
                              DW_OUTPUTS=2, DW_INPUTS=2)
WIDE_VECTOR_BITS = 512

# Fixed local sizes (on PoCL a new local size costs a compile).
FORWARD_LOCAL = (1, 16)
BACKWARD_LOCAL = 16  # work-items sharing one staged chunk
SUM_LOCAL = 16

# Local memory staging one chunk of the backward: a chunk of C sample blocks
# takes C (n_out + n_in + n_skip + 1) real16s. 1 MiB stays in the L2 cache of
# the CPUs here; a chunk has at most MAX_CHUNK_BLOCKS blocks (longer chunks
# gained nothing measurable and cut the parallelism at small n).
STAGE_BYTES = 1 << 20
MAX_CHUNK_BLOCKS = 64

# Fused networks (kernels/mlp.cl, N_LAYERS builds): MAX_LAYERS there.
FUSED_MAX_LAYERS = 4
FUSED_MAX_WIDTH = 128
FUSED_FORWARD_LOCAL = 16
FUSED_MAX_CHUNK_BLOCKS = 32


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def register_blocks(device, dtype) -> dict:
    """The register blocks (defines) for ``device``'s native vectors of
    ``dtype``: wide where one holds WIDE_VECTOR_BITS, else narrow (AVX2,
    float64 on AVX2, GPUs and simulators, whose native width is 1)."""
    dtype = np.dtype(dtype)
    lanes = (device.native_vector_width_double if dtype == np.float64
             else device.native_vector_width_float)
    wide = lanes * dtype.itemsize * 8 >= WIDE_VECTOR_BITS
    return dict(WIDE_REGISTER_BLOCKS if wide else NARROW_REGISTER_BLOCKS)


def partial_rows(rt, dtype, chunks: int, size: int):
    """Scratch real [chunks, size rounded up to 16] for per-chunk partial sums."""
    return rt.empty((chunks, _ceil_div(size, BLOCK) * BLOCK), dtype)


def sum_chunks(rt, kernel, partial, chunks: int, total):
    """total = sum of the first ``chunks`` rows of partial (zero if none),
    with ``kernel`` a dense_sum_partials of kernels/mlp.cl."""
    rt.launch(kernel, _ceil_div(total.size, BLOCK), SUM_LOCAL,
              # partial: real16 [chunks][stride / 16]; total: real [size]
              partial, partial.shape[1] // BLOCK, chunks, total, total.size)


def stage_vectors(rt, dtype, rows: int, what: str) -> int:
    """real16s of local memory for staging backward chunks (STAGE_VECTORS),
    with ``rows`` real16s staged per sample block."""
    stage_bytes = min(STAGE_BYTES, rt.device.local_mem_size)
    vector_bytes = BLOCK * dtype.itemsize
    if stage_bytes < rows * vector_bytes:
        raise ValueError(f"the backward of {what} needs {rows * vector_bytes} bytes of "
                         f"local memory; {rt.device.name} has {stage_bytes}")
    return stage_bytes // vector_bytes


class DenseGrads(NamedTuple):
    """Gradients of a dense layer; an input gradient not asked for is None."""

    dx: object  # real [NB, n_in, 16] blocked
    dweight: object  # real [n_out, n_in + n_skip]
    dbias: object  # real [n_out]
    dx_skip: object = None  # real [NB, n_skip, 16] blocked


class DenseLayer(Stage):
    """``y = act(x W1^T + x_skip W2^T + b)`` on blocked activations.

    Args:
        rt: the runtime; dtype: float32 or float64.
        n_in: features of the input ``x``.
        n_out: output features.
        activation: "none", "relu" or "sigmoid".
        n_skip: features of a second input concatenated after ``x`` (a skip
            connection); 0 for a plain layer.
        source: replacement text of kernels/mlp.cl (mutation tests).
    """

    kernel_file = "mlp.cl"

    def __init__(self, rt=None, dtype="float", n_in: int = 1, n_out: int = 1,
                 activation: str = "none", n_skip: int = 0, source=None):
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation {activation!r} is not supported; "
                             f"use one of {sorted(ACTIVATIONS)}")
        if n_in < 1 or n_out < 1 or n_skip < 0:
            raise ValueError(f"bad layer sizes n_in={n_in}, n_out={n_out}, n_skip={n_skip}")
        super().__init__(rt, dtype, source, ACTIVATION=ACTIVATIONS[activation])
        self.defines.update(register_blocks(self.rt.device, self.dtype))
        self.n_in, self.n_out, self.n_skip = n_in, n_out, n_skip
        self.activation = activation
        self.defines["STAGE_VECTORS"] = self._stage_vectors()
        self._partial_w = self._partial_b = None  # reduction scratch, grown on demand

    # Kernels are built on first use: the layers of a fused MLP never build theirs.
    @functools.cached_property
    def _forward_kernel(self):
        return self.kernel("dense_forward")

    @functools.cached_property
    def _backward_kernel(self):
        return self.kernel("dense_backward")

    @functools.cached_property
    def _sum_kernel(self):
        return self.kernel("dense_sum_partials")

    @property
    def weight_shape(self) -> tuple[int, int]:
        return (self.n_out, self.n_in + self.n_skip)

    # -- argument checks ----------------------------------------------------
    def _check(self, name: str, array, shape):
        self.check_dtype(**{name: array})
        if tuple(array.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {list(shape)}, got {list(array.shape)}")

    def _check_inputs(self, n: int, x, x_skip, weight):
        if (x_skip is None) != (self.n_skip == 0):
            raise ValueError("x_skip must be given exactly when the layer has n_skip > 0")
        nb = n_blocks(n)
        self._check("x", x, (nb, self.n_in, BLOCK))
        if x_skip is not None:
            self._check("x_skip", x_skip, (nb, self.n_skip, BLOCK))
        self._check("weight", weight, self.weight_shape)

    # -- forward ------------------------------------------------------------
    def forward(self, x, weight, bias, n: int, x_skip=None, out=None, limit=None):
        """``y = act(x W1^T + x_skip W2^T + b)`` for n samples.

        Args:
            x: real [NB, n_in, 16] blocked; x_skip: real [NB, n_skip, 16]
                blocked (skip layers only).
            weight: real [n_out, n_in + n_skip]; bias: real [n_out].
            n: true sample count (NB = ceil(n / 16)).
            out: optional preallocated y.
            limit: int32 [1] device bound on n, or None (:meth:`Stage.bound`).

        Returns:
            y: real [NB, n_out, 16] blocked, padded lanes zero.
        """
        self._check_inputs(n, x, x_skip, weight)
        self._check("bias", bias, (self.n_out,))
        nb = n_blocks(n)
        y = output(self.rt, out, (nb, self.n_out, BLOCK), self.dtype, "out")
        self.rt.launch(self._forward_kernel,
                       (_ceil_div(self.n_out, self.defines["FWD_OUTPUTS"]),
                        _ceil_div(nb, self.defines["FWD_BLOCKS"])), FORWARD_LOCAL,
                       # x: real16 [NB][n_in]; x_skip: real16 [NB][n_skip]
                       x, self.n_in, x if x_skip is None else x_skip, self.n_skip,
                       # weight: real [n_out][n_in + n_skip]; bias: real [n_out]
                       weight, bias,
                       # y: real16 [NB][n_out]; limit: int32 [1]
                       y, self.n_out, n, self.bound(limit))
        return y

    # -- backward -----------------------------------------------------------
    def backward(self, dy, y, x, weight, n: int, x_skip=None, need_dx: bool = True,
                 need_dx_skip: bool = True, accumulate_dx: bool = False,
                 out: DenseGrads | None = None, limit=None) -> DenseGrads:
        """Gradients through :meth:`forward` from ``dy = dL/dy``.

        Args:
            dy: real [NB, n_out, 16] blocked, padded lanes zero.
            y: real [NB, n_out, 16], the forward's output (act' is taken from it).
            x, x_skip, weight, n, limit: the forward's inputs.
            need_dx, need_dx_skip: compute dx / dx_skip; nothing is computed
                for an input gradient that is not needed.
            accumulate_dx: add dx and dx_skip into the buffers given in ``out``
                instead of overwriting them (for an input read by several
                layers). The parameter gradients are always overwritten.
            out: optional DenseGrads of preallocated buffers (None fields are
                allocated).

        Returns:
            DenseGrads(dx real [NB, n_in, 16] or None, dweight real
            [n_out, n_in + n_skip], dbias real [n_out], dx_skip real
            [NB, n_skip, 16] or None).
        """
        self._check_inputs(n, x, x_skip, weight)
        nb = n_blocks(n)
        self._check("dy", dy, (nb, self.n_out, BLOCK))
        self._check("y", y, (nb, self.n_out, BLOCK))
        out = out or DenseGrads(None, None, None)
        need_dx_skip = need_dx_skip and x_skip is not None
        if accumulate_dx and ((need_dx and out.dx is None)
                              or (need_dx_skip and out.dx_skip is None)):
            raise ValueError("accumulate_dx needs the input-gradient buffers in out")
        dx = self._input_grad_buffer(out.dx, self.n_in, n, "dx") if need_dx else None
        dx_skip = (self._input_grad_buffer(out.dx_skip, self.n_skip, n, "dx_skip")
                   if need_dx_skip else None)
        dweight = output(self.rt, out.dweight, self.weight_shape, self.dtype, "dweight")
        dbias = output(self.rt, out.dbias, (self.n_out,), self.dtype, "dbias")
        chunk_blocks = self.chunk_blocks()
        chunks = _ceil_div(nb, chunk_blocks)
        partial_w, partial_b = self.partials(chunks)
        if chunks:
            self.rt.launch(self._backward_kernel, (BACKWARD_LOCAL, chunks),
                           (BACKWARD_LOCAL, 1),  # one work-group per chunk
                           # dy, y: real16 [NB][n_out]
                           dy, y, self.n_out,
                           # x: real16 [NB][n_in]; x_skip: real16 [NB][n_skip]
                           x, self.n_in, x if x_skip is None else x_skip, self.n_skip,
                           # weight: real [n_out][n_in + n_skip]; limit: int32 [1]
                           weight, n, self.bound(limit), chunk_blocks,
                           # dx: real16 [NB][n_in]; dx_skip: real16 [NB][n_skip]
                           partial_w if dx is None else dx, int(need_dx),
                           partial_w if dx_skip is None else dx_skip, int(need_dx_skip),
                           int(accumulate_dx),
                           # partial_w: real [chunks][w_stride]; partial_b: real [chunks][b_stride]
                           partial_w, partial_w.shape[1], partial_b, partial_b.shape[1])
        self.sum_chunks(partial_w, chunks, dweight)
        self.sum_chunks(partial_b, chunks, dbias)
        return DenseGrads(dx, dweight, dbias, dx_skip)

    def _input_grad_buffer(self, out, features: int, n: int, name: str):
        return output(self.rt, out, (n_blocks(n), features, BLOCK), self.dtype, name)

    def _stage_vectors(self) -> int:
        """real16s of local memory staging one chunk (STAGE_VECTORS)."""
        return stage_vectors(self.rt, self.dtype, self._staged_rows(),
                             f"a {self.n_in}+{self.n_skip}->{self.n_out} layer")

    def _staged_rows(self) -> int:
        """Staged real16s per sample block: dz, x, x_skip and the constant 1."""
        return self.n_out + self.n_in + self.n_skip + 1

    def chunk_blocks(self) -> int:
        """Sample blocks per chunk of the backward."""
        return min(MAX_CHUNK_BLOCKS, self.defines["STAGE_VECTORS"] // self._staged_rows())

    def partials(self, chunks: int):
        """Scratch real [chunks, P rounded up to 16] for the weight (P = O I) and
        bias (P = O) partial sums, reused while large enough."""
        if self._partial_w is None or self._partial_w.shape[0] < chunks:
            self._partial_w = partial_rows(self.rt, self.dtype, chunks,
                                           self.n_out * (self.n_in + self.n_skip))
            self._partial_b = partial_rows(self.rt, self.dtype, chunks, self.n_out)
        return self._partial_w, self._partial_b

    def sum_chunks(self, partial, chunks: int, total):
        """total = sum of the first ``chunks`` rows of partial (zero if none)."""
        sum_chunks(self.rt, self._sum_kernel, partial, chunks, total)


# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    """A stack of dense layers; JSON-able through dataclasses.asdict."""

    n_in: int  # input features
    width: int  # features of every hidden layer
    depth: int  # hidden layers (the output layer comes on top)
    n_out: int  # output features
    skip: int | None = None  # layer (1 <= skip <= depth) whose input is [h, network input]
    n_extra: int = 0  # features of a second input the first layer reads beside x (no gradient)
    hidden_activation: str = "relu"  # act of the hidden layers
    output_activation: str = "none"  # act of the output layer

    def layer_sizes(self) -> list[tuple[int, int, int]]:
        """(n_in, n_skip, n_out) of each of the depth + 1 layers."""
        if self.depth < 1:
            raise ValueError(f"depth must be >= 1, got {self.depth}")
        if self.skip is not None and not 1 <= self.skip <= self.depth:
            raise ValueError(f"skip must be None or in [1, {self.depth}], got {self.skip}")
        return [(self.n_in if layer == 0 else self.width,
                 self.n_in if layer == self.skip else (self.n_extra if layer == 0 else 0),
                 self.width if layer < self.depth else self.n_out)
                for layer in range(self.depth + 1)]

    def max_width(self) -> int:
        """The most features any layer reads or writes."""
        return max(max(i + s, o) for i, s, o in self.layer_sizes())

    def fusable(self) -> bool:
        """Whether the fused kernels can run this network: no skip layer, at
        most FUSED_MAX_LAYERS layers, no width above FUSED_MAX_WIDTH."""
        return (self.skip is None and len(self.layer_sizes()) <= FUSED_MAX_LAYERS
                and self.max_width() <= FUSED_MAX_WIDTH)


class FusedMLPKernels(Stage):
    """The fused forward and backward of one network shape (kernels/mlp.cl
    built with N_LAYERS): layer sizes and activations are compile-time.

    Args:
        rt, dtype: as DenseLayer; config: a fusable MLPConfig.
        source: replacement text of kernels/mlp.cl (mutation tests).
    """

    kernel_file = "mlp.cl"

    def __init__(self, rt, dtype, config: MLPConfig, source=None):
        if not config.fusable():
            raise ValueError(f"{config} cannot run fused: it needs no skip layer, at most "
                             f"{FUSED_MAX_LAYERS} layers and widths <= {FUSED_MAX_WIDTH}")
        sizes = config.layer_sizes()
        activations = [config.hidden_activation] * config.depth + [config.output_activation]
        pad = [0] * (FUSED_MAX_LAYERS - len(sizes))

        def listed(values):
            return ",".join(str(v) for v in list(values) + pad)

        super().__init__(rt, dtype, source, N_LAYERS=len(sizes), N_INPUT=config.n_in,
                         LAYER_IN=listed(i + s for i, s, _ in sizes),
                         LAYER_OUT=listed(o for _, _, o in sizes),
                         LAYER_ACT=listed(ACTIVATIONS[a] for a in activations),
                         MAX_WIDTH=config.max_width())
        self.defines.update(register_blocks(self.rt.device, self.dtype))
        rows = self.staged_rows(config)
        self.defines["STAGE_VECTORS"] = stage_vectors(self.rt, self.dtype, rows,
                                                      f"the fused MLP {config}")
        self.chunk_blocks = min(FUSED_MAX_CHUNK_BLOCKS, self.defines["STAGE_VECTORS"] // rows)
        self.forward = self.kernel("mlp_forward")
        self.backward = self.kernel("mlp_backward")
        self.sum_partials = self.kernel("dense_sum_partials")

    @staticmethod
    def staged_rows(config: MLPConfig) -> int:
        """real16s the backward stages per sample block: each layer's input,
        a ones row and its dz."""
        return sum(i + s + 1 + o for i, s, o in config.layer_sizes())

    @classmethod
    def fits(cls, rt, dtype, config: MLPConfig) -> bool:
        """Whether one sample block of the backward's staging fits the
        device's local memory (a colour network of two 64-wide hidden
        layers takes 36.75 KiB in float64: more than Oclgrind's 32 KiB, or
        many GPUs' 32-48 KiB)."""
        stage_bytes = min(STAGE_BYTES, rt.device.local_mem_size)
        return cls.staged_rows(config) * BLOCK * np.dtype(dtype).itemsize <= stage_bytes


class MLP:
    """Dense layers with their parameters, gradients and activations on the device.

    Parameters start as torch's default Linear init, weights and biases
    ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``, drawn from a seeded numpy
    generator. :meth:`forward` keeps every layer's output for
    :meth:`backward`; buffers grow to the largest sample count seen and are
    reused, so a training step allocates nothing.

    Args:
        rt: the runtime; dtype: float32 or float64; config: an MLPConfig.
        seed: seed of the parameter initialisation.
        fused: run the fused kernels (default: when config.fusable() and their
            backward's staging fits the device's local memory) or the
            per-layer ones.
        source: replacement text of kernels/mlp.cl for the fused kernels
            (mutation tests).
    """

    def __init__(self, rt, dtype, config: MLPConfig, seed: int = 0, fused: bool | None = None,
                 source=None):
        self.config = config
        self.layers = [
            DenseLayer(rt, dtype, n_in, n_out,
                       config.hidden_activation if layer < config.depth
                       else config.output_activation, n_skip)
            for layer, (n_in, n_skip, n_out) in enumerate(config.layer_sizes())]
        self.rt, self.dtype = self.layers[0].rt, self.layers[0].dtype
        initial = [self.rt.to_device(a.astype(self.dtype))
                   for a in self.initial_parameters(config, seed)]
        self.weights, self.biases = initial[::2], initial[1::2]
        self.weight_grads = [self.rt.empty(w.shape, self.dtype) for w in self.weights]
        self.bias_grads = [self.rt.empty(b.shape, self.dtype) for b in self.biases]
        self._capacity = 0  # sample blocks the activation buffers hold
        self._x = self._extra = None  # the inputs of the last forward
        self._limit = None  # and its bound
        self._for_backward = False  # whether it kept every activation for a backward
        if fused is None:
            fused = config.fusable() and FusedMLPKernels.fits(self.rt, self.dtype, config)
        self.fused = FusedMLPKernels(self.rt, self.dtype, config, source) if fused else None

    @staticmethod
    def initial_parameters(config: MLPConfig, seed: int) -> list[np.ndarray]:
        """The float64 draws a new MLP starts from: [W_0, b_0, W_1, b_1, ...],
        each U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
        rng = np.random.default_rng(seed)
        parameters = []
        for n_in, n_skip, n_out in config.layer_sizes():
            bound = 1.0 / np.sqrt(n_in + n_skip)
            parameters += [rng.uniform(-bound, bound, (n_out, n_in + n_skip)),
                           rng.uniform(-bound, bound, n_out)]
        return parameters

    def parameters(self) -> list[tuple[object, object]]:
        """(parameter, gradient) buffer pairs: the weight and bias of each layer."""
        pairs = []
        for w, b, dw, db in zip(self.weights, self.biases, self.weight_grads, self.bias_grads):
            pairs += [(w, dw), (b, db)]
        return pairs

    def _grow(self, nb: int):
        """Activation and gradient buffers for at least nb sample blocks."""
        if nb <= self._capacity:
            return
        # outputs[l]: real [NB, n_out of layer l, 16]
        self._outputs = [self.rt.empty((nb, layer.n_out, BLOCK), self.dtype)
                         for layer in self.layers]
        # ping-pong gradients of the hidden activations: real [NB, width, 16]
        # (the per-layer backward only: the fused one keeps them in local memory)
        self._hidden_grads = [] if self.fused else [
            self.rt.empty((nb, self.config.width, BLOCK), self.dtype) for _ in range(2)]
        # dL/dx: real [NB, n_in, 16]
        self._input_grad = self.rt.empty((nb, self.config.n_in, BLOCK), self.dtype)
        self._capacity = nb

    def forward(self, x, n: int, extra=None, limit=None, outputs: int | None = None):
        """Network output for n samples.

        Args:
            x: real [NB, n_in, 16] blocked; read again by :meth:`backward`, so
                it must stay unchanged until then.
            extra: real [NB, n_extra, 16] blocked, read by the first layer
                beside x (only when config.n_extra > 0; e.g. a direction
                encoding). It gets no gradient and must also stay unchanged.
            limit: int32 [1] device bound on n, or None (:meth:`Stage.bound`);
                :meth:`backward` keeps it.
            outputs: None (or n_out) for a forward the backward follows;
                k < n_out for the first k outputs alone, with no backward
                after it (the fused kernels then compute and store those
                only, and none of the hidden activations; the per-layer ones
                still compute everything).
        Returns:
            real [NB, n_out, 16] blocked, owned by the MLP (overwritten by the
            next forward); with ``outputs``, only its first rows hold values.
        """
        nb = n_blocks(n)
        self._grow(nb)
        if (extra is None) != (self.config.n_extra == 0):
            raise ValueError(f"MLP: config.n_extra is {self.config.n_extra}, so the extra "
                             f"input must be {'given' if self.config.n_extra else 'None'}")
        if outputs is not None and not 1 <= outputs <= self.config.n_out:
            raise ValueError(f"MLP: outputs must be None or in [1, {self.config.n_out}], "
                             f"got {outputs}")
        self._for_backward = outputs is None or outputs == self.config.n_out
        self._x, self._extra, self._limit = x, extra, limit
        if self.fused:
            return self._fused_forward(x, extra, n, limit, self.config.n_out
                                       if self._for_backward else outputs)
        h = x
        for index, (layer, w, b, y) in enumerate(zip(self.layers, self.weights, self.biases,
                                                     self._outputs)):
            h = layer.forward(h, w, b, n, x_skip=self._skip_input(index), out=y[:nb],
                              limit=limit)
        return h

    def _padded(self, buffers):
        """buffers padded to FUSED_MAX_LAYERS with the first (unused by the kernel)."""
        return list(buffers) + [buffers[0]] * (FUSED_MAX_LAYERS - len(buffers))

    def _fused_forward(self, x, extra, n: int, limit, outputs: int):
        nb = n_blocks(n)
        params = [a for pair in zip(self._padded(self.weights), self._padded(self.biases))
                  for a in pair]
        self.rt.launch(self.fused.forward,
                       _ceil_div(nb, self.fused.defines["FWD_BLOCKS"]), FUSED_FORWARD_LOCAL,
                       # x: real16 [NB][n_in]; extra: real16 [NB][n_extra]
                       x, x if extra is None else extra,
                       # w_l: real [n_out_l][n_in_l]; b_l: real [n_out_l], layers 0..3
                       *params,
                       # y_l: real16 [NB][n_out_l], layers 0..3; limit: int32 [1]
                       *self._padded(self._outputs), n, self.fused.bound(limit), outputs)
        return self._outputs[-1][:nb]

    def _skip_input(self, index: int):
        """The second input of layer ``index``: the extra input for layer 0,
        the network input for the skip layer, None for the others."""
        if not self.layers[index].n_skip:
            return None
        return self._extra if index == 0 else self._x

    def backward(self, dy, n: int, need_dx: bool = False):
        """Parameter gradients (into :attr:`weight_grads` and :attr:`bias_grads`)
        from ``dy = dL/d(output)`` of the last forward, over the same n samples
        (and within its bound).

        Args:
            dy: real [NB, n_out, 16] blocked, padded lanes zero.
            need_dx: also compute dL/dx (through the first layer and the skip).
        Returns:
            dL/dx real [NB, n_in, 16] blocked (owned by the MLP), or None.
        """
        if not self._for_backward:
            raise RuntimeError("MLP.backward: the last forward computed some outputs alone "
                               "(forward(outputs=k)) and kept nothing for a backward")
        nb = n_blocks(n)
        x = self._x
        input_grad = self._input_grad[:nb] if need_dx else None
        if self.fused:
            self._fused_backward(dy, input_grad, n)
            return input_grad
        grad = dy
        for index in reversed(range(len(self.layers))):
            layer, first = self.layers[index], index == 0
            g = layer.backward(
                grad, self._outputs[index][:nb],
                x if first else self._outputs[index - 1][:nb], self.weights[index], n,
                x_skip=self._skip_input(index),
                # the extra input of the first layer never needs a gradient
                need_dx=need_dx or not first, need_dx_skip=need_dx and not first,
                # the first layer adds its dx to the skip layer's dx_skip
                accumulate_dx=first and need_dx and self.config.skip is not None,
                out=DenseGrads(input_grad if first else self._hidden_grads[index % 2][:nb],
                               self.weight_grads[index], self.bias_grads[index], input_grad),
                limit=self._limit)
            grad = g.dx
        return input_grad

    def _fused_backward(self, dy, input_grad, n: int):
        chunk_blocks = self.fused.chunk_blocks
        chunks = _ceil_div(n_blocks(n), chunk_blocks)
        partials = [layer.partials(chunks) for layer in self.layers]
        partial_args = []
        for partial_w, partial_b in self._padded(partials):
            partial_args += [partial_w, partial_w.shape[1], partial_b, partial_b.shape[1]]
        if chunks:
            self.rt.launch(self.fused.backward, (BACKWARD_LOCAL, chunks),
                           (BACKWARD_LOCAL, 1),  # one work-group per chunk
                           # dy: real16 [NB][n_out]
                           dy,
                           # x: real16 [NB][n_in]; extra: real16 [NB][n_extra]
                           self._x, self._x if self._extra is None else self._extra,
                           # w_l: real [n_out_l][n_in_l], layers 0..3
                           *self._padded(self.weights),
                           # y_l: real16 [NB][n_out_l], layers 0..3
                           *self._padded(self._outputs),
                           # dx: real16 [NB][n_in]
                           dy if input_grad is None else input_grad, int(input_grad is not None),
                           # limit: int32 [1]
                           n, self.fused.bound(self._limit), chunk_blocks,
                           # pw_l: real [chunks][stride], pb_l: real [chunks][stride], layers 0..3
                           *partial_args)
        for (partial_w, partial_b), dw, db in zip(partials, self.weight_grads, self.bias_grads):
            sum_chunks(self.rt, self.fused.sum_partials, partial_w, chunks, dw)
            sum_chunks(self.rt, self.fused.sum_partials, partial_b, chunks, db)

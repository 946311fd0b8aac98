"""Frequency (positional) encoding stage (``kernels/encoding_frequency.cl``).

For a D-wide input x and L frequencies::

    y = [x,] sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x)

each block D wide (no factor of pi, the NeRF convention), so
F = D (include_input + 2 L). The backward pass is::

    dx = [dy_x +] sum_k 2^k (cos(2^k x) dy_sin_k - sin(2^k x) dy_cos_k)

Scale positions into [-1, 1] first: 2^k x is exact, so every output carries
only the few-ulp error of sin/cos, but an error e already in x becomes a
phase error 2^k e (for float32 x, up to 2^(L-1) ulp(x)).
"""

from __future__ import annotations

import numpy as np

from .blocked import BLOCK
from .buffers import output
from .stage import Stage

LOCAL_SIZE = 16  # work-group size of both kernels (fixed: no recompiles)
MAX_FREQS = 30   # 2^(L-1) must stay an exact int in the kernel


class FrequencyEncoding(Stage):
    """Forward and backward of the frequency encoding, in the blocked layout.

    Args:
        n_freqs: L, number of octaves (a build define: the loop unrolls).
        include_input: put x itself first (a build define).
    """

    kernel_file = "encoding_frequency.cl"

    def __init__(self, rt=None, dtype="float", n_freqs: int = 10,
                 include_input: bool = True, source=None):
        if not 0 <= n_freqs <= MAX_FREQS or (n_freqs == 0 and not include_input):
            raise ValueError(f"frequency encoding: n_freqs must be in 0..{MAX_FREQS} "
                             f"(and >= 1 without include_input), got {n_freqs}")
        super().__init__(rt, dtype, source, N_FREQS=int(n_freqs),
                         INCLUDE_INPUT=int(bool(include_input)))
        self.n_freqs = int(n_freqs)
        self.include_input = bool(include_input)

    def n_outputs(self, n_dims: int) -> int:
        """F = D (include_input + 2 L)."""
        return n_dims * (self.include_input + 2 * self.n_freqs)

    def forward(self, x, n_samples: int, out=None):
        """y = encoding of x; padded samples (n >= n_samples) give zeros.

        x: real [NB, D, 16]. Returns y: real [NB, F, 16].
        """
        self.check_dtype(x=x)
        blocks, n_dims, _ = x.shape
        # y: real [NB, F, 16]
        y = output(self.rt, out, (blocks, self.n_outputs(n_dims), BLOCK), self.dtype, "y")
        pairs = blocks * n_dims  # one work-item per (block, dimension)
        self.rt.launch(self.kernel("frequency_encode_forward"), pairs, LOCAL_SIZE,
                       np.int32(n_samples), np.int32(n_dims), np.int32(pairs), x, y)
        return y

    def backward(self, x, dy, n_samples: int, out=None):
        """dx from dy (see the module doc); padded samples give zeros.

        x: real [NB, D, 16]; dy: real [NB, F, 16]. Returns dx: real [NB, D, 16].
        """
        self.check_dtype(x=x, dy=dy)
        blocks, n_dims, _ = x.shape
        if dy.shape != (blocks, self.n_outputs(n_dims), BLOCK):
            raise ValueError(f"frequency encoding backward: dy must be "
                             f"[{blocks}, {self.n_outputs(n_dims)}, {BLOCK}], "
                             f"got {list(dy.shape)}")
        # dx: real [NB, D, 16]
        dx = output(self.rt, out, x.shape, self.dtype, "dx")
        pairs = blocks * n_dims  # one work-item per (block, dimension)
        self.rt.launch(self.kernel("frequency_encode_backward"), pairs, LOCAL_SIZE,
                       np.int32(n_samples), np.int32(n_dims), np.int32(pairs),
                       x, dy, dx)
        return dx

"""Spherical-harmonics direction encoding (``kernels/encoding_sh.cl``).

The 16 real spherical harmonics of bands 0..3 of a unit direction
``d = (x, y, z)``, the basis of tiny-cuda-nn's ``SphericalHarmonics``
encoding of degree 4 (fed the direction itself, not ``(d + 1) / 2``)::

    Y0         = 1 / (2 sqrt(pi))
    Y1, Y2, Y3 = sqrt(3) / (2 sqrt(pi)) (-y, z, -x)
    Y4, Y5, Y7 = sqrt(15) / (2 sqrt(pi)) (xy, -yz, -xz)
    Y6         = sqrt(5) (3 z^2 - 1) / (4 sqrt(pi))
    Y8         = sqrt(15) (x^2 - y^2) / (4 sqrt(pi))
    Y9..Y15    = the band-3 polynomials (kernels/encoding_sh.cl, clnerf.oracle.reference.sh_encode)

orthonormal over the unit sphere (``int Y_i Y_j dOmega = delta_ij``). Some
are written with ``x^2 + y^2 + z^2 = 1`` folded in, so directions must be
unit vectors. Forward only: no parameter lies upstream of a direction.
"""

from __future__ import annotations

import numpy as np

from .blocked import BLOCK, n_blocks
from .buffers import output
from .stage import Stage

LOCAL_SIZE = 16  # sample blocks per work-group (fixed: no recompiles)
N_OUTPUTS = 16   # SH coefficients of bands 0..3


class SphericalHarmonicsEncoding(Stage):
    """Degree-4 (16-value) spherical harmonics of unit directions, blocked."""

    kernel_file = "encoding_sh.cl"
    n_outputs = N_OUTPUTS

    def __init__(self, rt=None, dtype="float", source=None):
        super().__init__(rt, dtype, source)
        self._forward_kernel = self.kernel("sh_encode_forward")

    def forward(self, d, n_samples: int, out=None, limit=None):
        """SH values of the first n_samples directions; padded samples give 0.

        d: real [NB, 3, 16] unit directions; limit: int32 [1] device bound on
        n_samples, or None (:meth:`Stage.bound`). Returns y: real [NB, 16, 16].
        """
        self.check_dtype(d=d)
        blocks = n_blocks(n_samples)
        if tuple(d.shape) != (blocks, 3, BLOCK):
            raise ValueError(f"SH encoding: d must be [{blocks}, 3, {BLOCK}], "
                             f"got {list(d.shape)}")
        # y: real [NB, 16, 16]
        y = output(self.rt, out, (blocks, N_OUTPUTS, BLOCK), self.dtype, "y")
        self.rt.launch(self._forward_kernel, blocks, LOCAL_SIZE, np.int32(n_samples),
                       self.bound(limit), d, y)
        return y

"""Host-side conversion to and from the blocked activation layout.

Per-sample network stages store an F-wide activation of N samples as
``real [NB, F, 16]`` with ``NB = ceil(N / 16)``: 16 samples side by side in the
lanes of a ``real16`` (see ``kernels/common.h``, ``BLOCKED_INDEX``). Padded
samples hold zeros. These helpers are for tests and the torch wrappers; inside
a training step the kernels read and write the layout directly.
"""

import numpy as np

BLOCK = 16


def n_blocks(n: int) -> int:
    return -(-n // BLOCK)


def to_blocked(x: np.ndarray) -> np.ndarray:
    """[N, F] row-major -> [NB, F, 16] blocked, zero-padded."""
    n, f = x.shape
    nb = n_blocks(n)
    padded = np.zeros((nb * BLOCK, f), dtype=x.dtype)
    padded[:n] = x
    return np.ascontiguousarray(padded.reshape(nb, BLOCK, f).transpose(0, 2, 1))


def from_blocked(xb: np.ndarray, n: int) -> np.ndarray:
    """[NB, F, 16] blocked -> [N, F] row-major (drops the padding)."""
    nb, f, _ = xb.shape
    return np.ascontiguousarray(xb.transpose(0, 2, 1).reshape(nb * BLOCK, f)[:n])

"""Error measures for comparing kernel results with the float64 reference."""

import numpy as np


def elementwise_rel_err(got, want, floor) -> float:
    """Largest ``|got - want| / max(|want|, floor)``.

    ``floor`` (the smallest normal number of the kernel's type) makes it an
    absolute error where ``want`` is too small for that type to resolve. A NaN
    anywhere counts as an infinite error.
    """
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if want.size == 0:
        return 0.0
    err = np.abs(got - want) / np.maximum(np.abs(want), floor)
    return float(np.nan_to_num(err, nan=np.inf).max())


def rel_err(got, want) -> float:
    """Largest deviation relative to the largest reference magnitude (NaN: inf)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if want.size == 0:
        return 0.0
    scale = max(float(np.abs(want).max()), np.finfo(np.float64).tiny)
    return float(np.nan_to_num(np.abs(got - want), nan=np.inf).max() / scale)

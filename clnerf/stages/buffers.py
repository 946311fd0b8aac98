"""Output buffers of stages: allocated on demand or supplied by the caller.

A training loop passes preallocated outputs (``out=``-style arguments) so
that a step allocates nothing; tests and one-off calls let the stage allocate.
"""

from __future__ import annotations


def output(rt, out, shape, dtype, name: str):
    """``out`` if it is a ``dtype`` buffer of ``shape``; a new one if None."""
    shape = tuple(shape)
    if out is None:
        return rt.empty(shape, dtype)
    if tuple(out.shape) != shape or out.dtype != dtype:
        raise ValueError(
            f"{name} must be {dtype} {list(shape)}, got {out.dtype} {list(out.shape)}"
        )
    return out

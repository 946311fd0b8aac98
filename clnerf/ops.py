"""torch.autograd.Function wrappers that run the OpenCL kernels.

For tests and for torch users: tensors are copied through host memory to the
device and back, which is fine here and never done inside a training step. The
dtype (float32 or float64) follows the inputs. ``composite``,
``frequency_encode`` and ``mlp_layer`` are a stable public contract.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from .runtime import get_runtime


@functools.lru_cache(maxsize=None)
def stage(cls, dtype: str, **kwargs):
    """One cached stage instance per (class, dtype, options)."""
    return cls(get_runtime(), dtype, **kwargs)


def to_cl(t: torch.Tensor):
    """torch tensor -> pyopencl array on the default runtime's queue."""
    return get_runtime().to_device(t.detach().cpu().contiguous().numpy())


def to_torch(a) -> torch.Tensor:
    """pyopencl array -> torch tensor (waits for the queue)."""
    return torch.from_numpy(np.ascontiguousarray(a.get()))


def real_of(t: torch.Tensor) -> str:
    if t.dtype == torch.float64:
        return "double"
    if t.dtype == torch.float32:
        return "float"
    raise TypeError(f"expected a float32 or float64 tensor, got {t.dtype}")

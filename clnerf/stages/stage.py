"""Base class of every pipeline stage.

A stage is a small object holding its compiled kernels; its ``forward`` and
``backward`` methods take and return ``pyopencl.array.Array`` buffers and only
enqueue work (no host synchronisation), so a training step never waits between
kernels. The scalar type is fixed per stage instance: float32 for speed,
float64 for checking against the torch reference.
"""

from __future__ import annotations

import numpy as np
import pyopencl.cltypes as cltypes

from ..runtime import Runtime, get_runtime, np_real, read_kernel_source, real_name


def vector_argument(type_name: str, values):
    """An OpenCL vector kernel argument (``type_name`` e.g. "int4",
    "float3", "uint2") from its components, as cltypes.make_<type> gives
    it, but built directly: those go through eval, ~22 us a call against
    ~1 us, several times a training step."""
    dtype = getattr(cltypes, type_name)
    values = tuple(values)
    return np.array(values + (0,) * (len(dtype.names) - len(values)), dtype=dtype)


class Stage:
    """Holds a runtime, the build-time real type and the stage's defines.

    Subclasses set ``kernel_file`` and fetch kernels with :meth:`kernel`.

    Args:
        rt: the runtime (default: the process-wide one).
        dtype: float32 or float64 (numpy or torch dtype, or 'float'/'double').
        source: replaces the kernel file's text (used by the tests to prove
            that a deliberately broken kernel is caught).
        defines: extra ``-D`` build options for compile-time specialisation.
    """

    kernel_file: str = ""

    def __init__(self, rt: Runtime | None = None, dtype=np.float32,
                 source: str | None = None, **defines):
        self.rt = rt or get_runtime()
        self.real = real_name(dtype)
        self.dtype = np_real(self.real)
        self.source = source
        self.defines = defines

    def kernel(self, name: str):
        """The cached ``cl.Kernel`` ``name`` of this stage's file."""
        source = None
        if self.source is not None:
            source = read_kernel_source(self.kernel_file, self.source)
        return self.rt.kernel(self.kernel_file, name, self.real, self.defines, source)

    def bound(self, limit):
        """The device bound a bounded kernel takes (int32 [1]; None: none).
        A bound is a device count below the launch's n, e.g. a cut batch's
        kept samples: such a kernel computes what it would with n =
        min(n, limit[0]) and leaves the samples past that untouched."""
        if limit is None:
            return self.rt.no_limit
        if limit.dtype != np.int32 or limit.size != 1:
            raise ValueError(f"{type(self).__name__}: limit must be int32 [1], got "
                             f"{limit.dtype} {list(limit.shape)}")
        return limit

    def check_dtype(self, **arrays):
        """Raise TypeError unless every named array has this stage's dtype."""
        for name, arr in arrays.items():
            if arr.dtype != self.dtype:
                raise TypeError(
                    f"{type(self).__name__}: {name} has dtype {arr.dtype}, "
                    f"expected {self.dtype}"
                )

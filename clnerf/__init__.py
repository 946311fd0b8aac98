"""clnerf: neural radiance fields trained and rendered by OpenCL kernels."""

__version__ = "0.1.0"

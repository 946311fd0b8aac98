"""The device's own ceilings, measured in the same run as everything compared
with them.

- Peak arithmetic: ``kernels/bench_ceilings.cl:peak_multiply_add``, eight
  independent chains of explicit vector multiply-adds ``a * b + c`` per
  work-item, at every vector width 1..16 (the best counts), float32 and (where
  the device has it) float64.
- Bandwidth: ``copy_vectors``, one read and one write per element, over a
  cache-sized and a memory-sized buffer (the best counts: a stage whose data
  fits in a cache is measured against the rate a cache can give).
- On a CPU device only: numpy's float32 matmul on large square matrices, the
  practical BLAS ceiling of the same cores.

A ceiling is the best (minimum-time) repeat; stage figures use medians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from ..runtime import has_fp64
from .profiling import ProfiledRuntime, time_device, time_host

KERNEL_FILE = "bench_ceilings.cl"
VECTOR_WIDTHS = (1, 2, 4, 8, 16)
COPY_WIDTHS = (4, 16)
FLOPS_PER_ITERATION = 8 * 4 * 2  # chains x unroll x (multiply + add), per lane
MULTIPLIER, ADDEND = 0.999, 0.001  # the chains' b and c (converge to 1)
LOCAL_SIZE = 64
MIB = 1 << 20


@dataclass
class Ceilings:
    """Ceilings of one device (all rates from the best repeat)."""

    peak_gflops: dict  # dtype name -> best GFLOP/s over vector widths
    peak_gflops_by_width: dict  # dtype name -> {vector width: GFLOP/s}
    copy_gbps: float  # best copy GB/s (bytes read + written) over buffer sizes
    copy_gbps_by_mib: dict  # buffer size in MiB -> best copy GB/s over vector widths
    numpy_matmul_gflops: float | None  # float32 numpy matmul; None unless the device is a CPU
    numpy_matmul_size: int | None  # n of the n x n matrices


def is_cpu(device) -> bool:
    return bool(device.type & cl.device_type.CPU)


def local_size(rt) -> int:
    """The fixed work-group size of the bench kernels, within the device's limit."""
    return min(LOCAL_SIZE, rt.device.max_work_group_size)


def peak_gflops(rt: ProfiledRuntime, real: str, width: int, target_s: float,
                repeats: int) -> float:
    """GFLOP/s of ``peak_multiply_add`` at one vector width, its iteration
    count scaled so that one launch takes about ``target_s``."""
    kernel = rt.kernel(KERNEL_FILE, "peak_multiply_add", real, {"VEC_WIDTH": width})
    local = local_size(rt)
    items = min(rt.device.max_compute_units * rt.device.max_work_group_size * 2, 1 << 20)
    items = -(-items // local) * local
    dtype = np.dtype(np.float64 if real == "double" else np.float32)
    out = rt.empty(items * width, dtype)  # vec [items]
    b, c = dtype.type(MULTIPLIER), dtype.type(ADDEND)

    def launch(iterations):
        return lambda: rt.launch(kernel, items, local, np.int32(iterations), b, c, out)

    iterations = 16
    probe, _ = time_device(rt, launch(iterations), warmup=1, repeats=1)
    iterations = max(1, int(iterations * target_s / max(probe.min_s, 1e-7)))
    timing, _ = time_device(rt, launch(iterations), warmup=0, repeats=repeats)
    flops = items * iterations * FLOPS_PER_ITERATION * width
    return flops / timing.min_s * 1e-9


def copy_gbps(rt: ProfiledRuntime, mib: int, width: int, repeats: int) -> float:
    """GB/s (bytes read + written) of ``copy_vectors`` over two float32
    buffers of ``mib`` MiB each."""
    kernel = rt.kernel(KERNEL_FILE, "copy_vectors", "float", {"VEC_WIDTH": width})
    floats = mib * MIB // 4
    src = rt.zeros(floats, np.float32)
    dst = rt.empty(floats, np.float32)
    n = floats // width  # vec [n]
    timing, _ = time_device(rt, lambda: rt.launch(kernel, n, local_size(rt), np.int32(n),
                                                  src, dst),
                            warmup=1, repeats=repeats)
    return 2 * floats * 4 / timing.min_s * 1e-9


def numpy_matmul_gflops(n: int, repeats: int) -> float:
    """GFLOP/s of numpy's float32 ``a @ b`` on n x n matrices (2 n^3 flops)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    timing = time_host(lambda: a @ b, warmup=1, repeats=repeats)
    return 2.0 * n**3 / timing.min_s * 1e-9


def copy_sizes_mib(rt, sizes_mib: tuple[int, ...]) -> list[int]:
    """The buffer sizes that fit the device's largest allocation."""
    limit = rt.device.max_mem_alloc_size // MIB
    return [m for m in sizes_mib if m <= limit] or [max(1, limit // 2)]


def measure_ceilings(rt: ProfiledRuntime, target_s: float, repeats: int,
                     copy_mib: tuple[int, ...], matmul_n: int) -> Ceilings:
    """Every ceiling of ``rt``'s device (see the module doc)."""
    reals = ["float"] + (["double"] if has_fp64(rt.device) else [])
    by_width = {
        ("float32" if real == "float" else "float64"):
            {w: peak_gflops(rt, real, w, target_s, repeats) for w in VECTOR_WIDTHS}
        for real in reals}
    by_size = {m: max(copy_gbps(rt, m, w, repeats) for w in COPY_WIDTHS)
               for m in copy_sizes_mib(rt, copy_mib)}
    cpu = is_cpu(rt.device)
    return Ceilings(
        peak_gflops={dtype: max(rates.values()) for dtype, rates in by_width.items()},
        peak_gflops_by_width=by_width,
        copy_gbps=max(by_size.values()),
        copy_gbps_by_mib=by_size,
        numpy_matmul_gflops=numpy_matmul_gflops(matmul_n, repeats) if cpu else None,
        numpy_matmul_size=matmul_n if cpu else None)

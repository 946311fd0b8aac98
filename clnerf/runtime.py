"""OpenCL runtime: device choice, one command queue, cached programs and kernels.

A :class:`Runtime` owns one context and one in-order command queue. Kernel
files in ``kernels/`` are built on first use with ``common.h`` prepended and
``-DREAL=float|double``; programs are cached by (context, source, options) and
each ``cl.Kernel`` is created once (pyopencl's ``prg.name`` makes a new Kernel
object on every access, and PoCL does not cache builds in memory).

float32 programs are built with ``-cl-denorms-are-zero`` (flush denormals to
zero). PoCL keeps IEEE gradual underflow by default, and on the CPUs here every
operation that reads or writes a denormal float costs a microcode assist: with
values in the denormal range (transmittance behind an opaque surface,
gradients behind it) a dense-layer backward ran ~75x slower, Adam ~35x and
compositing ~7x (tests/test_denormals.py). Flushed, a float32 result loses at
most the smallest normal float (1.2e-38) in absolute terms. float64 programs
are not flushed (PoCL would flush them too, through the same MXCSR bits): they
are the checking path and keep full IEEE semantics. The option is a hint in
OpenCL, so another driver may keep denormals; the results are right either way.

Device choice, in order: an explicit ``device`` spec, the ``PYOPENCL_CTX``
environment variable, then the first CPU device of any platform (PoCL on a
machine without a GPU driver), then the first device of any kind.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from .errors import BuildError, DeviceError

try:
    import pyopencl as cl
    import pyopencl.array as cla
except ImportError as exc:  # pragma: no cover - pyopencl is a hard dependency
    raise DeviceError(
        "pyopencl is not installed: pip install 'pyopencl[pocl]'"
    ) from exc

NO_PLATFORM_HINT = (
    "no OpenCL platform found. Install PoCL, a portable CPU implementation, "
    "with `pip install 'pyopencl[pocl]'` (it brings pocl-binary-distribution), "
    "or your GPU vendor's OpenCL driver."
)


FLUSH_DENORMALS = "-cl-denorms-are-zero"  # float32 builds (see the module doc)


def kernel_dir() -> Path:
    """Folder holding the ``.cl`` sources: ``clnerf/kernels`` in an installed
    wheel, the repository's top-level ``kernels/`` in a source checkout."""
    installed = Path(__file__).resolve().parent / "kernels"
    if (installed / "common.h").is_file():
        return installed
    return Path(__file__).resolve().parent.parent / "kernels"


@functools.lru_cache(maxsize=None)
def read_kernel_source(filename: str, body: str | None = None) -> str:
    """``common.h`` followed by ``kernels/<filename>`` (or by ``body``, a
    replacement text for that file), as the build sees it. Read once per
    process: stages fetch their kernels on every call, and the same string
    object keeps the program-cache lookup cheap."""
    folder = kernel_dir()
    if body is None:
        path = folder / filename
        if not path.is_file():
            raise BuildError(f"kernel source {path} not found (looked in {folder})")
        body = path.read_text()
    common = (folder / "common.h").read_text()
    return common + f'\n#line 1 "{filename}"\n' + body


def real_name(dtype) -> str:
    """OpenCL scalar name of a numpy/torch float dtype (or of 'float' or
    'double' themselves): 'float' or 'double'."""
    if isinstance(dtype, str):
        name = dtype
    elif type(dtype).__module__.startswith("torch"):
        name = str(dtype).replace("torch.", "")
    else:
        name = np.dtype(dtype).name
    if name in ("float32", "float"):
        return "float"
    if name in ("float64", "double"):
        return "double"
    raise TypeError(f"unsupported real dtype {dtype!r}: expected float32 or float64")


def np_real(real: str) -> np.dtype:
    """numpy dtype for an OpenCL real name."""
    return np.dtype(np.float64 if real == "double" else np.float32)


def _all_devices():
    try:
        platforms = cl.get_platforms()
    except cl.Error:  # PLATFORM_NOT_FOUND_KHR when no ICD is installed
        platforms = []
    devices = []
    for platform in platforms:
        try:
            devices.extend(platform.get_devices())
        except cl.Error:
            continue
    if not devices:
        raise DeviceError(NO_PLATFORM_HINT)
    return devices


def list_devices() -> list:
    """All OpenCL devices of all platforms, in platform order."""
    return _all_devices()


def select_device(spec: str | None = None):
    """Pick a device.

    ``spec`` is ``"P:D"`` (platform and device index, as ``PYOPENCL_CTX``),
    ``"P"`` (first device of platform P), or a case-insensitive substring of a
    device or platform name (``"cpu"``, ``"gpu"``, ``"pthread"``, ``"nvidia"``).
    """
    devices = _all_devices()
    if spec is None:
        spec = os.environ.get("PYOPENCL_CTX") or None
    if spec is None:
        cpus = [d for d in devices if d.type & cl.device_type.CPU]
        return (cpus or devices)[0]
    spec = str(spec).strip()
    platforms = cl.get_platforms()
    parts = spec.split(":")
    if all(p.isdigit() for p in parts if p) and parts[0]:
        p = int(parts[0])
        if p >= len(platforms):
            raise DeviceError(
                f"device spec {spec!r}: platform {p} does not exist "
                f"({len(platforms)} platform(s); see `clnerf devices`)"
            )
        devs = platforms[p].get_devices()
        d = int(parts[1]) if len(parts) > 1 and parts[1] else 0
        if d >= len(devs):
            raise DeviceError(
                f"device spec {spec!r}: platform {p} has {len(devs)} device(s)"
            )
        return devs[d]
    key = spec.lower()
    for dev in devices:
        kind = cl.device_type.to_string(dev.type).lower()
        if key in dev.name.lower() or key in dev.platform.name.lower() or key in kind:
            return dev
    names = ", ".join(d.name for d in devices)
    raise DeviceError(f"device spec {spec!r} matches no device (have: {names})")


def has_fp64(device) -> bool:
    return "cl_khr_fp64" in device.extensions or bool(device.double_fp_config)


def _build_log(program, device) -> str:
    try:
        return program.get_build_info(device, cl.program_build_info.LOG).strip()
    except cl.Error:
        return ""


def _kernel_arg(value):
    if isinstance(value, cla.Array):
        if value.offset:
            raise ValueError("kernel arguments must start at their buffer's origin")
        return value.base_data
    if isinstance(value, (bool, int)) and not isinstance(value, np.generic):
        return np.int32(value)
    if type(value) is float:
        raise TypeError("pass float kernel arguments as numpy scalars of the real type")
    return value


class Runtime:
    """One OpenCL context and queue, with program and kernel caches.

    Args:
        device: a device spec for :func:`select_device`, a ``cl.Device``, or None.
        profiling: create the queue with profiling enabled (for benchmarks).
        flush_denormals: build float32 programs with ``-cl-denorms-are-zero``
            (see the module doc); float64 programs never are.
    """

    def __init__(self, device=None, profiling: bool = False, flush_denormals: bool = True):
        self.device = device if isinstance(device, cl.Device) else select_device(device)
        self.flush_denormals = flush_denormals
        self.context = cl.Context([self.device])
        props = cl.command_queue_properties.PROFILING_ENABLE if profiling else 0
        self.queue = cl.CommandQueue(self.context, properties=props)
        self.profiling = profiling
        self._programs: dict[tuple, cl.Program] = {}
        self._kernels: dict[tuple, cl.Kernel] = {}
        self._typed: set = set()  # kernels whose scalar argument types are declared
        self.builds = 0  # number of programs actually compiled (for tests)

    # -- building -----------------------------------------------------------
    def build_options(self, real: str, defines: dict | None = None) -> list[str]:
        if real not in ("float", "double"):
            raise TypeError(f"real must be 'float' or 'double', got {real!r}")
        if real == "double" and not has_fp64(self.device):
            raise DeviceError(
                f"device {self.device.name!r} has no float64 support "
                "(cl_khr_fp64); use float32"
            )
        opts = [f"-DREAL={real}"]
        if real == "double":
            opts.append("-DREAL_IS_DOUBLE")
        elif self.flush_denormals:
            opts.append(FLUSH_DENORMALS)
        for key, value in sorted((defines or {}).items()):
            if value is True:
                opts.append(f"-D{key}")
            elif value is False or value is None:
                continue
            else:
                opts.append(f"-D{key}={value}")
        return opts

    def program(self, filename: str, real: str = "float", defines: dict | None = None,
                source: str | None = None, options: tuple[str, ...] = ()) -> cl.Program:
        """Built program for ``kernels/<filename>`` (or an explicit ``source``)."""
        if source is None:
            source = read_kernel_source(filename)
        opts = tuple(self.build_options(real, defines)) + tuple(options)
        key = (source, opts)
        prg = self._programs.get(key)
        if prg is None:
            prg = cl.Program(self.context, source)
            try:
                prg.build(options=list(opts))
            except cl.RuntimeError as exc:
                log = _build_log(prg, self.device) or str(exc)
                raise BuildError(
                    f"building kernels/{filename} with {' '.join(opts)} failed "
                    f"on {self.device.name}:\n{log}"
                ) from exc
            self.builds += 1
            self._programs[key] = prg
        return prg

    def kernel(self, filename: str, name: str, real: str = "float",
               defines: dict | None = None, source: str | None = None,
               options: tuple[str, ...] = ()) -> cl.Kernel:
        """The ``cl.Kernel`` ``name`` of a cached program, created once."""
        prg = self.program(filename, real, defines, source, options)
        key = (id(prg), name)
        krn = self._kernels.get(key)
        if krn is None:
            try:
                krn = cl.Kernel(prg, name)
            except cl.LogicError as exc:
                raise BuildError(f"kernels/{filename} has no kernel {name!r}") from exc
            self._kernels[key] = krn
        return krn

    # -- launching ----------------------------------------------------------
    def launch(self, kernel: cl.Kernel, global_size, local_size, *args, wait_for=None):
        """Enqueue ``kernel`` over ``global_size`` rounded up to ``local_size``.

        Kernels receive their true sizes as arguments and guard the tail.
        Sizes are tuples (or ints); local_size None lets the driver choose.
        Python ints are passed as int32; float scalars must be given as numpy
        scalars of the kernel's real type (e.g. ``self.dtype.type(x)``).
        """
        gs = (global_size,) if np.isscalar(global_size) else tuple(global_size)
        if local_size is not None:
            ls = (local_size,) if np.isscalar(local_size) else tuple(local_size)
            gs = tuple(max(l, -(-g // l) * l) for g, l in zip(gs, ls))
        else:
            ls = None
            gs = tuple(max(1, g) for g in gs)
        args = [_kernel_arg(a) for a in args]
        if kernel not in self._typed:
            # Declared scalar types make set_args ~6x cheaper (pyopencl
            # otherwise inspects each numpy scalar, ~8 us apiece).
            kernel.set_scalar_arg_dtypes(
                [None if isinstance(a, cl.MemoryObjectHolder) else a.dtype for a in args])
            self._typed.add(kernel)
        kernel.set_args(*args)
        return cl.enqueue_nd_range_kernel(self.queue, kernel, gs, ls, wait_for=wait_for)

    # -- buffers ------------------------------------------------------------
    def empty(self, shape, dtype) -> cla.Array:
        shape = (shape,) if np.isscalar(shape) else tuple(shape)
        # Zero-size buffers are illegal in OpenCL; keep one element behind them.
        if int(np.prod(shape)) == 0:
            one = cl.Buffer(self.context, cl.mem_flags.READ_WRITE, np.dtype(dtype).itemsize)
            return cla.Array(self.queue, shape, dtype, data=one)
        return cla.empty(self.queue, shape, dtype)

    def zeros(self, shape, dtype) -> cla.Array:
        return self.clear(self.empty(shape, dtype))

    def clear(self, array: cla.Array) -> cla.Array:
        """Enqueue setting every element of ``array`` to zero; returns it.
        (clEnqueueFillBuffer: ~15x faster on PoCL than pyopencl's fill kernel.)"""
        if array.size:
            cl.enqueue_fill_buffer(self.queue, array.base_data, np.zeros(1, np.uint8),
                                   array.offset, array.nbytes)
        return array

    def to_device(self, array) -> cla.Array:
        array = np.ascontiguousarray(array)
        if array.size == 0:
            return self.empty(array.shape, array.dtype)
        return cla.to_device(self.queue, array)

    def finish(self):
        self.queue.finish()

    def describe(self) -> dict:
        d = self.device
        return {
            "name": d.name.strip(),
            "platform": d.platform.name.strip(),
            "vendor": d.vendor.strip(),
            "driver_version": d.driver_version,
            "opencl_version": d.version,
            "type": cl.device_type.to_string(d.type),
            "compute_units": d.max_compute_units,
            "preferred_vector_width_float": d.preferred_vector_width_float,
            "preferred_vector_width_double": d.preferred_vector_width_double,
            "fp64": has_fp64(d),
            "global_mem_bytes": d.global_mem_size,
        }


_DEFAULT: dict = {}


def get_runtime(device=None) -> Runtime:
    """Process-wide runtime for ``device`` (shared so programs are built once)."""
    key = device if not isinstance(device, cl.Device) else device.int_ptr
    rt = _DEFAULT.get(key)
    if rt is None:
        rt = _DEFAULT[key] = Runtime(device)
    return rt

"""The OpenCL runtime: device choice, caches and its error messages."""

import os
import re
import subprocess
import sys

import numpy as np
import pyopencl as cl
import pytest

from clnerf import runtime
from clnerf.errors import BuildError, DeviceError
from clnerf.runtime import Runtime, select_device

SOURCE = "__kernel void scale(__global real *x, const real a) { x[get_global_id(0)] *= a; }"


def test_default_device_is_a_cpu_when_there_is_one(monkeypatch):
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    devices = runtime.list_devices()
    chosen = select_device()
    if any(d.type & cl.device_type.CPU for d in devices):
        assert chosen.type & cl.device_type.CPU


def test_pocl_is_the_default_beside_other_implementations(monkeypatch):
    """Intel's runtime lists a CPU too, and Oclgrind every device type:
    without a spec, PoCL's device is taken wherever PoCL is installed."""
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    devices = runtime.list_devices()
    chosen = select_device()
    if any(runtime.implementation_of(d) == "pocl" for d in devices):
        assert runtime.implementation_of(chosen) == "pocl"
    assert not runtime.is_simulator(chosen) or all(runtime.is_simulator(d) for d in devices)


@pytest.mark.parametrize("name", sorted(runtime.IMPLEMENTATIONS))
def test_implementation_names_pick_their_platform_or_say_what_to_install(monkeypatch, name):
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    platform, install, _ = runtime.IMPLEMENTATIONS[name]
    present = [d for d in runtime.list_devices() if d.platform.name.strip() == platform]
    if present:
        assert select_device(name) == present[0]
        assert select_device(name.upper()) == present[0]
    else:
        with pytest.raises(DeviceError, match=re.escape(install)):
            select_device(name)


def test_packaged_drivers_are_added_to_the_loaders_list_once(monkeypatch, tmp_path):
    library = str(tmp_path / "libvendor.so")
    monkeypatch.setattr(runtime, "packaged_icd_libraries", lambda: [library])
    monkeypatch.setenv("OCL_ICD_FILENAMES", "/opt/other/libicd.so")
    runtime.register_packaged_drivers()
    runtime.register_packaged_drivers()
    assert os.environ["OCL_ICD_FILENAMES"] == f"/opt/other/libicd.so:{library}"


def test_intel_runtime_needs_no_environment_from_the_user():
    """PYOPENCL_CTX=intel in a fresh process with no loader variables set
    runs a stage on Intel's runtime (where it is installed)."""
    if not runtime.packaged_icd_libraries():
        pytest.skip("Intel's OpenCL runtime is not installed (pip install 'clnerf[intel]')")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OCL_ICD_FILENAMES", "OCL_ICD_VENDORS", "LD_LIBRARY_PATH")}
    code = ("import numpy as np; from clnerf.stages.loss import ColourLoss; "
            "loss = ColourLoss(); x = loss.rt.to_device(np.ones((2, 3), np.float32)); "
            "print(loss.rt.device.platform.name, loss.forward(x, x)[0].get()[0])")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, env={**env, "PYOPENCL_CTX": "intel"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "Intel(R) OpenCL 0.0"


def test_device_spec_by_index_and_by_name(monkeypatch):
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    first = cl.get_platforms()[0].get_devices()[0]
    assert select_device("0:0") == first
    assert select_device("0") == first
    assert select_device(first.name[:6].lower()) .name == first.name
    monkeypatch.setenv("PYOPENCL_CTX", "0:0")
    assert select_device() == first


@pytest.mark.parametrize("spec", ["99", "0:99", "no-such-device-anywhere"])
def test_bad_device_spec_is_a_clear_error(spec):
    with pytest.raises(DeviceError, match="device spec"):
        select_device(spec)


def test_no_platform_says_how_to_install_pocl(monkeypatch):
    def no_platforms():
        raise cl.LogicError("clGetPlatformIDs", cl.status_code.PLATFORM_NOT_FOUND_KHR, "")

    monkeypatch.setattr(cl, "get_platforms", no_platforms)
    with pytest.raises(DeviceError, match="pocl"):
        select_device()


def test_programs_and_kernels_are_built_once(rt):
    builds = rt.builds
    k1 = rt.kernel("x.cl", "scale", "float", source=runtime.read_kernel_source("x.cl", SOURCE))
    k2 = rt.kernel("x.cl", "scale", "float", source=runtime.read_kernel_source("x.cl", SOURCE))
    assert k1 is k2 and rt.builds == builds + 1
    rt.kernel("x.cl", "scale", "double", source=runtime.read_kernel_source("x.cl", SOURCE))
    assert rt.builds == builds + 2


@pytest.mark.parametrize("real", ["float", "double"])
def test_real_type_is_chosen_at_build_time(rt, real):
    if real == "double" and not runtime.has_fp64(rt.device):
        pytest.skip("no fp64 on this device")
    dtype = runtime.np_real(real)
    kernel = rt.kernel("x.cl", "scale", real, source=runtime.read_kernel_source("x.cl", SOURCE))
    x = rt.to_device(np.array([1.0, 1.0 / 3.0], dtype))
    rt.launch(kernel, 2, None, x, dtype.type(3.0))
    np.testing.assert_array_equal(x.get(), np.array([1.0, 1.0 / 3.0], dtype) * dtype.type(3))


def test_build_failure_carries_the_build_log(rt):
    broken = runtime.read_kernel_source("broken.cl", "__kernel void f() { undeclared_name = 1; }")
    with pytest.raises(BuildError, match="undeclared_name") as info:
        rt.kernel("broken.cl", "f", source=broken)
    assert "broken.cl" in str(info.value)


def test_float64_on_a_device_without_fp64_says_so(monkeypatch):
    rt = Runtime()
    monkeypatch.setattr(runtime, "has_fp64", lambda device: False)
    with pytest.raises(DeviceError, match="float64"):
        rt.kernel("composite.cl", "composite_forward", "double")


def test_missing_kernel_name_is_a_build_error(rt):
    with pytest.raises(BuildError, match="no kernel"):
        rt.kernel("composite.cl", "no_such_kernel")


@pytest.mark.parametrize("n", [0, 1, 3, 5, 9])
def test_leading_views_share_the_buffer_and_match_numpy(rt, rng, n):
    """``a[:n]`` (the quick view of runtime.DeviceArray) is the first n rows of
    the same buffer, numpy's clamping included; a kernel run on it writes
    the whole array's rows; other indices give pyopencl's views."""
    host = rng.normal(size=(5, 3, 2)).astype(np.float32)
    a = rt.to_device(host)
    view = a[:n]
    assert isinstance(view, runtime.DeviceArray) and view.base_data is a.base_data
    assert (view.shape, view.strides, view.size, view.nbytes) == \
        (host[:n].shape, host[:n].strides, host[:n].size, host[:n].nbytes)
    np.testing.assert_array_equal(view.get(), host[:n])
    kernel = rt.kernel("x.cl", "scale", "float", source=runtime.read_kernel_source("x.cl", SOURCE))
    if view.size:
        rt.launch(kernel, view.size, None, view, np.float32(2))
    expected = host.copy()
    expected[:n] *= 2
    np.testing.assert_array_equal(a.get(), expected)
    np.testing.assert_array_equal(a[1:4].get(), expected[1:4])
    assert a[:n:2].shape == expected[:n:2].shape and a[:n:2].base_data is a.base_data
    np.testing.assert_array_equal(a[2].get(), expected[2])


def test_a_work_group_larger_than_the_device_allows_is_a_clear_error(rt):
    """Fixed local sizes are checked against the kernel's limit on the device
    (CL_KERNEL_WORK_GROUP_SIZE), not assumed to fit."""
    fresh = Runtime(rt.device)
    kernel = fresh.kernel("x.cl", "scale", "float", source=runtime.read_kernel_source("x.cl", SOURCE))
    x = fresh.to_device(np.ones(16, np.float32))
    fresh._group_limits[kernel] = 8  # as on a device that allows this kernel 8
    fresh.launch(kernel, 16, 8, x, np.float32(2))
    fresh.launch(kernel, 16, 8, x, np.float32(2))  # a checked size, not checked again
    with pytest.raises(DeviceError, match="scale runs work-groups of 16 work-items.*at most 8"):
        fresh.launch(kernel, 16, 16, x, np.float32(2))

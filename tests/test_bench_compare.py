"""`clnerf bench --all-devices`: the side-by-side comparison of device reports."""

import types

import pyopencl as cl

from clnerf import runtime
from clnerf.bench.cli import devices_from
from clnerf.bench.compare import comparison, comparison_markdown


def device_report(name, scale, psnr):
    """A report as clnerf.bench.run makes it, cut to what the comparison reads."""
    kernel = {"stage": "composite", "direction": "forward", "dtype": "float32",
              "build_options": "", "size": "4096 x 64", "median_s": 0.01 * scale,
              "error": 1e-7 * scale}
    return {"device": {"name": name, "platform": name + " platform", "driver_version": "1"},
            "ceilings": {"peak_gflops": {"float32": 100 / scale}, "copy_gbps": 50 / scale},
            "kernels": [kernel, {**kernel, "stage": "loss", "median_s": 0.002}],
            "training": [{"model": "ngp", "backend": "opencl", "dataset": "lego", "steps": 10,
                          "final_psnr": psnr, "samples_per_s": 1e6 / scale,
                          "curve": [{"seconds": 0.0, "psnr": 10.0, "step": 0},
                                    {"seconds": 60.0, "psnr": psnr, "step": 10}]}]}


def test_comparison_puts_each_devices_figures_side_by_side():
    compared = comparison([("pocl", device_report("A", 1.0, 31.0)),
                           ("intel", device_report("B", 4.0, 29.0))])
    composite, loss = compared["kernels"]
    assert composite["median_s"] == {"pocl": 0.01, "intel": 0.04}
    assert composite["ratio"] == {"intel": 0.25}  # pocl's time / intel's: intel 4x slower
    assert loss["ratio"] == {"intel": 1.0}
    (run,) = compared["training"]
    assert run["final_psnr"] == {"pocl": 31.0, "intel": 29.0}
    text = comparison_markdown(compared)
    assert "| composite | forward | float32 | 4096 x 64 | 10 | 40 | 0.25 |" in text
    assert "pocl / intel" in text and "| ngp | opencl | lego | 31 | 29 |" in text


def test_all_devices_leaves_out_simulators_and_labels_by_implementation(monkeypatch):
    devices = [d for p in cl.get_platforms() for d in p.get_devices()]
    monkeypatch.setattr(runtime, "is_simulator", lambda device: device == devices[0])
    skipped = []
    pairs = devices_from(types.SimpleNamespace(all_devices=True), skipped.append)
    assert sorted(d.int_ptr for _, d in pairs) == sorted(d.int_ptr for d in devices[1:])
    if pairs and runtime.default_device(devices[1:]) in [d for _, d in pairs]:
        assert pairs[0][1] == runtime.default_device(devices[1:])  # the others' baseline
    assert len(skipped) == 1 and "simulator" in skipped[0]
    for label, device in pairs:
        assert label.startswith(runtime.implementation_of(device) or "")

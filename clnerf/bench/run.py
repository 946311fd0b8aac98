"""One benchmark run on one device: configuration and the report it produces."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import platform
import sys
import time
from datetime import datetime, timezone

import numpy as np
import pyopencl as cl

from ..errors import ClnerfError
from ..runtime import has_fp64
from ..stages.mlp import MLPConfig
from .cases import all_cases
from .ceilings import measure_ceilings
from .curves import TrainingPlan, training_comparison
from .profiling import ProfiledRuntime
from .quadrature import fields, work_precision
from .stages import StageBenchmark, Variant
from .step import StepPlan, step_entries

SCHEMA = "clnerf-bench/1"
SECTIONS = ("kernels", "quadrature", "training", "step")
FAST_MATH = ("-cl-fast-relaxed-math",)


@dataclasses.dataclass
class BenchConfig:
    """Sizes, repeats and budgets of a run (JSON-able; see quick_config and full_config)."""

    mode: str  # "quick" or "full"
    rays: int  # rays per stage call; per-sample stages run rays x samples_per_ray samples
    samples_per_ray: int
    mlp_widths: tuple  # widths of the width x width dense layers benchmarked
    fused_mlp_widths: tuple  # widths of the fused width x width networks benchmarked
    n_freqs: int  # octaves of the frequency encoding benchmarked
    adam_mlp: MLPConfig  # the network whose parameters the Adam benchmark updates
    warmup: int  # untimed calls before each measurement
    repeats: int  # timed calls (median and min are reported)
    variants: tuple  # Variant builds of every stage: dtype and build options
    ceiling_target_s: float  # duration of one peak-FLOP launch
    ceiling_repeats: int  # timed launches per ceiling (the best counts)
    copy_mib: tuple  # buffer sizes of the copy-bandwidth ceiling
    matmul_n: int  # n of the numpy n x n matmul ceiling (CPU devices)
    wp_rays: int  # rays rendered per work-precision point
    wp_samples: tuple  # samples per ray of the work-precision points
    wp_slab_stiffness: tuple  # stiffness (peak sigma dt at 64 samples) of the slab fields
    wp_step_stiffness: tuple  # stiffness of the sphere-step fields
    wp_dtypes: tuple  # dtypes of the work-precision pipeline
    training: TrainingPlan
    step: StepPlan  # the training-step breakdown
    data: str | None  # training data (None: the built-in scene)
    downscale: int  # of the training data


# smaller models for a quick run: both training backends take tens of steps in 6 s
QUICK_MODELS = {"tiny": {"width": 64, "depth": 2}, "ngp": {"n_levels": 8, "log2_table_size": 15}}


def quick_config() -> BenchConfig:
    """A smoke-test run: small sizes, the built-in scene, about 1.5 minutes on 2 cores."""
    return BenchConfig(
        mode="quick", rays=512, samples_per_ray=64, mlp_widths=(64, 256),
        fused_mlp_widths=(64,), n_freqs=10,
        adam_mlp=MLPConfig(63, 256, 8, 4, skip=4), warmup=1, repeats=3,
        variants=(Variant("float32"), Variant("float32", FAST_MATH)),
        ceiling_target_s=0.02, ceiling_repeats=7, copy_mib=(4, 16, 128), matmul_n=1024,
        wp_rays=128, wp_samples=(4, 8, 16, 32, 64, 128, 256), wp_slab_stiffness=(1, 100, 1e4),
        wp_step_stiffness=(10,), wp_dtypes=("float32",),
        training=TrainingPlan(seconds=6.0, min_steps=20, first_eval_s=1.5, eval_views=2,
                              train_overrides={},
                              model_overrides=QUICK_MODELS),
        step=StepPlan(warmup=30, steps=10, model_overrides=QUICK_MODELS), data=None,
        downscale=2)


def full_config() -> BenchConfig:
    """Realistic sizes (4096 rays x 64 samples), float64 too, longer training."""
    return BenchConfig(
        mode="full", rays=4096, samples_per_ray=64, mlp_widths=(64, 256),
        fused_mlp_widths=(16, 32, 64, 128), n_freqs=10,
        adam_mlp=MLPConfig(63, 256, 8, 4, skip=4), warmup=2, repeats=5,
        variants=(Variant("float32"), Variant("float32", FAST_MATH), Variant("float64")),
        ceiling_target_s=0.1, ceiling_repeats=10, copy_mib=(4, 16, 512),
        matmul_n=2048,
        wp_rays=1024, wp_samples=(4, 8, 16, 32, 64, 128, 256, 512, 1024),
        wp_slab_stiffness=(1, 10, 100, 1e3, 1e4), wp_step_stiffness=(10, 1000),
        wp_dtypes=("float32", "float64"),
        training=TrainingPlan(seconds=180.0, min_steps=20, first_eval_s=5.0, eval_views=4,
                              train_overrides={}, model_overrides={}),
        step=StepPlan(warmup=300, steps=50), data=None, downscale=1)


def device_info(rt) -> dict:
    """Runtime.describe() and the limits that explain the figures."""
    d = rt.device
    return {**rt.describe(), "device_version": d.version.strip(),
            "opencl_c_version": d.opencl_c_version.strip(),
            "max_clock_mhz": d.max_clock_frequency,
            "max_work_group_size": d.max_work_group_size,
            "local_mem_bytes": d.local_mem_size, "max_mem_alloc_bytes": d.max_mem_alloc_size,
            "profiling_timer_resolution_ns": d.profiling_timer_resolution}


TORCH_MISSING = ("torch is not installed: no torch timings, errors or training curves (for "
                 "them: pip install torch==2.13.0 --index-url "
                 "https://download.pytorch.org/whl/cpu, or pip install 'clnerf[test]')")


def torch_available() -> bool:
    return importlib.util.find_spec("torch") is not None


def load_average() -> float | None:
    """The host's 1-minute load average (None where the OS has none)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def host_info() -> dict:
    import pyopencl

    info = {"python": sys.version.split()[0], "platform": platform.platform(),
            "processor": platform.processor(), "cpu_count": os.cpu_count(),
            "load_average_start": load_average(), "numpy": np.__version__,
            "pyopencl": pyopencl.VERSION_TEXT}
    if torch_available():
        import torch

        info["torch"] = torch.__version__
    return info


def load_note(host: dict) -> str | None:
    """A warning when other work shared the host's CPUs during the run."""
    loads = (host["load_average_start"], host["load_average_end"])
    if None in loads or max(loads) < 0.5:
        return None
    return (f"the host was busy (1-minute load average {host['load_average_start']:.1f} at the "
            f"start, {host['load_average_end']:.1f} at the end, {host['cpu_count']} CPUs): "
            "timings are noisy, compare figures of one run only")


def kernel_rows(runtimes, ceilings, config: BenchConfig, variants, with_torch, notes, log):
    """The ``kernels`` section: every stage case in every build variant."""
    bench = StageBenchmark(runtimes, ceilings, config.warmup, config.repeats, with_torch)
    rows = []
    for case in all_cases(config.rays, config.samples_per_ray, config.mlp_widths,
                          config.n_freqs, config.adam_mlp, config.fused_mlp_widths):
        log(f"stage {case.stage} {case.direction} ({case.size})")
        try:
            rows += bench.rows(case, variants)
        except (ClnerfError, cl.Error) as exc:
            notes.append(f"stage {case.stage} {case.direction} failed on this device: {exc}")
    return rows


def quadrature_entries(rt, config: BenchConfig, dtypes, notes, log) -> list[dict]:
    """The ``work_precision`` section: every field and sampler in every dtype."""
    samplers = ["midpoint", "stratified", "occupancy"]
    field_list = fields(config.wp_slab_stiffness, config.wp_step_stiffness)
    exact: dict = {}
    entries = []
    for dtype in dtypes:
        log(f"work precision {dtype}: {len(field_list)} fields x {len(samplers)} samplers")
        entries += work_precision(rt, np.dtype(dtype), field_list, samplers, config.wp_samples,
                                  config.wp_rays, config.warmup, config.repeats, exact)
    return entries


def run_device(device, config: BenchConfig, sections=SECTIONS, log=lambda message: None) -> dict:
    """The full report of one device (see clnerf.bench.report for its shape)."""
    start = time.perf_counter()
    plain = ProfiledRuntime(device)
    notes: list[str] = []
    fp64 = has_fp64(plain.device)
    variants = [v for v in config.variants if fp64 or v.dtype != "float64"]
    wp_dtypes = [d for d in config.wp_dtypes if fp64 or d != "float64"]
    if not fp64:
        notes.append("the device has no fp64: float64 rows are missing; errors are still "
                     "taken against torch float64 on the host")
    with_torch = torch_available()
    if not with_torch:
        notes.append(TORCH_MISSING)
    report = {"schema": SCHEMA, "mode": config.mode,
              "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "config": dataclasses.asdict(config), "host": host_info(),
              "device": device_info(plain), "notes": notes, "section_seconds": {}}
    if with_torch:
        notes.append("torch runs on the host CPU, each stage and training run at the faster "
                     "of 1 and all CPU threads (torch_threads)")

    def section(name: str, compute):
        begin = time.perf_counter()
        result = compute()
        report["section_seconds"][name] = time.perf_counter() - begin
        return result

    log(f"ceilings on {plain.device.name.strip()}")
    ceilings = section("ceilings", lambda: measure_ceilings(
        plain, config.ceiling_target_s, config.ceiling_repeats, config.copy_mib,
        config.matmul_n))
    report["ceilings"] = dataclasses.asdict(ceilings)
    runtimes = {options: plain if not options else ProfiledRuntime(plain.device, options)
                for options in {v.options for v in variants}}
    chosen = {
        "kernels": lambda: kernel_rows(runtimes, ceilings, config, variants, with_torch, notes,
                                       log),
        "quadrature": lambda: quadrature_entries(plain, config, wp_dtypes, notes, log),
        "training": lambda: training_entries(plain, config, with_torch, notes, log),
        "step": lambda: step_entries(plain, load_data(config), config.step, ceilings, log)}
    for name, report_key in zip(SECTIONS, ("kernels", "work_precision", "training", "step")):
        report[report_key] = section(name, chosen[name]) if name in sections else []
    report["host"]["load_average_end"] = load_average()
    note = load_note(report["host"])
    if note:
        notes.append(note)
    report["elapsed_s"] = time.perf_counter() - start
    return report


def load_data(config: BenchConfig):
    """The configured training data."""
    from ..data import load_dataset

    return load_dataset(config.data, config.downscale, progress=False)


def training_entries(rt, config: BenchConfig, with_torch: bool, notes, log) -> list[dict]:
    """The ``training`` section, on the configured data."""
    dataset = load_data(config)
    log(f"training on {dataset.name} {dataset.height}x{dataset.width}, "
        f"{config.training.seconds:g} s per model and backend")
    return training_comparison(rt, dataset, config.training, with_torch, notes)

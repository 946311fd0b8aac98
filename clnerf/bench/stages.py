"""Per-stage timings, rates, fractions of peak, torch comparison and errors.

For every :class:`~clnerf.bench.cases.Case` and every build variant (dtype
and build options), one row of the report's ``kernels`` list:

- ``median_s``, ``min_s``: device time of one call (sum of its kernels'
  profiling events) over ``repeats`` calls after ``warmup`` calls;
  ``wall_median_s`` adds the host's enqueueing and one wait;
- ``gflops`` or ``gbps`` from the median, and ``fraction_of_peak`` of the
  device ceiling (peak multiply-add rate of the dtype, or best copy rate);
  MLP rows on a CPU also get ``fraction_of_numpy_matmul``;
- ``torch_median_s``, ``torch_min_s``: the torch equivalent in the same dtype
  in the same run, at the faster of 1 and all CPU threads (``torch_threads``),
  and ``torch_ratio = torch_median_s / median_s`` (above 1: the kernels are
  faster);
- ``error``: the first call's outputs against the torch float64 computation
  on the exact (float64) inputs, ``max_k max|out_k - ref_k| / max|ref_k|``
  over the stage's outputs k (a normwise relative error in the infinity
  norm): what computing in the variant's dtype costs, input rounding
  included (which the encodings amplify: 2^(L-1) x in sin, N_max x in the
  hash grid); ``arithmetic_error``: the same against torch float64 fed the
  inputs rounded to the variant's dtype, the kernels' own rounding only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cases import Case, tensor_maker
from .ceilings import Ceilings
from .profiling import fastest_torch_threads, time_device, time_host

ERROR_REFERENCE = "torch float64, normwise relative (max abs error / max abs value, worst output)"


@dataclass(frozen=True)
class Variant:
    """A build of the stages: dtype and extra build options."""

    dtype: str  # "float32" or "float64"
    options: tuple[str, ...] = ()


def relative_error(results, reference) -> float:
    """Worst normwise relative error of the outputs against the reference."""
    worst = 0.0
    for out, ref in zip(results, reference, strict=True):
        out = np.asarray(out, np.float64).reshape(-1)
        ref = np.asarray(ref, np.float64).reshape(-1)
        if out.shape != ref.shape:
            raise ValueError(f"output of {out.size} values against a reference of {ref.size}")
        scale = np.max(np.abs(ref)) if ref.size else 0.0
        error = np.max(np.abs(out - ref)) if ref.size else 0.0
        worst = max(worst, float(error / scale) if scale > 0 else float(error))
    return worst


def torch_numpy(tensors) -> list[np.ndarray]:
    import torch

    return [t.detach().to(torch.float64).numpy() for t in tensors]


class StageBenchmark:
    """Runs cases over build variants, caching the torch side per dtype.

    Args:
        runtimes: build options (tuple) -> ProfiledRuntime with those options.
        ceilings: the device's measured ceilings.
        warmup, repeats: calls before and during measurement.
        with_torch: run the torch equivalents (timings and reference).
    """

    def __init__(self, runtimes: dict, ceilings: Ceilings, warmup: int, repeats: int,
                 with_torch: bool):
        self.runtimes, self.ceilings = runtimes, ceilings
        self.warmup, self.repeats, self.with_torch = warmup, repeats, with_torch

    def rows(self, case: Case, variants: list[Variant]) -> list[dict]:
        """One report row per variant of ``case``."""
        references, torch_timings = {}, {}
        rows = []
        for variant in variants:
            row, results = self._opencl_row(case, variant)
            if self.with_torch:
                row.update(self._errors(case, variant, results, references))
                row.update(self._torch_figures(case, variant, row["median_s"], torch_timings))
            rows.append(row)
        return rows

    def _opencl_row(self, case: Case, variant: Variant) -> tuple[dict, list]:
        """Timings and rates of one build, and the host outputs of its first
        call (for Adam: one step)."""
        rt = self.runtimes[variant.options]
        prepared = case.opencl(rt, np.dtype(variant.dtype))
        prepared.call()
        results = prepared.results()
        device, wall = time_device(rt, prepared.call, self.warmup, self.repeats)
        rate = prepared.work / device.median_s * 1e-9
        row = {"stage": case.stage, "direction": case.direction, "dtype": variant.dtype,
               "build_options": " ".join(variant.options), "size": case.size,
               "median_s": device.median_s, "min_s": device.min_s,
               "wall_median_s": wall.median_s, "repeats": device.repeats,
               case.metric: rate, "fraction_of_peak": rate / self._ceiling(case, variant)}
        if case.metric == "gflops" and self.ceilings.numpy_matmul_gflops:
            row["fraction_of_numpy_matmul"] = rate / self.ceilings.numpy_matmul_gflops
        return row, results

    def _errors(self, case: Case, variant: Variant, results, references: dict) -> dict:
        """error and arithmetic_error of one build's results; ``references``
        caches the torch float64 results per input rounding."""
        errors = {"error_reference": ERROR_REFERENCE}
        for key, round_to in (("error", None), ("arithmetic_error", variant.dtype)):
            round_to = None if round_to == "float64" else round_to
            if round_to not in references:
                references[round_to] = torch_numpy(
                    case.torch(tensor_maker("float64", round_to))())
            errors[key] = relative_error(results, references[round_to])
        return errors

    def _torch_figures(self, case: Case, variant: Variant, median_s: float,
                       timings: dict) -> dict:
        """The torch timing in the build's dtype, at torch's faster thread
        count (cached in ``timings``), and the ratio."""
        if variant.dtype not in timings:
            compute = case.torch(tensor_maker(variant.dtype))
            timings[variant.dtype] = fastest_torch_threads(
                lambda: time_host(compute, self.warmup, self.repeats))
        threads, timing = timings[variant.dtype]
        return {"torch_median_s": timing.median_s, "torch_min_s": timing.min_s,
                "torch_ratio": timing.median_s / median_s, "torch_threads": threads,
                "torch_impl": case.torch_impl}

    def _ceiling(self, case: Case, variant: Variant) -> float:
        if case.metric == "gflops":
            return self.ceilings.peak_gflops[variant.dtype]
        return self.ceilings.copy_gbps

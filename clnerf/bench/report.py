"""The report of a benchmark run as JSON, Markdown, PNG plots and a summary.

The JSON shape (other tools read it; extra keys may be added, none removed):

- ``device``: {``name``, ``platform``, ``vendor``, ``driver_version``,
  ``compute_units``, ``preferred_vector_width_float``, ``fp64``, ...}
- ``ceilings``: measured peak GFLOP/s per dtype, copy GB/s, numpy matmul
- ``kernels``: list of {``stage``, ``direction``, ``dtype``,
  ``build_options``, ``median_s``, ``min_s``, ``gflops`` or ``gbps``,
  ``fraction_of_peak``, ``torch_median_s``, ``torch_ratio``, ``error``, ...}
- ``work_precision``: list of {``field``, ``stiffness``, ``sampler``,
  ``dtype``, ``order``, ``points``: list of {``samples_per_ray``,
  ``seconds``, ``error``, ...}}
- ``training``: list of {``model``, ``backend`` ("opencl" or "torch"),
  ``curve``: list of {``seconds``, ``psnr``, ``step``}, ...}
- ``step``: list of {``model``, ``wall_ms``, ``kernel_ms``, ``idle_ms``,
  ``samples_per_s``, ``stages``: list of {``stage``, ``ms``, ``share``,
  ``launches``, ``metric``, ``rate``, ``fraction_of_ceiling``}, ...}
  (clnerf.bench.step; absent from reports older than it)
- ``host``, ``notes``, ``mode``, ``created``, ``elapsed_s``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

PLOT_FILES = {"samples": "work_precision_samples.png", "seconds": "work_precision_seconds.png",
              "training": "training_psnr.png"}
SAMPLER_STYLES = {"midpoint": "-", "stratified": "--", "occupancy": ":"}


def finite_or_none(value):
    """The report with every NaN or infinity (a stage gone wrong) as None:
    strict JSON has no such numbers."""
    if isinstance(value, dict):
        return {k: finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(report: dict, path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(finite_or_none(report), indent=1, allow_nan=False) + "\n")


# -- Markdown ----------------------------------------------------------------------


def _g(value, digits: int = 3) -> str:
    """A number in a table cell ('' for None)."""
    if value is None:
        return ""
    if isinstance(value, float) and (value == 0 or 1e-3 <= abs(value) < 1e5):
        return f"{value:.{digits}g}"
    return f"{value:.{digits - 1}e}" if isinstance(value, float) else str(value)


def _table(header: list[str], rows: list[list]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(_g(c) if not isinstance(c, str) else c for c in row) + " |"
                    for row in rows]


def markdown(report: dict) -> str:
    """The report's tables in Markdown."""
    d, c = report["device"], report["ceilings"]
    lines = [f"## clnerf bench ({report['mode']}) on {d['name']}", "",
             f"{d['platform']}, driver {d['driver_version']}, {d['compute_units']} compute "
             f"units, preferred float vector width {d['preferred_vector_width_float']}, "
             f"fp64 {'yes' if d['fp64'] else 'no'}. Host: {report['host']['cpu_count']} CPUs, "
             f"load average {_g(report['host']['load_average_start'], 2)} at the start, "
             f"{_g(report['host']['load_average_end'], 2)} at the end.", ""]
    lines += [f"- {note}" for note in report["notes"]] + [""]
    lines += ["### Ceilings (measured in this run)", ""]
    ceiling_rows = [[f"peak multiply-add {dtype}", f"{rate:.1f} GFLOP/s"]
                    for dtype, rate in c["peak_gflops"].items()]
    ceiling_rows.append(["copy bandwidth", f"{c['copy_gbps']:.1f} GB/s"])
    if c["numpy_matmul_gflops"]:
        ceiling_rows.append([f"numpy float32 matmul {c['numpy_matmul_size']}^2",
                             f"{c['numpy_matmul_gflops']:.1f} GFLOP/s"])
    lines += _table(["ceiling", "rate"], ceiling_rows) + [""]
    no_torch = "torch" not in report["host"]
    if report["kernels"]:
        lines += ["### Stages", "", "Device time per call (OpenCL profiling events), median "
                  "and min; rate from the median; x torch = torch time / clnerf time; error "
                  "against torch float64 from the exact inputs, arithmetic error from the "
                  "inputs rounded to the build's dtype.", ""]
        lines += _table(["stage", "direction", "build", "size", "median ms", "min ms", "rate",
                         "% of peak", "torch ms", "x torch", "error", "arith. error"],
                        [[k["stage"], k["direction"],
                          (k["dtype"] + " " + k["build_options"]).strip(), k["size"],
                          k["median_s"] * 1e3, k["min_s"] * 1e3, _rate(k),
                          100 * k["fraction_of_peak"],
                          *(_torch_columns(k) if not no_torch else [NO_TORCH] * 4)]
                         for k in report["kernels"]])
        lines.append("")
    if report["work_precision"]:
        counts = sorted({p["samples_per_ray"] for e in report["work_precision"]
                         for p in e["points"]})
        lines += ["### Quadrature work-precision", "", "RMS colour error against the exact "
                  "ray integral at each number of samples per ray; order = observed order "
                  "of convergence.", ""]
        lines += _table(["field", "stiffness", "sampler", "dtype", "order"]
                        + [f"N={n}" for n in counts],
                        [[e["field"], e["stiffness"], e["sampler"], e["dtype"], e["order"]]
                         + [_point_error(e, n) for n in counts]
                         for e in report["work_precision"]])
        lines.append("")
    if report["training"]:
        lines += ["### Training", "", "Held-out PSNR (dB) against training wall time.", ""]
        lines += _table(["model", "backend", "dataset", "steps", "seconds", "samples/s",
                         "final PSNR", "curve (s: dB)"],
                        [[t["model"], t["backend"], t["dataset"], t["steps"], t["seconds"],
                          t["samples_per_s"], t["final_psnr"],
                          ", ".join(f"{p['seconds']:.3g}: {p['psnr']:.1f}" for p in t["curve"])]
                         for t in report["training"]])
        lines.append("")
    for entry in report.get("step", []):
        lines += step_markdown(entry) + [""]
    return "\n".join(lines)


def _cuts(entry: dict) -> str:
    """How many of the recorded steps were cut behind their opaque fronts,
    the samples their density passes marched and evaluated (bench JSON of
    revisions before cut_steps: none; before evaluated_per_step: marched)."""
    cuts = entry.get("cut_steps")
    if not cuts:
        return ""
    marched = entry["marched_per_step"] * entry["steps"] / cuts
    evaluated = entry.get("evaluated_per_step")
    density = ("" if evaluated is None else
               f", the density of {evaluated * entry['steps'] / cuts:.0f} of them evaluated")
    return (f" ({cuts} of the {entry['steps']} steps cut behind their opaque fronts, "
            f"from {marched:.0f} marched samples each{density})")


def _padding(entry: dict) -> str:
    """The slots a cut step's network launches are sized for beyond its
    samples (its room; the kernels stop at the samples: kernels/common.h,
    "Bounded kernels"; bench JSON of revisions before slots_per_step: not
    known)."""
    slots = entry.get("slots_per_step")
    if not slots or slots <= entry["samples_per_step"]:
        return ""
    return f" in {slots:.0f} slots"


LARGEST_KERNELS = 6  # named below a step's table


def step_markdown(entry: dict) -> list[str]:
    """One model's training step by stage (clnerf.bench.step)."""
    head = [f"### One training step of {entry['model']} ({entry['dataset']} "
            f"{entry['height']}x{entry['width']}, {entry['dtype']})", "",
            f"Mean of {entry['steps']} steps after {entry['warmup_steps']}: "
            f"{entry['rays_per_step']} rays, {entry['samples_per_step']:.0f} network samples"
            + _padding(entry) + _cuts(entry) + ", "
            f"{entry['wall_ms']:.1f} ms wall ({entry['samples_per_s'] / 1e3:.0f}k samples/s): "
            f"kernels {entry['kernel_ms']:.1f} ms, device waiting for the host "
            f"{entry['idle_ms']:.1f} ms ({100 * entry['idle_ms'] / entry['wall_ms']:.1f}%).", ""]
    rows = [[s["stage"], s["ms"], 100 * s["share"], s["launches"],
             _rate(s) if "metric" in s else "",
             100 * s["fraction_of_ceiling"] if s.get("fraction_of_ceiling") else None]
            for s in entry["stages"]]
    rows.append(["(device waiting for the host)", entry["idle_ms"],
                 100 * entry["idle_ms"] / entry["wall_ms"], None, "", None])
    largest = sorted(((ms, name) for s in entry["stages"] for name, ms in s["kernels"].items()),
                     reverse=True)[:LARGEST_KERNELS]
    return head + _table(["stage", "ms per step", "% of step", "launches", "rate",
                          "% of ceiling"], rows) + [
        "", "Largest kernels (ms per step): "
        + ", ".join(f"{name} {ms:.3g}" for ms, name in largest) + "."]


NO_TORCH = "torch not installed"  # in the torch-only cells of a report made without torch


def _torch_columns(kernel: dict) -> list:
    return [kernel["torch_median_s"] * 1e3 if "torch_median_s" in kernel else None,
            kernel.get("torch_ratio"), _e(kernel.get("error")),
            _e(kernel.get("arithmetic_error"))]


def _rate(kernel: dict) -> str:
    if "metric" in kernel:  # a step stage
        return f"{kernel['rate']:.1f} {'GFLOP/s' if kernel['metric'] == 'gflops' else 'GB/s'}"
    if "gflops" in kernel:
        return f"{kernel['gflops']:.1f} GFLOP/s"
    return f"{kernel['gbps']:.1f} GB/s"


def _e(value) -> str:
    """An error in a table cell, always in e-notation ('' for None)."""
    return "" if value is None else f"{value:.2e}"


def _point_error(entry: dict, n: int) -> str:
    return _e(next((p["error"] for p in entry["points"] if p["samples_per_ray"] == n), None))


# -- plots -------------------------------------------------------------------------


def write_plots(report: dict, folder: Path, suffix: str = "") -> list[Path]:
    """PNG plots of the report into folder; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    float32 = [e for e in report["work_precision"] if e["dtype"] == "float32"]
    for axis, xlabel in (("samples", "samples per ray (mean kept)"),
                         ("seconds", "device seconds per render")):
        if float32:
            paths.append(_work_precision_plot(plt, float32, axis, xlabel, report,
                                              folder / _name(PLOT_FILES[axis], suffix)))
    if report["training"]:
        paths.append(_training_plot(plt, report, folder / _name(PLOT_FILES["training"], suffix)))
    return paths


def _name(filename: str, suffix: str) -> str:
    stem, ext = filename.rsplit(".", 1)
    return f"{stem}{suffix}.{ext}"


def _work_precision_plot(plt, entries, axis, xlabel, report, path: Path) -> Path:
    """Log-log error against samples (or seconds), one panel per field, a
    colour per stiffness and a line style per sampler."""
    names = list(dict.fromkeys(e["field"] for e in entries))
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4.2), dpi=110,
                             squeeze=False)
    for ax, name in zip(axes[0], names):
        mine = [e for e in entries if e["field"] == name]
        stiffness = sorted({e["stiffness"] for e in mine})
        for e in mine:
            x = [p["mean_samples"] if axis == "samples" else p["seconds"] for p in e["points"]]
            colour = f"C{stiffness.index(e['stiffness'])}"
            order = "" if e["order"] is None else f", order {e['order']:.2f}"
            ax.loglog(x, [p["error"] for p in e["points"]], SAMPLER_STYLES.get(e["sampler"], "-"),
                      marker="o", ms=3, color=colour,
                      label=f"{e['sampler']}, stiffness {e['stiffness']:.3g}{order}")
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("RMS colour error")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(f"work-precision, float32, on {report['device']['name']}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _training_plot(plt, report, path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    models = list(dict.fromkeys(entry["model"] for entry in report["training"]))
    for entry in report["training"]:
        curve = entry["curve"]
        ax.plot([p["seconds"] for p in curve], [p["psnr"] for p in curve],
                "o-" if entry["backend"] == "opencl" else "s--",
                color=f"C{models.index(entry['model'])}",
                label=f"{entry['model']} ({entry['backend']})")
    ax.set_xlabel("training wall time (s)")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title(f"{report['training'][0]['dataset']}: clnerf vs torch, "
                 f"{report['device']['name'][:40]}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# -- summary -----------------------------------------------------------------------


def summary(report: dict) -> str:
    """A few lines for stdout: ceilings and the headline figure of each section."""
    c = report["ceilings"]
    lines = [f"clnerf bench ({report['mode']}, {report['elapsed_s']:.0f} s) on "
             f"{report['device']['name']} ({report['device']['platform']})",
             "  ceilings: " + ", ".join(f"{dtype} {rate:.0f} GFLOP/s"
                                        for dtype, rate in c["peak_gflops"].items())
             + f", copy {c['copy_gbps']:.0f} GB/s"
             + (f", numpy matmul {c['numpy_matmul_gflops']:.0f} GFLOP/s"
                if c["numpy_matmul_gflops"] else "")]
    for k in report["kernels"]:
        if k["dtype"] == "float32" and not k["build_options"]:
            torch = (f", torch x{k['torch_ratio']:.2f}" if "torch_ratio" in k else "")
            error = f", error {k['error']:.1e}" if "error" in k else ""
            lines.append(f"  {k['stage']:>18} {k['direction']:<16} {k['median_s'] * 1e3:8.3f} ms "
                         f"{_rate(k):>14} ({100 * k['fraction_of_peak']:.0f}% of peak)"
                         f"{torch}{error}")
    for e in report["work_precision"]:
        if e["dtype"] == "float32":
            order = "n/a" if e["order"] is None else f"{e['order']:.2f}"
            best = min(e["points"], key=lambda p: p["error"])
            lines.append(f"  {e['field']} (stiffness {e['stiffness']:.3g}) {e['sampler']}: "
                         f"order {order}, best error {best['error']:.1e} at "
                         f"{best['samples_per_ray']} samples")
    for t in report["training"]:
        lines.append(f"  train {t['model']} {t['backend']}: {t['final_psnr']:.2f} dB after "
                     f"{t['seconds']:.0f} s ({t['steps']} steps, "
                     f"{t['samples_per_s'] / 1e3:.0f}k samples/s)")
    for entry in report.get("step", []):
        top = ", ".join(f"{s['stage']} {100 * s['share']:.0f}%" for s in entry["stages"][:3])
        lines.append(f"  step {entry['model']}: {entry['wall_ms']:.1f} ms, "
                     f"{entry['samples_per_s'] / 1e3:.0f}k samples/s ({top}, waiting for the "
                     f"host {100 * entry['idle_ms'] / entry['wall_ms']:.0f}%)")
    lines += [f"  note: {note}" for note in report["notes"]]
    return "\n".join(lines)

"""Several devices' benchmark reports side by side (``clnerf bench --all-devices``).

The comparison matches the rows of the per-device reports (see
:mod:`clnerf.bench.report`) by what they measure and puts each device's
figure in a column of its own:

- ``ceilings``: peak multiply-add per dtype, copy bandwidth;
- ``kernels``: one row per (stage, direction, build, size) with each
  device's median device time and error, and ``ratio`` = the first
  device's time / this device's time for every other device (above 1: this
  device is faster);
- ``training``: each model and backend's final PSNR and samples/s per device,
  and one plot of every device's training curves.

Devices are labelled by their OpenCL implementation (``pocl``, ``intel``)
where clnerf knows it, otherwise by platform and device index ``P-D``.
"""

from __future__ import annotations

from pathlib import Path

from .report import _e, _g, _table

SCHEMA = "clnerf-bench-comparison/1"
PLOT_FILE = "training_psnr_devices.png"


def _kernel_key(row: dict) -> tuple:
    return (row["stage"], row["direction"], (row["dtype"] + " " + row["build_options"]).strip(),
            row["size"])


def comparison(labelled: list[tuple[str, dict]]) -> dict:
    """The side-by-side report of [(label, report)], first device first."""
    labels = [label for label, _ in labelled]
    first = labels[0]
    ceilings = {label: {"peak_gflops": r["ceilings"]["peak_gflops"],
                        "copy_gbps": r["ceilings"]["copy_gbps"]} for label, r in labelled}
    kernels: dict[tuple, dict] = {}
    for label, report in labelled:
        for row in report["kernels"]:
            entry = kernels.setdefault(_kernel_key(row), {
                "stage": row["stage"], "direction": row["direction"],
                "build": _kernel_key(row)[2], "size": row["size"],
                "median_s": {}, "error": {}, "ratio": {}})
            entry["median_s"][label] = row["median_s"]
            entry["error"][label] = row.get("error")
    for entry in kernels.values():
        base = entry["median_s"].get(first)
        for label, seconds in entry["median_s"].items():
            if label != first and base and seconds:
                entry["ratio"][label] = base / seconds
    training: dict[tuple, dict] = {}
    for label, report in labelled:
        for run in report["training"]:
            entry = training.setdefault((run["model"], run["backend"], run["dataset"]), {
                "model": run["model"], "backend": run["backend"], "dataset": run["dataset"],
                "final_psnr": {}, "samples_per_s": {}, "steps": {}, "curve": {}})
            entry["final_psnr"][label] = run["final_psnr"]
            entry["samples_per_s"][label] = run["samples_per_s"]
            entry["steps"][label] = run["steps"]
            entry["curve"][label] = run["curve"]
    return {"schema": SCHEMA, "devices": [
                {"label": label, **{k: r["device"][k] for k in ("name", "platform",
                                                                "driver_version")}}
                for label, r in labelled],
            "ceilings": ceilings, "kernels": list(kernels.values()),
            "training": list(training.values())}


def comparison_markdown(compared: dict) -> str:
    """The comparison's tables in Markdown."""
    labels = [d["label"] for d in compared["devices"]]
    first, others = labels[0], labels[1:]
    lines = ["## clnerf bench: devices side by side", ""]
    lines += [f"- {d['label']}: {d['name']} ({d['platform']}, driver {d['driver_version']})"
              for d in compared["devices"]] + [""]
    ceilings = compared["ceilings"]
    dtypes = list(dict.fromkeys(t for c in ceilings.values() for t in c["peak_gflops"]))
    rows = [[f"peak multiply-add {t} GFLOP/s"] + [ceilings[l]["peak_gflops"].get(t)
                                                  for l in labels] for t in dtypes]
    rows.append(["copy GB/s"] + [ceilings[l]["copy_gbps"] for l in labels])
    lines += _table(["ceiling"] + labels, rows) + [""]
    if compared["kernels"]:
        lines += ["### Stages", "", f"Median device time per call (ms); {first} / X = "
                  f"{first}'s time / X's time (above 1: X is faster); error against torch "
                  "float64.", ""]
        header = (["stage", "direction", "build", "size"] + [f"{l} ms" for l in labels]
                  + [f"{first} / {l}" for l in others] + [f"{l} error" for l in labels])
        rows = [[k["stage"], k["direction"], k["build"], k["size"]]
                + [_ms(k["median_s"].get(l)) for l in labels]
                + [k["ratio"].get(l) for l in others]
                + [_e(k["error"].get(l)) for l in labels] for k in compared["kernels"]]
        lines += _table(header, rows) + [""]
    if compared["training"]:
        lines += ["### Training", "", "Final held-out PSNR (dB) and network samples/s.", ""]
        header = (["model", "backend", "dataset"] + [f"{l} dB" for l in labels]
                  + [f"{l} samples/s" for l in labels])
        rows = [[t["model"], t["backend"], t["dataset"]]
                + [t["final_psnr"].get(l) for l in labels]
                + [t["samples_per_s"].get(l) for l in labels] for t in compared["training"]]
        lines += _table(header, rows) + [""]
    return "\n".join(lines)


def _ms(seconds) -> str:
    return "" if seconds is None else _g(seconds * 1e3)


def write_comparison_plot(compared: dict, folder: Path) -> Path | None:
    """Every device's training curves in one plot (None without training)."""
    if not compared["training"]:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [d["label"] for d in compared["devices"]]
    fig, ax = plt.subplots(figsize=(6.5, 4.2), dpi=120)
    for k, entry in enumerate(compared["training"]):
        for label, curve in entry["curve"].items():
            ax.plot([p["seconds"] for p in curve], [p["psnr"] for p in curve],
                    ["o-", "s--", "^:", "d-."][labels.index(label) % 4], color=f"C{k}", ms=3,
                    label=f"{entry['model']} ({entry['backend']}) on {label}")
    ax.set_xlabel("training wall time (s)")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title(f"{compared['training'][0]['dataset']}: {' vs '.join(labels)}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / PLOT_FILE
    fig.savefig(path)
    plt.close(fig)
    return path

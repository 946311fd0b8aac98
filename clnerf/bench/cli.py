"""``clnerf bench`` and ``tools/bench.py``: the command line of the benchmark."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from ..cli import positive_float, positive_int

DESCRIPTION = """\
How fast and how accurate each clnerf stage is on an OpenCL device, and how
quality grows with time: per-stage device times (forward and backward) with
achieved GFLOP/s or GB/s against the device's own measured ceilings and
against torch in the same run; float32 and -cl-fast-relaxed-math errors
against float64; quadrature work-precision on analytic density fields; and
held-out PSNR against training time for clnerf and torch."""


def add_arguments(parser: argparse.ArgumentParser):
    from .run import SECTIONS

    parser.add_argument("--quick", action="store_true",
                        help="small sizes, built-in scene, under 2 minutes on 2 CPU cores")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--device", help="OpenCL device: pocl, intel, P:D indices or a name "
                                        "substring (default: PYOPENCL_CTX, else PoCL)")
    where.add_argument("--all-devices", action="store_true",
                       help="benchmark every OpenCL device (simulators such as Oclgrind "
                            "excepted) and compare them side by side")
    parser.add_argument("--json", type=Path, metavar="PATH",
                        help="write the report as JSON (with several devices: the side-by-"
                             "side comparison, and each device's report at PATH with "
                             ".LABEL before the suffix, e.g. bench.intel.json)")
    parser.add_argument("--markdown", type=Path, metavar="PATH",
                        help="write the tables as Markdown (default: print them)")
    parser.add_argument("--plots", type=Path, metavar="DIR",
                        help="write PNG plots here (default: beside --json; none without it)")
    parser.add_argument("--sections", default=",".join(SECTIONS),
                        help=f"comma-separated subset of {','.join(SECTIONS)} "
                             "(the ceilings are always measured)")
    parser.add_argument("--data", help="training data (default: the built-in scene), e.g. "
                                       "a NeRF-synthetic folder such as lego")
    parser.add_argument("--downscale", type=positive_int,
                        help="of the training data (default: 8 for --data, 2 for the "
                             "built-in scene in --quick, else 1)")
    parser.add_argument("--train-seconds", type=positive_float, metavar="S",
                        help="training wall time per model and backend")
    parser.add_argument("--repeats", type=positive_int, help="timed calls per measurement")
    parser.add_argument("--step-warmup", type=positive_int, metavar="N",
                        help="training steps before the step section records (default: 300, "
                             "30 in --quick)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def config_from(args):
    """The BenchConfig of the mode, with the command line's overrides."""
    from .run import full_config, quick_config

    config = quick_config() if args.quick else full_config()
    if args.data is not None:
        config = dataclasses.replace(config, data=args.data, downscale=8)
    if args.downscale is not None:
        config = dataclasses.replace(config, downscale=args.downscale)
    if args.repeats is not None:
        config = dataclasses.replace(config, repeats=args.repeats)
    if args.step_warmup is not None:
        config = dataclasses.replace(config, step=dataclasses.replace(
            config.step, warmup=args.step_warmup))
    if args.train_seconds is not None:
        config = dataclasses.replace(config, training=dataclasses.replace(
            config.training, seconds=args.train_seconds))
    return config


def sections_from(text: str) -> tuple[str, ...]:
    from ..errors import UsageError
    from .run import SECTIONS

    sections = tuple(s.strip() for s in text.split(",") if s.strip())
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise UsageError(f"--sections: unknown {', '.join(unknown)} (choose from "
                         f"{', '.join(SECTIONS)})")
    return sections


def devices_from(args, log=lambda message: None) -> list:
    """(label, device) pairs: the chosen device (label ""), or every device
    but the simulators, the default device first (the others are compared
    with it), labelled by implementation ("pocl", "intel") or else by
    platform and device index ("P-D")."""
    import pyopencl as cl

    from ..runtime import (
        default_device,
        implementation_of,
        is_simulator,
        list_devices,
        select_device,
    )

    if not args.all_devices:
        return [("", select_device(args.device))]
    default = default_device(list_devices())  # DeviceError, with an install hint, if none
    pairs = []
    for p, platform in enumerate(cl.get_platforms()):
        try:
            devices = platform.get_devices()
        except cl.Error:  # a platform without devices
            continue
        for d, device in enumerate(devices):
            if is_simulator(device):
                log(f"skipping {device.name.strip()}: a simulator (run it with --device)")
                continue
            name = implementation_of(device)
            pairs.append((f"{name}-{d}" if name and d else name or f"{p}-{d}", device))
    return sorted(pairs, key=lambda pair: pair[1] != default)


def run(args) -> int:
    """Benchmark each device and write the outputs; returns the exit code."""
    from .compare import comparison, comparison_markdown, write_comparison_plot
    from .report import markdown, summary, write_json, write_plots
    from .run import run_device

    config, sections = config_from(args), sections_from(args.sections)
    log = (lambda message: None) if args.quiet else (
        lambda message: print(f"clnerf bench: {message}", file=sys.stderr, flush=True))
    devices = devices_from(args, log)
    plots = args.plots or (args.json.parent if args.json else None)
    reports, tables, summaries = [], [], []
    for label, device in devices:
        report = run_device(device, config, sections, log)
        suffix = f".{label}" if len(devices) > 1 else ""
        if args.json:
            write_json(report, args.json.with_name(args.json.stem + suffix + args.json.suffix))
        if plots:
            write_plots(report, plots, suffix)
        reports.append((label, report))
        tables.append(markdown(report))
        summaries.append(summary(report))
    if len(reports) > 1:
        compared = comparison(reports)
        if args.json:
            write_json(compared, args.json)
        if plots:
            write_comparison_plot(compared, plots)
        tables.insert(0, comparison_markdown(compared))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text("\n\n".join(tables) + "\n")
    else:
        print("\n\n".join(tables))
    print("\n".join(summaries))
    return 0


def add_bench_command(subparsers):
    """Register ``bench`` on the ``clnerf`` command line's subparsers."""
    parser = subparsers.add_parser("bench", help="benchmark speed and accuracy on a device",
                                   description=DESCRIPTION)
    add_arguments(parser)
    parser.set_defaults(func=run)


def main(argv=None) -> int:
    """Entry point of tools/bench.py (the same as ``clnerf bench``)."""
    from ..cli import main as clnerf_main

    return clnerf_main(["bench", *(sys.argv[1:] if argv is None else argv)])

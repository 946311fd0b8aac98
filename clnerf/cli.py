"""The ``clnerf`` command line."""

from __future__ import annotations

import argparse
import sys

from .errors import ClnerfError


def cmd_devices(args) -> int:
    """Print the OpenCL platforms and devices with their key properties."""
    from .runtime import Runtime, list_devices

    import pyopencl as cl

    list_devices()  # raises DeviceError, with an install hint, when there is none
    for p_index, platform in enumerate(cl.get_platforms()):
        print(f"platform {p_index}: {platform.name.strip()} ({platform.version.strip()})")
        for d_index, device in enumerate(platform.get_devices()):
            info = Runtime(device).describe()
            print(f"  device {p_index}:{d_index}: {info['name']}")
            for key in ("type", "driver_version", "compute_units",
                        "preferred_vector_width_float", "fp64", "global_mem_bytes"):
                print(f"    {key}: {info[key]}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="clnerf",
        description="Neural radiance fields trained and rendered by OpenCL kernels.")
    parser.add_argument("--debug", action="store_true",
                        help="show Python tracebacks for errors")
    sub = parser.add_subparsers(dest="command", required=True)
    devices = sub.add_parser("devices", help="list OpenCL platforms and devices")
    devices.set_defaults(func=cmd_devices)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ClnerfError as exc:
        if args.debug:
            raise
        print(f"clnerf: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("clnerf: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

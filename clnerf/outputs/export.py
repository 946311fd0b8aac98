"""``clnerf export mesh`` and ``clnerf export points``: the command line of
the geometry exports (:mod:`clnerf.outputs.mesh`, :mod:`clnerf.outputs.points`)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path

from ..errors import ClnerfError

LIBRARIES = {"skimage": "scikit-image", "trimesh": "trimesh", "scipy": "scipy"}


def require_libraries():
    """ClnerfError naming the export extra when a library it needs is missing."""
    missing = [name for module, name in LIBRARIES.items()
               if importlib.util.find_spec(module) is None]
    if missing:
        raise ClnerfError(f"clnerf export needs {', '.join(missing)}: "
                          "pip install 'clnerf[export]'")


def cmd_export_mesh(args) -> int:
    from ..run.saved import load_saved_model
    from ..runtime import Runtime
    from .mesh import export_mesh

    require_libraries()
    model = load_saved_model(Runtime(args.device), args.checkpoint)
    seen_by = None
    if not args.keep_hidden:
        seen_by, _ = training_views(model, args, "clnerf export mesh RUN DATA (or --keep-hidden)")
    result = export_mesh(model, args.out, args.resolution, args.threshold, args.box, seen_by,
                         progress=not args.quiet)
    if not args.quiet:
        lo, hi = result["bounding_box"][:3], result["bounding_box"][3:]
        print(f"clnerf: mesh of {result['triangles']} triangles ({result['vertices']} "
              f"vertices) at density {result['threshold']:.4g}, bounding box {lo} to {hi}, "
              f"written to {', '.join(result['out'])}", file=sys.stderr)
    print(json.dumps({"checkpoint": model.path, **result}))
    return 0


def cmd_export_points(args) -> int:
    from ..run.saved import load_saved_model
    from ..runtime import Runtime
    from .points import export_points

    require_libraries()
    model = load_saved_model(Runtime(args.device), args.checkpoint)
    views, name = training_views(model, args, "clnerf export points RUN DATA")
    result = export_points(model, views, args.out, args.box, args.max_points,
                           progress=not args.quiet)
    if not args.quiet:
        print(f"clnerf: {result['points']} points from {result['views']} training views of "
              f"{name}, written to {result['out']}", file=sys.stderr)
    print(json.dumps({"checkpoint": model.path, **result}))
    return 0


def training_views(model, args, usage: str):
    """The training views ``--views`` picks (a Split) of the run's data (or
    DATA), and the data's name."""
    from .points import view_indices

    dataset = model.dataset(args.data, ("train",), usage, args.allow_outside,
                            progress=not args.quiet)
    return dataset.train.select(view_indices(args.views, dataset.train.num_views)), dataset.name


def file_of(suffixes: tuple):
    """An argparse type: a path whose suffix is one of ``suffixes``."""
    def check(text: str) -> Path:
        if Path(text).suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(f"--out {text}: expected a {' or '.join(suffixes)} "
                                             "file name")
        return Path(text)
    return check


def lattice_resolution(text: str) -> int:
    from ..cli import positive_int

    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"expected an integer >= 2, got {text}")
    return value


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
    return value


def add_export_command(sub, common):
    """The ``export`` subcommand and its ``mesh`` and ``points`` commands;
    ``common(parser, debug=True)`` adds the options every command shares."""
    from ..cli import positive_float, positive_int
    from .mesh import DEFAULT_RESOLUTION, MESH_FORMATS

    export = sub.add_parser("export", help="geometry of a trained field: a mesh or a point cloud",
                            description="Geometry of a trained field. Needs the export extra: "
                                        "pip install 'clnerf[export]'.")
    kinds = export.add_subparsers(dest="kind", required=True)
    box_help = ("the part of the scene to export, world units (default: the run's scene "
                "box, for an unbounded run its foreground box; a box reaching past a bounded "
                "run's scene box is cut to it)")

    mesh = kinds.add_parser("mesh", help="marching-cubes mesh of the density, vertex colours",
                            description="The density field sampled on a lattice over the "
                                        "occupied part of the box, surfaced by marching cubes, "
                                        "coloured by what a camera looking along each vertex "
                                        "normal sees.")
    mesh.add_argument("checkpoint", help="checkpoint.npz or its run folder")
    mesh.add_argument("data", nargs="?", default=None,
                      help="the dataset whose training views decide what is seen (default: "
                           "the data the run was trained on)")
    mesh.add_argument("--out", required=True, action="append", metavar="FILE",
                      type=file_of(MESH_FORMATS),
                      help="a .ply (binary) or .obj file; repeat for both")
    mesh.add_argument("--resolution", type=lattice_resolution, default=DEFAULT_RESOLUTION,
                      metavar="N", help="lattice points along the longest side of the occupied "
                                        f"box (default {DEFAULT_RESOLUTION}; N^3 at most)")
    mesh.add_argument("--threshold", type=positive_float, metavar="SIGMA",
                      help="the density (per world unit) of the surface (default: the density "
                           "at which one march step of the run is 10%% opaque, ~10 for a box "
                           "of side 3)")
    mesh.add_argument("--keep-hidden", action="store_true",
                      help="keep the whole closed surface, also what no training view sees "
                           "(inside solids, below them); needs no data")
    mesh.set_defaults(func=cmd_export_mesh)

    points = kinds.add_parser("points", help="a coloured point per opaque training pixel",
                              description="One coloured point per training pixel whose ray is "
                                          "opaque (opacity > 0.5), at its rendered depth.")
    points.add_argument("checkpoint", help="checkpoint.npz or its run folder")
    points.add_argument("data", nargs="?", default=None,
                        help="the dataset (default: the data the run was trained on)")
    points.add_argument("--out", required=True, metavar="FILE.ply", type=file_of((".ply",)),
                        help="binary PLY: x, y, z and red, green, blue per point")
    points.add_argument("--max-points", type=positive_int, metavar="N",
                        help="keep a uniform random subset of N points")
    points.set_defaults(func=cmd_export_points)

    for command in (mesh, points):
        command.add_argument("--box", type=finite_float, nargs=6,
                             metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                             help=box_help)
        command.add_argument("--views", metavar="LIST",
                             help="training views to use: indices and slices, e.g. 0,4,9 or "
                                  "::10 (default: all)")
        command.add_argument("--allow-outside", action="store_true",
                             help="accept image paths outside the dataset folder")
        common(command, debug=True)

"""Draw an exported mesh or point cloud (``clnerf export``) to a PNG with
matplotlib, for the README.

    python tools/plot_geometry.py IN.ply OUT.png [--elevation DEG] [--azimuth DEG] [--title T]

A mesh's faces take the mean of their vertices' colours, shaded a little by
a light from above the viewer so that its shape shows; a point
cloud's points their own colours (at most 200k, a random subset).
"""

import argparse

import matplotlib
import numpy as np
import trimesh

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

MAX_POINTS = 200_000


def view_direction(elevation: float, azimuth: float) -> np.ndarray:
    """Unit vector from the scene towards matplotlib's camera."""
    e, a = np.radians(elevation), np.radians(azimuth)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ply")
    parser.add_argument("png")
    parser.add_argument("--elevation", type=float, default=30.0)
    parser.add_argument("--azimuth", type=float, default=-60.0)
    parser.add_argument("--size", type=float, default=4.0, help="figure size, inches")
    parser.add_argument("--title", default="")
    args = parser.parse_args(argv)
    geometry = trimesh.load(args.ply, process=False)
    fig = plt.figure(figsize=(args.size, args.size), dpi=120)
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    if isinstance(geometry, trimesh.Trimesh):
        triangles = geometry.vertices[geometry.faces]
        colours = geometry.visual.vertex_colors[geometry.faces, :3].mean(axis=1) / 255
        towards = view_direction(args.elevation, args.azimuth)
        light = towards + np.array([0.0, 0.0, 0.6])
        light /= np.linalg.norm(light)
        lit = np.clip(geometry.face_normals @ light, 0, 1)
        shaded = np.clip(colours * (0.65 + 0.35 * lit[:, None]), 0, 1)
        ax.add_collection3d(Poly3DCollection(triangles, facecolors=shaded, linewidths=0))
        points = geometry.vertices
    else:
        points = np.asarray(geometry.vertices)
        colours = np.asarray(geometry.colors)[:, :3] / 255
        if len(points) > MAX_POINTS:
            keep = np.random.default_rng(0).choice(len(points), MAX_POINTS, replace=False)
            points, colours = points[keep], colours[keep]
        ax.scatter(*points.T, c=colours, s=0.3, linewidths=0, depthshade=False)
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1), zoom=1.35)
    ax.view_init(elev=args.elevation, azim=args.azimuth)
    ax.set_axis_off()
    if args.title:
        ax.set_title(args.title, fontsize=9)
    fig.subplots_adjust(0, 0, 1, 1)
    fig.savefig(args.png)


if __name__ == "__main__":
    main()

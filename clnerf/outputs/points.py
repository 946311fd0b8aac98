"""A point cloud of a trained field: ``clnerf export points``.

Every pixel of the chosen training views is rendered by the run's renderer,
its ray cut to the export box (what lies outside it, such as an unbounded
scene's background, neither hides what is inside nor blends into its
depth); each opaque one (opacity > 0.5) gives one point where its ray ends,
at the rendered depth, coloured with the rendered colour less the
background (:func:`clnerf.outputs.depth_maps.view_points`). Points outside
the box (by rounding) are dropped; ``max_points`` keeps a uniform random
subset.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from ..errors import UsageError
from ..models.renderer import render_image
from .depth_maps import view_points
from .region import export_box


def view_indices(spec: str | None, n_views: int) -> np.ndarray:
    """The views ``spec`` picks out of ``n_views``: None: all; otherwise
    comma-separated indices and Python slices (``0,4,9``, ``::10``,
    ``0:40:2``). UsageError for an index out of range or bad syntax."""
    if spec is None:
        return np.arange(n_views)
    picked = []
    for part in spec.split(","):
        try:
            if ":" in part:
                bounds = [int(v) if v.strip() else None for v in part.split(":")]
                if len(bounds) > 3:
                    raise ValueError
                picked.extend(range(n_views)[slice(*bounds)])
            else:
                index = int(part)
                if not 0 <= index < n_views:
                    raise UsageError(f"--views {spec}: view {index} does not exist (the "
                                     f"training split has views 0 to {n_views - 1})")
                picked.append(index)
        except ValueError:
            raise UsageError(f"--views {spec}: expected comma-separated view indices or "
                             "slices such as 0,4,9 or ::10") from None
    if not picked:
        raise UsageError(f"--views {spec} picks none of the {n_views} training views")
    return np.unique(picked)


def export_points(model, views, out, box=None, max_points: int | None = None, seed: int = 0,
                  progress: bool = True) -> dict:
    """Write the coloured points of the views ``views`` (a clnerf.data
    Split) rendered from the saved model ``model`` to ``out`` (binary PLY);
    returns what the command prints."""
    import trimesh

    box = export_box(model.bounds, box)
    renderer = model.renderer(crop=box)
    positions, colours = [], []
    for v in tqdm(range(views.num_views), unit="view", disable=not progress, leave=False,
                  desc="points"):
        image = render_image(renderer, views.poses[v], views.intrinsics[v], views.height,
                             views.width, model.background)
        points, rgb = view_points(image, views.poses[v], model.background)
        inside = ((points >= box[:3]) & (points <= box[3:])).all(axis=1)
        positions.append(points[inside])
        colours.append(rgb[inside])
    positions, colours = np.concatenate(positions), np.concatenate(colours)
    found = positions.shape[0]
    if found == 0:
        raise UsageError("no opaque pixel in the chosen views sees anything inside the box: "
                         "no points to write")
    if max_points is not None and found > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(found, max_points, replace=False))
        positions, colours = positions[keep], colours[keep]
    cloud = trimesh.PointCloud(positions, colors=np.round(colours * 255).astype(np.uint8))
    cloud.export(out)
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    return {"points": int(positions.shape[0]), "opaque_in_box": found, "views": views.num_views,
            "bounding_box": [round(float(v), 5) for v in (*lo, *hi)], "out": str(out)}

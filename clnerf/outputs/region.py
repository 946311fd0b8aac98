"""Which part of a scene an export covers: the box the user gives
(``--box``), else the run's scene box, narrowed to the cells of the
occupancy grid that hold anything."""

from __future__ import annotations

import numpy as np

from ..errors import UsageError


def export_box(scene: dict, box=None) -> np.ndarray:
    """The box (xmin, ymin, zmin, xmax, ymax, zmax), float [6], an export
    covers: ``box`` (``--box``) cut to the scene box ``scene["aabb"]``
    (the field is defined only inside it), else the scene box.

    UsageError when ``box`` is empty or lies outside the scene box.
    """
    aabb = np.asarray(scene["aabb"], float)
    if box is None:
        return aabb
    box = np.asarray(box, float)
    if not (box[:3] < box[3:]).all():
        raise UsageError(f"--box {format_box(box)}: expected xmin ymin zmin xmax ymax zmax with "
                         "each min below its max")
    cut = np.concatenate([np.maximum(box[:3], aabb[:3]), np.minimum(box[3:], aabb[3:])])
    if not (cut[:3] < cut[3:]).all():
        raise UsageError(f"--box {format_box(box)} lies outside the scene box "
                         f"{format_box(aabb)}")
    return cut


def occupied_cells(grid) -> np.ndarray:
    """The grid's occupied cells, bool [G, G, G] indexed (i, j, k), i along x
    (the bitfield's flat order, :mod:`clnerf.stages.occupancy`)."""
    bits = np.unpackbits(grid.bitfield.get().view(np.uint8), bitorder="little")
    g = grid.resolution
    return bits[:g**3].astype(bool).reshape(g, g, g)


def occupied_part(box: np.ndarray, aabb, occupied: np.ndarray | None) -> np.ndarray | None:
    """The smallest box, float [6], around the cells of ``occupied`` (bool
    [G, G, G] over the scene box ``aabb``; None: all of them) that meet
    ``box``, cut to ``box``; None when no occupied cell meets it."""
    aabb = np.asarray(aabb, float)
    if occupied is None:
        return box
    g = occupied.shape[0]
    cell = (aabb[3:] - aabb[:3]) / g
    # cell index ranges meeting the box, per axis: first, last + 1
    first = np.clip(np.floor((box[:3] - aabb[:3]) / cell), 0, g - 1).astype(int)
    stop = np.clip(np.ceil((box[3:] - aabb[:3]) / cell), first + 1, g).astype(int)
    inside = occupied[first[0]:stop[0], first[1]:stop[1], first[2]:stop[2]]
    cells = np.argwhere(inside)
    if cells.size == 0:
        return None
    lo = aabb[:3] + (first + cells.min(axis=0)) * cell
    hi = aabb[:3] + (first + cells.max(axis=0) + 1) * cell
    return np.concatenate([np.maximum(lo, box[:3]), np.minimum(hi, box[3:])])


def format_box(box) -> str:
    return " ".join(f"{v:.4g}" for v in box)

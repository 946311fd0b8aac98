"""Which part of a scene an export covers: the box the user gives
(``--box``), else the run's scene box (for an unbounded run its foreground
box, the region its cameras look at), narrowed to the cells of the
occupancy grid that hold anything.

The grid's G^3 cells tile the field's coordinates [-1, 1]^3
(``kernels/sampling.cl``, field_coordinates): cell q covers -1 + 2 q / G to
-1 + 2 (q + 1) / G along each axis. In a bounded scene these are the scene
box mapped to [-1, 1]^3; in a contracted one the grid covers all of space,
the foreground box in the middle half of the cells.
"""

from __future__ import annotations

import numpy as np

from ..errors import UsageError
from ..stages.sampling import box_to_unit_cube


def export_box(bounds, box=None) -> np.ndarray:
    """The box (xmin, ymin, zmin, xmax, ymax, zmax), float [6], an export
    of a scene with ``bounds`` (clnerf.models.renderer.SceneBounds) covers:
    ``box`` (``--box``), cut to the scene box ``bounds.aabb`` in a bounded
    scene (the field is defined only inside it) and whole in a contracted
    one; else the scene box, in a contracted scene the foreground box.

    UsageError when ``box`` is empty or lies outside a bounded scene's box.
    """
    aabb = np.asarray(bounds.aabb, float)
    if box is None:
        return aabb
    box = np.asarray(box, float)
    if not (box[:3] < box[3:]).all():
        raise UsageError(f"--box {format_box(box)}: expected xmin ymin zmin xmax ymax zmax with "
                         "each min below its max")
    if bounds.contraction:
        return box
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


def cell_world_boxes(cells: np.ndarray, resolution: int, aabb, contraction: bool):
    """World boxes (lo, hi float [C, 3]) holding the grid cells ``cells``
    (int [C, 3]) of a G^3 grid, G = ``resolution``, over the scene box
    ``aabb``: their exact boxes in a bounded scene; with ``contraction``,
    boxes around them, through the inverse of the contraction: with c = 2 f
    (f the field coordinates) and m = |c|_inf, the scene point is y = c g(m),
    g = 1 for m <= 1 and 1 / (m (2 - m)) beyond, growing with m, so over a
    cell y_i lies between the products of c_i's and g's bounds (infinite for
    the outermost cells, which reach to infinity)."""
    f_lo = -1 + 2 * np.asarray(cells, float) / resolution
    f_hi = f_lo + 2 / resolution
    if contraction:
        a, b = 2 * f_lo, 2 * f_hi
        m_hi = np.maximum(np.abs(a), np.abs(b)).max(axis=1, keepdims=True)
        nearest = np.where((a <= 0) & (b >= 0), 0, np.minimum(np.abs(a), np.abs(b)))
        m_lo = nearest.max(axis=1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):  # g_hi = inf at m = 2
            g_lo, g_hi = (np.where(m <= 1, 1, 1 / (m * (2 - m))) for m in (m_lo, m_hi))
            f_lo = np.where(a < 0, a * g_hi, a * g_lo)  # y's bounds, in the unit-box frame
            f_hi = np.where(b > 0, b * g_hi, b * g_lo)
    centre, scale = box_to_unit_cube(aabb)
    return centre + f_lo / scale, centre + f_hi / scale


def occupied_part(box: np.ndarray, aabb, occupied: np.ndarray | None,
                  contraction: bool = False) -> np.ndarray | None:
    """The smallest box, float [6], around the cells of ``occupied`` (bool
    [G, G, G] over the scene box ``aabb``, contracted beyond it with
    ``contraction``; None: all of them) that meet ``box``, cut to ``box``
    (:func:`cell_world_boxes`); None when no occupied cell meets it."""
    if occupied is None:
        return box
    lo, hi = cell_world_boxes(np.argwhere(occupied), occupied.shape[0], aabb, contraction)
    meets = ((lo < box[3:]) & (hi > box[:3])).all(axis=1)
    if not meets.any():
        return None
    return np.concatenate([np.maximum(lo[meets].min(axis=0), box[:3]),
                           np.minimum(hi[meets].max(axis=0), box[3:])])


def format_box(box) -> str:
    return " ".join(f"{v:.4g}" for v in box)

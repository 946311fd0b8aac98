"""Held-out evaluation: render the views of a split and score them.

A training run (its evaluations along the way and the final one) and
``clnerf eval`` of its checkpoint go through :func:`evaluate_views`, with the
same renderer settings and ray batches, so the two give the same pixels and
the same PSNR.

PSNR is the mean over views of each view's ``-10 log10(MSE)`` (colours in
[0, 1]), as published tables report it; SSIM is averaged the same way.
"""

from __future__ import annotations

import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from tqdm import tqdm

from ..metrics import psnr, ssim
from ..models.renderer import render_image

EVAL_CHUNK = 8192  # rays per batch when rendering a view


def spread_order(n: int) -> np.ndarray:
    """The indices 0 .. n-1 (int64 [n]) in an order whose every prefix is
    spread evenly over them: view ``floor(v_k n)`` for the van der Corput
    sequence ``v_k`` = 0, 1/2, 1/4, 3/4, 1/8, ... (each index once). The
    first k views of it are a fair sample of the split for any k, and a
    longer evaluation holds every view of a shorter one."""
    bits = max(1, (n - 1).bit_length())
    k = np.arange(1 << bits)
    reversed_bits = np.zeros_like(k)
    for b in range(bits):
        reversed_bits |= ((k >> b) & 1) << (bits - 1 - b)
    order = (reversed_bits * n) >> bits  # floor(v_k n), v_k = reversed_bits / 2^bits
    _, first = np.unique(order, return_index=True)
    return order[np.sort(first)]


def evaluate_views(renderer, split, views, background, *, renders: Path | None = None,
                   progress: bool = False) -> dict:
    """Render the ``views`` (indices into ``split``) and score them.

    Args:
        renderer: a view renderer (:func:`clnerf.run.step.view_renderer`).
        split: a :class:`clnerf.data.Split` with the ground truth (each view
            rendered through its own camera and lens).
        views: int [K], the views to evaluate, in that order.
        background: RGB [3] the split's images were composited onto.
        renders: a folder for ``NNN_<name>.png`` images (prediction left,
            ground truth right), or None.
        progress: show a progress bar over the views.
    Returns:
        ``{"psnr", "ssim"}`` (means over the views), ``"views"`` (name ->
        PSNR), ``"n_views"`` (K), ``"of"`` (views in the split) and
        ``"eval_seconds"`` (wall time).
    """
    start = time.monotonic()
    scores, ssims = {}, []
    for v in tqdm(views, unit="view", desc="evaluating", disable=not progress, leave=False):
        image = render_image(renderer, split.poses[v], split.intrinsics[v], split.height,
                             split.width, background, EVAL_CHUNK, split.lens,
                             None if split.distortion is None else split.distortion[v])["color"]
        scores[split.names[v]] = psnr(image, split.images[v])
        ssims.append(ssim(image, split.images[v]))
        if renders is not None:
            save_side_by_side(renders / f"{v:03d}_{Path(split.names[v]).stem}.png", image,
                              split.images[v])
    return {"psnr": float(np.mean(list(scores.values()))), "ssim": float(np.mean(ssims)),
            "views": {name: round(score, 4) for name, score in scores.items()},
            "n_views": len(scores), "of": split.num_views,
            "eval_seconds": round(time.monotonic() - start, 3)}


def to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


def save_side_by_side(path: Path, prediction: np.ndarray, truth: np.ndarray):
    """PNG with the prediction on the left and the ground truth on the right."""
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, to_uint8(np.concatenate([prediction, truth], axis=1)))

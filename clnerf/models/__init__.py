"""Radiance-field models: a registry from model name to (config, field) classes.

A field maps sample positions (and directions) in the blocked layout to
density ``sigma [S]`` and colour ``rgb [S, 3]``, and back-propagates the
gradients of those into its parameters. Every field offers::

    forward(positions, directions, n) -> (sigma, rgb)
    backward(dsigma, drgb, n)          # into the gradient buffers
    parameters() -> [(param, grad), ...]
"""

from .ngp import NGPConfig, NGPField
from .tiny import TinyConfig, TinyField

MODELS = {"tiny": (TinyConfig, TinyField), "ngp": (NGPConfig, NGPField)}


def model_names() -> list[str]:
    return sorted(MODELS)

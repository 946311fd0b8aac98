"""Radiance-field models: a registry from model name to its classes and the
training settings it learns best with.

A field maps sample positions (and directions) in the blocked layout to
density ``sigma [S]`` and colour ``rgb [S, 3]``, and back-propagates the
gradients of those into its parameters. Every field offers::

    forward(positions, directions, n) -> (sigma, rgb)
    backward(dsigma, drgb, n)          # into the gradient buffers
    parameters() -> [(param, grad), ...]
"""

from typing import NamedTuple

from .ngp import NGP_TRAINING, NGPConfig, NGPField
from .tiny import TINY_TRAINING, TinyConfig, TinyField


class ModelSpec(NamedTuple):
    config: type  # the model's hyper-parameter dataclass
    field: type  # the field class, built as field(rt, dtype, config, seed)
    training: dict  # TrainConfig values this model trains best with


MODELS = {"tiny": ModelSpec(TinyConfig, TinyField, TINY_TRAINING),
          "ngp": ModelSpec(NGPConfig, NGPField, NGP_TRAINING)}


def model_names() -> list[str]:
    return sorted(MODELS)

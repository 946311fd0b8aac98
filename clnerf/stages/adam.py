"""Adam on flat parameter buffers (kernels/adam.cl), and a learning-rate schedule.

One step, per element, with torch.optim.Adam semantics (Kingma & Ba 2015,
bias-corrected; ``weight_decay`` is the L2 penalty added to the gradient)::

    g = grad + weight_decay * param
    m = beta1 m + (1 - beta1) g
    v = beta2 v + (1 - beta2) g^2
    param -= lr * (m / (1 - beta1^t)) / (sqrt(v / (1 - beta2^t)) + eps)
           = step_size m / (sqrt(v) + eps_hat)

with ``step_size = lr sqrt(bias2) / bias1`` and ``eps_hat = eps sqrt(bias2)``
(``bias1 = 1 - beta1^t``, ``bias2 = 1 - beta2^t``; :func:`step_scalars`). The
learning rate and the step count ``t`` enter only through these two kernel
arguments, computed on the host in double precision, so a schedule changes
them every step without a rebuild. Each parameter buffer is one launch of
``ceil(n / (16 ITEM_BLOCKS))`` work-items, each updating ITEM_BLOCKS real16
blocks (kernels/adam.cl).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..runtime import real_name
from .stage import Stage

BLOCK = 16  # elements per real16, kernels/common.h
ITEM_BLOCKS = 16  # real16 blocks updated by one work-item (4 to 64 timed the same)
# Work-groups of one: each work-item loops over its own blocks, so PoCL has
# nothing to vectorize across work-items (groups of 16 or 64 timed the same),
# and a small buffer's one work-item does not bring idle ones along.
LOCAL_SIZE = 1


def step_scalars(lr: float, t: int, betas: tuple[float, float], eps: float) -> tuple[float, float]:
    """``(step_size, eps_hat)`` of step ``t`` (1-based) at learning rate ``lr``:
    ``lr sqrt(bias2) / bias1`` and ``eps sqrt(bias2)``, with the bias
    corrections ``bias1 = 1 - beta1^t`` and ``bias2 = 1 - beta2^t``."""
    beta1, beta2 = betas
    root2 = math.sqrt(1.0 - beta2 ** t)
    return lr * root2 / (1.0 - beta1 ** t), eps * root2


class Adam(Stage):
    """Adam over device parameter buffers, updated in place.

    Args:
        params: list of ``(param, grad)`` pyopencl arrays, each pair of equal
            size (any shapes: both are used as flat views) and all of one real
            dtype, float32 or float64. The stage reads ``grad`` at every
            :meth:`step`; whoever computes the gradients writes into it.
        rt: the runtime (default: the process-wide one).
        betas: ``(beta1, beta2)``, the moment decay rates.
        eps: added to the root of the second moment.
        weight_decay: L2 penalty coefficient (torch.optim.Adam's, not AdamW's).
        source: replacement text of ``kernels/adam.cl`` (mutation tests).
    """

    kernel_file = "adam.cl"

    def __init__(self, params, rt=None, betas=(0.9, 0.999), eps: float = 1e-8,
                 weight_decay: float = 0.0, source: str | None = None):
        self.params = [tuple(pair) for pair in params]
        if not self.params:
            raise ValueError("Adam needs at least one (param, grad) pair")
        super().__init__(rt, real_name(self.params[0][0].dtype), source, ITEM_BLOCKS=ITEM_BLOCKS)
        for k, (param, grad) in enumerate(self.params):
            self.check_dtype(**{f"param {k}": param, f"grad {k}": grad})
            if param.size != grad.size:
                raise ValueError(f"param {k} has {param.size} elements but its grad has {grad.size}")
        self.betas, self.eps = tuple(betas), eps
        real = self.dtype.type
        self._constants = (real(1.0 - self.betas[0]), real(1.0 - self.betas[1]),
                           real(weight_decay))
        self.m = [self.rt.zeros(param.shape, self.dtype) for param, _ in self.params]
        self.v = [self.rt.zeros(param.shape, self.dtype) for param, _ in self.params]
        self.step_count = 0
        self._finite = self.rt.zeros(1, self.dtype)  # the guard of unguarded steps
        self._step = self.kernel("adam_step")

    def step(self, lr: float, guard=None):
        """Enqueue one Adam step at learning rate ``lr`` on every buffer.

        guard: optional real [>= 1] device buffer (the step's loss); the step
        is skipped on the device when guard[0] is not finite.
        """
        guard = self._finite if guard is None else guard
        self.step_count += 1
        real = self.dtype.type
        per_step = tuple(real(x) for x in step_scalars(lr, self.step_count, self.betas, self.eps))
        for (param, grad), m, v in zip(self.params, self.m, self.v):
            # param, grad, m, v: real [n] (flat views of one parameter tensor);
            # one work-item per ITEM_BLOCKS blocks of 16 elements, the last partial
            items = -(-param.size // (BLOCK * ITEM_BLOCKS))
            self.rt.launch(self._step, items, LOCAL_SIZE, param.size, guard,
                           param, grad, m, v, *self._constants, *per_step)

    def state_dict(self) -> dict:
        """The optimizer state as host arrays, for checkpoints (waits for the queue).

        Returns ``{"step": int, "m": [ndarray], "v": [ndarray]}``, one array
        per parameter, shaped like it.
        """
        return {"step": self.step_count,
                "m": [m.get() for m in self.m],
                "v": [v.get() for v in self.v]}

    def load_state_dict(self, state: dict):
        """Restore a :meth:`state_dict` taken from an Adam over the same parameter shapes."""
        for key in ("m", "v"):
            arrays = state[key]
            if len(arrays) != len(self.params):
                raise ValueError(f"state has {len(arrays)} {key} arrays for {len(self.params)} parameters")
            for k, (array, buf) in enumerate(zip(arrays, getattr(self, key))):
                if tuple(np.shape(array)) != buf.shape:
                    raise ValueError(f"state {key}[{k}] has shape {np.shape(array)}, expected {buf.shape}")
                buf.set(np.ascontiguousarray(array, dtype=self.dtype))
        self.step_count = int(state["step"])


@dataclass(frozen=True)
class ExponentialDecay:
    """Learning rate decaying exponentially from ``lr0`` to ``lr1`` over ``steps``
    steps, held at ``lr1`` afterwards, with an optional linear warm-up.

    For the step index ``t = 0, 1, ...`` (the number of steps already taken)::

        lr(t) = lr0 (lr1 / lr0)^f * min(1, (t + 1) / warmup),  f = min(t, steps) / steps

    (the warm-up factor is 1 when ``warmup = 0``). Given the share of a
    run's budget already spent, ``progress`` in [0, 1], the decay follows
    the budget where it is the longer, ``f = min(t / steps, progress, 1)``:
    over the whole of a run of more than ``steps`` steps, over ``steps``
    steps in a shorter one (which then ends at a larger rate).
    """

    lr0: float
    lr1: float
    steps: int
    warmup: int = 0

    def __post_init__(self):
        if not (self.lr0 > 0 and self.lr1 > 0):
            raise ValueError(f"learning rates must be > 0, got lr0={self.lr0}, lr1={self.lr1}")
        if self.steps < 1 or self.warmup < 0:
            raise ValueError(f"need steps >= 1 and warmup >= 0, got {self.steps}, {self.warmup}")

    def __call__(self, t: int, progress: float | None = None) -> float:
        f = min(t / self.steps, 1.0 if progress is None else progress, 1.0)
        decay = (self.lr1 / self.lr0) ** f
        ramp = min(1.0, (t + 1) / self.warmup) if self.warmup else 1.0
        return self.lr0 * decay * ramp

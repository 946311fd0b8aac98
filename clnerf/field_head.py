"""NeRF output activations (kernels/field_head.cl): raw MLP output -> density, colour.

For sample ``n`` with raw density ``x`` (feature 0) and raw colour ``y_c``
(features 1..3) of the MLP output ``raw: real [NB, 4, 16]`` (blocked layout)::

    sigma_n   = density(x + density_bias)           -> real [S]
    rgb_{n,c} = sigmoid(y_c) = 1 / (1 + exp(-y_c))  -> real [S, 3]

with ``density`` one of (chosen at build time):

- ``"trunc_exp"``: ``exp(min(x, EXP_MAX))``, gradient taken as
  ``exp(min(x, EXP_GRAD_MAX))`` (the truncated exponential of instant-NGP and
  torch-ngp: the forward clamp keeps float32 ``exp`` finite, the tighter
  gradient clamp keeps a few huge densities from dominating a step);
- ``"softplus"``: ``log(1 + exp(x)) = log1p(exp(-|x|)) + max(x, 0)``,
  gradient ``sigmoid(x)``;
- ``"relu"``: ``max(x, 0)``, gradient ``1 if x > 0 else 0``.

The sigmoid and its gradient ``e / (1 + e)^2`` (``e = exp(-|y|)``) are
evaluated so that neither overflows nor loses its tails; all outputs and
gradients are finite for every finite input. The padding lanes of ``raw`` are
never reach a result (they may hold anything, NaN included). One
work-item handles one block of 16 samples with ``real16`` vector maths.
"""

from __future__ import annotations

from .blocked import BLOCK, n_blocks
from .buffers import output
from .stage import Stage

LOCAL_SIZE = 64
DENSITY_DEFINES = {"trunc_exp": "DENSITY_TRUNC_EXP", "softplus": "DENSITY_SOFTPLUS",
                   "relu": "DENSITY_RELU"}
RAW_FEATURES = 4  # raw density + 3 raw colour channels


class FieldHead(Stage):
    """Density and colour activations of the field's raw output, forward and backward.

    Args:
        rt: the runtime (default: the process-wide one).
        dtype: float32 or float64.
        density: ``"trunc_exp"``, ``"softplus"`` or ``"relu"`` (build time).
        density_bias: added to the raw density before the activation.
        source: replacement text of ``kernels/field_head.cl`` (mutation tests).
    """

    kernel_file = "field_head.cl"
    EXP_MAX = 88.0  # trunc_exp forward clamp: exp(88) = 1.7e38 < float32 max 3.4e38
    EXP_GRAD_MAX = 15.0  # trunc_exp gradient clamp

    def __init__(self, rt=None, dtype="float", density: str = "trunc_exp",
                 density_bias: float = 0.0, source: str | None = None):
        if density not in DENSITY_DEFINES:
            raise ValueError(f"density activation {density!r} is not supported: "
                             f"use one of {sorted(DENSITY_DEFINES)}")
        defines = {DENSITY_DEFINES[density]: True}
        if density == "trunc_exp":
            defines.update(EXP_MAX=self.EXP_MAX, EXP_GRAD_MAX=self.EXP_GRAD_MAX)
        super().__init__(rt, dtype, source, **defines)
        self.density = density
        self.density_bias = self.dtype.type(density_bias)
        self._forward = self.kernel("field_head_forward")
        self._backward = self.kernel("field_head_backward")

    def forward(self, raw, n_samples: int, sigma=None, rgb=None):
        """Enqueue the activations of the first ``n_samples`` samples of ``raw``.

        Args:
            raw: real [NB, 4, 16] blocked, NB = ceil(n_samples / 16).
            n_samples: S, the number of real (not padding) samples.
            sigma, rgb: optional output buffers real [S] and real [S, 3].

        Returns:
            ``(sigma real [S], rgb real [S, 3])``.
        """
        self._check_raw(raw, n_samples)
        sigma = output(self.rt, sigma, (n_samples,), self.dtype, "sigma")
        rgb = output(self.rt, rgb, (n_samples, 3), self.dtype, "rgb")
        # raw: real [NB, 4, 16] -> sigma: real [S], rgb: real [S, 3]; one work-item per block
        self.rt.launch(self._forward, raw.shape[0], LOCAL_SIZE,
                       n_samples, raw, self.density_bias, sigma, rgb)
        return sigma, rgb

    def backward(self, raw, dsigma, drgb, draw=None):
        """Enqueue the gradient with respect to ``raw``.

        Args:
            raw: real [NB, 4, 16], the forward's input.
            dsigma: real [S]; drgb: real [S, 3] (loss gradients of the outputs).
            draw: optional output buffer real [NB, 4, 16].

        Returns:
            ``draw`` real [NB, 4, 16], zero in the padding lanes.
        """
        n_samples = dsigma.shape[0]
        self._check_raw(raw, n_samples)
        self.check_dtype(dsigma=dsigma, drgb=drgb)
        if drgb.shape != (n_samples, 3):
            raise ValueError(f"drgb must be [{n_samples}, 3] like dsigma, got {list(drgb.shape)}")
        draw = output(self.rt, draw, raw.shape, self.dtype, "draw")
        blocks = raw.shape[0]
        # raw: real [NB, 4, 16], dsigma: real [S], drgb: real [S, 3] -> draw: real [NB, 4, 16]
        self.rt.launch(self._backward, blocks, LOCAL_SIZE, n_samples, blocks,
                       raw, self.density_bias, dsigma, drgb, draw)
        return draw

    def _check_raw(self, raw, n_samples: int):
        self.check_dtype(raw=raw)
        expected = (n_blocks(n_samples), RAW_FEATURES, BLOCK)
        if raw.shape != expected:
            raise ValueError(f"raw must be blocked {list(expected)} for {n_samples} samples, "
                             f"got {list(raw.shape)}")

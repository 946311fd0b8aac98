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
        self._density_forward = self.kernel("field_head_density_forward")
        self._density_backward = self.kernel("field_head_density_backward")
        self._colour_backward = self.kernel("field_head_colour_backward")

    @staticmethod
    def _colour_source(raw, raw_colour):
        """(buffer, first feature) of the raw colour: features 1..3 of the
        4-feature raw output, or features 0..2 of a separate [NB, 3, 16]."""
        return (raw, 1) if raw_colour is None else (raw_colour, 0)

    def forward(self, raw, n_samples: int, sigma=None, rgb=None, raw_colour=None, limit=None):
        """Enqueue the activations of the first ``n_samples`` samples.

        Args:
            raw: real [NB, 4, 16] blocked (density, then colour), NB =
                ceil(n_samples / 16); or, with ``raw_colour``, real [NB, F, 16]
                whose feature 0 is the raw density.
            n_samples: S, the number of real (not padding) samples.
            sigma, rgb: optional output buffers real [S] and real [S, 3].
            raw_colour: optional real [NB, 3, 16], the raw colour.
            limit: int32 [1] device bound on S, or None (:meth:`Stage.bound`).

        Returns:
            ``(sigma real [S], rgb real [S, 3])``.
        """
        colour, offset = self._colour_source(raw, raw_colour)
        self._check_raw(raw, n_samples, RAW_FEATURES if raw_colour is None else None)
        if raw_colour is not None:
            self._check_raw(raw_colour, n_samples, 3)
        sigma = output(self.rt, sigma, (n_samples,), self.dtype, "sigma")
        rgb = output(self.rt, rgb, (n_samples, 3), self.dtype, "rgb")
        # raw: real [NB, Fd, 16], colour: real [NB, Fc, 16] -> sigma: real [S],
        # rgb: real [S, 3]; limit: int32 [1]; one work-item per block
        self.rt.launch(self._forward, raw.shape[0], LOCAL_SIZE, n_samples, self.bound(limit),
                       raw, raw.shape[1], colour, colour.shape[1], offset, self.density_bias,
                       sigma, rgb)
        return sigma, rgb

    def forward_density(self, raw, n_samples: int, sigma=None, limit=None):
        """Enqueue the density alone: ``sigma_n = density(x_n + density_bias)``
        of the first ``n_samples`` samples (what an occupancy update, a
        density lattice or a cut's round needs; no colour is computed), or
        of the first min(n_samples, limit[0]) with a device bound ``limit``
        (int32 [1], :meth:`Stage.bound`).

        Args:
            raw: real [NB, F, 16] blocked, feature 0 the raw density.
            n_samples: S, the number of real (not padding) samples.
            sigma: optional output buffer real [S].

        Returns:
            sigma real [S].
        """
        self._check_raw(raw, n_samples)
        sigma = output(self.rt, sigma, (n_samples,), self.dtype, "sigma")
        # raw: real [NB, F, 16] -> sigma: real [S]; one work-item per block
        self.rt.launch(self._density_forward, raw.shape[0], LOCAL_SIZE, n_samples,
                       self.bound(limit), raw, raw.shape[1], self.density_bias, sigma)
        return sigma

    def backward(self, raw, dsigma, drgb, draw=None):
        """Enqueue the gradient with respect to the 4-feature ``raw``.

        Args:
            raw: real [NB, 4, 16], the forward's input.
            dsigma: real [S]; drgb: real [S, 3] (loss gradients of the outputs).
            draw: optional output buffer real [NB, 4, 16].

        Returns:
            ``draw`` real [NB, 4, 16], zero in the padding lanes.
        """
        if drgb.shape != (dsigma.shape[0], 3):
            raise ValueError(f"drgb must be [{dsigma.shape[0]}, 3] like dsigma, "
                             f"got {list(drgb.shape)}")
        self._check_raw(raw, dsigma.shape[0], RAW_FEATURES)
        draw = output(self.rt, draw, raw.shape, self.dtype, "draw")
        self.backward_colour(raw, drgb, draw)
        return self.backward_density(raw, dsigma, draw)

    def backward_density(self, raw, dsigma, d_raw, accumulate: bool = False, limit=None):
        """d_raw[:, 0] = dsigma * density'(raw[:, 0]) (added to it when
        ``accumulate``); the other features of d_raw are left as they are.

        raw, d_raw: real [NB, F, 16]; dsigma: real [S]; limit: int32 [1]
        device bound on S, or None (:meth:`Stage.bound`). Returns d_raw.
        """
        n_samples = dsigma.shape[0]
        self.check_dtype(dsigma=dsigma, d_raw=d_raw)
        self._check_raw(raw, n_samples)
        if d_raw.shape != raw.shape:
            raise ValueError(f"d_raw must be {list(raw.shape)} like raw, got {list(d_raw.shape)}")
        # raw, d_raw: real [NB, F, 16]; dsigma: real [S]; limit: int32 [1]
        self.rt.launch(self._density_backward, raw.shape[0], LOCAL_SIZE, n_samples,
                       self.bound(limit), raw.shape[0], raw, raw.shape[1], self.density_bias,
                       dsigma, int(accumulate), d_raw)
        return d_raw

    def backward_colour(self, colour, drgb, d_colour, limit=None):
        """d_colour = drgb * sigmoid'(colour) on the colour features of
        ``colour``: features 1..3 of a 4-feature raw output, or all of a
        3-feature raw colour. Other features of d_colour are left as they are.

        colour, d_colour: real [NB, 4 or 3, 16]; drgb: real [S, 3]; limit:
        int32 [1] device bound on S, or None (:meth:`Stage.bound`). Returns
        d_colour.
        """
        n_samples = drgb.shape[0]
        self.check_dtype(colour=colour, drgb=drgb, d_colour=d_colour)
        if drgb.shape != (n_samples, 3):
            raise ValueError(f"drgb must be [S, 3], got {list(drgb.shape)}")
        expected = (n_blocks(n_samples), colour.shape[1], BLOCK)
        if colour.shape != expected or colour.shape[1] not in (3, RAW_FEATURES) \
                or d_colour.shape != colour.shape:
            raise ValueError(f"colour and d_colour must be blocked [{expected[0]}, 3 or 4, 16] "
                             f"for {n_samples} samples, got {list(colour.shape)} and "
                             f"{list(d_colour.shape)}")
        offset = colour.shape[1] - 3
        # colour, d_colour: real [NB, Fc, 16]; drgb: real [S, 3]; limit: int32 [1]
        self.rt.launch(self._colour_backward, colour.shape[0], LOCAL_SIZE, n_samples,
                       self.bound(limit), colour.shape[0], colour, colour.shape[1], offset,
                       drgb, d_colour)
        return d_colour

    def _check_raw(self, raw, n_samples: int, features: int | None = None):
        """raw must be blocked [ceil(S / 16), features (any if None), 16]."""
        self.check_dtype(raw=raw)
        nb = n_blocks(n_samples)
        if raw.ndim != 3 or raw.shape[0] != nb or raw.shape[2] != BLOCK or raw.shape[1] < 1 \
                or (features is not None and raw.shape[1] != features):
            want = [nb, features or "F", BLOCK]
            raise ValueError(f"raw must be blocked {want} for {n_samples} samples, "
                             f"got {list(raw.shape)}")

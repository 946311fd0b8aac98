"""Per-ray colour loss and its gradient (kernels/loss.cl).

With the residual ``d = pred - target`` over the ``n = 3R`` elements of
``real [R, 3]`` colours:

- MSE: ``loss = (1/n) sum d^2``, ``dpred = 2 d / n``.
- Huber (``torch.nn.functional.huber_loss`` convention, mean reduction):
  ``l(d) = d^2 / 2`` where ``|d| < delta``, else ``delta (|d| - delta/2)``;
  ``loss = (1/n) sum l(d)``, ``dpred = clamp(d, -delta, delta) / n``.

Every call also returns the mean squared error (equal to the loss for MSE) for
PSNR logging: ``psnr = -10 log10(mse)``. The mean is reduced on the device in
a fixed order (per-work-group trees, then one work-group), so it is
deterministic and needs no atomics.
"""

from __future__ import annotations

from .buffers import output
from .stage import Stage

LOCAL_SIZE = 256  # work-group size of both kernels: the span of one partial sum
LOSS_DEFINES = {"mse": "LOSS_MSE", "huber": "LOSS_HUBER"}


class ColourLoss(Stage):
    """Mean colour loss of predicted against target ray colours, with its gradient.

    Args:
        rt: the runtime (default: the process-wide one).
        dtype: float32 or float64.
        kind: ``"mse"`` or ``"huber"`` (chosen at build time).
        delta: the Huber threshold (``kind="huber"`` only), > 0.
        source: replacement text of ``kernels/loss.cl`` (mutation tests).
    """

    kernel_file = "loss.cl"

    def __init__(self, rt=None, dtype="float", kind: str = "mse",
                 delta: float = 1.0, source: str | None = None):
        if kind not in LOSS_DEFINES:
            raise ValueError(f"loss kind {kind!r} is not supported: use one of {sorted(LOSS_DEFINES)}")
        defines = {LOSS_DEFINES[kind]: True, "GROUP_SIZE": LOCAL_SIZE}
        if kind == "huber":
            if not delta > 0:
                raise ValueError(f"Huber delta must be > 0, got {delta!r}")
            defines["HUBER_DELTA"] = repr(float(delta))
        super().__init__(rt, dtype, source, **defines)
        self.kind = kind
        self.delta = delta
        self._partial = self.kernel("loss_partial")
        self._final = self.kernel("loss_final")
        self._partials = None  # real [G, 2] scratch, grown to the largest batch seen

    def forward(self, pred, target, dpred=None, loss=None):
        """Enqueue the loss and its gradient.

        Args:
            pred: real [R, 3] predicted colours.
            target: real [R, 3] target colours.
            dpred: optional real [R, 3] output buffer.
            loss: optional real [2] output buffer.

        Returns:
            ``(loss, dpred)``: ``loss`` real [2] = (mean loss, mean squared
            error), ``dpred`` real [R, 3] = gradient of the mean loss.
        """
        if pred.shape != target.shape or pred.ndim != 2 or pred.shape[1] != 3:
            raise ValueError(f"pred and target must both be [R, 3], got {pred.shape} and {target.shape}")
        if pred.shape[0] == 0:
            raise ValueError("the loss of an empty batch of rays is undefined")
        n = pred.size
        groups = -(-n // LOCAL_SIZE)
        self.check_dtype(pred=pred, target=target)
        dpred = output(self.rt, dpred, pred.shape, self.dtype, "dpred")
        loss = output(self.rt, loss, (2,), self.dtype, "loss")
        partials = self._partials_for(groups)
        # pred, target, dpred: real [R, 3] (flat n = 3R); partials: real2 [groups]
        self.rt.launch(self._partial, n, LOCAL_SIZE, n, pred, target, dpred, partials)
        # partials: real2 [groups] -> loss: real [2] (mean loss, mean squared error)
        self.rt.launch(self._final, LOCAL_SIZE, LOCAL_SIZE, n, groups, partials, loss)
        return loss, dpred

    def _partials_for(self, groups: int):
        """The scratch buffer of per-work-group sums, real [>= groups, 2]."""
        if self._partials is None or self._partials.shape[0] < groups:
            self._partials = self.rt.empty((groups, 2), self.dtype)
        return self._partials

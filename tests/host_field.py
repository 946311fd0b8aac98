"""A field given by numpy functions, for tests of what runs a field
(occupancy grid, renderer, exports) without training one."""

import numpy as np

from clnerf.stages.blocked import from_blocked


class HostField:
    """A field given by numpy functions of positions x [n, 3] in [-1, 1]^3:
    sigma(x) [n] and rgb(x) [n, 3], or rgb(x, d) of the unit directions d
    [n, 3] too with ``view_dependent`` (through host copies; for tests)."""

    def __init__(self, rt, dtype, sigma, rgb=None, view_dependent: bool = False):
        self.rt, self.dtype, self.sigma, self.rgb = rt, dtype, sigma, rgb
        self.view_dependent = view_dependent
        self.evaluated = 0  # samples evaluated in all

    def density(self, positions, n, limit=None, first=0):
        """sigma of the first n samples, or min(n, limit[0]) of them (the
        rest 0); ``first`` (where a device field keeps features) is unused."""
        if limit is not None:
            n_real = min(n, int(limit.get()[0]))
            sigma = np.zeros(n, self.dtype)
            sigma[:n_real] = self.density(positions, n_real).get()
            return self.rt.to_device(sigma)
        x = from_blocked(positions.get(), n).astype(np.float64)
        self.evaluated += n
        return self.rt.to_device(self.sigma(x).astype(self.dtype))

    def forward(self, positions, directions, n, kept=None):
        """``kept`` (the samples are some of the last density call's) is
        ignored: the functions are evaluated at the positions again."""
        x = from_blocked(positions.get(), n).astype(np.float64)
        self.evaluated += n
        if self.rgb is None:
            rgb = np.zeros((n, 3))
        elif self.view_dependent:
            rgb = self.rgb(x, from_blocked(directions.get(), n).astype(np.float64))
        else:
            rgb = self.rgb(x)
        return (self.rt.to_device(self.sigma(x).astype(self.dtype)),
                self.rt.to_device(rgb.astype(self.dtype)))

"""The oracle: every kernel's math in plain torch, written for clarity.

Nothing here is fast or clever; each function is the textbook formula the
corresponding kernel implements, so that tests can compare values and, through
torch autograd, gradients. Sections follow the stages in kernels/.
"""

import torch


# -- compositing (kernels/composite.cl) ---------------------------------------


def composite(sigma, rgb, t_start, t_end, packed_info, background):
    """Volume rendering of packed rays, straight from the definition.

    sigma, t_start, t_end: [S]; rgb: [S, 3]; packed_info: int [R, 2] (start,
    count); background: [3] or [R, 3]. Returns (color [R, 3], opacity [R],
    depth [R]) with, per ray, ``T_i = exp(-sum_{j<i} sigma_j dt_j)``,
    ``w_i = T_i (1 - exp(-sigma_i dt_i))``, ``opacity = sum w``,
    ``color = sum w_i rgb_i + (1 - opacity) background``,
    ``depth = sum w_i (t_start_i + t_end_i) / 2``.
    """
    n_rays = packed_info.shape[0]
    background = background.expand(n_rays, 3)
    colors, opacities, depths = [], [], []
    for r in range(n_rays):
        start, count = int(packed_info[r, 0]), int(packed_info[r, 1])
        s = slice(start, start + count)
        dt = t_end[s] - t_start[s]
        x = torch.where(dt > 0, sigma[s] * dt, torch.zeros_like(dt))
        tau = torch.cumsum(x, 0) - x  # exclusive prefix sum
        w = torch.exp(-tau) * -torch.expm1(-x)
        opacity = w.sum()
        colors.append((w[:, None] * rgb[s]).sum(0) + (1 - opacity) * background[r])
        opacities.append(opacity)
        depths.append((w * 0.5 * (t_start[s] + t_end[s])).sum())
    return torch.stack(colors), torch.stack(opacities), torch.stack(depths)

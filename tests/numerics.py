"""Error measures for comparing kernel results with the float64 reference."""

import numpy as np


def elementwise_rel_err(got, want, floor) -> float:
    """Largest ``|got - want| / max(|want|, floor)``.

    ``floor`` (the smallest normal number of the kernel's type) makes it an
    absolute error where ``want`` is too small for that type to resolve. A NaN
    anywhere counts as an infinite error.
    """
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if want.size == 0:
        return 0.0
    err = np.abs(got - want) / np.maximum(np.abs(want), floor)
    return float(np.nan_to_num(err, nan=np.inf).max())


def rel_err(got, want) -> float:
    """Largest deviation relative to the largest reference magnitude (NaN: inf)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if want.size == 0:
        return 0.0
    scale = max(float(np.abs(want).max()), np.finfo(np.float64).tiny)
    return float(np.nan_to_num(np.abs(got - want), nan=np.inf).max() / scale)


def scaled_err(got, want, magnitude, floor) -> float:
    """Largest ``|got - want| / max(magnitude, floor)``, elementwise.

    ``magnitude`` is the size of the terms that make up each entry (the sum of
    their absolute values), so an entry that cancels to nearly zero is held
    to the accuracy its terms allow; ``floor`` is the absolute error a
    flushed denormal may leave (see :func:`flush_floor`). NaN or an
    infinity where the reference is finite counts as an infinite error.
    """
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if want.size == 0:
        return 0.0
    with np.errstate(invalid="ignore"):
        diff = np.where(got == want, 0.0, np.abs(got - want))
    err = diff / np.maximum(np.asarray(magnitude, np.float64), floor)
    return float(np.nan_to_num(err, nan=np.inf).max())


def flush_floor(dtype, tol, multiplier=1.0) -> float:
    """``floor`` for :func:`scaled_err` under which the error of a flushed
    denormal passes the tolerance ``tol``.

    float32 kernels are built with -cl-denorms-are-zero (clnerf.runtime): a
    factor below the smallest normal number ``tiny`` may become 0, and times
    a multiplier m that is an absolute error of up to m * tiny, which
    ``scaled_err <= tol`` admits when the floor is m * tiny / tol. float64
    kernels keep gradual underflow; the same floor (2.2e-308 m / tol) is
    harmless there.
    """
    return float(np.finfo(dtype).tiny) * max(1.0, float(multiplier)) / tol


def composite_exact(sigma, rgb, t_start, t_end, packed, background,
                    dcolor, dopacity, ddepth):
    """Compositing and its gradients in float64 from the closed form, with the
    magnitude of every entry; independent of torch autograd, and exact where
    autograd would meet inf * 0 (an opaque +inf density) or an underflowed
    transmittance.

    Per ray, with x_i = sigma_i dt_i (0 where dt_i = 0), tau_i = sum_{j<i} x_j
    (exclusive, so that no inf - inf occurs), T_i = exp(-tau_i),
    alpha_i = -expm1(-x_i), w_i = T_i alpha_i, T_N the transmittance left,
    g_i = dcolor . rgb_i + dopacity + ddepth m_i, g_bg = dcolor . bg and
    S_k = sum_{i>k} w_i g_i + T_N g_bg:
        dsigma_k = dt_k (T_{k+1} g_k - S_k),  drgb_k = w_k dcolor,
        dbackground = T_N dcolor (per ray).
    Returns (values, magnitudes): dicts of float64 arrays keyed color,
    opacity, depth, dsigma, drgb, dbackground.
    """
    f = lambda a: np.asarray(a, np.float64)
    sigma, rgb, t_start, t_end = f(sigma), f(rgb), f(t_start), f(t_end)
    dcolor, dopacity, ddepth = f(dcolor), f(dopacity), f(ddepth)
    packed = np.asarray(packed)
    n_rays = packed.shape[0]
    bg = np.broadcast_to(f(background).reshape(-1, 3), (n_rays, 3))
    out = {k: np.zeros(s) for k, s in (("color", (n_rays, 3)), ("opacity", n_rays),
                                        ("depth", n_rays), ("dsigma", sigma.shape),
                                        ("drgb", rgb.shape), ("dbackground", (n_rays, 3)))}
    mag = {k: np.zeros_like(v) for k, v in out.items()}
    for r in range(n_rays):
        s = slice(int(packed[r, 0]), int(packed[r, 0]) + int(packed[r, 1]))
        dt = t_end[s] - t_start[s]  # exact: float32 inputs, float64 difference
        with np.errstate(invalid="ignore"):
            x = np.where(dt > 0, sigma[s] * dt, 0.0)
        tau_incl = np.cumsum(x)
        tau = np.concatenate([[0.0], tau_incl[:-1]])
        t_left = np.exp(-tau_incl[-1]) if x.size else 1.0
        trans, trans_next = np.exp(-tau), np.exp(-tau_incl)
        w = trans * -np.expm1(-x)
        mid = 0.5 * (t_start[s] + t_end[s])
        c, dc = rgb[s], dcolor[r]
        out["color"][r] = w @ c + t_left * bg[r]
        mag["color"][r] = w @ np.abs(c) + t_left * np.abs(bg[r])
        out["opacity"][r] = mag["opacity"][r] = -np.expm1(-(tau_incl[-1] if x.size else 0.0))
        out["depth"][r] = w @ mid
        mag["depth"][r] = w @ np.abs(mid)
        g = c @ dc + dopacity[r] + ddepth[r] * mid
        g_abs = np.abs(c) @ np.abs(dc) + abs(dopacity[r]) + abs(ddepth[r]) * np.abs(mid)
        suffix = _exclusive_suffix_sum(w * g) + t_left * (dc @ bg[r])
        suffix_abs = _exclusive_suffix_sum(w * g_abs) + t_left * (np.abs(dc) @ np.abs(bg[r]))
        out["dsigma"][s] = np.where(dt > 0, dt * (trans_next * g - suffix), 0.0)
        mag["dsigma"][s] = np.where(dt > 0, dt * (trans_next * g_abs + suffix_abs), 0.0)
        out["drgb"][s] = w[:, None] * dc[None, :]
        mag["drgb"][s] = w[:, None] * np.abs(dc)[None, :]
        out["dbackground"][r] = t_left * dc
        mag["dbackground"][r] = t_left * np.abs(dc)
    return out, mag


def _exclusive_suffix_sum(v):
    """s_k = sum_{i>k} v_i, summed from the back (no subtraction)."""
    s = np.cumsum(v[::-1])[::-1]
    return np.concatenate([s[1:], [0.0]])

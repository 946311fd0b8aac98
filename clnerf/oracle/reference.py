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


def distortion(sigma, t_start, t_end, packed_info, near: float, far: float,
               disparity: bool):
    """mip-NeRF 360's distortion loss of each ray, straight from its definition
    (a double sum over sample pairs): with the compositing weights ``w_i`` of
    :func:`composite` and the intervals mapped to the normalised distance
    ``s = (t - near) / (far - near)`` (or ``(1/near - 1/t) / (1/near - 1/far)``
    with ``disparity``), midpoints ``m_i`` and widths ``ds_i``::

        L = sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 ds_i.

    Returns L [R]."""
    def s_of(t):
        if disparity:
            return (1 / near - 1 / t) / (1 / near - 1 / far)
        return (t - near) / (far - near)

    losses = []
    for r in range(packed_info.shape[0]):
        start, count = int(packed_info[r, 0]), int(packed_info[r, 1])
        s = slice(start, start + count)
        dt = t_end[s] - t_start[s]
        x = torch.where(dt > 0, sigma[s] * dt, torch.zeros_like(dt))
        w = torch.exp(-(torch.cumsum(x, 0) - x)) * -torch.expm1(-x)
        s0, s1 = s_of(t_start[s]), s_of(t_end[s])
        m = 0.5 * (s0 + s1)
        pairs = (w[:, None] * w[None, :] * (m[:, None] - m[None, :]).abs()).sum()
        losses.append(pairs + (w * w * (s1 - s0)).sum() / 3)
    return torch.stack(losses) if losses else sigma.new_zeros(0)


# -- rays (kernels/rays.cl) ----------------------------------------------------


def rays_from_pixels(image_index, pixel_index, cam_to_world, intrinsics, width):
    """Pinhole rays through pixel centres, Blender/OpenGL convention.

    image_index, pixel_index: int [R] (pixel = v * width + u); cam_to_world:
    [N_img, 4, 4]; intrinsics: [N_img, 4] (fx, fy, cx, cy). Returns origins
    [R, 3] = t and unit directions [R, 3] = R d_cam / |R d_cam| with
    ``d_cam = ((u + 1/2 - cx) / fx, -(v + 1/2 - cy) / fy, -1)``.
    """
    fx, fy, cx, cy = intrinsics[image_index].unbind(-1)
    u = (pixel_index % width).to(fx.dtype) + 0.5
    v = (pixel_index // width).to(fx.dtype) + 0.5
    d_cam = torch.stack([(u - cx) / fx, -(v - cy) / fy, -torch.ones_like(u)], -1)
    pose = cam_to_world[image_index]
    d = (pose[:, :3, :3] @ d_cam[:, :, None])[:, :, 0]
    return pose[:, :3, 3], d / d.norm(dim=-1, keepdim=True)


def clip_to_box(origins, directions, aabb, near, far):
    """Slab-method ray/box clipping, clamped to [near, far].

    Per axis the ray is in the slab for t between (lo - o) / d and
    (hi - o) / d, or for all t / no t when d = 0 (o inside / outside the
    slab). ``t_near = clamp(max entry, near, far)``, ``t_far = max(t_near,
    clamp(min exit, near, far))``: t_near == t_far for a miss.
    origins, directions: [R, 3]; aabb: (xmin, ymin, zmin, xmax, ymax, zmax).
    """
    box = torch.as_tensor(aabb, dtype=origins.dtype)
    lo, hi = box[:3], box[3:]
    inv = 1 / directions
    t_lo, t_hi = (lo - origins) * inv, (hi - origins) * inv
    inside = (origins >= lo) & (origins <= hi)
    parallel = torch.isinf(inv)
    inf = torch.full_like(origins, float("inf"))
    entry = torch.where(parallel, torch.where(inside, -inf, inf), torch.minimum(t_lo, t_hi))
    exit_ = torch.where(parallel, torch.where(inside, inf, -inf), torch.maximum(t_lo, t_hi))
    t_near = entry.amax(-1).clamp(near, far)
    t_far = torch.maximum(t_near, exit_.amin(-1).clamp(near, far))
    return t_near, t_far


# -- Philox4x32-10 (kernels/common.h) -------------------------------------------

PHILOX_M = (0xD2511F53, 0xCD9E8D57)
PHILOX_W = (0x9E3779B9, 0xBB67AE85)
PHILOX_STREAM_PIXEL_PICK = 1
PHILOX_STREAM_SAMPLE_JITTER = 2
PHILOX_STREAM_BACKGROUND = 5
_MASK32 = 0xFFFFFFFF


def _mulhilo32(a, m):
    """(hi, lo) 32-bit words of a * m, for int64 tensors a of 32-bit words and
    a 32-bit constant m, split so that no int64 product overflows."""
    p_lo, p_hi = a * (m & 0xFFFF), a * (m >> 16)  # a * m = p_hi 2^16 + p_lo
    lo = (p_lo + ((p_hi & 0xFFFF) << 16)) & _MASK32
    hi = (p_hi + (p_lo >> 16)) >> 16
    return hi, lo


def philox4x32_10(counter, key):
    """Philox4x32-10 (Salmon et al. 2011). counter: int64 [..., 4] of 32-bit
    words; key: two 32-bit ints. Returns int64 [..., 4] of 32-bit words."""
    c0, c1, c2, c3 = counter.unbind(-1)
    k0, k1 = key
    for _ in range(10):
        hi0, lo0 = _mulhilo32(c0, PHILOX_M[0])
        hi1, lo1 = _mulhilo32(c2, PHILOX_M[1])
        c0, c1, c2, c3 = hi1 ^ c1 ^ k0, lo1, hi0 ^ c3 ^ k1, lo0
        k0, k1 = (k0 + PHILOX_W[0]) & _MASK32, (k1 + PHILOX_W[1]) & _MASK32
    return torch.stack([c0, c1, c2, c3], -1)


def philox_key(seed):
    """The key words (low, high) of a 64-bit seed."""
    seed = int(seed) & 0xFFFF_FFFF_FFFF_FFFF
    return seed & _MASK32, seed >> 32


def philox_counter(*words):
    """int64 [..., 4] counters from four int tensors or ints (broadcast)."""
    words = torch.broadcast_tensors(*(torch.as_tensor(w, dtype=torch.int64) for w in words))
    return torch.stack(words, -1)


def philox_uniform(bits):
    """Uniform in [0, 1): (bits >> 8) 2^-24, exact in float32 and float64."""
    return (bits >> 8).to(torch.float64) * 2.0**-24


def philox_below(bits, n):
    """Uniform integer in [0, n) from words (lo, hi) = bits[..., 0:2]:
    floor((hi 2^32 + lo) n / 2^64), exactly."""
    lo, hi = bits[..., 0], bits[..., 1]
    return (hi * n + ((lo * n) >> 32)) >> 32


def pick_pixels(n_rays, n_images, pixels_per_image, seed, step):
    """Training pixel picks of one step: ray r draws Philox at counter
    (r, 0, step, stream) and takes a uniform flat pixel index.
    Returns (image_index, pixel_index), int64 [R]."""
    counter = philox_counter(torch.arange(n_rays), 0, step, PHILOX_STREAM_PIXEL_PICK)
    flat = philox_below(philox4x32_10(counter, philox_key(seed)), n_images * pixels_per_image)
    return flat // pixels_per_image, flat % pixels_per_image


def random_backgrounds(n_rays, seed, step):
    """Training backgrounds of one step: ray r draws Philox at counter
    (r, 0, step, stream) and takes three uniforms. Returns float64 [R, 3]."""
    counter = philox_counter(torch.arange(n_rays), 0, step, PHILOX_STREAM_BACKGROUND)
    return philox_uniform(philox4x32_10(counter, philox_key(seed))[:, :3])


# -- sampling (kernels/sampling.cl) ----------------------------------------------


def sample_edge_offsets(n_rays, n_samples, seed, step):
    """Jitter offsets in [-1/2, 1/2) of the n + 1 interval edges of each ray
    as sampling.cl draws them: Philox at counter (k, ray, step, stream).
    Returns float64 [R, n + 1] (the end edges 0 and n ignore theirs)."""
    k = torch.arange(n_samples + 1)[None, :]
    ray = torch.arange(n_rays)[:, None]
    counter = philox_counter(k, ray, step, PHILOX_STREAM_SAMPLE_JITTER)
    return philox_uniform(philox4x32_10(counter, philox_key(seed))[..., 0]) - 0.5


def stratified_samples(t_near, t_far, n_samples, edge_offsets, disparity: bool = False):
    """Stratified intervals packed per ray.

    A hitting ray (t_far > t_near) gets the n intervals between the edges
    ``e_0 = t_near, e_n = t_far, e_k = t_near + (k + offset_k) w`` with
    ``w = (t_far - t_near) / n``; a missing ray none. With ``disparity`` the
    strata are uniform in 1/t instead (a contracted scene):
    ``1/e_k = (1 - s_k) / t_near + s_k / t_far`` with ``s_k = (k + offset_k) / n``.
    edge_offsets: [R, n + 1] (zeros for the midpoint grid). Returns
    (packed_info int64 [R, 2] (start, count), t_starts [S], t_ends [S],
    ray_indices int64 [S]).
    """
    hit = t_far > t_near
    counts = torch.where(hit, n_samples, 0)
    starts = torch.cumsum(counts, 0) - counts
    k = torch.arange(n_samples + 1, dtype=t_near.dtype)
    fraction = (k + edge_offsets.to(t_near.dtype)) / n_samples
    if disparity:
        edges = 1 / ((1 - fraction) / t_near[:, None] + fraction / t_far[:, None])
    else:
        edges = t_near[:, None] + fraction * (t_far - t_near)[:, None]
    edges = edges.clone()
    edges[:, 0], edges[:, -1] = t_near, t_far
    t_starts, t_ends = edges[hit, :-1].reshape(-1), edges[hit, 1:].reshape(-1)
    ray_indices = torch.arange(len(t_near))[hit].repeat_interleave(n_samples)
    return torch.stack([starts, counts], -1), t_starts, t_ends, ray_indices


def sample_points(t_starts, t_ends, ray_indices, origins, directions, aabb=None):
    """Midpoint positions x = o + d (t_start + t_end) / 2 of the samples, mapped
    by aabb (xmin, ymin, zmin, xmax, ymax, zmax) to [-1, 1]^3 as
    (x - centre) * 2 / (max - min) unless aabb is None; and their rays'
    directions. Returns ([S, 3], [S, 3])."""
    d = directions[ray_indices]
    x = origins[ray_indices] + d * ((t_starts + t_ends) / 2)[:, None]
    if aabb is not None:
        box = torch.as_tensor(aabb, dtype=x.dtype)
        x = (x - (box[:3] + box[3:]) / 2) * (2 / (box[3:] - box[:3]))
    return x, d


# -- frequency encoding (kernels/encoding_frequency.cl) ------------------------


def frequency_encode(x, n_freqs, include_input=True):
    """[x,] sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x) along
    the last axis, each block D wide: [..., D] -> [..., D (I + 2 L)]."""
    parts = [x] if include_input else []
    for k in range(n_freqs):
        parts += [torch.sin(2**k * x), torch.cos(2**k * x)]
    return torch.cat(parts, -1)


# -- colour loss (kernels/loss.cl) ---------------------------------------------


def mse_loss(pred, target):
    """Mean over rays and channels of (pred - target)^2; pred, target: [R, 3]."""
    return ((pred - target) ** 2).mean()


def huber_loss(pred, target, delta):
    """Mean over rays and channels of l(pred - target), the
    torch.nn.functional.huber_loss convention:
    ``l(d) = d^2 / 2`` if ``|d| < delta`` else ``delta (|d| - delta / 2)``."""
    d = pred - target
    return torch.where(d.abs() < delta, 0.5 * d**2, delta * (d.abs() - 0.5 * delta)).mean()


# -- per-image appearance (kernels/appearance.cl) -----------------------------


def appearance(color, transforms, image_index):
    """Per-image affine colour transforms: ray r of image i = image_index[r]
    gets ``(I + D_i) color[r] + b_i``, with transforms [N, 12] rows (D_i
    row-major, b_i); color [R, 3] -> [R, 3]."""
    rows = transforms[image_index.long()]
    a = torch.eye(3, dtype=color.dtype) + rows[:, :9].reshape(-1, 3, 3)
    return (a @ color[:, :, None])[:, :, 0] + rows[:, 9:]


# -- field head activations (kernels/field_head.cl) ----------------------------


class TruncExp(torch.autograd.Function):
    """``exp(min(x, max_exponent))`` whose gradient is taken as
    ``exp(min(x, grad_max_exponent))`` (the truncated exponential)."""

    @staticmethod
    def forward(ctx, x, max_exponent, grad_max_exponent):
        ctx.save_for_backward(x)
        ctx.grad_max_exponent = grad_max_exponent
        return torch.exp(x.clamp(max=max_exponent))

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(max=ctx.grad_max_exponent)), None, None


def trunc_exp(x, max_exponent=88.0, grad_max_exponent=15.0):
    """``exp(min(x, 88))`` with the gradient ``exp(min(x, 15))`` (see TruncExp)."""
    return TruncExp.apply(x, max_exponent, grad_max_exponent)


def softplus(x):
    """log(1 + e^x), as logaddexp(x, 0) (stable for any x; gradient sigmoid(x))."""
    return torch.logaddexp(x, torch.zeros_like(x))


class Sigmoid(torch.autograd.Function):
    """torch.sigmoid with the backward ``sigmoid(x) sigmoid(-x)``, accurate in
    both tails (torch's own ``y (1 - y)`` loses the upper tail once y rounds
    to 1, e.g. 1e-3 relative at x = 30 in float64)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.sigmoid(x)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return grad * torch.sigmoid(x) * torch.sigmoid(-x)


DENSITY_ACTIVATIONS = {"trunc_exp": trunc_exp, "softplus": softplus, "relu": torch.relu}


def field_head(raw, density="trunc_exp", density_bias=0.0):
    """raw: [S, 4] rows (raw density, 3 raw colour channels) -> (sigma [S],
    rgb [S, 3]) with ``sigma = density(raw[:, 0] + density_bias)`` and
    ``rgb = sigmoid(raw[:, 1:])``."""
    return DENSITY_ACTIVATIONS[density](raw[:, 0] + density_bias), Sigmoid.apply(raw[:, 1:])


# -- dense layers (kernels/mlp.cl) ----------------------------------------------


def mlp_layer(x, weight, bias, activation):
    """x: [N, I], weight: [O, I], bias: [O] -> act(x @ weight.T + bias) [N, O],
    act in {"none", "relu", "sigmoid"}."""
    z = x @ weight.T + bias
    if activation == "none":
        return z
    if activation == "relu":
        return torch.relu(z)
    if activation == "sigmoid":
        return torch.sigmoid(z)
    raise ValueError(f"unknown activation {activation!r}")


# -- multiresolution hash encoding (kernels/encoding_hash.cl) ---------------------

HASH_PRIMES = (1, 2654435761, 805459861)


def hash_grid_rows(vertex, resolution, hashed, log2_table_size):
    """Row within its level of integer grid vertices int64 [..., 3]:
    ``v_x + (N + 1) (v_y + (N + 1) v_z)`` for a dense level, else
    ``(v_x * 1 ^ v_y * 2654435761 ^ v_z * 805459861) mod 2^T`` (the low T bits
    of the exact products equal those of 32-bit wrapping ones)."""
    if hashed:
        terms = [vertex[..., axis] * prime for axis, prime in enumerate(HASH_PRIMES)]
        return (terms[0] ^ terms[1] ^ terms[2]) & ((1 << log2_table_size) - 1)
    side = resolution + 1
    return vertex[..., 0] + side * (vertex[..., 1] + side * vertex[..., 2])


def hash_grid_corners(x, config):
    """Table rows and trilinear weights of the 8 cell corners of positions x
    [N, 3] in [-1, 1] (clamped into it) on every level of config (a
    clnerf.stages.encoding_hash.HashEncodingConfig). Per level: ``p = clamp((x + 1)
    / 2, 0, 1) N``, lower vertex ``c = min(floor(p), N - 1)``, fraction
    ``w = p - c``; corner b = (b_x, b_y, b_z) = bits of 0..7 (b_x lowest) is
    row ``offset + row(c + b)`` with weight ``prod_axes (b ? w : 1 - w)``.
    Returns (rows int64 [N, L, 8], weights [N, L, 8])."""
    u = ((x + 1) / 2).clamp(0, 1)
    bits = torch.tensor([[b & 1, (b >> 1) & 1, b >> 2] for b in range(8)])  # [8, 3]
    rows, weights = [], []
    for resolution, offset, hashed in zip(config.resolutions, config.level_offsets,
                                          config.hashed):
        p = u * resolution
        cell = torch.floor(p).clamp(max=resolution - 1)
        fraction = (p - cell)[:, None, :]  # [N, 1, 3]
        weights.append(torch.where(bits == 1, fraction, 1 - fraction).prod(-1))
        vertices = cell.long()[:, None, :] + bits  # [N, 8, 3]
        rows.append(offset + hash_grid_rows(vertices, resolution, hashed,
                                            config.log2_table_size))
    return torch.stack(rows, 1), torch.stack(weights, 1)


def hash_encode(x, table, config):
    """Multiresolution hash encoding (Mueller et al. 2022): x [N, 3] in
    [-1, 1], table [rows, F] -> [N, L F], level-major; level l's features are
    ``sum_b weight_b table[row_b]`` over the corners of hash_grid_corners."""
    rows, weights = hash_grid_corners(x, config)
    features = (weights[..., None] * table[rows]).sum(2)  # [N, L, F]
    return features.reshape(len(x), -1)


# -- spherical harmonics (kernels/encoding_sh.cl) -----------------------------------


def sh_encode(d):
    """Real spherical harmonics of bands 0..3 (16 values; tiny-cuda-nn's
    ``SphericalHarmonics`` of degree 4, fed the unit direction itself) of unit
    directions d [N, 3] -> [N, 16], orthonormal on the sphere."""
    x, y, z = d.unbind(-1)
    xy, xz, yz, x2, y2, z2 = x * y, x * z, y * z, x * x, y * y, z * z
    return torch.stack([
        torch.full_like(x, 0.28209479177387814),      # 1 / (2 sqrt(pi))
        -0.48860251190291987 * y,                     # sqrt(3) / (2 sqrt(pi))
        0.48860251190291987 * z,
        -0.48860251190291987 * x,
        1.0925484305920792 * xy,                      # sqrt(15) / (2 sqrt(pi))
        -1.0925484305920792 * yz,
        0.94617469575755997 * z2 - 0.31539156525251999,  # sqrt(5) (3 z^2 - 1) / (4 sqrt(pi))
        -1.0925484305920792 * xz,
        0.54627421529603959 * (x2 - y2),              # sqrt(15) / (4 sqrt(pi))
        0.59004358992664352 * y * (y2 - 3 * x2),      # sqrt(70) / (8 sqrt(pi))
        2.8906114426405538 * xy * z,                  # sqrt(105) / (2 sqrt(pi))
        0.45704579946446572 * y * (1 - 5 * z2),       # sqrt(42) / (8 sqrt(pi))
        0.3731763325901154 * z * (5 * z2 - 3),        # sqrt(7) / (4 sqrt(pi))
        0.45704579946446572 * x * (1 - 5 * z2),
        1.4453057213202769 * z * (x2 - y2),           # sqrt(105) / (4 sqrt(pi))
        0.59004358992664352 * x * (3 * y2 - x2),
    ], -1)

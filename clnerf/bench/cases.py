"""The stage benchmarks: each stage, forward and backward, as a :class:`Case`.

A case builds the same seeded inputs as an OpenCL stage on a runtime in a
given dtype (:attr:`Case.opencl`), and as a torch computation
(:attr:`Case.torch`, given a :func:`tensor_maker`): in float32 for the timing
comparison, and in float64 as the reference every OpenCL variant's error is
measured against, both from the exact inputs and from the inputs rounded to
the variant's dtype. Inputs are drawn in float64 and rounded to the dtype of
each build, so every variant sees the same numbers; the dense layers' inputs
keep every pre-activation away from the ReLU kink (:func:`away_from_kink`).

Work per call: MLP layers count flops (2 per multiply-add); every other stage
counts the bytes its kernels must move, i.e. each kernel's inputs read once
and its outputs written once (gathers count the elements touched, not whole
tables), so an intermediate array written by one kernel and read by the next
counts twice. Padding of the blocked layout counts: the kernels move it.

Torch equivalents: the :mod:`clnerf.oracle.reference` functions where they are
vectorised; a vectorised torch composite (:func:`composite_dense`) in place of
the per-ray loop of ``reference.composite``; ``torch.nn.functional.linear``
for the dense layers; ``torch.optim.Adam(foreach=True)`` for the optimizer.
Backward timings are ``torch.autograd.grad`` through a graph recorded once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..data.cameras import focal_from_angle, look_at
from ..stages.adam import Adam
from ..stages.blocked import BLOCK, from_blocked, n_blocks, to_blocked
from ..stages.composite import Composite
from ..stages.encoding_frequency import FrequencyEncoding
from ..stages.field_head import FieldHead
from ..stages.loss import ColourLoss
from ..stages.mlp import MLP, DenseGrads, DenseLayer, MLPConfig
from ..stages.rays import Rays
from ..stages.sampling import PackedSamples, Sampler

AABB = (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5)  # the NeRF-synthetic scene box
NEAR, FAR = 2.0, 6.0
SEED, STEP = 7, 3  # Philox key and step of the random draws (rays, jitter)
ADAM_LR = 1e-3


@dataclass
class Prepared:
    """One OpenCL stage call with its inputs and outputs on the device."""

    call: Callable[[], object]  # enqueue one call (no wait)
    results: Callable[[], list]  # the outputs of the last call as host arrays (waits)
    work: float  # flops (metric "gflops") or bytes (metric "gbps") of one call


@dataclass
class Case:
    """One stage and direction at one size."""

    stage: str  # "composite", "mlp", ...
    direction: str  # "forward", "backward", "forward+backward" or "step"
    size: str  # the problem size in words
    metric: str  # "gflops" or "gbps"
    opencl: Callable  # (rt, numpy dtype) -> Prepared
    torch: Callable  # tensor_maker(...) -> compute(), which returns a list of tensors
    torch_impl: str  # what the torch side runs


def nbytes(*arrays) -> int:
    return sum(int(a.nbytes) for a in arrays)


def host_blocked(array, n: int) -> np.ndarray:
    """A device array in the blocked layout, [NB, F, 16], as host [n, F]."""
    return from_blocked(array.get(), n)


def tensor_maker(dtype: str, round_to: str | None = None):
    """tensor(array, requires_grad=False): a torch tensor of ``dtype`` from a
    float64 host array, first rounded to ``round_to`` if given (so that a
    float64 computation sees exactly the inputs a float32 kernel saw)."""
    import torch

    def tensor(array, requires_grad=False):
        array = np.asarray(array)
        if round_to is not None:
            array = array.astype(round_to)
        return torch.tensor(array, dtype=getattr(torch, dtype), requires_grad=requires_grad)
    return tensor


def gradients_of(outputs, inputs, grads):
    """compute() that back-propagates ``grads`` through a recorded graph."""
    import torch

    return lambda: list(torch.autograd.grad(outputs, inputs, grads, retain_graph=True))


# -- rays -------------------------------------------------------------------------


def rays_cases(n_rays: int, rng) -> list[Case]:
    """Pixel picks, target colours, camera rays and box clipping of one
    training batch over 100 views of 100x100 pixels (no backward: nothing
    flows into the rays)."""
    n_images, height, width = 100, 100, 100
    images = rng.uniform(0, 1, (n_images, height, width, 3))
    eyes = rng.standard_normal((n_images, 3))
    eyes[:, 2] = np.abs(eyes[:, 2]) + 0.1
    eyes *= 4.0 / np.linalg.norm(eyes, axis=1, keepdims=True)
    poses = look_at(eyes, np.zeros(3)).astype(np.float64)
    focal = focal_from_angle(0.69, width)
    intrinsics = np.tile([focal, focal, width / 2, height / 2], (n_images, 1))
    pixels = height * width

    def opencl(rt, dtype):
        stage = Rays(rt, dtype)
        images_d, poses_d, intrinsics_d = (rt.to_device(a.astype(dtype))
                                           for a in (images, poses, intrinsics))
        picks = (rt.empty(n_rays, np.int32), rt.empty(n_rays, np.int32))
        rgb = rt.empty((n_rays, 3), dtype)
        rays = (rt.empty((n_rays, 3), dtype), rt.empty((n_rays, 3), dtype))
        bounds = (rt.empty(n_rays, dtype), rt.empty(n_rays, dtype))

        def call():
            stage.pick_pixels(n_rays, n_images, pixels, SEED, STEP, out=picks)
            stage.gather_rgb(images_d, *picks, out=rgb)
            stage.from_pixels(*picks, poses_d, intrinsics_d, width, out=rays)
            stage.clip_to_box(*rays, AABB, NEAR, FAR, out=bounds)

        b = np.dtype(dtype).itemsize
        # picks: write 2 int32; gather: read 2 int32 + rgb, write rgb; rays:
        # read 2 int32 + 16 pose + 4 intrinsics, write 6; clip: read 6, write 2
        work = n_rays * (8 + (8 + 6 * b) + (8 + 26 * b) + 8 * b)
        return Prepared(call, lambda: [a.get() for a in (*picks, rgb, *rays, *bounds)], work)

    def torch_(tensor):
        from ..oracle import reference

        images_t = tensor(images.reshape(n_images, pixels, 3))
        poses_t, intrinsics_t = tensor(poses), tensor(intrinsics)

        def compute():
            image, pixel = reference.pick_pixels(n_rays, n_images, pixels, SEED, STEP)
            origins, directions = reference.rays_from_pixels(image, pixel, poses_t,
                                                             intrinsics_t, width)
            t_near, t_far = reference.clip_to_box(origins, directions, AABB, NEAR, FAR)
            return [image, pixel, images_t[image, pixel], origins, directions, t_near, t_far]
        return compute

    return [Case("rays", "forward", f"{n_rays} rays", "gbps", opencl, torch_,
                 "clnerf.oracle.reference (pick_pixels, rays_from_pixels, clip_to_box)")]


# -- sampling ---------------------------------------------------------------------


def sampling_cases(n_rays: int, n_samples: int, rng) -> list[Case]:
    """Jittered stratified samples packed per ray, and their positions (no
    backward: nothing flows into the samples)."""
    directions = rng.standard_normal((n_rays, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = -4.0 * directions + rng.uniform(-0.5, 0.5, (n_rays, 3))
    t_near = rng.uniform(2.0, 2.5, n_rays)
    t_far = t_near + rng.uniform(1.0, 3.0, n_rays)
    total = n_rays * n_samples

    def opencl(rt, dtype):
        stage = Sampler(rt, dtype)
        o, d, tn, tf = (rt.to_device(a.astype(dtype)) for a in (origins, directions, t_near, t_far))
        samples = PackedSamples.empty(rt, n_rays, total, dtype)
        shape = (n_blocks(total), 3, BLOCK)
        points = (rt.empty(shape, dtype), rt.empty(shape, dtype))

        def call():
            stage.stratified(tn, tf, n_samples, SEED, STEP, jitter=True, out=samples)
            stage.points(samples, o, d, AABB, out=points)

        def results():
            return [samples.t_starts.get(), samples.t_ends.get(),
                    *(host_blocked(p, total) for p in points)]

        b = np.dtype(dtype).itemsize
        # counts: read 2, write int2; scan: read int2, write int2 (+ block sums);
        # samples: read 2 + int2, write 2 per sample + int32; points: read 2 +
        # int32 per sample and 6 per ray, write 6 per (padded) sample
        work = (n_rays * (2 * b + 8) + 16 * n_rays + n_rays * (2 * b + 8)
                + total * (2 * b + 4) + total * (2 * b + 4) + 6 * n_rays * b
                + nbytes(*points))
        return Prepared(call, results, work)

    def torch_(tensor):
        from ..oracle import reference

        o, d, tn, tf = (tensor(a) for a in (origins, directions, t_near, t_far))

        def compute():
            offsets = reference.sample_edge_offsets(n_rays, n_samples, SEED, STEP)
            _, t_starts, t_ends, ray_indices = reference.stratified_samples(tn, tf, n_samples,
                                                                            offsets)
            positions, sample_directions = reference.sample_points(t_starts, t_ends,
                                                                   ray_indices, o, d, AABB)
            return [t_starts, t_ends, positions, sample_directions]
        return compute

    return [Case("sampling", "forward", f"{n_rays} rays x {n_samples} samples", "gbps",
                 opencl, torch_,
                 "clnerf.oracle.reference (sample_edge_offsets, stratified_samples, sample_points)")]


# -- frequency encoding -----------------------------------------------------------


def encoding_cases(n: int, n_freqs: int, rng) -> list[Case]:
    """Frequency encoding of n 3D positions in [-1, 1], forward and backward."""
    x = rng.uniform(-1, 1, (n, 3))
    features = 3 * (1 + 2 * n_freqs)
    dy = rng.standard_normal((n, features))
    size = f"{n} samples x 3, {n_freqs} octaves"

    def opencl(direction):
        def build(rt, dtype):
            stage = FrequencyEncoding(rt, dtype, n_freqs, include_input=True)
            xb = rt.to_device(to_blocked(x.astype(dtype)))  # real [NB, 3, 16]
            y = rt.empty((n_blocks(n), features, BLOCK), dtype)  # real [NB, F, 16]
            if direction == "forward":
                return Prepared(lambda: stage.forward(xb, n, out=y),
                                lambda: [host_blocked(y, n)], nbytes(xb, y))
            dyb = rt.to_device(to_blocked(dy.astype(dtype)))  # real [NB, F, 16]
            dx = rt.empty(xb.shape, dtype)
            return Prepared(lambda: stage.backward(xb, dyb, n, out=dx),
                            lambda: [host_blocked(dx, n)], nbytes(xb, dyb, dx))
        return build

    def torch_(direction):
        def build(tensor):
            from ..oracle import reference

            xt = tensor(x, requires_grad=direction == "backward")
            if direction == "forward":
                return lambda: [reference.frequency_encode(xt, n_freqs)]
            return gradients_of(reference.frequency_encode(xt, n_freqs), xt,
                                tensor(dy))
        return build

    return [Case("encoding_frequency", direction, size, "gbps", opencl(direction),
                 torch_(direction), "clnerf.oracle.reference.frequency_encode")
            for direction in ("forward", "backward")]


def hash_encoding_cases(n: int, rng) -> list[Case]:
    """Multiresolution hash encoding (the default grid) of n positions,
    forward and backward into the table. Gathers and scatters count the 8
    corners of every level: 8 L F values read forward, read and written
    backward, plus the backward's zeroing of the whole table."""
    from ..stages.encoding_hash import HashEncoding, HashEncodingConfig

    config = HashEncodingConfig()
    x = rng.uniform(-1, 1, (n, 3))
    table = rng.uniform(-1, 1, (config.n_rows, config.n_features))
    dy = rng.standard_normal((n, config.n_outputs))
    corner_values = n * config.n_levels * 8 * config.n_features
    size = (f"{n} samples, {config.n_levels} levels x {config.n_features} features, "
            f"2^{config.log2_table_size} rows a level")

    def opencl(direction):
        def build(rt, dtype):
            stage = HashEncoding(rt, dtype, config)
            b = np.dtype(dtype).itemsize
            xb = rt.to_device(to_blocked(x.astype(dtype)))  # real [NB, 3, 16]
            table_d = rt.to_device(table.astype(dtype))  # real [rows, F]
            if direction == "forward":
                y = rt.empty((n_blocks(n), config.n_outputs, BLOCK), dtype)
                return Prepared(lambda: stage.forward(xb, table_d, n, out=y),
                                lambda: [host_blocked(y, n)],
                                nbytes(xb, y) + corner_values * b)
            dyb = rt.to_device(to_blocked(dy.astype(dtype)))  # real [NB, L F, 16]
            grad = rt.empty(table_d.shape, dtype)
            return Prepared(lambda: stage.backward(xb, dyb, n, out=grad),
                            lambda: [grad.get()],
                            nbytes(xb, dyb, grad) + 2 * corner_values * b)
        return build

    def torch_(direction):
        def build(tensor):
            from ..oracle import reference

            xt = tensor(x)
            table_t = tensor(table, requires_grad=direction == "backward")
            if direction == "forward":
                return lambda: [reference.hash_encode(xt, table_t, config)]
            return gradients_of(reference.hash_encode(xt, table_t, config), table_t,
                                tensor(dy))
        return build

    return [Case("encoding_hash", direction, size, "gbps", opencl(direction), torch_(direction),
                 "clnerf.oracle.reference.hash_encode (gather; autograd scatter-add)")
            for direction in ("forward", "backward")]


def sh_encoding_cases(n: int, rng) -> list[Case]:
    """Degree-4 spherical harmonics of n unit directions (forward only:
    nothing upstream of a direction needs a gradient)."""
    from ..stages.encoding_sh import SphericalHarmonicsEncoding

    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)

    def opencl(rt, dtype):
        stage = SphericalHarmonicsEncoding(rt, dtype)
        db = rt.to_device(to_blocked(d.astype(dtype)))  # real [NB, 3, 16]
        y = rt.empty((n_blocks(n), stage.n_outputs, BLOCK), dtype)  # real [NB, 16, 16]
        return Prepared(lambda: stage.forward(db, n, out=y), lambda: [host_blocked(y, n)],
                        nbytes(db, y))

    def torch_(tensor):
        from ..oracle import reference

        dt = tensor(d)
        return lambda: [reference.sh_encode(dt)]

    return [Case("encoding_sh", "forward", f"{n} directions", "gbps", opencl, torch_,
                 "clnerf.oracle.reference.sh_encode")]


# -- dense layers -----------------------------------------------------------------


RELU_MARGIN = 1e-4  # no benchmark pre-activation lies closer than this to the ReLU kink


def away_from_kink(x, layers, rng) -> np.ndarray:
    """x [n, I] with the samples redrawn whose pre-activations come within
    RELU_MARGIN of 0 in any of the ReLU layers ``layers`` [(W, b), ...]
    applied in turn, where float32 and float64 may take different branches
    of the ReLU (an error of the comparison, not of the kernels: a flipped
    unit changes its sample's input gradient by about its own size)."""
    layers32 = [(w.T.astype(np.float32), b.astype(np.float32)) for w, b in layers]

    def near_kink(rows):  # float32 suffices: its rounding is far below the margin
        h, near = rows.astype(np.float32), np.zeros(len(rows), bool)
        for weight_t, bias in layers32:
            z = h @ weight_t + bias
            near |= (np.abs(z) < RELU_MARGIN).any(1)
            h = np.maximum(z, 0)
        return near

    redraw = np.nonzero(near_kink(x))[0]
    while redraw.size:
        x[redraw] = rng.uniform(-1, 1, (redraw.size, x.shape[1]))
        redraw = redraw[near_kink(x[redraw])]
    return x


def mlp_cases(n: int, width: int, rng) -> list[Case]:
    """One width x width ReLU layer over n samples, forward and backward
    (backward: the input gradient and the weight and bias gradients)."""
    bound = 1 / np.sqrt(width)
    weight = rng.uniform(-bound, bound, (width, width))
    bias = rng.uniform(-bound, bound, width)
    x = away_from_kink(rng.uniform(-1, 1, (n, width)), [(weight, bias)], rng)
    dy = rng.standard_normal((n, width))
    size = f"{n} samples, {width}->{width} relu"
    flops = {"forward": 2.0 * n * width * width, "backward": 4.0 * n * width * width}

    def opencl(direction):
        def build(rt, dtype):
            layer = DenseLayer(rt, dtype, width, width, "relu")
            xb = rt.to_device(to_blocked(x.astype(dtype)))  # real [NB, W, 16]
            w, b = rt.to_device(weight.astype(dtype)), rt.to_device(bias.astype(dtype))
            y = layer.forward(xb, w, b, n)  # real [NB, W, 16]
            if direction == "forward":
                return Prepared(lambda: layer.forward(xb, w, b, n, out=y),
                                lambda: [host_blocked(y, n)], flops[direction])
            dyb = rt.to_device(to_blocked(dy.astype(dtype)))
            grads = DenseGrads(rt.empty(xb.shape, dtype), rt.empty(w.shape, dtype),
                               rt.empty(b.shape, dtype))
            return Prepared(lambda: layer.backward(dyb, y, xb, w, n, out=grads),
                            lambda: [host_blocked(grads.dx, n), grads.dweight.get(),
                                     grads.dbias.get()], flops[direction])
        return build

    def torch_(direction):
        def build(tensor):
            import torch

            xt = tensor(x, requires_grad=True)
            wt = tensor(weight, requires_grad=True)
            bt = tensor(bias, requires_grad=True)
            if direction == "forward":
                return lambda: [torch.relu(torch.nn.functional.linear(xt, wt, bt))]
            y = torch.relu(torch.nn.functional.linear(xt, wt, bt))
            return gradients_of(y, (xt, wt, bt), tensor(dy))
        return build

    return [Case(f"mlp{width}", direction, size, "gflops", opencl(direction),
                 torch_(direction), "torch.nn.functional.linear + relu")
            for direction in ("forward", "backward")]


FUSED_DEPTH = 2  # hidden layers of the fused networks benchmarked (3 layers in all)


def fused_mlp_cases(n: int, width: int, rng) -> list[Case]:
    """A fused network of FUSED_DEPTH + 1 width x width layers over n samples,
    forward and backward (the input gradient and every parameter gradient).
    Hidden activations are relu, as in model ngp, with no sample near a kink
    of any hidden layer (away_from_kink)."""
    config = MLPConfig(width, width, FUSED_DEPTH, width, hidden_activation="relu")
    seed = int(rng.integers(1 << 31))
    initial = MLP.initial_parameters(config, seed)
    hidden = list(zip(initial[::2], initial[1::2]))[:FUSED_DEPTH]
    x = away_from_kink(rng.uniform(-1, 1, (n, width)), hidden, rng)
    dy = rng.standard_normal((n, width))
    size = f"{n} samples, {FUSED_DEPTH + 1} fused {width}->{width} layers, relu"
    layer_flops = 2.0 * n * width * width * (FUSED_DEPTH + 1)
    flops = {"forward": layer_flops, "backward": 2 * layer_flops}

    def opencl(direction):
        def build(rt, dtype):
            mlp = MLP(rt, dtype, config, seed=seed, fused=True)
            xb = rt.to_device(to_blocked(x.astype(dtype)))  # real [NB, W, 16]
            y = mlp.forward(xb, n)  # real [NB, W, 16]
            if direction == "forward":
                return Prepared(lambda: mlp.forward(xb, n), lambda: [host_blocked(y, n)],
                                flops[direction])
            dyb = rt.to_device(to_blocked(dy.astype(dtype)))
            dx = mlp.backward(dyb, n, need_dx=True)  # real [NB, W, 16], reused by every call
            grads = mlp.weight_grads + mlp.bias_grads
            return Prepared(lambda: mlp.backward(dyb, n, need_dx=True),
                            lambda: [host_blocked(dx, n)] + [g.get() for g in grads],
                            flops[direction])
        return build

    def torch_(direction):
        def build(tensor):
            import torch

            xt = tensor(x, requires_grad=True)
            params = [tensor(a, requires_grad=True) for a in initial]

            def network():
                h = xt
                for layer in range(FUSED_DEPTH + 1):
                    h = torch.nn.functional.linear(h, params[2 * layer], params[2 * layer + 1])
                    h = torch.relu(h) if layer < FUSED_DEPTH else h
                return h

            if direction == "forward":
                return lambda: [network()]
            weights, biases = params[::2], params[1::2]
            return gradients_of(network(), [xt] + weights + biases, tensor(dy))
        return build

    return [Case(f"fused_mlp{width}", direction, size, "gflops", opencl(direction),
                 torch_(direction), "torch.nn.functional.linear + relu")
            for direction in ("forward", "backward")]


# -- field head -------------------------------------------------------------------


def field_head_cases(n: int, rng) -> list[Case]:
    """trunc_exp density and sigmoid colour of n raw outputs, forward and backward."""
    raw = rng.normal(0, 1.5, (n, 4))
    dsigma, drgb = rng.standard_normal(n), rng.standard_normal((n, 3))
    size = f"{n} samples"

    def opencl(direction):
        def build(rt, dtype):
            head = FieldHead(rt, dtype, "trunc_exp")
            rawb = rt.to_device(to_blocked(raw.astype(dtype)))  # real [NB, 4, 16]
            sigma, rgb = rt.empty(n, dtype), rt.empty((n, 3), dtype)
            if direction == "forward":
                return Prepared(lambda: head.forward(rawb, n, sigma, rgb),
                                lambda: [sigma.get(), rgb.get()], nbytes(rawb, sigma, rgb))
            ds, dc = rt.to_device(dsigma.astype(dtype)), rt.to_device(drgb.astype(dtype))
            draw = rt.empty(rawb.shape, dtype)
            return Prepared(lambda: head.backward(rawb, ds, dc, draw),
                            lambda: [host_blocked(draw, n)], nbytes(rawb, ds, dc, draw))
        return build

    def torch_(direction):
        def build(tensor):
            from ..oracle import reference

            rawt = tensor(raw, requires_grad=True)
            if direction == "forward":
                return lambda: list(reference.field_head(rawt, "trunc_exp"))
            return gradients_of(reference.field_head(rawt, "trunc_exp"), rawt,
                                (tensor(dsigma), tensor(drgb)))
        return build

    return [Case("field_head", direction, size, "gbps", opencl(direction), torch_(direction),
                 "clnerf.oracle.reference.field_head")
            for direction in ("forward", "backward")]


# -- compositing ------------------------------------------------------------------


def composite_dense(sigma, rgb, t_start, t_end, background):
    """Vectorised torch compositing of rays that all have N samples.

    sigma, t_start, t_end: [R, N]; rgb: [R, N, 3]; background: [3].
    Returns (color [R, 3], opacity [R], depth [R]): the formulas of
    ``clnerf.oracle.reference.composite`` over a rectangular batch, with the
    transmittance left behind the last sample as exp(-tau_N).
    """
    import torch

    dt = t_end - t_start
    x = torch.where(dt > 0, sigma * dt, torch.zeros_like(dt))
    tau = torch.cumsum(x, 1) - x
    w = torch.exp(-tau) * -torch.expm1(-x)
    t_left = torch.exp(-x.sum(1))
    color = (w[..., None] * rgb).sum(1) + t_left[:, None] * background
    depth = (w * 0.5 * (t_start + t_end)).sum(1)
    return color, w.sum(1), depth


def composite_cases(n_rays: int, n_samples: int, rng) -> list[Case]:
    """Compositing of n_rays packed rays of n_samples each over [2, 6],
    forward and backward (to sigma and rgb, from colour, opacity and depth
    gradients)."""
    total = n_rays * n_samples
    sigma = rng.uniform(0, 4, total)
    rgb = rng.uniform(0, 1, (total, 3))
    edges = np.linspace(NEAR, FAR, n_samples + 1)
    t_start = np.tile(edges[:-1], n_rays)
    t_end = np.tile(edges[1:], n_rays)
    packed_info = np.stack([np.arange(n_rays) * n_samples,
                            np.full(n_rays, n_samples)], 1).astype(np.int32)
    background = np.array([0.2, 0.3, 0.4])
    dcolor, dopacity, ddepth = (rng.standard_normal((n_rays, 3)), rng.standard_normal(n_rays),
                                rng.standard_normal(n_rays))
    size = f"{n_rays} rays x {n_samples} samples"

    def opencl(direction):
        def build(rt, dtype):
            stage = Composite(rt, dtype)
            per_sample = [rt.to_device(a.astype(dtype)) for a in (sigma, rgb, t_start, t_end)]
            inputs = (*per_sample, rt.to_device(packed_info),
                      rt.to_device(background.astype(dtype)))
            if direction == "forward":
                out = (rt.empty((n_rays, 3), dtype), rt.empty(n_rays, dtype),
                       rt.empty(n_rays, dtype))
                return Prepared(lambda: stage.forward(*inputs, out=out),
                                lambda: [a.get() for a in out], nbytes(*inputs, *out))
            grads_in = [rt.to_device(a.astype(dtype)) for a in (dcolor, dopacity, ddepth)]
            out = (rt.empty(total, dtype), rt.empty((total, 3), dtype))
            return Prepared(lambda: stage.backward(*inputs, *grads_in, out=out),
                            lambda: [a.get() for a in out], nbytes(*inputs, *grads_in, *out))
        return build

    def torch_(direction):
        def build(tensor):
            shape = (n_rays, n_samples)
            s = tensor(sigma.reshape(shape), requires_grad=True)
            c = tensor(rgb.reshape(*shape, 3), requires_grad=True)
            t0, t1 = (tensor(a.reshape(shape)) for a in (t_start, t_end))
            bg = tensor(background)
            if direction == "forward":
                return lambda: list(composite_dense(s, c, t0, t1, bg))
            grads = tuple(tensor(a) for a in (dcolor, dopacity, ddepth))
            backward = gradients_of(composite_dense(s, c, t0, t1, bg), (s, c), grads)
            return lambda: [g.reshape(total, -1).squeeze(1) for g in backward()]
        return build

    return [Case("composite", direction, size, "gbps", opencl(direction), torch_(direction),
                 "vectorised torch, rays reshaped [R, N] (bench composite_dense; "
                 "reference.composite loops over rays)")
            for direction in ("forward", "backward")]


# -- loss -------------------------------------------------------------------------


def loss_cases(n_rays: int, rng) -> list[Case]:
    """Mean squared colour error of a batch and its gradient, in one call."""
    pred, target = rng.uniform(0, 1, (n_rays, 3)), rng.uniform(0, 1, (n_rays, 3))

    def opencl(rt, dtype):
        stage = ColourLoss(rt, dtype, "mse")
        p, t = rt.to_device(pred.astype(dtype)), rt.to_device(target.astype(dtype))
        dpred, loss = rt.empty((n_rays, 3), dtype), rt.empty(2, dtype)
        return Prepared(lambda: stage.forward(p, t, dpred, loss),
                        lambda: [loss.get()[:1], dpred.get()], nbytes(p, t, dpred, loss))

    def torch_(tensor):
        import torch

        from ..oracle import reference

        p = tensor(pred, requires_grad=True)
        t = tensor(target)

        def compute():
            loss = reference.mse_loss(p, t)
            (dpred,) = torch.autograd.grad(loss, p)
            return [loss.reshape(1), dpred]
        return compute

    return [Case("loss", "forward+backward", f"{n_rays} rays, mse", "gbps", opencl, torch_,
                 "clnerf.oracle.reference.mse_loss + autograd")]


# -- optimizer --------------------------------------------------------------------


def adam_cases(config: MLPConfig, rng) -> list[Case]:
    """One Adam step over the parameters of an MLP (from zero moments)."""
    shapes = []
    for n_in, n_skip, n_out in config.layer_sizes():
        shapes += [(n_out, n_in + n_skip), (n_out,)]
    params = [rng.uniform(-0.05, 0.05, s) for s in shapes]
    grads = [rng.normal(0, 1e-2, s) for s in shapes]
    count = sum(p.size for p in params)
    size = f"{count} parameters ({config.depth}x{config.width} MLP)"

    def opencl(rt, dtype):
        pairs = [(rt.to_device(p.astype(dtype)), rt.to_device(g.astype(dtype)))
                 for p, g in zip(params, grads)]
        adam = Adam(pairs, rt)
        # per element: read param, grad, m, v; write param, m, v
        return Prepared(lambda: adam.step(ADAM_LR), lambda: [p.get() for p, _ in pairs],
                        7 * count * np.dtype(dtype).itemsize)

    def torch_(tensor):
        import torch

        tensors = [tensor(p, requires_grad=True) for p in params]
        for t, g in zip(tensors, grads):
            t.grad = tensor(g)
        optimizer = torch.optim.Adam(tensors, lr=ADAM_LR, foreach=True)

        def compute():
            optimizer.step()
            return tensors
        return compute

    return [Case("adam", "step", size, "gbps", opencl, torch_, "torch.optim.Adam(foreach=True)")]


def all_cases(n_rays: int, n_samples: int, mlp_widths, n_freqs: int,
              adam_config: MLPConfig, fused_mlp_widths=(), seed: int = 0) -> list[Case]:
    """Every stage at ``n_rays`` x ``n_samples`` (the per-sample stages run
    over all ``n_rays * n_samples`` samples)."""
    rng = np.random.default_rng(seed)
    n = n_rays * n_samples
    cases = rays_cases(n_rays, rng) + sampling_cases(n_rays, n_samples, rng)
    cases += encoding_cases(n, n_freqs, rng) + hash_encoding_cases(n, rng)
    cases += sh_encoding_cases(n, rng)
    for width in mlp_widths:
        cases += mlp_cases(n, width, rng)
    for width in fused_mlp_widths:
        cases += fused_mlp_cases(n, width, rng)
    cases += field_head_cases(n, rng) + composite_cases(n_rays, n_samples, rng)
    return cases + loss_cases(n_rays, rng) + adam_cases(adam_config, rng)

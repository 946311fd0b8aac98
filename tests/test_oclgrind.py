"""Every kernel under Oclgrind, forward and backward, at tiny sizes: no
out-of-bounds access, no read of uninitialised memory, no data race, no API
misuse (see tests/oclgrind.py for how they run).

The paths are the models' own: training steps of models ngp and tiny (rays,
stratified sampling or marching through an occupancy grid with its updates,
encodings, networks, field head, compositing, per-image colour transforms
for tiny, loss, Adam) and view renders
(midpoints or marching, early ray termination), so every build-time
specialisation they use is built, in float32 and float64. Layer widths,
sample and ray counts are kernel arguments, not build defines, except the
fused network's layer sizes (kept as in the model) and the hash grid's level
lists (smaller grids, dense and hashed levels both). The specialisations the
models offer but do not use by default (softplus and relu densities, Huber
loss, atomic hash-grid adds, full compositing gradients, the frequency
encoding's input gradient) and the benchmark's kernels run on their own.

Skipped where Oclgrind is not installed (``pip install 'clnerf[oclgrind]'``),
unless PYOPENCL_CTX asks for it (``bash tools/test.sh --device oclgrind -k
oclgrind``), where its absence is a failure.
"""

import os

import numpy as np
import pytest
from mutation import mutated_source
from oclgrind import SUPPRESSED, GrindRuntime, kernel_names

from clnerf.data.dataset import Split
from clnerf.errors import DeviceError
from clnerf.models.renderer import SceneBounds, render_image
from clnerf.run.loop import UNBOUNDED_FAR
from clnerf.run.step import TrainConfig, Trainer, view_renderer
from clnerf.runtime import kernel_dir, select_device

BOUNDS = SceneBounds((-1.0, -1.0, -1.0, 1.0, 1.0, 1.0), 0.5, 6.0)
# The same box as the foreground of an unbounded scene (-DSCENE_CONTRACTION:
# contracted stratified samples and march), its rays running UNBOUNDED_FAR
# box diagonals on as training's do.
CONTRACTED = SceneBounds(BOUNDS.aabb, BOUNDS.near, UNBOUNDED_FAR * 2 * 3 ** 0.5,
                         contraction=True)
# The models at tiny sizes: only what kernel arguments carry is smaller, plus
# the hash grid's levels (4 levels, two dense, two hashed) and the occupancy
# grid (8^3 cells, one coarse block).
MODELS = {
    "ngp": dict(batch_rays=16, grid_resolution=8, grid_update_every=1, target_samples=0,
                march_steps_per_diagonal=32,
                model_config=dict(n_levels=4, log2_table_size=10, min_resolution=4,
                                  max_resolution=32)),
    # with per-image colour transforms (appearance), trained and rendered with their mean
    "tiny": dict(batch_rays=4, n_samples=8, appearance="on",
                 model_config=dict(width=16, skip=2)),
}
# Only the sampler is built otherwise for a contracted scene, so there ngp's
# networks are narrower and its batch smaller (the fused networks take most
# of the simulator's time; at the model's widths they run in the bounded case).
CONTRACTED_MODELS = {
    "ngp": dict(MODELS["ngp"], batch_rays=4,
                model_config=dict(MODELS["ngp"]["model_config"], density_width=16,
                                  colour_width=16)),
    "tiny": MODELS["tiny"],
}


LAUNCHED: set[str] = set()  # kernels the tests of this module ran under Oclgrind


@pytest.fixture
def grind(tmp_path):
    """A fresh Oclgrind context per test: its reports (and its cap on them)
    are the test's own."""
    try:
        select_device("oclgrind")
    except DeviceError as exc:
        if "oclgrind" in os.environ.get("PYOPENCL_CTX", "").lower():
            pytest.fail(str(exc))
        pytest.skip(str(exc))
    runtime = GrindRuntime(tmp_path / "oclgrind.log")
    yield runtime
    LAUNCHED.update(runtime.launched)


def assert_no_reports(grind):
    reports = grind.reports()
    assert not reports, f"{len(reports)} Oclgrind report(s), the first:\n\n" + "\n\n".join(
        reports[:3])


def tiny_views(dtype, n_views=2, size=8):
    """Random images of a size x size camera looking at the box from +z."""
    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4, dtype=np.float32), (n_views, 1, 1))
    poses[:, 2, 3] = 3.0
    poses[1:, 0, 3] = 0.3
    intrinsics = np.tile(np.array([size, size, size / 2, size / 2], np.float32), (n_views, 1))
    return Split(rng.random((n_views, size, size, 3), dtype=np.float32), None, poses,
                 intrinsics, [f"view_{k}" for k in range(n_views)])


def test_oclgrind_reports_a_read_past_the_end(grind):
    """The harness can fail: a loss kernel whose guard lets the last
    work-item read (and write) one element past its buffers is reported."""
    from clnerf.stages.loss import ColourLoss

    broken = mutated_source("loss.cl", "if (i < n) {", "if (i <= n) {")
    loss = ColourLoss(grind, np.float32, source=broken)
    pred = grind.to_device(np.full((5, 3), 0.5, np.float32))
    target = grind.to_device(np.zeros((5, 3), np.float32))
    loss.forward(pred, target)
    reports = grind.reports()
    assert any(r.startswith("Invalid read") and "loss_partial" in r for r in reports), reports


def test_oclgrind_silenced_by_an_earlier_context_is_a_failure(grind, tmp_path, monkeypatch):
    """Oclgrind's cap on reports holds for the whole process: once any
    context of it has said it suppresses further errors, this one's reports
    say that nothing is being checked (they would otherwise be empty)."""
    earlier = tmp_path / "earlier.log"
    earlier.write_text(f"Oclgrind: 1000 errors generated - {SUPPRESSED}\n")
    monkeypatch.setattr(GrindRuntime, "logs", [earlier, grind.log])
    reports = grind.reports()
    assert len(reports) == 1 and "stopped reporting" in reports[0], reports


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("scene", ["bounded", "contracted"])
@pytest.mark.parametrize("model", sorted(MODELS))
def test_oclgrind_training_steps_and_renders(grind, model, scene, dtype):
    contracted = scene == "contracted"
    config = TrainConfig.for_model(model, dtype=dtype,
                                   **(CONTRACTED_MODELS if contracted else MODELS)[model])
    bounds = CONTRACTED if contracted else BOUNDS
    trainer = Trainer(grind, tiny_views(dtype), bounds, (1.0, 1.0, 1.0), config)
    assert trainer.renderer.sampler.contraction == bounds.contraction
    if trainer.grid is not None:
        # one warm-up update: the first step's refreshes every cell, the second's a random share
        trainer.grid.warmup_updates = 1
    trainer.step()
    trainer.step()
    assert np.isfinite(trainer.last_loss()).all()
    assert_no_reports(grind)
    transforms = None if trainer.transforms is None else trainer.transforms.get()
    renderer = view_renderer(grind, trainer.field, bounds, config, trainer.grid, transforms)
    intrinsics = (4.0, 4.0, 2.0, 2.0)
    image = render_image(renderer, tiny_views(dtype).poses[0], intrinsics, 4, 4, (1.0, 1.0, 1.0))
    assert np.isfinite(image["color"]).all()
    assert_no_reports(grind)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_oclgrind_stage_variants(grind, dtype):
    """What the models offer beyond their defaults, forward and backward."""
    from clnerf.stages.blocked import BLOCK, n_blocks
    from clnerf.stages.composite import Composite, distortion_defines
    from clnerf.stages.encoding_frequency import FrequencyEncoding
    from clnerf.stages.encoding_hash import HashEncoding, HashEncodingConfig
    from clnerf.stages.field_head import FieldHead
    from clnerf.stages.loss import ColourLoss
    from clnerf.stages.rays import Rays

    rng = np.random.default_rng(1)
    n = 20  # samples: one full block and a partial one
    nb = n_blocks(n)
    dev = grind.to_device

    def blocked(features):
        return dev(rng.uniform(-1, 1, (nb, features, BLOCK)).astype(dtype))

    for density in ("softplus", "relu"):
        head = FieldHead(grind, dtype, density)
        raw = blocked(4)
        head.forward(raw, n)
        head.backward(raw, dev(rng.random(n).astype(dtype)), dev(rng.random((n, 3)).astype(dtype)))
    ColourLoss(grind, dtype, "huber", delta=0.1).forward(
        dev(rng.random((7, 3)).astype(dtype)), dev(rng.random((7, 3)).astype(dtype)))
    hashed = HashEncoding(grind, dtype, HashEncodingConfig(4, 2, 10, 4, 32), accumulate="atomic")
    x = blocked(3)
    table = hashed.init_table(0)
    hashed.backward(x, hashed.forward(x, table, n), n)
    frequency = FrequencyEncoding(grind, dtype, 4, include_input=True)
    y = frequency.forward(x, n)
    frequency.backward(x, dev(rng.random(y.shape).astype(dtype)), n)
    counts = np.array([0, 1, 4, 15], np.int32)
    packed = np.stack([np.cumsum(counts) - counts, counts], 1).astype(np.int32)
    s = int(counts.sum())
    t = np.sort(rng.uniform(0.5, 2.5, 2 * s)).reshape(s, 2).astype(dtype)  # ordered along rays
    args = (dev(rng.uniform(0, 5, s).astype(dtype)), dev(rng.random((s, 3)).astype(dtype)),
            dev(t[:, 0].copy()), dev(t[:, 1].copy()), dev(packed),
            dev(np.ones(3, dtype)))
    grads = [dev(rng.random(shape).astype(dtype)) for shape in ((4, 3), 4, 4)]
    # opacity and depth gradients too; then the distortion loss's backward
    for composite in (Composite(grind, dtype),
                      Composite(grind, dtype, **distortion_defines(0.1, 0.5, 3.0, True))):
        composite.forward(*args)
        composite.backward(*args, *grads, need_dbackground=True)
    # training colours on random backgrounds (images with alpha): 3 rays of a 2x3 image
    Rays(grind, dtype).gather_rgb_on_random_background(
        dev(rng.random((1, 2, 3, 3)).astype(dtype)), dev(rng.random((1, 2, 3)).astype(dtype)),
        dev(np.ones(3, dtype)), dev(np.zeros(3, np.int32)), dev(np.array([0, 3, 5], np.int32)),
        seed=0, step=0)
    assert_no_reports(grind)


def test_oclgrind_benchmark_kernels(grind):
    """The device ceilings at every vector width, and the analytic density
    fields through every sampler (clnerf bench's own kernels)."""
    from clnerf.bench import ceilings
    from clnerf.bench.quadrature import fields, work_precision

    for width in (1, 2, 4, 8, 16):
        peak = grind.kernel(ceilings.KERNEL_FILE, "peak_multiply_add", "float",
                            {"VEC_WIDTH": width})
        copy = grind.kernel(ceilings.KERNEL_FILE, "copy_vectors", "float", {"VEC_WIDTH": width})
        out = grind.empty(16 * width, np.float32)
        grind.launch(peak, 16, 16, np.int32(1), np.float32(0.5), np.float32(0.25), out)
        src = grind.to_device(np.arange(16 * width, dtype=np.float32))
        grind.launch(copy, 16, 16, np.int32(15), src, out)
    work_precision(grind, np.float32, fields((1.0,), (10.0,)),
                   ["midpoint", "stratified", "occupancy"], (4,), 4, 0, 1)
    assert_no_reports(grind)


def test_oclgrind_ran_every_kernel(grind):
    """The tests above launched every kernel of kernels/ (run them with it)."""
    missing = kernel_names(kernel_dir()) - LAUNCHED
    assert not missing, f"never run under Oclgrind: {sorted(missing)}"

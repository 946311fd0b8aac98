"""The benchmark tool: its exact references and torch twins, then one
``clnerf bench --quick`` run whose report is checked for content."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_occupancy import (
    BOX,
    clustered_occupancy,
    device_march,
    grid_with,
    random_rays,
)

from clnerf.bench import quadrature
from clnerf.bench.cases import RELU_MARGIN, away_from_kink, composite_dense
from clnerf.bench.curves import held_out_psnr
from clnerf.bench.profiling import ProfiledRuntime, time_device
from clnerf.bench.cli import add_arguments, config_from
from clnerf.bench.report import step_markdown, write_json
from clnerf.bench.torch_models import (
    TorchBackend,
    TorchNGP,
    TorchOccupancyGrid,
    TorchTiny,
    march,
)
from clnerf.cli import main
from clnerf.data import load_dataset
from clnerf.models.ngp import NGPConfig, NGPField
from clnerf.models.tiny import TinyConfig, TinyField
from clnerf.oracle import reference
from clnerf.run.step import TrainConfig
from clnerf.stages.blocked import to_blocked
from clnerf.stages.sampling import Sampler

ROOT = Path(__file__).resolve().parent.parent
STAGES = {("rays", "forward"), ("sampling", "forward"), ("encoding_frequency", "forward"),
          ("encoding_frequency", "backward"), ("mlp64", "forward"), ("mlp64", "backward"),
          ("mlp256", "forward"), ("mlp256", "backward"),
          ("fused_mlp64", "forward"), ("fused_mlp64", "backward"), ("field_head", "forward"),
          ("field_head", "backward"), ("composite", "forward"), ("composite", "backward"),
          ("loss", "forward+backward"), ("adam", "step"), ("encoding_hash", "forward"),
          ("encoding_hash", "backward"), ("encoding_sh", "forward")}
# float32 against float64, normwise. The kernels' own rounding (arithmetic
# error, same rounded inputs) is a few ulps, except in the hash grid, whose
# float32 position-to-cell map resolves a cell fraction at the finest level
# (2048 cells) only to ~2048 ulp(1) = 2.4e-4. With exact inputs (error) the
# frequency encoding adds its phase error 2^(L-1) ulp(x) (L = 10: ~3e-5).
ARITHMETIC_ERROR = {"encoding_hash": 1e-3}
# -cl-fast-relaxed-math lets a driver compute exp and divisions at reduced
# accuracy. Intel's CPU runtime does in the field head (trunc_exp density,
# sigmoid colour): 8.8e-5 measured there, PoCL POCL_FIELD_HEAD_FAST.
FAST_MATH_ARITHMETIC_ERROR = {"field_head": 2e-4}
ERROR = 1e-3
DEFAULT_ARITHMETIC_ERROR = 1e-5
# -- exact references ---------------------------------------------------------------


def test_integration_matrix_is_exact_for_polynomials():
    nodes, weights, integration = quadrature.gauss_legendre_rule(8)
    p = np.polynomial.Polynomial([0.3, -1.0, 2.0, 0.5, -0.7, 1.1, 0.2, -0.4])  # degree 7
    assert np.allclose(integration @ p(nodes), p.integ()(nodes) - p.integ()(0), atol=1e-14)
    assert math.isclose(weights @ p(nodes), p.integ()(1) - p.integ()(0), abs_tol=1e-14)


def test_gauss_legendre_colour_matches_a_closed_form():
    """One blob of constant colour: C = c (1 - T) + T b with the optical
    depth T = exp(-tau) from erf."""
    centre, std, peak, colour = (0.1, 0.0, 0.2), 0.2, 5.0, np.array([0.3, 0.6, 0.9])
    blob = quadrature.GaussianBlobs(blobs=((centre, std, peak, tuple(colour)),))
    rays = quadrature.crossing_rays(16)
    exact = []
    for o, d, t0, t1 in zip(rays.origins, rays.directions, rays.t_near, rays.t_far):
        t_closest = (np.array(centre) - o) @ d
        miss2 = np.sum((o + t_closest * d - centre) ** 2)
        scale = std * math.sqrt(2)
        tau = (peak * math.exp(-miss2 / (2 * std**2)) * std * math.sqrt(math.pi / 2)
               * (math.erf((t1 - t_closest) / scale) - math.erf((t0 - t_closest) / scale)))
        exact.append(colour * (1 - math.exp(-tau)) + math.exp(-tau) * quadrature.BACKGROUND)
    assert np.abs(blob.exact_colour(rays) - np.array(exact)).max() < 1e-13


@pytest.mark.parametrize("field", [quadrature.GaussianBlobs(), quadrature.GaussianSlab(1e4)],
                         ids=lambda f: f"{f.name}-{f.stiffness:g}")
def test_gauss_legendre_colour_has_converged(field):
    rays = quadrature.crossing_rays(16)
    fine = quadrature.gauss_legendre_colour(field.sigma_rgb, rays, quadrature.BACKGROUND,
                                            panels=2 * quadrature.GL_PANELS)
    assert np.abs(field.exact_colour(rays) - fine).max() < 1e-12


def test_sphere_closed_form_matches_fine_compositing():
    """Fine midpoint compositing converges to the closed form at first order
    (the step): 2e5 samples per ray leave ~1e-5."""
    field = quadrature.SphereStep(10)
    rays = quadrature.crossing_rays(16)
    n = 200_000
    dt = ((rays.t_far - rays.t_near) / n)[:, None]
    x = quadrature.points_on(rays, rays.t_near[:, None] + dt * (np.arange(n) + 0.5))
    inside = ((x - np.array(field.centre)) ** 2).sum(-1) < field.radius**2
    depth = np.where(inside, quadrature.sigma_for(field.stiffness), 0.0) * dt
    weights = np.exp(-(np.cumsum(depth, 1) - depth)) * -np.expm1(-depth)
    colour = ((weights[..., None] * field.wave.colour(x)).sum(1)
              + np.exp(-depth.sum(1))[:, None] * quadrature.BACKGROUND)
    assert np.abs(field.exact_colour(rays) - colour).max() < 5e-5


def test_observed_order_fits_the_slope_above_the_floor():
    points = [{"samples_per_ray": n, "mean_samples": n, "error": 3.0 * n**-2.0}
              for n in (4, 8, 16, 32)]
    points += [{"samples_per_ray": 1 << k, "mean_samples": 1 << k, "error": 1e-7}
               for k in (6, 7)]  # at the float32 floor
    order, fit = quadrature.observed_order(points, np.float32)
    assert abs(order - 2.0) < 1e-9 and fit == [4, 32]
    assert quadrature.observed_order(points[-3:], np.float32) == (None, None)


# -- torch twins and timing -----------------------------------------------------------


def test_composite_dense_matches_the_reference(rng):
    rays, n = 5, 7
    sigma = torch.tensor(rng.exponential(2.0, rays * n))
    rgb = torch.tensor(rng.random((rays * n, 3)))
    t_start = torch.tensor(np.sort(rng.uniform(2, 6, (rays, n)), 1).reshape(-1))
    t_end = t_start + torch.tensor(rng.uniform(0, 0.3, rays * n))
    bg = torch.tensor(rng.random(3))
    packed = torch.tensor([[r * n, n] for r in range(rays)])
    expected = reference.composite(sigma, rgb, t_start, t_end, packed, bg)
    got = composite_dense(sigma.reshape(rays, n), rgb.reshape(rays, n, 3),
                          t_start.reshape(rays, n), t_end.reshape(rays, n), bg)
    for a, b in zip(got, expected):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-14)


def test_torch_tiny_is_the_same_model(rt, rng):
    """The torch twin with the OpenCL model's parameters gives its outputs."""
    config = TinyConfig(pos_freqs=4, width=32, depth=3, skip=2)
    field = TinyField(rt, np.float64, config, seed=3)
    twin = TorchTiny(config).double()
    params = [p.get() for p, _ in field.parameters()]
    with torch.no_grad():
        for layer, weight, bias in zip(twin.layers, params[::2], params[1::2]):
            layer.weight.copy_(torch.from_numpy(weight))
            layer.bias.copy_(torch.from_numpy(bias))
    n = 50
    x = rng.uniform(-1, 1, (n, 3))
    sigma, rgb = field.forward(rt.to_device(to_blocked(x)), rt.to_device(to_blocked(x)), n)
    twin_sigma, twin_rgb = twin(torch.from_numpy(x))
    assert np.allclose(sigma.get(), twin_sigma.detach().numpy(), rtol=1e-10)
    assert np.allclose(rgb.get(), twin_rgb.detach().numpy(), rtol=1e-10)


# two dense and two hashed levels, small networks
SMALL_NGP = NGPConfig(n_levels=4, log2_table_size=12, min_resolution=4, max_resolution=64,
                      density_width=16, geo_features=8, colour_width=16)


def test_torch_ngp_is_the_same_model(rt, rng):
    """The torch twin with the OpenCL model's parameters gives its outputs
    and, from the same output gradients, its parameter gradients."""
    field = NGPField(rt, np.float64, SMALL_NGP, seed=3)
    twin = TorchNGP(SMALL_NGP).double()
    assert twin.encoding.n_dense == 2
    table, *layers = [torch.from_numpy(p.get()) for p, _ in field.parameters()]
    twin.encoding.load_table(table)
    twin_layers = [*twin.density_net.parameters(), *twin.colour_net.parameters()]
    with torch.no_grad():
        for param, value in zip(twin_layers, layers, strict=True):
            param.copy_(value)
    n = 300
    x = rng.uniform(-1.1, 1.1, (n, 3))  # some outside the cube: clamped to its surface
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sigma, rgb = field.forward(rt.to_device(to_blocked(x)), rt.to_device(to_blocked(d)), n)
    twin_sigma, twin_rgb = twin(torch.from_numpy(x), torch.from_numpy(d))
    assert np.allclose(sigma.get(), twin_sigma.detach().numpy(), rtol=1e-10, atol=0)
    assert np.allclose(rgb.get(), twin_rgb.detach().numpy(), rtol=1e-10, atol=0)
    assert torch.equal(twin.density(torch.from_numpy(x)), twin_sigma)
    empty_sigma, empty_rgb = twin(torch.from_numpy(x[:0]), torch.from_numpy(d[:0]))  # no samples
    assert empty_sigma.shape == (0,) and empty_rgb.shape == (0, 3)
    dsigma, drgb = rng.standard_normal(n), rng.standard_normal((n, 3))
    field.backward(rt.to_device(dsigma), rt.to_device(drgb), n)
    torch.autograd.backward([twin_sigma, twin_rgb], [torch.from_numpy(dsigma),
                                                     torch.from_numpy(drgb)])
    grads = [twin.encoding.flat_table(twin.encoding.dense.grad, twin.encoding.hashed.grad)]
    for (_, grad), twin_grad in zip(field.parameters(), grads + [p.grad for p in twin_layers],
                                    strict=True):
        assert np.allclose(grad.get(), twin_grad.numpy(), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("twin_cls,field_cls,config", [
    (TorchTiny, TinyField, TinyConfig(pos_freqs=4, width=32, depth=3, skip=2)),
    (TorchNGP, NGPField, SMALL_NGP)], ids=["tiny", "ngp"])
def test_torch_twins_start_from_the_kernels_parameters(rt, twin_cls, field_cls, config):
    field = field_cls(rt, np.float32, config, seed=5)
    twin = twin_cls(config, seed=5)
    params = [torch.from_numpy(p.get()) for p, _ in field.parameters()]
    if twin_cls is TorchNGP:
        table, *params = params
        assert torch.equal(twin.encoding.flat_table(twin.encoding.dense, twin.encoding.hashed),
                           table)
        twin = torch.nn.ModuleList([twin.density_net, twin.colour_net])
    for twin_param, param in zip(twin.parameters(), params, strict=True):
        assert torch.equal(twin_param, param)


def test_torch_march_keeps_the_kernels_samples(rt, rng):
    """march through the same occupied cells keeps Sampler.march's samples."""
    resolution, step = 36, 0.02
    occupied = clustered_occupancy(rng, resolution)
    origins, directions = random_rays(rng, 200, np.float64)
    (t_near, t_far), (_, t_starts, t_ends, ray_indices) = device_march(
        rt, Sampler(rt, np.float64), origins, directions,
        grid_with(rt, np.float64, occupied, resolution), step, jitter=False)
    grid = TorchOccupancyGrid(BOX, resolution, step, torch.Generator())
    grid.occupied = torch.from_numpy(occupied)
    ray, t_mid = march(*map(torch.from_numpy, (origins, directions, t_near, t_far)), grid,
                       jitter=False)
    assert len(ray) > 1000 and torch.equal(ray, torch.from_numpy(ray_indices).long())
    assert np.allclose(t_mid.numpy(), (t_starts + t_ends) / 2, rtol=1e-14)


def test_torch_ngp_training_learns():
    """Steps of the ngp recipe (grid updates, marching, adapted batch)
    raise the held-out PSNR and leave empty space out."""
    scene = load_dataset(None, 4, progress=False)
    config = TrainConfig.for_model("ngp", model_config=dataclasses.asdict(SMALL_NGP),
                                   batch_rays=256, grid_resolution=24, grid_update_every=8,
                                   target_samples=1 << 15, decay_steps=80)
    backend = TorchBackend(TorchNGP, scene, config, SMALL_NGP)
    before = held_out_psnr(backend, scene.test, 1)
    for _ in range(80):
        backend.step()
    assert backend.grid.updates == 10 and backend.grid.occupied.float().mean() < 0.5
    assert backend.batch_rays > config.batch_rays  # fewer samples per ray: more rays
    assert held_out_psnr(backend, scene.test, 1) > before + 3


def test_profiled_runtime_adds_build_options_and_records_events():
    rt = ProfiledRuntime(build_options=("-cl-fast-relaxed-math",))
    source = ("__kernel void flag(__global int *out) {\n#ifdef __FAST_RELAXED_MATH__\n"
              "out[0] = 1;\n#else\nout[0] = 0;\n#endif\n}\n")
    kernel = rt.kernel("flag.cl", "flag", source=source)
    out = rt.zeros(1, np.int32)
    with rt.recording() as events:
        rt.launch(kernel, 1, 1, out)
    assert len(events) == 1 and out.get()[0] == 1
    device, wall = time_device(rt, lambda: rt.launch(kernel, 1, 1, out), warmup=1, repeats=3)
    assert 0 < device.min_s <= device.median_s and wall.repeats == 3


def test_json_report_is_strict(tmp_path):
    write_json({"kernels": [{"error": float("nan"), "median_s": 1e-3}], "inf": float("inf")},
               tmp_path / "r.json")
    assert json.loads((tmp_path / "r.json").read_text()) == {
        "kernels": [{"error": None, "median_s": 1e-3}], "inf": None}


def test_bad_sections_are_a_usage_error(capsys):
    assert main(["bench", "--quick", "--sections", "kernels,speed"]) == 2
    assert "unknown speed" in capsys.readouterr().err


# -- one quick run ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """``tools/bench.py --quick`` once: (report, Markdown text, output folder, stdout)."""
    out = tmp_path_factory.mktemp("bench")
    done = subprocess.run([sys.executable, str(ROOT / "tools" / "bench.py"), "--quick", "--quiet",
                           "--json", str(out / "bench.json"), "--markdown", str(out / "bench.md")],
                          capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    report = json.loads((out / "bench.json").read_text())
    return report, (out / "bench.md").read_text(), out, done.stdout


def finite_positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def test_report_describes_the_device(quick):
    report = quick[0]
    device = report["device"]
    for key in ("name", "platform", "driver_version", "compute_units",
                "preferred_vector_width_float", "preferred_vector_width_double", "fp64"):
        assert key in device, key
    ceilings = report["ceilings"]
    assert finite_positive(ceilings["peak_gflops"]["float32"])
    assert finite_positive(ceilings["copy_gbps"])
    assert report["mode"] == "quick" and report["schema"] == "clnerf-bench/1"


def test_every_stage_is_timed_and_checked(quick):
    kernels = quick[0]["kernels"]
    assert {(k["stage"], k["direction"]) for k in kernels} == STAGES
    for k in kernels:
        name = f"{k['stage']} {k['direction']} {k['dtype']} {k['build_options']}"
        assert finite_positive(k["median_s"]) and finite_positive(k["min_s"]), name
        assert k["min_s"] <= k["median_s"], name
        assert finite_positive(k.get("gflops", k.get("gbps"))), name
        assert ("gflops" in k) == ("mlp" in k["stage"]), name
        assert finite_positive(k["fraction_of_peak"]), name
        assert finite_positive(k["torch_median_s"]) and finite_positive(k["torch_ratio"]), name
        assert math.isclose(k["torch_ratio"], k["torch_median_s"] / k["median_s"]), name
        assert 0 <= k["error"] < ERROR, name
        bounds = {**ARITHMETIC_ERROR, **(FAST_MATH_ARITHMETIC_ERROR if k["build_options"] else {})}
        assert k["arithmetic_error"] < bounds.get(k["stage"], DEFAULT_ARITHMETIC_ERROR), name
    assert {k["build_options"] for k in kernels} == {"", "-cl-fast-relaxed-math"}


def test_work_precision_errors_fall_with_samples(quick):
    entries = quick[0]["work_precision"]
    fields = {(e["field"], e["stiffness"]) for e in entries}
    assert {name for name, _ in fields} == {"gaussian_blobs", "gaussian_slab", "sphere_step"}
    assert {s for name, s in fields if name == "gaussian_slab"} == {1, 100, 1e4}
    assert {"midpoint", "stratified"} <= {e["sampler"] for e in entries}
    for e in entries:
        points = e["points"]
        assert [p["samples_per_ray"] for p in points] == sorted(p["samples_per_ray"]
                                                               for p in points)
        assert all(finite_positive(p["seconds"]) and finite_positive(p["error"])
                   for p in points)
        assert points[-1]["error"] < points[0]["error"] / 20, (e["field"], e["sampler"])
    smooth = next(e for e in entries if e["field"] == "gaussian_blobs"
                  and e["sampler"] == "midpoint")
    assert 1.7 < smooth["order"] < 2.3  # the midpoint rule is second order
    step = next(e for e in entries if e["field"] == "sphere_step" and e["sampler"] == "midpoint")
    assert 0.7 < step["order"] < 1.7  # a step costs an order


def test_training_curves_of_both_backends(quick):
    training = quick[0]["training"]
    assert {(t["model"], t["backend"]) for t in training} >= {("tiny", "opencl"),
                                                                ("tiny", "torch")}
    for t in training:
        curve = t["curve"]
        seconds = [p["seconds"] for p in curve]
        assert seconds[0] == 0 and seconds == sorted(seconds) and len(curve) >= 3
        assert all(math.isfinite(p["psnr"]) for p in curve)
        assert curve[-1]["psnr"] > curve[0]["psnr"] + 2, t["backend"]
        assert finite_positive(t["samples_per_s"])


def test_training_step_broken_down_by_stage(quick):
    """Every model's step: stages that add up to its kernel time, which with
    the host wait makes its wall time; rates where a stage has a work model."""
    report, text = quick[0], quick[1]
    entries = {e["model"]: e for e in report["step"]}
    assert set(entries) == {"tiny", "ngp"}
    for model, e in entries.items():
        stages = {s["stage"]: s for s in e["stages"]}
        assert {"mlp", "composite", "adam", "loss", "rays"} <= set(stages), model
        assert math.isclose(sum(s["ms"] for s in e["stages"]), e["kernel_ms"], rel_tol=1e-9)
        assert all(math.isclose(sum(s["kernels"].values()), s["ms"], rel_tol=1e-9)
                   for s in e["stages"]), model
        assert math.isclose(e["kernel_ms"] + e["idle_ms"], e["wall_ms"], rel_tol=1e-9)
        assert 0 < e["kernel_ms"] <= e["wall_ms"] * 1.001, model  # profiling clock rounding
        assert all(0 < s["share"] <= 1 and s["launches"] > 0 for s in e["stages"]), model
        assert [s["ms"] for s in e["stages"]] == sorted((s["ms"] for s in e["stages"]),
                                                        reverse=True)
        assert "?" not in stages, "a kernel whose file is unknown"
        assert stages["mlp"]["metric"] == "gflops" and finite_positive(stages["mlp"]["rate"])
        assert 0 < stages["mlp"]["fraction_of_ceiling"] < 1.5, model
        assert finite_positive(e["samples_per_s"]) and e["samples_per_step"] > 0
        assert e["samples_per_step"] <= e["slots_per_step"], model  # samples, not padding
        assert f"### One training step of {model}" in text
        largest = max((ms, name) for s in e["stages"] for name, ms in s["kernels"].items())
        assert f"Largest kernels (ms per step): {largest[1]} {largest[0]:.3g}" in text
    assert entries["ngp"]["stages"][0]["stage"] in {"mlp", "encoding_hash"}
    hashed = {s["stage"]: s for s in entries["ngp"]["stages"]}["encoding_hash"]
    assert hashed["metric"] == "gbps" and finite_positive(hashed["rate"])
    assert "encoding_frequency" in {s["stage"] for s in entries["tiny"]["stages"]}


def test_step_line_names_the_cut_steps():
    """marched_per_step is a mean over all recorded steps: the line gives the
    cut steps and what each of them marched."""
    entry = {"model": "ngp", "dataset": "lego", "height": 100, "width": 100,
             "dtype": "float32", "steps": 50, "warmup_steps": 300, "rays_per_step": 2240,
             "samples_per_step": 60000.0, "marched_per_step": 2400.0, "cut_steps": 2,
             "samples_per_s": 1.2e6, "wall_ms": 50.0, "kernel_ms": 48.0, "idle_ms": 2.0,
             "stages": [{"stage": "mlp", "ms": 48.0, "share": 0.96, "launches": 14.0,
                         "kernels": {"mlp_forward": 20.0, "mlp_backward": 28.0}}]}
    line = step_markdown(entry)[2]
    assert ("60000 network samples (2 of the 50 steps cut behind their opaque fronts, "
            "from 60000 marched samples each), 50.0 ms wall") in line
    assert "cut" not in step_markdown({**entry, "cut_steps": 0, "marched_per_step": 0.0})[2]
    padded = step_markdown({**entry, "slots_per_step": 67200.0})[2]
    assert "60000 network samples in 67200 slots (2 of the 50 steps cut" in padded
    rounds = step_markdown({**entry, "evaluated_per_step": 1500.0})[2]
    assert "from 60000 marched samples each, the density of 37500 of them evaluated)" in rounds


@pytest.mark.parametrize("flags, warmup", [([], 300), (["--quick"], 30),
                                           (["--step-warmup", "1200"], 1200)])
def test_step_warmup_option(flags, warmup):
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert config_from(parser.parse_args(flags)).step.warmup == warmup


NO_TORCH = "import sys; sys.modules['torch'] = None; from clnerf.cli import main; sys.exit(main())"


def test_bench_runs_without_torch(tmp_path):
    """On a plain install (import torch fails): every clnerf figure, and the
    torch columns say that torch is not installed and how to get it."""
    done = subprocess.run([sys.executable, "-c", NO_TORCH, "bench", "--quick", "--quiet",
                           "--sections", "kernels,training", "--train-seconds", "1",
                           "--json", str(tmp_path / "bench.json"),
                           "--markdown", str(tmp_path / "bench.md")],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((tmp_path / "bench.json").read_text())
    assert "torch" not in report["host"]
    assert {(k["stage"], k["direction"]) for k in report["kernels"]} == STAGES
    assert all("torch_ratio" not in k and finite_positive(k["median_s"])
               for k in report["kernels"])
    assert {t["backend"] for t in report["training"]} == {"opencl"}
    assert any("torch is not installed" in note and "pip install" in note
               for note in report["notes"])
    stage_rows = [line for line in (tmp_path / "bench.md").read_text().splitlines()
                  if line.startswith("| rays |")]
    assert stage_rows and all("torch not installed" in row for row in stage_rows)


def test_markdown_plots_and_summary(quick):
    report, text, out, stdout = quick
    for heading in ("### Ceilings", "### Stages", "### Quadrature work-precision",
                    "### Training"):
        assert heading in text
    assert text.count("| mlp256 |") == 4  # forward and backward, two builds each
    for name in ("work_precision_samples.png", "work_precision_seconds.png",
                 "training_psnr.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert report["device"]["name"] in stdout and "ceilings:" in stdout


def test_benchmark_inputs_keep_off_every_relu_kink():
    """Through several layers: a unit whose pre-activation float32 rounds
    across 0 changes its sample's input gradient by about its own size (the
    fused MLP's backward once showed a 4e-2 'error' from that alone)."""
    rng = np.random.default_rng(11)
    layers = [(rng.uniform(-0.3, 0.3, (16, 16)), rng.uniform(-0.3, 0.3, 16)) for _ in range(2)]
    x = away_from_kink(rng.uniform(-1, 1, (5000, 16)), layers, rng)
    h = x
    for weight, bias in layers:
        z = h @ weight.T + bias
        assert np.abs(z).min() >= RELU_MARGIN
        h = np.maximum(z, 0)

"""What a run reports is what its saved model gives.

A run of model ngp (with its occupancy grid) on the built-in scene written
out as a Blender folder: ``clnerf eval`` of the run folder reproduces the
run's final held-out PSNR, ``clnerf render`` of the test poses gives the
pixels of the run's own renders, and a run stopped and resumed ends with the
same arrays, bit for bit, as the same run uninterrupted (with per-image
appearance too, whose run ``clnerf eval`` reproduces as well). ``clnerf eval`` reads
only the split it scores, at whatever resolution the data is stored, and
checkpoints follow the wall clock.
"""

import json
import math
import shutil
import types
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from clnerf.cli import main
from clnerf.data import load_dataset
from clnerf.data.builtin import CAMERA_ANGLE
from clnerf.data.images import block_mean
from clnerf.run import evaluation, loop
from clnerf.run.checkpoint import load_checkpoint
from clnerf.run.evaluation import spread_order
from clnerf.run.loop import Run, RunOptions, read_metrics
from clnerf.run.step import TrainConfig

NGP = ["--model", "ngp", "--downscale", "2", "--quiet"]
STEPS = 40  # grid updates at steps 0, 16 and 32; the batch adapts along the way


def write_blender(folder: Path, split, name: str, factor: int = 1):
    """The views of ``split`` as RGBA PNGs (area-downscaled by ``factor``) and
    a transforms_<name>.json beside them."""
    (folder / name).mkdir(parents=True, exist_ok=True)
    frames = []
    for k in range(split.num_views):
        rgba = np.concatenate([split.images[k], split.alpha[k][..., None]], axis=2)
        pixels = block_mean(rgba, factor)
        iio.imwrite(folder / name / f"r_{k}.png", (pixels * 255 + 0.5).astype(np.uint8))
        frames.append({"file_path": f"./{name}/r_{k}",
                       "transform_matrix": split.poses[k].tolist()})
    (folder / f"transforms_{name}.json").write_text(
        json.dumps({"camera_angle_x": CAMERA_ANGLE, "frames": frames}))


@pytest.fixture(scope="module")
def blender_scene(tmp_path_factory) -> Path:
    """The built-in scene as a Blender / NeRF-synthetic folder (100x100)."""
    folder = tmp_path_factory.mktemp("scene")
    scene = load_dataset(None, progress=False)
    write_blender(folder, scene.train, "train")
    write_blender(folder, scene.test, "test")
    return folder


@pytest.fixture(scope="module")
def ngp_run(blender_scene, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ngp_run")
    assert main(["train", str(blender_scene), "--out", str(out), "--steps", str(STEPS),
                 *NGP]) == 0
    return out


def final_eval(run: Path) -> dict:
    return [row for row in read_metrics(run / "metrics.jsonl") if row["kind"] == "eval"][-1]


def evaluated(capsys, *argv) -> tuple[dict, str]:
    assert main(["eval", *map(str, argv)]) == 0
    captured = capsys.readouterr()
    return json.loads(captured.out.splitlines()[-1]), captured.err


def test_eval_of_a_run_gives_its_final_psnr(ngp_run, blender_scene, capsys):
    result, err = evaluated(capsys, ngp_run)
    logged = final_eval(ngp_run)
    assert (result["n_views"], logged["n_views"]) == (13, 13)
    assert result["psnr"] == pytest.approx(logged["psnr"], abs=1e-4)
    assert result["views"] == logged["views"]
    assert result["data"] == str(blender_scene.resolve())
    assert "the data it was trained on" in err and str(blender_scene.resolve()) in err


def test_render_gives_the_pixels_of_the_runs_renders(ngp_run, blender_scene, tmp_path, capsys):
    assert main(["render", str(ngp_run), "--poses", str(blender_scene / "transforms_test.json"),
                 "--out", str(tmp_path), "--quiet"]) == 0
    capsys.readouterr()
    renders = sorted((ngp_run / "renders").glob("*.png"))
    assert len(renders) == 13
    for k, side_by_side in enumerate(renders):
        run_view = iio.imread(side_by_side)[:, :50]
        np.testing.assert_array_equal(iio.imread(tmp_path / f"{k:04d}.png"), run_view)


def only_the_test_split(scene: Path, folder: Path, factor: int) -> Path:
    """A folder holding the test split of ``scene`` only: its own files, or
    downscaled by ``factor`` (composited onto white, RGB)."""
    shutil.copy(scene / "transforms_test.json", folder)
    if factor == 1:
        shutil.copytree(scene / "test", folder / "test")
        return folder
    data = load_dataset(scene, factor, splits=("test",), progress=False)
    (folder / "test").mkdir()
    for k, image in enumerate(data.test.images):
        iio.imwrite(folder / "test" / f"r_{k}.png", (image * 255 + 0.5).astype(np.uint8))
    return folder


@pytest.mark.parametrize("factor", [1, 2], ids=["full size", "at the model's size"])
def test_eval_on_a_test_split_alone_at_any_resolution(ngp_run, blender_scene, tmp_path, capsys,
                                                      factor):
    folder = only_the_test_split(blender_scene, tmp_path, factor)
    result, _ = evaluated(capsys, ngp_run, folder, "--quiet")
    assert (result["n_views"], result["split_rule"]) == (13, "own test split")
    # at the model's size the stored images are the area average rounded to
    # 8 bits, which moves the PSNR by far less than 0.05 dB
    tolerance = 1e-4 if factor == 1 else 0.05
    assert result["psnr"] == pytest.approx(final_eval(ngp_run)["psnr"], abs=tolerance)


def test_eval_reads_only_the_split_it_scores(ngp_run, blender_scene, tmp_path, capsys):
    copy = tmp_path / "scene"
    shutil.copytree(blender_scene, copy)
    shutil.rmtree(copy / "train")  # the training images are gone; their list is not
    result, _ = evaluated(capsys, ngp_run, copy, "--quiet")
    assert result["n_views"] == 13
    assert main(["eval", str(ngp_run), str(copy), "--split", "train", "--quiet"]) == 2
    assert "r_0" in capsys.readouterr().err


def test_eval_of_every_kth_view(ngp_run, capsys):
    result, _ = evaluated(capsys, ngp_run, "--views", 4, "--quiet")
    assert (result["n_views"], result["of"]) == (math.ceil(13 / 4), 13)
    assert list(result["views"]) == ["./test/r_0", "./test/r_4", "./test/r_8", "./test/r_12"]


def checkpoint_arrays(run: Path) -> dict:
    checkpoint = load_checkpoint(run)
    arrays = {f"param/{k}": a for k, a in enumerate(checkpoint["params"])}
    arrays.update({f"adam_{key}/{k}": a for key in ("m", "v")
                   for k, a in enumerate(checkpoint["adam"][key])})
    arrays.update({f"grid/{key}": np.asarray(a) for key, a in checkpoint["grid"].items()})
    if checkpoint["transforms"] is not None:
        arrays["appearance/transforms"] = checkpoint["transforms"]
    return arrays


@pytest.mark.parametrize("appearance", ["off", "on"])
def test_a_resumed_run_continues_exactly(blender_scene, tmp_path, capsys, appearance):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    common = [str(blender_scene), *NGP, "--appearance", appearance]
    assert main(["train", *common, "--out", str(straight), "--steps", str(STEPS)]) == 0
    assert main(["train", *common, "--out", str(resumed), "--steps", "23"]) == 0
    assert main(["train", "--resume", str(resumed), "--steps", str(STEPS), "--quiet"]) == 0
    capsys.readouterr()
    a, b = checkpoint_arrays(straight), checkpoint_arrays(resumed)
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    run_a, run_b = load_checkpoint(straight)["run"], load_checkpoint(resumed)["run"]
    for key in ("step", "batch_rays", "samples_per_ray"):
        assert run_a[key] == run_b[key], key
    assert final_eval(straight)["views"] == final_eval(resumed)["views"]
    assert ("appearance/transforms" in a) == (appearance == "on")
    if appearance == "on":  # trained away from the identity, and evaluated with their mean
        assert np.abs(a["appearance/transforms"]).max() > 1e-3
        result, _ = evaluated(capsys, straight, "--quiet")
        assert result["psnr"] == pytest.approx(final_eval(straight)["psnr"], abs=1e-4)
        assert result["views"] == final_eval(straight)["views"]


# ------------------------------------------------------- the wall clock


class FakeClock:
    """time.monotonic for clnerf.run.loop and clnerf.run.evaluation: a step
    takes STEP_S and an evaluation EVAL_S of (fake) wall time."""

    STEP_S, EVAL_S = 3.0, 50.0

    def __init__(self):
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now


def test_checkpoints_follow_the_wall_clock(rt, tmp_path, monkeypatch):
    clock = FakeClock()
    for module in (loop, evaluation):
        monkeypatch.setattr(module, "time", types.SimpleNamespace(monotonic=clock.monotonic))
    events = []  # (kind, fake time)
    real_step, real_save = loop.Trainer.step, Run.save
    real_evaluate = loop.evaluate_views

    def step(self, progress=None):
        events.append(("step", clock.now))
        real_step(self, progress)
        clock.now += clock.STEP_S

    def save(self):
        events.append(("save", clock.now))
        real_save(self)

    def evaluate(*args, **kwargs):
        events.append(("eval", clock.now))
        clock.now += clock.EVAL_S
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(loop.Trainer, "step", step)
    monkeypatch.setattr(Run, "save", save)
    monkeypatch.setattr(loop, "evaluate_views", evaluate)
    scene = load_dataset(None, 4, progress=False)
    config = TrainConfig(batch_rays=64, n_samples=8)
    run = Run(rt, scene, config, tmp_path, {"path": None, "downscale": 4,
                                           "background": [1.0, 1.0, 1.0], "split_rule": "x"})
    run.train(RunOptions(steps=40, checkpoint_every_s=30.0, progress=False))
    steps = [t for kind, t in events if kind == "step"]
    saves = [t for kind, t in events if kind == "save"]
    evals = [t for kind, t in events if kind == "eval"]
    assert saves[0] - steps[0] <= 30.0 + FakeClock.STEP_S
    for t in steps:  # no step starts with a checkpoint more than 30 s (+ a step) behind it
        last = max(s for s in saves + [steps[0]] if s <= t)
        assert t - last <= 30.0 + FakeClock.STEP_S, (t, last)
    along_the_way = evals[:-1]
    assert along_the_way and set(along_the_way) <= set(saves)  # saved before evaluating
    assert events[-1][0] == "eval" and events[-2][0] == "save"  # the final one is saved first


# ----------------------------------------------- evaluations along the way


def test_spread_order_is_a_permutation_whose_prefixes_are_spread():
    for n in (1, 2, 3, 13, 100, 200, 257):
        order = spread_order(n)
        assert sorted(order) == list(range(n))
        for k in (1, 2, 4, 8, 16):
            if k <= n:
                chosen = np.sort(order[:k])
                gaps = np.diff(np.append(chosen, chosen[0] + n))  # around the circle
                assert gaps.max() <= math.ceil(n / k) + 1, (n, k, chosen)


def budget_case(eval_seconds: float, seconds_per_sample, size=800, samples_per_ray=50.0):
    test = types.SimpleNamespace(height=size, width=size, num_views=200)
    trainer = types.SimpleNamespace(samples_seen=10**6, samples_per_ray=samples_per_ray)
    return types.SimpleNamespace(dataset=types.SimpleNamespace(test=test), trainer=trainer,
                                 eval_seconds=eval_seconds, seconds_per_sample=seconds_per_sample,
                                 _samples_per_view=size * size * 20.0)


def test_evaluations_along_the_way_stay_within_their_share_of_the_time():
    # before any evaluation: judged from training (1e6 samples in 10 s), so one
    # 800x800 view (32M samples) is ~160 s, over the 2.5 s allowed at 10 s,
    # and a 100x100 view of 40 samples per ray 2 s
    assert Run.views_within_budget(budget_case(0.0, None), 10.0) == 0
    assert Run.views_within_budget(budget_case(0.0, None, 100, 40.0), 10.0) == 1
    # measured: a view costs 12.8 s; at 300 s, 75 s allowed minus 20 spent
    assert Run.views_within_budget(budget_case(20.0, 1e-6), 300.0) == 4
    # never more views than the split has
    assert Run.views_within_budget(budget_case(0.0, 1e-12), 300.0) == 200

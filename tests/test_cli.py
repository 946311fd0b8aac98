"""The command line end to end on the built-in scene (a few steps each)."""

import json
import math
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from clnerf.cli import main
from clnerf.run.checkpoint import load_checkpoint

FAST = ["--model", "tiny", "--batch-rays", "256", "--samples", "16", "--quiet"]


def run_cli(capsys, *argv) -> dict:
    code = main([str(a) for a in argv])
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 0
    return json.loads(out[-1])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One short run shared by the tests that only read it."""
    out = tmp_path_factory.mktemp("run")
    assert main(["train", "--out", str(out), "--steps", "12", *FAST]) == 0
    return out


def test_train_writes_every_output(trained):
    for name in ("checkpoint.npz", "config.json", "metrics.jsonl", "psnr_vs_time.png"):
        assert (trained / name).is_file(), name
    rows = [json.loads(line) for line in (trained / "metrics.jsonl").read_text().splitlines()]
    assert any(r["kind"] == "train" for r in rows)
    final = [r for r in rows if r["kind"] == "eval"][-1]
    assert final["step"] == 12 and np.isfinite(final["psnr"]) and len(final["views"]) == 13
    renders = sorted((trained / "renders").glob("*.png"))
    assert len(renders) == 13
    image = iio.imread(renders[0])
    assert image.shape == (100, 200, 3) and image.dtype == np.uint8
    plot = iio.imread(trained / "psnr_vs_time.png")
    assert plot.ndim == 3 and plot.shape[0] > 100
    config = json.loads((trained / "config.json").read_text())
    assert config["train_config"]["model"] == "tiny"
    assert config["data"]["split_rule"] == "every 8th view held out"


def test_learning_rate_decays_over_the_budget(tmp_path):
    """decay "budget": lr0 (lr1 / lr0)^f, f = min(t / decay_steps, share of
    the budget spent before step t). With decay_steps shorter than the run,
    f is the share of its steps with --steps (the row of step 10 logs the lr
    of step index 9 of 12) and of its minutes with --minutes."""
    config = tmp_path / "short_decay.json"
    config.write_text(json.dumps({"train_config": {"decay_steps": 1}}))
    out = tmp_path / "stepped"
    assert main(["train", "--out", str(out), "--steps", "12", "--config", str(config),
                 "--eval-views", "13", *FAST]) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    recorded = json.loads((out / "config.json").read_text())["train_config"]
    lr0, lr1 = recorded["lr"], recorded["lr_final"]
    assert recorded["decay"] == "budget" and recorded["decay_steps"] == 1
    row = [r for r in rows if r["kind"] == "train" and r["step"] == 10][0]
    assert row["lr"] == pytest.approx(lr0 * (lr1 / lr0) ** (9 / 12), rel=1e-12)
    out = tmp_path / "timed"
    assert main(["train", "--out", str(out), "--minutes", "0.05", "--config", str(config),
                 "--eval-views", "13", *FAST]) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    logged = [(r["seconds"], r["lr"]) for r in rows if r["kind"] == "train"]
    assert len(logged) >= 2
    for seconds, lr in logged:  # f: the share of the 3 s spent before the logged step
        f = math.log(lr / lr0) / math.log(lr1 / lr0)
        assert 0 < f < seconds / 3.0 + 1e-9, (seconds, lr, f)
    assert logged[-1][1] < logged[0][1]


def test_eval_prints_one_json_line(trained, capsys):
    result = run_cli(capsys, "eval", trained, "--quiet")
    assert result["n_views"] == 13 and len(result["views"]) == 13
    logged = [json.loads(line) for line in (trained / "metrics.jsonl").read_text().splitlines()]
    assert result["psnr"] == pytest.approx(logged[-1]["psnr"], abs=1e-3)
    assert 0 < result["ssim"] <= 1


def test_render_orbit_and_gif(trained, tmp_path, capsys):
    gif = tmp_path / "orbit.gif"
    result = run_cli(capsys, "render", trained, "--orbit", 3, "--out", tmp_path / "frames",
                     "--video", gif, "--quiet")
    assert result["views"] == 3
    frames = sorted((tmp_path / "frames").glob("[0-9][0-9][0-9][0-9].png"))
    assert len(frames) == 3 and iio.imread(frames[0]).shape == (100, 100, 3)
    for suffix, shape, dtype in (("_depth", (100, 100), np.uint16),
                                 ("_depth_preview", (100, 100, 3), np.uint8),
                                 ("_opacity", (100, 100), np.uint8)):
        maps = sorted((tmp_path / "frames").glob(f"*{suffix}.png"))
        assert len(maps) == 3, suffix
        image = iio.imread(maps[0])
        assert image.shape == shape and image.dtype == dtype, suffix
    assert iio.imread(gif).shape[0] == 3
    # an orbit looks at the scene: the frames differ and are not all background
    a, b = (iio.imread(f).astype(float) for f in frames[:2])
    assert np.abs(a - b).mean() > 1


def test_render_from_a_transforms_file(trained, tmp_path, capsys):
    pose = np.eye(4)
    pose[2, 3] = 4.0  # 4 units up the z axis, looking down -z at the scene
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps({"frames": [{"transform_matrix": pose.tolist()}] * 2}))
    result = run_cli(capsys, "render", trained, "--poses", path, "--out", tmp_path / "f", "--quiet")
    assert result["views"] == 2
    image = iio.imread(tmp_path / "f" / "0000.png")
    assert image.shape == (100, 100, 3) and image.std() > 1  # not a blank frame


def test_resume_continues_the_step_count(trained, tmp_path, capsys):
    import shutil

    run = tmp_path / "resumed"
    shutil.copytree(trained, run)
    before = load_checkpoint(run / "checkpoint.npz")
    assert before["run"]["step"] == 12
    result = run_cli(capsys, "train", "--resume", run, "--steps", 20, "--quiet")
    assert result["step"] == 20
    after = load_checkpoint(run / "checkpoint.npz")
    assert after["run"]["step"] == 20 and after["adam"]["step"] == 20
    assert after["run"]["train_seconds"] > before["run"]["train_seconds"]


def test_existing_run_is_not_overwritten_without_force(trained, capsys):
    assert main(["train", "--out", str(trained), "--steps", "1", *FAST]) == 2
    assert "--force" in capsys.readouterr().err


def test_entry_point_runs_as_a_program():
    done = subprocess.run([sys.executable, "-m", "clnerf.cli", "devices"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "device 0:0" in done.stdout


def test_print_config_shows_what_a_new_run_would_use(capsys):
    printed = run_cli_json(capsys, "train", "--model", "tiny", "--lr", "0.02", "--print-config")
    assert printed["train_config"]["model"] == "tiny" and printed["train_config"]["lr"] == 0.02
    assert printed["model_config"]["width"] == 128  # the model's own defaults, all of them
    assert printed["data"] == {"path": None, "downscale": 1, "background": [1.0, 1.0, 1.0]}


def test_config_file_sets_fields_and_options_win(tmp_path, capsys):
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"train_config": {"model": "tiny", "batch_rays": 128, "lr": 0.1},
                                "model_config": {"width": 32},
                                "data": {"downscale": 2, "background": [0, 0, 0]}}))
    printed = run_cli_json(capsys, "train", "--config", path, "--lr", "0.03", "--print-config")
    assert printed["train_config"]["batch_rays"] == 128 and printed["train_config"]["lr"] == 0.03
    assert printed["model_config"]["width"] == 32
    assert printed["data"]["downscale"] == 2 and printed["data"]["background"] == [0, 0, 0]


def test_a_run_folders_config_repeats_the_run(trained, tmp_path, capsys):
    again = tmp_path / "again"
    assert main(["train", "--config", str(trained / "config.json"), "--out", str(again),
                 "--steps", "12", "--quiet"]) == 0
    capsys.readouterr()
    first, second = (json.loads((run / "config.json").read_text()) for run in (trained, again))
    # the same model config, given in full this time rather than as no overrides
    assert second["model_config"] == first["model_config"]
    for record in (first, second):
        record["train_config"].pop("model_config")
    assert second["train_config"] == first["train_config"]
    assert second["data"] == first["data"]
    a, b = load_checkpoint(trained), load_checkpoint(again)
    for x, y in zip(a["params"], b["params"]):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("document, fragments", [
    ({"train_config": {"lrate": 1}}, ["train_config", "unknown field(s) lrate"]),
    ({"train_config": {"batch_rays": 0}}, ["train_config.batch_rays", "an integer >= 1"]),
    ({"model_config": {"width": "wide"}}, ["model_config.width", "expected int"]),
    ({"data": {"downscale": 1.5}}, ["data.downscale", "an integer >= 1"]),
    ({"optimiser": {}}, ["unknown field(s) optimiser"]),
], ids=["unknown field", "out of range", "wrong type", "bad data setting", "unknown section"])
def test_bad_config_file_is_a_data_error(tmp_path, capsys, document, fragments):
    path = tmp_path / "config.json"
    path.write_text(json.dumps(document))
    code = main(["train", "--model", "tiny", "--config", str(path), "--print-config"])
    err = capsys.readouterr().err
    assert code == 2 and str(path) in err and all(f in err for f in fragments), err


def run_cli_json(capsys, *argv) -> dict:
    """The CLI's pretty-printed JSON output (--print-config)."""
    assert main([str(a) for a in argv]) == 0
    return json.loads(capsys.readouterr().out)

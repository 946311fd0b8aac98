"""The command line end to end on the built-in scene (a few steps each)."""

import json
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

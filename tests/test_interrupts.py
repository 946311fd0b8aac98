"""Interrupted training loses nothing: checkpoints are written atomically, a
run killed with SIGKILL leaves one that evaluates and resumes, and SIGINT or
SIGTERM save the run and exit cleanly.

The subprocess tests train on the built-in scene with a checkpoint every
second and poll the run folder (no fixed sleeps).
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from clnerf.cli import INTERRUPTED, build_parser, main
from clnerf.errors import DataError
from clnerf.run import checkpoint
from clnerf.run.checkpoint import load_checkpoint, save_checkpoint
from clnerf.run.loop import RunOptions, drop_metrics_after, read_metrics

REPO = Path(__file__).resolve().parent.parent
FAST = ["--model", "tiny", "--batch-rays", "256", "--samples", "16", "--quiet"]
START_TIMEOUT_S = 60  # imports, the built-in scene and kernel builds, on a busy machine
RUN = {"train_config": {}, "step": 1}


def adam_state(params, step: int) -> dict:
    return {"step": step, "m": [np.zeros_like(p) for p in params],
            "v": [np.zeros_like(p) for p in params]}


def test_a_failed_write_leaves_the_old_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.npz"
    params = [np.ones((2, 3), np.float32)]
    save_checkpoint(path, RUN, params, adam_state(params, 1))
    before = path.read_bytes()

    def killed_mid_write(f, **arrays):
        f.write(b"PK\x03\x04 half a checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint.np, "savez", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {**RUN, "step": 2}, params, adam_state(params, 2))
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.npz"]


def recorded(calls: list, name: str, function):
    """``function``, appending ``name`` to ``calls`` on each call."""
    def wrapper(*args):
        calls.append(name)
        return function(*args)
    return wrapper


def test_checkpoint_is_synced_before_it_replaces_the_old_one(tmp_path, monkeypatch):
    calls = []
    for name in ("fsync", "replace"):
        monkeypatch.setattr(os, name, recorded(calls, name, getattr(os, name)))
    params = [np.ones(4, np.float32)]
    save_checkpoint(tmp_path / "checkpoint.npz", RUN, params, adam_state(params, 1))
    assert calls == ["fsync", "replace", "fsync"]  # the file, the rename, the folder
    assert load_checkpoint(tmp_path)["run"]["step"] == 1


def test_resuming_drops_metrics_logged_after_the_checkpoint_and_a_torn_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    rows = [{"kind": "train", "step": step} for step in (10, 20, 30)]
    path.write_text("".join(json.dumps(row) + "\n" for row in rows) + '{"kind": "tr')
    drop_metrics_after(path, 20)
    assert read_metrics(path) == rows[:2]


def test_checkpoints_every_30_seconds_by_default():
    assert build_parser().parse_args(["train"]).checkpoint_every == 30
    assert RunOptions().checkpoint_every_s == 30


# ------------------------------------------------------------ subprocesses


@pytest.fixture
def training(tmp_path):
    """(run folder, process) of `clnerf train` on the built-in scene for up to
    5 minutes with a checkpoint every second; killed at teardown if still running."""
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "clnerf.cli", "train", "--out", str(out), "--minutes", "5",
            "--checkpoint-every", "1", *FAST]
    process = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    yield out, process
    if process.poll() is None:
        process.kill()
        process.communicate()


def wait_for(condition, process: subprocess.Popen, what: str):
    """Poll ``condition`` until it holds; fail if the process ends first or
    it takes longer than START_TIMEOUT_S."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while not condition():
        if process.poll() is not None:
            pytest.fail(f"training ended (status {process.returncode}) before {what}:\n"
                        f"{process.stderr.read()}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} after {START_TIMEOUT_S} s")
        time.sleep(0.05)


def logged_steps(out: Path) -> list[int]:
    """Steps of the training rows in metrics.jsonl so far (a line being
    written may be torn)."""
    rows = []
    path = out / "metrics.jsonl"
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return [row["step"] for row in rows if row["kind"] == "train"]


def logged_past_the_checkpoint(out: Path) -> bool:
    """Whether the run has logged a training row after its last checkpoint
    (what a resumed run must not log twice)."""
    try:
        saved = load_checkpoint(out)["run"]["step"]
    except DataError:  # none written yet
        return False
    return max(logged_steps(out), default=-1) > saved


def test_sigkill_leaves_a_checkpoint_that_evaluates_and_resumes(training, capsys):
    out, process = training
    wait_for(lambda: logged_past_the_checkpoint(out), process, "a row logged after a checkpoint")
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=30)
    assert process.returncode == -signal.SIGKILL

    saved = load_checkpoint(out)["run"]["step"]
    assert saved > 0
    assert main(["eval", str(out), "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["n_views"] == 13

    assert main(["train", "--resume", str(out), "--steps", str(saved + 15), "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["step"] == saved + 15
    resumed = load_checkpoint(out)
    assert resumed["run"]["step"] == resumed["adam"]["step"] == saved + 15
    steps = logged_steps(out)
    assert steps == sorted(set(steps)) and steps[-1] == (saved + 15) // 10 * 10  # none twice


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_stop_signal_saves_and_exits_cleanly(training, stop):
    out, process = training
    wait_for((out / "checkpoint.npz").exists, process, "a checkpoint")
    process.send_signal(stop)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == INTERRUPTED, stderr
    assert "Traceback" not in stderr
    result = json.loads(stdout.splitlines()[-1])
    assert result["interrupted"] is True
    final_eval = [row for row in read_metrics(out / "metrics.jsonl") if row["kind"] == "eval"][-1]
    assert load_checkpoint(out)["run"]["step"] == result["step"] == final_eval["step"]
    assert (out / "psnr_vs_time.png").is_file()

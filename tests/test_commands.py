"""The README's two commands: the main job passes its arguments on to `clnerf train`,
and the shared set-up never records a failed install as good."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_train_script_runs_the_main_job_with_extra_arguments(tmp_path):
    # CLNERF_VENV: reuse the environment running the tests (the script
    # installs into it only if its stamp is missing).
    env = {**os.environ, "CLNERF_VENV": sys.prefix}
    done = subprocess.run(
        ["bash", str(ROOT / "tools" / "train.sh"), "--steps", "2", "--model", "tiny",
         "--batch-rays", "64", "--samples", "8", "--quiet", "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "run" / "checkpoint.npz").is_file()
    assert '"step": 2' in done.stdout


def test_a_failed_install_is_never_recorded_as_good(tmp_path):
    """venv.sh over an environment in which clnerf already imports (an earlier
    install), for a project whose pyproject.toml pip cannot read: it stops
    with pip's error and leaves no stamp, so the next call installs again."""
    root = tmp_path / "project"
    (root / "tools").mkdir(parents=True)
    shutil.copy(ROOT / "tools" / "venv.sh", root / "tools")
    (root / "pyproject.toml").write_text("[project\nname = 'broken'\n")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    site = next(venv.glob("lib/python*/site-packages"))
    outer = [p for p in sys.path if p.endswith("site-packages")]
    (site / "earlier_install.pth").write_text("\n".join([str(ROOT), *outer]) + "\n")
    env = {**os.environ, "CLNERF_VENV": str(venv)}
    check = subprocess.run([str(venv / "bin" / "python"), "-c", "import clnerf, pyopencl"],
                           env=env, timeout=120)
    assert check.returncode == 0  # the old install imports: only pip's status can tell
    done = subprocess.run(["bash", "-c", 'source "$1/tools/venv.sh" ""', "venv.sh", str(root)],
                          capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 1, done.stderr[-2000:]
    assert "failed at 'pip install -e" in done.stderr
    assert not list(venv.glob(".clnerf-installed*"))


def test_set_up_refuses_an_unknown_extra_before_touching_anything(tmp_path):
    venv = tmp_path / "venv"
    done = subprocess.run(["bash", "-c", 'source "$1/tools/venv.sh" "test,gpu"', "venv.sh",
                           str(ROOT)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "CLNERF_VENV": str(venv)})
    assert done.returncode == 2 and "unknown extra 'gpu'" in done.stderr, done.stderr
    assert not venv.exists()


def test_test_script_needs_a_spec_after_device():
    done = subprocess.run(["bash", str(ROOT / "tools" / "test.sh"), "--device"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "needs a device spec" in done.stderr

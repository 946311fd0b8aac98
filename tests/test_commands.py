"""The README's main-job command passes its arguments on to `clnerf train`."""

import os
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

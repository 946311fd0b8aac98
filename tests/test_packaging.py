"""A non-editable build ships the whole package and its kernels, and runs."""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

RUN_FROM_WHEEL = """
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import clnerf
from clnerf.stages.composite import Composite
from clnerf.runtime import get_runtime, kernel_dir
assert clnerf.__file__.startswith(sys.argv[1]), clnerf.__file__
assert str(kernel_dir()).startswith(sys.argv[1]), kernel_dir()
rt = get_runtime()
stage = Composite(rt, "float")
packed = rt.to_device(np.array([[0, 1]], np.int32))
one = rt.to_device(np.ones(1, np.float32))
color, opacity, _ = stage.forward(rt.to_device(np.full(1, 1e4, np.float32)),
                                  rt.to_device(np.ones((1, 3), np.float32)),
                                  rt.to_device(np.zeros(1, np.float32)), one, packed,
                                  rt.to_device(np.zeros(3, np.float32)))
assert abs(opacity.get()[0] - 1) < 1e-6, opacity.get()
print("ok")
"""


def test_wheel_holds_every_module_and_kernel_and_builds_them(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "-w", str(tmp_path), str(ROOT)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("clnerf-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {p.relative_to(ROOT).as_posix() for p in (ROOT / "clnerf").rglob("*.py")}
    expected |= {"clnerf/kernels/" + p.name for p in (ROOT / "kernels").iterdir()
                 if p.suffix in (".cl", ".h")}
    assert expected <= names, sorted(expected - names)
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    done = subprocess.run([sys.executable, "-c", RUN_FROM_WHEEL, str(site)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "ok" in done.stdout, done.stderr

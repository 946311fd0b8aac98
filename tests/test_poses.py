"""`clnerf poses`: structure from motion on the fern photos (when ../shared
is present; checked against the poses of its poses_bounds.npy, which COLMAP
made from the full-size photos), the transforms.json it writes read back by
clnerf, and the errors users can cause.

The built-in scene does not serve here: its smooth, shaded solids on a
plain background give COLMAP too few stable features (4 of 12 views at
240x240 registered, 8 of 12 at 320x320, measured), while fern's 20 photos
all register.
"""

import json
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from clnerf.cli import main
from clnerf.data import load_dataset
from clnerf.data.sfm import estimate_poses
from clnerf.errors import DataError

FERN = Path("/work/shared/data/nerf_llff_data/fern")


def similarity_residual(found: np.ndarray, truth: np.ndarray) -> float:
    """RMS distance of camera centres ``found`` [N, 3] from ``truth`` after
    the best similarity transform (Umeyama), relative to the spread of truth."""
    a, b = found - found.mean(0), truth - truth.mean(0)
    u, s, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rotation, scale = u @ d @ vt, (s * np.diag(d)).sum() / (a**2).sum()
    residual = b - scale * a @ rotation.T
    return float(np.sqrt((residual**2).sum(1).mean() / (b**2).sum(1).mean()))


def test_poses_of_the_fern_photos(tmp_path):
    if not (FERN / "images_8").is_dir():
        pytest.skip(f"the fern scene is not present in {FERN}")
    out = tmp_path / "fern"
    summary = estimate_poses(FERN / "images_8", out, progress=False, log=lambda *a: None)
    assert summary["registered"] == summary["photos"] == 20
    document = json.loads((out / "transforms.json").read_text())
    assert document["camera_model"] == "OPENCV" and (document["w"], document["h"]) == (504, 378)
    assert {"k1", "k2", "p1", "p2", "aabb_scale", "scale", "offset"} <= set(document)
    assert document["fl_x"] == pytest.approx(407.57, rel=0.05)  # poses_bounds.npy's, at 504 px
    found = load_dataset(out, progress=False)  # clnerf reads it with no flags
    truth = load_dataset(FERN, 8, progress=False)
    assert found.test.names == [f"images/{name}" for name in truth.test.names]
    poses = np.concatenate([found.train.poses, found.test.poses])
    want = np.concatenate([truth.train.poses, truth.test.poses])
    assert similarity_residual(poses[:, :3, 3], want[:, :3, 3]) < 0.03  # 0.011 measured
    relative = [np.degrees(np.arccos(np.clip((np.trace(
        (poses[0, :3, :3].T @ poses[k, :3, :3]).T @ (want[0, :3, :3].T @ want[k, :3, :3])) - 1)
        / 2, -1, 1))) for k in range(1, 20)]
    assert max(relative) < 0.5  # degrees; 0.18 measured
    assert (out / "colmap/sparse/0/cameras.bin").is_file() and (out / "images").is_symlink()


def test_photos_that_do_not_register(tmp_path, rng):
    noise = tmp_path / "noise"
    noise.mkdir()
    for index in range(4):
        iio.imwrite(noise / f"{index}.png", rng.integers(0, 256, (64, 64), dtype=np.uint8))
    with pytest.raises(DataError, match=r"noise: structure from motion registered \d of 4 "
                                        r"photos, expected at least 3"):
        estimate_poses(noise, tmp_path / "out", progress=False)


def test_bad_photo_folders_exit_2(tmp_path, rng, capsys):
    few = tmp_path / "few"
    few.mkdir()
    iio.imwrite(few / "a.png", rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    assert main(["poses", str(few), "--out", str(tmp_path / "out")]) == 2
    assert "few: 1 photo(s)" in capsys.readouterr().err
    iio.imwrite(few / "b.png", rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    iio.imwrite(few / "c.png", rng.integers(0, 256, (8, 9, 3), dtype=np.uint8))
    assert main(["poses", str(few), "--out", str(tmp_path / "out")]) == 2
    assert "c.png: photo is 9x8 but a.png is 8x8" in capsys.readouterr().err
    assert main(["poses", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")]) == 2
    assert "nowhere: not a folder" in capsys.readouterr().err


def test_an_existing_transforms_file_needs_force(tmp_path, capsys):
    (tmp_path / "transforms.json").write_text("{}")
    assert main(["poses", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "transforms.json exists: pass --force" in capsys.readouterr().err


def test_without_pycolmap_the_error_says_how_to_install_it(tmp_path, rng, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap raises ImportError
    for index in range(3):
        iio.imwrite(tmp_path / f"{index}.png", rng.integers(0, 256, (8, 8, 3), dtype=np.uint8))
    assert main(["poses", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "pip install 'clnerf[poses]'" in capsys.readouterr().err

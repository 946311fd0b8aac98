"""`clnerf poses`: structure from motion on photos rendered by clnerf from
known cameras (the built-in scene), the transforms.json it writes read back
by clnerf, and the errors users can cause."""

import json
import math
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from clnerf.cli import main
from clnerf.data import load_dataset
from clnerf.data.builtin import CAMERA_ANGLE, render, still_life
from clnerf.data.cameras import focal_from_angle, look_at
from clnerf.data.images import composite
from clnerf.data.sfm import estimate_poses
from clnerf.errors import DataError

SIZE = 240  # pixels, square
VIEWS = 12


def arc_cameras(count: int) -> np.ndarray:
    """Cameras 8 degrees apart on an arc at distance 3.5, looking at the origin."""
    azimuth = np.radians(8.0) * np.arange(count)
    eyes = 3.5 * np.stack([np.cos(azimuth) * math.cos(0.6), np.sin(azimuth) * math.cos(0.6),
                           np.full(count, math.sin(0.6))], axis=1)
    return look_at(eyes, np.zeros(3))


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """VIEWS photos of the built-in scene on a grey background, and their cameras."""
    folder = tmp_path_factory.mktemp("photos")
    poses = arc_cameras(VIEWS)
    colour, alpha = render(still_life(np.random.default_rng(1)), poses,
                           focal_from_angle(CAMERA_ANGLE, SIZE), SIZE, 2)
    for index, (c, a) in enumerate(zip(colour, alpha)):
        image = composite(c, a, (0.5, 0.5, 0.5))
        iio.imwrite(folder / f"photo_{index:02d}.png", (image * 255 + 0.5).astype(np.uint8))
    return folder, poses


def similarity_residual(found: np.ndarray, truth: np.ndarray) -> float:
    """RMS distance of camera centres ``found`` [N, 3] from ``truth`` after
    the best similarity transform (Umeyama), relative to the spread of truth."""
    a, b = found - found.mean(0), truth - truth.mean(0)
    u, s, vt = np.linalg.svd(b.T @ a)
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rotation, scale = u @ d @ vt, (s * np.diag(d)).sum() / (a**2).sum()
    residual = b - scale * a @ rotation.T
    return float(np.sqrt((residual**2).sum(1).mean() / (b**2).sum(1).mean()))


def test_poses_of_rendered_photos(photos, tmp_path):
    folder, truth = photos
    out = tmp_path / "scene"
    summary = estimate_poses(folder, out, progress=False, log=lambda *a: None)
    assert summary["registered"] == VIEWS
    document = json.loads((out / "transforms.json").read_text())
    assert document["camera_model"] == "OPENCV" and document["w"] == SIZE
    assert {"k1", "k2", "p1", "p2", "aabb_scale", "scale", "offset"} <= set(document)
    focal = focal_from_angle(CAMERA_ANGLE, SIZE)
    assert document["fl_x"] == pytest.approx(focal, rel=0.02)
    data = load_dataset(out, progress=False)  # the file is clnerf's to read, no flags
    assert data.train.num_views + data.test.num_views == VIEWS
    poses = np.concatenate([data.test.poses, data.train.poses])
    names = data.test.names + data.train.names
    index = [int(name.split("_")[-1][:2]) for name in names]
    assert similarity_residual(poses[:, :3, 3], truth[index, :3, 3]) < 0.01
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

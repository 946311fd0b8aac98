"""LLFF captures: an LLFF-layout copy written by the test from known
cameras (poses_bounds.npy, images/ and images_2/), its conventions, the
folder chosen for a downscale, the bad inputs users can cause, and the real
fern scene when ../shared is present."""

import math
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from clnerf.data import EVERY_8TH_HELD_OUT, load_dataset
from clnerf.data.cameras import look_at
from clnerf.data.images import block_mean
from clnerf.errors import DataError

FERN = Path("/work/shared/data/nerf_llff_data/fern")
WIDTH, HEIGHT = 48, 24  # full-size photos; images_2/ holds them at 24x12
FOCAL = 40.0
VIEWS = 10


def forward_facing_cameras(count: int) -> np.ndarray:
    """OpenGL camera-to-world float32 [count, 4, 4]: a small grid of cameras
    near the origin looking at a point 10 units down -z, as a handheld
    forward-facing capture."""
    angles = np.arange(count) * 2 * math.pi / count
    eyes = np.stack([np.cos(angles), 0.5 * np.sin(angles), 0.1 * np.arange(count)], axis=1)
    return look_at(eyes, np.array([0.0, 0.0, -10.0]), up=(0.0, 1.0, 0.0))


def llff_rows(poses: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """poses_bounds.npy rows [N, 17] of OpenGL poses: columns (down, right,
    back, origin, hwf), row-major, then near, far."""
    right, up, back, origin = (poses[:, :3, k] for k in range(4))
    hwf = np.tile([HEIGHT, WIDTH, FOCAL], (len(poses), 1))
    matrices = np.stack([-up, right, back, origin, hwf], axis=2)  # [N, 3, 5]
    return np.concatenate([matrices.reshape(len(poses), 15), bounds], axis=1)


def write_images(folder: Path, images, name="image{:03d}.png"):
    folder.mkdir(parents=True, exist_ok=True)
    for index, image in enumerate(images):
        iio.imwrite(folder / name.format(index), image)


@pytest.fixture
def llff(tmp_path, rng):
    """An LLFF folder: poses_bounds.npy, images/ (48x24 JPEG-named PNGs, as
    LLFF keeps the camera's names) and images_2/ (24x12, other content, so
    that a test sees which folder was read)."""
    poses = forward_facing_cameras(VIEWS)
    bounds = np.stack([rng.uniform(2, 3, VIEWS), rng.uniform(20, 30, VIEWS)], axis=1)
    np.save(tmp_path / "poses_bounds.npy", llff_rows(poses, bounds))
    write_images(tmp_path / "images", [rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
                                       for _ in range(VIEWS)], "IMG_{:04d}.png")
    write_images(tmp_path / "images_2", [rng.integers(0, 256, (HEIGHT // 2, WIDTH // 2, 3),
                                                      dtype=np.uint8) for _ in range(VIEWS)])
    return tmp_path, poses, bounds


def in_clnerf_units(poses: np.ndarray, bounds: np.ndarray):
    """The poses and bounds of the file in the world clnerf trains in: scaled
    so that the nearest bound lies at 1 / 0.75 (NeRF's LLFF loader)."""
    scale = 1 / (0.75 * bounds[:, 0].min())
    poses = poses.copy()
    poses[:, :3, 3] *= scale
    return poses, bounds * scale


def test_poses_intrinsics_bounds_and_split(llff):
    folder, poses, bounds = llff
    poses, bounds = in_clnerf_units(poses, bounds)
    data = load_dataset(folder, progress=False)
    assert data.unbounded
    assert data.split_rule == EVERY_8TH_HELD_OUT
    assert data.test.names == ["IMG_0000.png", "IMG_0008.png"]
    assert data.train.names[:2] == ["IMG_0001.png", "IMG_0002.png"]
    np.testing.assert_allclose(data.test.poses, poses[[0, 8]], atol=1e-6)
    np.testing.assert_allclose(data.train.poses, np.delete(poses, [0, 8], axis=0), atol=1e-6)
    np.testing.assert_allclose(data.train.intrinsics, [[FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2]] * 8)
    np.testing.assert_allclose(data.test.depth_bounds, bounds[[0, 8]], rtol=1e-6)
    assert data.train.lens == "pinhole" and data.train.distortion is None
    assert not data.exposure_varies  # appearance off by default (it cost 0.1-0.2 dB on fern)
    assert data.near == pytest.approx(0.9 * bounds[:, 0].min(), rel=1e-6)
    corner = math.sqrt(1 + (WIDTH / 2 / FOCAL) ** 2 + (HEIGHT / 2 / FOCAL) ** 2)
    assert data.far == pytest.approx(bounds[:, 1].max() * corner, rel=1e-6)
    image = iio.imread(folder / "images" / "IMG_0003.png").astype(np.float32) / 255
    np.testing.assert_array_equal(data.train.images[2], image)


def test_the_box_is_the_foreground_every_view_sees(llff):
    """The box holds each view's frustum from its near bound to 2.5 times it
    (the fixture's far bounds lie beyond that), and not the far bound."""
    folder, poses, bounds = llff
    poses, bounds = in_clnerf_units(poses, bounds)
    data = load_dataset(folder, splits=("test",), progress=False)

    def point(u, v, depth):  # of view 3, in the world
        camera = np.array([(u - WIDTH / 2) / FOCAL, -(v - HEIGHT / 2) / FOCAL, -1.0]) * depth
        return poses[3, :3, :3] @ camera + poses[3, :3, 3]

    def inside(p):
        return np.all(p >= data.aabb_min - 1e-4) and np.all(p <= data.aabb_max + 1e-4)

    foreground_end = 2.5 * bounds[3, 0]
    for u, v, depth in ((0, 0, foreground_end), (WIDTH, HEIGHT, foreground_end),
                        (WIDTH / 2, HEIGHT / 2, bounds[3, 0])):
        assert inside(point(u, v, depth))
    assert not inside(point(WIDTH / 2, HEIGHT / 2, bounds[3, 1]))
    assert data.aabb_max[2] < 0  # all of it in front of the cameras (down -z)


@pytest.mark.parametrize("downscale, folder_name, factor", [
    (2, "images_2", 1), (4, "images_2", 2), (6, "images_2", 3), (3, "images", 3)])
def test_downscale_reads_the_nearest_finer_folder(llff, downscale, folder_name, factor):
    folder, _, _ = llff
    data = load_dataset(folder, downscale, splits=("test",), progress=False)
    source = sorted((folder / folder_name).iterdir())[0]
    want = block_mean(iio.imread(source).astype(np.float32) / 255, factor)
    np.testing.assert_allclose(data.test.images[0], want, atol=1e-6)
    np.testing.assert_allclose(data.test.intrinsics[0],
                               np.array([FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2]) / downscale)


def test_a_target_size_reads_the_folder_that_reaches_it(llff):
    folder, _, _ = llff
    data = load_dataset(folder, size=(HEIGHT // 2, WIDTH // 2), splits=("test",), progress=False)
    want = iio.imread(folder / "images_2" / "image000.png").astype(np.float32) / 255
    np.testing.assert_array_equal(data.test.images[0], want)
    assert data.train is None


def test_poses_bounds_file_names_the_dataset(llff):
    folder, _, _ = llff
    assert load_dataset(folder / "poses_bounds.npy", 2, progress=False).test.num_views == 2


def rewrite_rows(folder: Path, change):
    rows = np.load(folder / "poses_bounds.npy")
    np.save(folder / "poses_bounds.npy", change(rows))


@pytest.mark.parametrize("change, fragments", [
    (lambda rows: rows[:, :15], ["poses_bounds.npy", "expected an array [N, 17]", "[10, 15]"]),
    (lambda rows: np.where(np.arange(17) == 16, np.nan, rows), ["view 0", "non-finite"]),
    (lambda rows: np.where(np.arange(17) == 15, -1.0, rows), ["view 0", "depth bounds",
                                                              "0 < near < far"]),
    (lambda rows: np.where(np.arange(17) == 14, 0.0, rows), ["column 4", "positive"]),
    (lambda rows: rows[:7], ["poses_bounds.npy: 7 views", "holds 10 images"]),
], ids=["15 columns", "NaN far", "negative near", "zero focal", "views and images differ"])
def test_bad_poses_bounds(llff, change, fragments):
    folder, _, _ = llff
    rewrite_rows(folder, change)
    with pytest.raises(DataError) as error:
        load_dataset(folder, 2, progress=False)
    for fragment in fragments:
        assert fragment in str(error.value), (fragment, str(error.value))


def test_a_downscale_without_its_folder(llff):
    folder, _, _ = llff
    for sub in ("images", "images_2"):
        for path in (folder / sub).iterdir():
            path.unlink()
        (folder / sub).rmdir()
    (folder / "images_4").mkdir()
    with pytest.raises(DataError, match=r"poses_bounds.npy: --downscale 2 .* there is images_4/"):
        load_dataset(folder, 2, progress=False)
    (folder / "images_4").rmdir()
    with pytest.raises(DataError, match="no photo folder"):
        load_dataset(folder, 2, progress=False)


def test_photos_of_another_shape(llff, rng):
    folder, _, _ = llff
    write_images(folder / "images_2", [rng.integers(0, 256, (20, 24, 3), dtype=np.uint8)] * VIEWS)
    with pytest.raises(DataError, match="image000.png: image is 24x20 .* 48x24"):
        load_dataset(folder, 2, progress=False)


def test_fern():
    if not (FERN / "poses_bounds.npy").is_file():
        pytest.skip(f"the fern scene is not present in {FERN}")
    data = load_dataset(FERN, 8, progress=False)
    assert (data.train.num_views, data.test.num_views) == (17, 3)
    assert data.test.names == ["image000.png", "image008.png", "image016.png"]
    assert data.train.images.shape[1:] == (378, 504, 3)
    np.testing.assert_allclose(data.train.intrinsics[0], [407.5658, 407.5658, 252, 189], rtol=1e-5)
    # NeRF's load_llff: [down, right, back] -> [right, -down, back]
    rows = np.load(FERN / "poses_bounds.npy")
    matrices = rows[:, :15].reshape(-1, 3, 5)
    nerf = np.concatenate([matrices[:, :, 1:2], -matrices[:, :, 0:1], matrices[:, :, 2:4]], 2)
    nerf[:, :, 3] /= 0.75 * rows[:, 15].min()  # the world rescaled: nearest bound at 1 / 0.75
    np.testing.assert_allclose(data.test.poses[:, :3, :], nerf[[0, 8, 16]], atol=1e-6)
    assert data.near < 1 / 0.75 and data.far > rows[:, 16].max() / (0.75 * rows[:, 15].min())

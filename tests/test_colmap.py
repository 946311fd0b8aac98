"""COLMAP sparse models: tiny text and binary models written by the test
from known cameras, read by clnerf.data.colmap and compared with the
cameras, with pycolmap reading the same files, and with pycolmap's camera
models projecting points; and the bad inputs users can cause."""

import math
import struct
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pycolmap
import pytest

from clnerf.data import lens as lenses
from clnerf.data import load_dataset
from clnerf.data.cameras import look_at
from clnerf.data.colmap import CAMERA_MODELS, MODEL_IDS, read_model
from clnerf.errors import DataError

WIDTH, HEIGHT = 16, 12
VIEWS = 10
# one camera of each supported model (parameters in COLMAP's order)
CAMERAS = {
    1: ("SIMPLE_PINHOLE", (14.0, 8.0, 6.0)),
    2: ("PINHOLE", (14.0, 15.0, 8.2, 5.9)),
    3: ("SIMPLE_RADIAL", (14.0, 8.0, 6.0, -0.08)),
    4: ("RADIAL", (14.0, 8.0, 6.0, -0.08, 0.01)),
    5: ("OPENCV", (14.0, 15.0, 8.2, 5.9, -0.1, 0.02, 1e-3, -2e-3)),
    6: ("OPENCV_FISHEYE", (9.0, 9.5, 8.0, 6.0, 0.05, -0.01, 2e-3, -1e-4)),
}


def object_cameras(count: int) -> np.ndarray:
    """OpenGL camera-to-world float32 [count, 4, 4] on a ring looking at the origin."""
    angles = np.arange(count) * 2 * math.pi / count
    eyes = np.stack([4 * np.cos(angles), 4 * np.sin(angles), 1 + 0.1 * np.arange(count)], 1)
    return look_at(eyes, np.zeros(3))


def world_to_camera(pose: np.ndarray):
    """COLMAP's (qw, qx, qy, qz), (tx, ty, tz) of an OpenGL camera-to-world pose."""
    opencv = pose.astype(np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])
    inverse = np.linalg.inv(opencv)
    x, y, z, w = pycolmap.Rotation3d(inverse[:3, :3]).quat
    q = np.array([w, x, y, z])
    return tuple(q / np.linalg.norm(q)), tuple(inverse[:3, 3])


def write_text_model(folder: Path, cameras, images, points):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text("# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]\n" + "".join(
        f"{cid} {model} {w} {h} {text(params)}\n" for cid, (model, w, h, params) in cameras.items()))
    (folder / "images.txt").write_text("# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME\n" + "".join(
        f"{iid} {text(q)} {text(t)} {cid} {name}\n\n" for iid, (q, t, cid, name) in images.items()))
    (folder / "points3D.txt").write_text("".join(
        f"{k + 1} {text(xyz)} 10 20 30 0.5\n" for k, xyz in enumerate(points)))


def text(values) -> str:
    """Numbers as COLMAP writes them: round-trip decimal, space-separated."""
    return " ".join(repr(float(value)) for value in values)


def write_binary_model(folder: Path, cameras, images, points):
    folder.mkdir(parents=True, exist_ok=True)
    data = struct.pack("<Q", len(cameras))
    for cid, (model, w, h, params) in cameras.items():
        data += struct.pack(f"<IiQQ{len(params)}d", cid, MODEL_IDS[model], w, h, *params)
    (folder / "cameras.bin").write_bytes(data)
    data = struct.pack("<Q", len(images))
    for iid, (q, t, cid, name) in images.items():
        # one 2D point each (x, y, point3D_id): image k observes point k, if there is one
        data += struct.pack("<I7dI", iid, *q, *t, cid) + name.encode() + b"\0"
        data += struct.pack("<Q2dq", 1, 1.5, 2.5, iid if iid <= len(points) else -1)
    (folder / "images.bin").write_bytes(data)
    data = struct.pack("<Q", len(points))
    for k, xyz in enumerate(points):
        # a track of one element: (image k + 1, its 2D point 0)
        data += struct.pack("<Q3d3BdQii", k + 1, *xyz, 10, 20, 30, 0.5, 1, k + 1, 0)
    (folder / "points3D.bin").write_bytes(data)


def scene(rng, camera_ids=(5,)):
    """(cameras, images, points, poses): VIEWS images named in reverse order
    of their ids, round-robin over ``camera_ids``."""
    cameras = {cid: (CAMERAS[cid][0], WIDTH, HEIGHT, CAMERAS[cid][1]) for cid in camera_ids}
    poses = object_cameras(VIEWS)
    images = {k + 1: (*world_to_camera(poses[k]), camera_ids[k % len(camera_ids)],
                      f"frame_{VIEWS - k:02d}.jpg") for k in range(VIEWS)}
    return cameras, images, rng.normal(size=(5, 3)), poses


def write_dataset(folder: Path, rng, kind="bin", camera_ids=(5,), sub="sparse/0"):
    cameras, images, points, poses = scene(rng, camera_ids)
    writer = write_binary_model if kind == "bin" else write_text_model
    writer(folder / sub, cameras, images, points)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    for _, _, _, name in images.values():
        iio.imwrite(folder / "images" / name, rng.integers(0, 256, (HEIGHT, WIDTH, 3),
                                                           dtype=np.uint8), extension=".png")
    return cameras, images, points, poses


@pytest.mark.parametrize("kind", ["bin", "txt"])
def test_dataset_from_a_model(tmp_path, rng, kind):
    _, images, points, poses = write_dataset(tmp_path, rng, kind)
    data = load_dataset(tmp_path, progress=False)
    order = sorted(images, key=lambda iid: images[iid][3])  # by name: ids 10, 9, ..., 1
    assert data.test.names == [images[order[0]][3], images[order[8]][3]]
    np.testing.assert_allclose(data.test.poses, poses[[order[0] - 1, order[8] - 1]], atol=1e-6)
    np.testing.assert_allclose(data.train.poses[0], poses[order[1] - 1], atol=1e-6)
    fx, fy, cx, cy, k1, k2, p1, p2 = CAMERAS[5][1]
    np.testing.assert_allclose(data.train.intrinsics[0], [fx, fy, cx, cy], rtol=1e-6)
    assert data.train.lens == "opencv"
    np.testing.assert_allclose(data.train.distortion[0], [k1, k2, p1, p2, 0.0], rtol=1e-6)
    np.testing.assert_allclose(data.points, points, rtol=1e-6)
    assert data.name == tmp_path.name and data.near < data.far
    assert data.exposure_varies


def test_points_give_depth_bounds_a_foreground_box_and_the_world_scale(tmp_path, rng):
    """With enough points in every view, each view's depth bounds are the
    0.1 and 99.9 percentiles of the depths of the points it sees, the world
    is rescaled so that the nearest bound is 1 / 0.75 (poses and points
    alike) and the box is the foreground: it holds the points near the
    object, which lie within 2.5 near bounds of every camera."""
    cameras, images, _, poses = scene(rng)
    points = rng.uniform(-0.5, 0.5, (400, 3))
    write_text_model(tmp_path / "sparse/0", cameras, images, points)
    (tmp_path / "images").mkdir()
    for _, _, _, name in images.values():
        iio.imwrite(tmp_path / "images" / name, np.zeros((HEIGHT, WIDTH, 3), np.uint8),
                    extension=".png")
    data = load_dataset(tmp_path, progress=False)
    assert data.unbounded
    bounds = np.concatenate([data.train.depth_bounds, data.test.depth_bounds])
    assert bounds[:, 0].min() == pytest.approx(1 / 0.75, rel=1e-5)
    scale = data.points[0, 0] / points[0, 0]
    np.testing.assert_allclose(data.points, points * scale, rtol=1e-5)
    local = (data.points - data.test.poses[0, :3, 3]) @ data.test.poses[0, :3, :3]
    depth = -local[:, 2]
    u = cameras[5][3][2] + cameras[5][3][0] * local[:, 0] / depth
    v = cameras[5][3][3] - cameras[5][3][1] * local[:, 1] / depth
    seen = (depth > 0) & (u >= 0) & (u <= WIDTH) & (v >= 0) & (v <= HEIGHT)
    np.testing.assert_allclose(data.test.depth_bounds[0],
                               np.percentile(depth[seen], (0.1, 99.9)), rtol=1e-5)
    assert np.all(data.points >= data.aabb_min) and np.all(data.points <= data.aabb_max)
    assert data.near == pytest.approx(0.9 / 0.75, rel=1e-5)


@pytest.mark.parametrize("kind", ["bin", "txt"])
def test_reader_agrees_with_pycolmap(tmp_path, rng, kind):
    write_dataset(tmp_path, rng, kind, camera_ids=tuple(CAMERAS))
    model = tmp_path / "sparse/0"
    cameras, images, points = read_model(model)
    reference = pycolmap.Reconstruction(str(model))
    assert sorted(cameras) == sorted(reference.cameras)
    for cid, camera in reference.cameras.items():
        assert cameras[cid].model == camera.model.name
        assert (cameras[cid].width, cameras[cid].height) == (camera.width, camera.height)
        np.testing.assert_array_equal(cameras[cid].params, camera.params)
    assert sorted(images) == sorted(reference.images)
    for iid, image in reference.images.items():
        assert images[iid].name == image.name and images[iid].camera_id == image.camera_id
        world_to_cam = np.linalg.inv(images[iid].cam_to_world() @ np.diag([1.0, -1, -1, 1]))
        np.testing.assert_allclose(world_to_cam[:3], image.cam_from_world().matrix(), atol=1e-12)
    want = np.array([point.xyz for point in reference.points3D.values()])
    np.testing.assert_allclose(np.sort(points, axis=0), np.sort(want, axis=0), rtol=1e-6)


@pytest.mark.parametrize("cid", CAMERAS)
def test_camera_models_project_as_pycolmaps(tmp_path, rng, cid):
    """Each camera's intrinsics and lens, through clnerf.data.lens, image
    camera-frame points where pycolmap's camera model does."""
    write_dataset(tmp_path, rng, "txt", camera_ids=(cid,))
    camera = read_model(tmp_path / "sparse/0")[0][cid]
    reference = pycolmap.Reconstruction(str(tmp_path / "sparse/0")).cameras[cid]
    points = np.concatenate([rng.uniform(-0.6, 0.6, (200, 2)), np.ones((200, 1))], axis=1)
    want = reference.img_from_cam(points)
    model, coefficients = camera.lens()
    fx, fy, cx, cy = camera.intrinsics()
    x, y = lenses.distort(model, coefficients, points[:, 0], points[:, 1])
    np.testing.assert_allclose(np.stack([fx * x + cx, fy * y + cy], 1), want, atol=1e-9)


def test_every_supported_camera_loads_with_its_lens(tmp_path, rng):
    write_dataset(tmp_path, rng, "txt", camera_ids=(1, 2, 3, 4, 5))
    data = load_dataset(tmp_path, progress=False)
    assert data.train.lens == "opencv"
    pinholes = [k for k, name in enumerate(data.train.names)
                if not data.train.distortion[k].any()]
    assert len(pinholes) == 3  # 2 of SIMPLE_PINHOLE's and PINHOLE's 4 views are held out
    fisheye = tmp_path / "fisheye"
    write_dataset(fisheye, rng, "bin", camera_ids=(6,))
    data = load_dataset(fisheye, progress=False)
    assert data.train.lens == "fisheye"
    np.testing.assert_allclose(data.train.distortion[0], CAMERAS[6][1][4:], rtol=1e-6)


def test_model_folder_given_itself_and_photos_in_images_k(tmp_path, rng):
    """The path may be the model folder (sparse/0); images_2/ may hold PNG
    copies of JPEG photos."""
    _, images, _, poses = write_dataset(tmp_path, rng, "bin", sub="sparse/0")
    (tmp_path / "images_2").mkdir()
    for _, _, _, name in images.values():
        iio.imwrite(tmp_path / "images_2" / name.replace(".jpg", ".png"),
                    rng.integers(0, 256, (HEIGHT // 2, WIDTH // 2, 3), dtype=np.uint8))
    data = load_dataset(tmp_path / "sparse/0", 2, progress=False)
    assert data.train.images.shape[1:3] == (HEIGHT // 2, WIDTH // 2)
    np.testing.assert_allclose(data.train.intrinsics[0], np.array(CAMERAS[5][1][:4]) / 2,
                               rtol=1e-6)
    assert load_dataset(tmp_path / "sparse/0", 4, progress=False).train.images.shape[1] == 3


def edit_text(path: Path, old: str, new: str):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def bad_camera_line(line):
    def change(folder):
        path = folder / "sparse/0/cameras.txt"
        path.write_text(path.read_text().splitlines()[0] + "\n" + line + "\n")
    return change


def truncated(name: str, keep: int):
    def change(folder):
        path = folder / "sparse/0" / name
        path.write_bytes(path.read_bytes()[:keep])
    return change


BAD_MODELS = {  # kind, change, fragments
    "unknown model name": ("txt", bad_camera_line("5 FANCY 16 12 1 2 3"),
                           ["cameras.txt: line 2 (camera 5): model", "unknown camera model "
                            "'FANCY'", "OPENCV_FISHEYE"]),
    "unsupported model": ("txt", bad_camera_line("5 FULL_OPENCV 16 12" + " 1" * 12),
                          ["camera 5", "model: camera model FULL_OPENCV is not supported"]),
    "too few params": ("txt", bad_camera_line("5 OPENCV 16 12 14 15 8 6 0.1"),
                       ["cameras.txt: line 2 (camera 5): params", "OPENCV has 8 parameters",
                        "got 5"]),
    "params not numbers": ("txt", bad_camera_line("5 PINHOLE 16 12 14 15 eight 6"),
                           ["cameras.txt: line 2: PARAMS", "expected numbers"]),
    "zero focal": ("txt", bad_camera_line("5 PINHOLE 16 12 0 15 8 6"),
                   ["camera 5", "positive focal lengths"]),
    "unknown model id": ("bin", lambda folder: (folder / "sparse/0/cameras.bin").write_bytes(
        struct.pack("<QIiQQ", 1, 5, 99, 16, 12)), ["cameras.bin: camera 5: model",
                                                   "unknown camera model 99"]),
    "truncated cameras": ("bin", truncated("cameras.bin", 40),
                          ["cameras.bin: truncated", "the params of camera 5"]),
    "truncated images": ("bin", truncated("images.bin", 100),
                         ["images.bin: truncated", "image"]),
    "trailing bytes": ("bin", lambda folder: (folder / "sparse/0/points3D.bin").write_bytes(
        (folder / "sparse/0/points3D.bin").read_bytes() + b"xx"),
                       ["points3D.bin: 2 bytes after the last record"]),
    "unknown camera id": ("txt", lambda folder: edit_text(folder / "sparse/0/images.txt",
                                                          " 5 frame_10.jpg", " 7 frame_10.jpg"),
                          ["images.txt: image 1 (frame_10.jpg): camera_id 7 is not in"]),
    "short image line": ("txt", lambda folder: edit_text(folder / "sparse/0/images.txt",
                                                         " 5 frame_10.jpg", ""),
                         ["images.txt: line 2", "expected IMAGE_ID QW"]),
    "missing photo": ("bin", lambda folder: (folder / "images/frame_03.jpg").unlink(),
                      ["images.bin", "image 'frame_03.jpg' not found in"]),
    "no photo folder": ("bin", lambda folder: [p.unlink() for p in (folder / "images").iterdir()]
                        and (folder / "images").rmdir(), ["images.bin: no photo folder"]),
}


@pytest.mark.parametrize("kind, change, fragments", BAD_MODELS.values(), ids=BAD_MODELS.keys())
def test_bad_models_are_data_errors(tmp_path, rng, kind, change, fragments):
    write_dataset(tmp_path, rng, kind)
    change(tmp_path)
    with pytest.raises(DataError) as error:
        load_dataset(tmp_path, progress=False)
    for fragment in fragments:
        assert fragment in str(error.value), (fragment, str(error.value))


def test_cameras_of_two_sizes_are_refused(tmp_path, rng):
    cameras, images, points, _ = scene(rng, camera_ids=(1, 2))
    cameras[2] = ("PINHOLE", WIDTH * 2, HEIGHT, CAMERAS[2][1])
    write_text_model(tmp_path / "sparse", cameras, images, points)
    with pytest.raises(DataError, match="cameras.txt: cameras of 2 image sizes"):
        load_dataset(tmp_path, progress=False)


def test_every_camera_model_id_is_colmaps():
    for model_id, (name, params) in CAMERA_MODELS.items():
        camera = pycolmap.Camera.create_from_model_id(1, model_id, 10.0, 16, 12)
        assert camera.model.name == name and len(camera.params) == len(params)

"""Data loading: Blender, instant-ngp / nerfstudio, tiny-NeRF .npz and the
built-in scene, their values, split rules, and the errors users can cause.

Every fixture is written by the tests into tmp_path; one test reads the real
lego scene when ../shared is present.
"""

import json
import math
import warnings
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from clnerf.data import EVERY_8TH_HELD_OUT, OWN_TEST_SPLIT, load_dataset
from clnerf.data.cameras import box_from_cameras, focus_point, look_at, near_far_for_box
from clnerf.errors import DataError, UsageError

REPO = Path(__file__).resolve().parent.parent
LEGO_CANDIDATES = [
    Path("/work/shared/data/nerf_synthetic/lego"),
    REPO.parent / "shared/data/nerf_synthetic/lego",
]
ANGLE = 2 * math.atan(0.5)  # camera_angle_x whose focal is exactly the image width
SIZE = 8  # fixture images are SIZE x SIZE


# ----------------------------------------------------------------- fixtures


def poses(count: int, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Cameras float32 [count, 4, 4] on a ring at distance 4 around ``target``,
    a little above it, looking at it."""
    angles = np.arange(count) * 2 * math.pi / count
    eyes = np.asarray(target) + np.stack(
        [4 * np.cos(angles), 4 * np.sin(angles), np.ones(count)], axis=1
    )
    return look_at(eyes, np.asarray(target))


def random_rgba(rng, count: int, size: int = SIZE) -> list[np.ndarray]:
    return [rng.integers(0, 256, (size, size, 4), dtype=np.uint8) for _ in range(count)]


def write_json(path: Path, document) -> Path:
    path.write_text(json.dumps(document, indent=1))
    return path


def write_split(folder: Path, split: str, images) -> Path:
    """``folder/<split>/r_<i>.png`` and ``transforms_<split>.json`` naming
    them; odd frames are written without the ``.png``, as NeRF-synthetic does."""
    (folder / split).mkdir(parents=True, exist_ok=True)
    frames = []
    for index, (image, pose) in enumerate(zip(images, poses(len(images)))):
        iio.imwrite(folder / split / f"r_{index}.png", image)
        name = f"./{split}/r_{index}" + ("" if index % 2 else ".png")
        frames.append({"file_path": name, "rotation": 0.0, "transform_matrix": pose.tolist()})
    document = {"camera_angle_x": ANGLE, "frames": frames}
    return write_json(folder / f"transforms_{split}.json", document)


@pytest.fixture
def blender(tmp_path, rng):
    """A Blender folder with 10 training views and 3 test views."""
    write_split(tmp_path, "train", random_rgba(rng, 10))
    write_split(tmp_path, "test", random_rgba(rng, 3))
    return tmp_path


def write_ngp(folder: Path, images, frame_fields=None, **top_level) -> Path:
    """``folder/images/<i>.png`` and a ``transforms.json`` with ``top_level``
    fields and ``frame_fields[i]`` in frame i."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    frame_fields = frame_fields or [{}] * len(images)
    frames = []
    for index, (image, pose, fields) in enumerate(zip(images, poses(len(images)), frame_fields)):
        iio.imwrite(folder / "images" / f"{index:04d}.png", image)
        frames.append(
            {"file_path": f"images/{index:04d}.png", "transform_matrix": pose.tolist(), **fields}
        )
    return write_json(folder / "transforms.json", {**top_level, "frames": frames})


def write_npz(path: Path, images, focal=20.0, **overrides) -> Path:
    arrays = {
        "images": images,
        "poses": poses(len(images)),
        "focal": np.float64(focal),
        **overrides,
    }
    np.savez(path, **arrays)
    return path


# ------------------------------------------------------------ Blender values


def test_compositing_onto_the_chosen_background(tmp_path):
    image = np.zeros((SIZE, SIZE, 4), np.uint8)
    image[...] = (255, 0, 0, 102)  # red at alpha 0.4
    write_split(tmp_path, "train", [image] * 2)
    a = 102 / 255
    white = load_dataset(tmp_path)
    black = load_dataset(tmp_path, background=(0, 0, 0))
    grey = load_dataset(tmp_path, background=(0.5, 0.5, 0.5))
    np.testing.assert_allclose(white.train.images[0, 0, 0], [1, 1 - a, 1 - a], atol=1e-6)
    np.testing.assert_allclose(black.train.images[0, 0, 0], [a, 0, 0], atol=1e-6)
    np.testing.assert_allclose(
        grey.train.images[0, 0, 0], [a + 0.5 * (1 - a), 0.5 * (1 - a), 0.5 * (1 - a)], atol=1e-6
    )
    np.testing.assert_allclose(white.train.alpha, a, atol=1e-6)
    np.testing.assert_array_equal(black.background, np.float32([0, 0, 0]))


def test_downscale_averages_premultiplied_colour_and_alpha(tmp_path):
    # Columns alternate opaque red and fully transparent green: a 2x2 block
    # is half covered by red. Straight averaging would tint it with green.
    image = np.zeros((SIZE, SIZE, 4), np.uint8)
    image[:, 0::2] = (255, 0, 0, 255)
    image[:, 1::2] = (0, 255, 0, 0)
    write_split(tmp_path, "train", [image] * 2)
    data = load_dataset(tmp_path, downscale=2, background=(0, 0, 1))
    assert data.train.images.shape == (1, SIZE // 2, SIZE // 2, 3)
    np.testing.assert_allclose(data.train.alpha, 0.5)
    np.testing.assert_allclose(
        data.train.images, np.broadcast_to([0.5, 0, 0.5], data.train.images.shape), atol=1e-6
    )


def test_downscale_matches_a_block_mean_of_random_images(tmp_path, rng):
    images = random_rgba(rng, 2, size=12)
    write_split(tmp_path, "train", images)
    data = load_dataset(tmp_path, downscale=3, background=(0.2, 0.4, 0.6))
    straight = images[1] / np.float64(255)  # view 1 is the training view (0 is held out)
    alpha = straight[..., 3]
    premultiplied = straight[..., :3] * alpha[..., None]
    blocks = lambda x: x.reshape(4, 3, 4, 3, *x.shape[2:]).mean(axis=(1, 3))
    expected = blocks(premultiplied) + (1 - blocks(alpha))[..., None] * np.array([0.2, 0.4, 0.6])
    np.testing.assert_allclose(data.train.images[0], expected, atol=1e-5)
    np.testing.assert_allclose(data.train.alpha[0], blocks(alpha), atol=1e-6)


def test_focal_from_camera_angle_x_and_intrinsics_scaled_by_downscale(tmp_path, rng):
    write_split(tmp_path, "train", random_rgba(rng, 2, size=16))
    full = load_dataset(tmp_path)
    half = load_dataset(tmp_path, downscale=2)
    np.testing.assert_allclose(full.train.intrinsics, [[16, 16, 8, 8]], rtol=1e-6)
    np.testing.assert_allclose(half.train.intrinsics, [[8, 8, 4, 4]], rtol=1e-6)
    assert (half.height, half.width) == (8, 8)


def test_blender_own_test_split(blender):
    data = load_dataset(blender)
    assert data.split_rule == OWN_TEST_SPLIT
    assert data.name == blender.name and data.source == str(blender)
    assert data.train.num_views == 10 and data.test.num_views == 3
    assert data.train.names[:2] == ["./train/r_0.png", "./train/r_1"]
    assert data.test.names == ["./test/r_0.png", "./test/r_1", "./test/r_2.png"]
    assert data.train.images.dtype == data.train.alpha.dtype == data.train.poses.dtype == np.float32
    assert data.train.intrinsics.dtype == np.float32
    np.testing.assert_array_equal(data.train.poses, poses(10))
    np.testing.assert_array_equal(data.aabb_min, [-1.5] * 3)
    np.testing.assert_array_equal(data.aabb_max, [1.5] * 3)
    assert (data.near, data.far) == (2.0, 6.0)
    assert not data.exposure_varies


def test_blender_val_split_when_there_is_no_test_split(tmp_path, rng):
    write_split(tmp_path, "train", random_rgba(rng, 4))
    write_split(tmp_path, "val", random_rgba(rng, 2))
    data = load_dataset(tmp_path / "transforms_train.json")  # the file works as the folder does
    assert data.split_rule == OWN_TEST_SPLIT
    assert data.test.names == ["./val/r_0.png", "./val/r_1"]


def test_blender_every_8th_view_held_out_without_test_split(tmp_path, rng):
    images = random_rgba(rng, 17)
    write_split(tmp_path, "train", images)
    data = load_dataset(tmp_path)
    assert data.split_rule == EVERY_8TH_HELD_OUT
    assert data.test.names == ["./train/r_0.png", "./train/r_8.png", "./train/r_16.png"]
    assert data.train.num_views == 14 and "./train/r_9" in data.train.names
    np.testing.assert_array_equal(data.test.poses, poses(17)[[0, 8, 16]])
    expected = images[8] / np.float32(255)
    np.testing.assert_allclose(data.test.alpha[1], expected[..., 3], atol=1e-6)


def test_images_without_alpha_have_no_alpha(tmp_path, rng):
    rgb = [image[..., :3] for image in random_rgba(rng, 2)]
    write_split(tmp_path, "train", rgb)
    data = load_dataset(tmp_path)
    assert data.train.alpha is None
    np.testing.assert_allclose(data.train.images[0], rgb[1] / 255, atol=1e-6)


# ------------------------------------------------------- instant-ngp values


def test_ngp_top_level_intrinsics(tmp_path, rng):
    path = write_ngp(
        tmp_path, random_rgba(rng, 9), fl_x=10.0, fl_y=11.0, cx=3.5, cy=4.5, w=SIZE, h=SIZE
    )
    data = load_dataset(path)
    assert data.split_rule == EVERY_8TH_HELD_OUT
    assert data.test.names == ["images/0000.png", "images/0008.png"]
    np.testing.assert_allclose(data.train.intrinsics, np.tile([10, 11, 3.5, 4.5], (7, 1)))


def test_ngp_per_frame_intrinsics_override_the_top_level(tmp_path, rng):
    per_frame = [{"fl_x": 20.0 + index, "cx": 3.0} if index % 2 else {} for index in range(4)]
    write_ngp(tmp_path, random_rgba(rng, 4, size=16), per_frame, fl_x=16.0, w=16, h=16)
    data = load_dataset(tmp_path, downscale=2)
    # view 0 is held out; fl_y defaults to fl_x and cy to the image centre
    np.testing.assert_allclose(
        data.train.intrinsics, [[10.5, 10.5, 1.5, 4], [8, 8, 4, 4], [11.5, 11.5, 1.5, 4]]
    )


@pytest.mark.parametrize("aabb_scale", [1, 2, 16])
def test_ngp_camera_angle_and_box_from_aabb_scale(tmp_path, rng, aabb_scale):
    """aabb_scale 1: instant-ngp's unit cube is the box; above 1 the scene is
    unbounded and the unit cube its foreground (instant-ngp's scale 0.33)."""
    write_ngp(tmp_path, random_rgba(rng, 3), camera_angle_x=ANGLE, aabb_scale=aabb_scale)
    data = load_dataset(tmp_path)
    np.testing.assert_allclose(data.train.intrinsics[0], [SIZE, SIZE, SIZE / 2, SIZE / 2])
    np.testing.assert_allclose(data.aabb_max, [0.5 / 0.33] * 3, rtol=1e-6)
    np.testing.assert_allclose(data.aabb_min, [-0.5 / 0.33] * 3, rtol=1e-6)
    assert data.unbounded == (aabb_scale > 1)
    assert not data.exposure_varies  # RGBA renders, whatever their box


def test_nerfstudio_photos_are_unbounded_masked_objects_are_not(tmp_path, rng):
    write_ngp(tmp_path / "photos", [image[..., :3] for image in random_rgba(rng, 3)], fl_x=8.0)
    write_ngp(tmp_path / "masked", random_rgba(rng, 3), fl_x=8.0)
    photos, masked = load_dataset(tmp_path / "photos"), load_dataset(tmp_path / "masked")
    assert photos.unbounded and photos.exposure_varies
    assert not masked.unbounded and not masked.exposure_varies


def test_ngp_offset_moves_the_box_as_instant_ngp_cycles_axes(tmp_path, rng):
    write_ngp(tmp_path, random_rgba(rng, 3), fl_x=8.0, scale=0.5, offset=[0.0, 0.5, 1.0])
    data = load_dataset(tmp_path)
    # ngp space = (y, z, x) * scale + offset; the box is 0.5 +- 0.5 there
    np.testing.assert_allclose((data.aabb_min + data.aabb_max) / 2, [-1, 1, 0])
    np.testing.assert_allclose(data.aabb_max - data.aabb_min, [2, 2, 2])


def test_nerfstudio_box_derived_from_cameras(tmp_path, rng):
    # nerfstudio writes no aabb_scale: the box comes from the cameras
    write_ngp(tmp_path, random_rgba(rng, 6), fl_x=8.0, camera_model="OPENCV")
    data = load_dataset(tmp_path)
    np.testing.assert_allclose((data.aabb_min + data.aabb_max) / 2, 0, atol=1e-5)
    assert data.near < 4 < data.far


def test_box_around_the_point_the_cameras_look_at():
    cameras = poses(8, target=(1.0, 2.0, 3.0))
    intrinsics = np.tile(np.float32([10, 10, 5, 5]), (8, 1))  # half field of view: tan = 0.5
    np.testing.assert_allclose(focus_point(cameras), [1, 2, 3], atol=1e-5)
    low, high = box_from_cameras(cameras, intrinsics, 10, 10, "test")
    np.testing.assert_allclose((low + high) / 2, [1, 2, 3], atol=1e-5)
    np.testing.assert_allclose(
        high - low, np.sqrt(17) * np.ones(3), rtol=1e-5
    )  # 2 * sqrt(4^2 + 1) * 0.5
    near, far = near_far_for_box(cameras, low, high)
    assert 0 < near < np.sqrt(17) < far


def test_box_around_cameras_looking_outward():
    outward = poses(4)
    outward[:, :3, :3] = outward[:, :3, :3] @ np.diag([-1, 1, -1]).astype(np.float32)  # turn around
    assert focus_point(outward) is None
    low, high = box_from_cameras(
        outward, np.tile(np.float32([10, 10, 5, 5]), (4, 1)), 10, 10, "test"
    )
    np.testing.assert_allclose((low + high) / 2, [0, 0, 1], atol=1e-5)
    np.testing.assert_allclose(high - low, 8 * np.ones(3), rtol=1e-5)


# ----------------------------------------------------------------- npz values


def test_npz_values_intrinsics_and_split(tmp_path, rng):
    images = rng.random((9, SIZE, SIZE, 3)).astype(np.float32)
    data = load_dataset(write_npz(tmp_path / "tiny.npz", images, focal=12.0), downscale=2)
    assert data.name == "tiny" and data.split_rule == EVERY_8TH_HELD_OUT
    assert data.train.alpha is None and data.test.num_views == 2
    assert not data.exposure_varies  # renders without alpha
    np.testing.assert_allclose(data.train.intrinsics, np.tile([6, 6, 2, 2], (7, 1)))
    expected = images[[0, 8]].reshape(2, 4, 2, 4, 2, 3).mean(axis=(2, 4))
    np.testing.assert_allclose(data.test.images, expected, atol=1e-6)
    np.testing.assert_array_equal(data.test.poses, poses(9)[[0, 8]])


def test_npz_uint8_images(tmp_path, rng):
    images = rng.integers(0, 256, (3, SIZE, SIZE, 3), dtype=np.uint8)
    data = load_dataset(write_npz(tmp_path / "bytes.npz", images))
    np.testing.assert_allclose(data.test.images[0], images[0] / 255, atol=1e-6)


# ------------------------------------------------------------ built-in scene


@pytest.fixture(scope="module")
def builtin():
    return load_dataset(None)


def test_builtin_shapes_and_split(builtin):
    assert builtin.name == "builtin" and builtin.split_rule == EVERY_8TH_HELD_OUT
    assert builtin.train.images.shape == (87, 100, 100, 3)
    assert builtin.test.images.shape == (13, 100, 100, 3)
    assert builtin.train.alpha.shape == (87, 100, 100)
    assert builtin.train.poses.shape == (87, 4, 4) and builtin.test.intrinsics.shape == (13, 4)
    assert builtin.test.names[:2] == ["view_000", "view_008"]
    for array in (
        builtin.train.images,
        builtin.train.alpha,
        builtin.train.poses,
        builtin.train.intrinsics,
    ):
        assert array.dtype == np.float32
    assert builtin.train.images.min() >= 0 and builtin.train.images.max() <= 1
    np.testing.assert_array_equal(builtin.aabb_min, [-1.5] * 3)
    assert 0 < builtin.near < builtin.far


def test_builtin_alpha_has_background_and_solid_pixels_in_every_view(builtin):
    alpha = np.concatenate([builtin.train.alpha, builtin.test.alpha])
    assert (alpha.reshape(100, -1) == 0).any(axis=1).all()
    assert (alpha.reshape(100, -1) == 1).any(axis=1).all()
    background = alpha == 0
    np.testing.assert_array_equal(
        np.concatenate([builtin.train.images, builtin.test.images])[background], 1.0
    )


def test_builtin_views_differ_and_cameras_look_at_the_origin(builtin):
    images = builtin.train.images
    assert np.abs(images[0] - images[1]).mean() > 0.01
    eyes = builtin.train.poses[:, :3, 3]
    forward = -builtin.train.poses[:, :3, 2]
    np.testing.assert_allclose(np.linalg.norm(eyes, axis=1), 4.0, rtol=1e-5)
    np.testing.assert_allclose(forward, -eyes / 4.0, atol=1e-5)
    assert (eyes[:, 2] > 0).all()


def test_builtin_is_deterministic_by_seed(builtin):
    again = load_dataset(None)
    other = load_dataset(None, seed=1)
    np.testing.assert_array_equal(again.train.images, builtin.train.images)
    assert np.abs(other.train.images - builtin.train.images).mean() > 0.01
    np.testing.assert_array_equal(other.train.poses, builtin.train.poses)


def test_builtin_downscale_is_a_block_mean_and_background_is_selectable(builtin):
    half = load_dataset(None, downscale=2, background=(0, 0, 0))
    assert half.train.images.shape == (87, 50, 50, 3)
    np.testing.assert_allclose(half.train.intrinsics, builtin.train.intrinsics / 2)
    alpha = builtin.train.alpha
    premultiplied = builtin.train.images - (1 - alpha)[..., None]  # the white background removed
    blocks = lambda x: x.reshape(87, 50, 2, 50, 2, *x.shape[3:]).mean(axis=(2, 4))
    np.testing.assert_allclose(half.train.alpha, blocks(alpha), atol=1e-5)
    np.testing.assert_allclose(half.train.images, blocks(premultiplied), atol=1e-5)


# -------------------------------------------------------------------- errors


def assert_data_error(*patterns, call):
    """``call()`` raises DataError whose message contains every pattern."""
    with pytest.raises(DataError) as caught:
        call()
    for pattern in patterns:
        assert pattern in str(caught.value), f"{pattern!r} not in {str(caught.value)!r}"


def edit_train_json(folder: Path, edit) -> Path:
    """Apply ``edit`` to the document of ``transforms_train.json``."""
    path = folder / "transforms_train.json"
    document = json.loads(path.read_text())
    edit(document)
    return write_json(path, document)


def test_missing_path(tmp_path):
    assert_data_error(
        "nothing-here", "no such file", call=lambda: load_dataset(tmp_path / "nothing-here")
    )


def test_empty_folder(tmp_path):
    assert_data_error(str(tmp_path), "empty", call=lambda: load_dataset(tmp_path))


def test_folder_without_transforms(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    assert_data_error(
        str(tmp_path),
        "transforms_train.json",
        "transforms.json",
        call=lambda: load_dataset(tmp_path),
    )


def test_unknown_file_kind(tmp_path):
    (tmp_path / "scene.obj").write_text("v 0 0 0")
    assert_data_error(
        "scene.obj", "unknown kind", call=lambda: load_dataset(tmp_path / "scene.obj")
    )


def test_malformed_json_names_the_line(blender):
    path = blender / "transforms_train.json"
    lines = path.read_text().splitlines()
    lines[2] += " oops"  # line 3
    path.write_text("\n".join(lines))
    assert_data_error(
        "transforms_train.json", "malformed JSON at line 3", call=lambda: load_dataset(blender)
    )


def test_json_that_is_not_an_object(tmp_path):
    write_json(tmp_path / "transforms.json", [1, 2, 3])
    assert_data_error("transforms.json", "JSON object", call=lambda: load_dataset(tmp_path))


@pytest.mark.parametrize(
    "edit, patterns",
    [
        (lambda d: d.pop("frames"), ["'frames'"]),
        (lambda d: d.update(frames=[]), ["frames is empty"]),
        (lambda d: d.update(frames={"a": 1}), ["frames: expected a list"]),
        (lambda d: d["frames"][2].pop("transform_matrix"), ["frames[2]", "'transform_matrix'"]),
        (lambda d: d["frames"][1].pop("file_path"), ["frames[1]", "'file_path'"]),
        (lambda d: d["frames"][3].update(file_path=7), ["frames[3].file_path", "file name"]),
        (
            lambda d: d["frames"][0].update(transform_matrix=[[1, 0, 0, 0]] * 3),
            ["frames[0].transform_matrix", "4x4", "(3, 4)"],
        ),
        (
            lambda d: d["frames"][0].update(transform_matrix=[[1, 0], [0, 1, 0]]),
            ["frames[0].transform_matrix", "4x4"],
        ),
        (
            lambda d: d["frames"][4]["transform_matrix"][1].__setitem__(2, "x"),
            ["frames[4].transform_matrix", "numbers"],
        ),
        (
            lambda d: d["frames"][4]["transform_matrix"][1].__setitem__(2, float("nan")),
            ["frames[4].transform_matrix", "finite"],
        ),
        (
            lambda d: d["frames"][5]["transform_matrix"].__setitem__(3, [0, 0, 1, 1]),
            ["frames[5].transform_matrix", "bottom row"],
        ),
        (lambda d: d.pop("camera_angle_x"), ["frames[0]", "camera_angle_x"]),
        (lambda d: d.update(camera_angle_x=0), ["camera_angle_x", "positive"]),
        (lambda d: d.update(camera_angle_x=-0.5), ["camera_angle_x", "positive"]),
        (lambda d: d.update(camera_angle_x=4.0), ["camera_angle_x", "below pi"]),
        (lambda d: d.update(camera_angle_x="wide"), ["camera_angle_x", "finite number"]),
        (lambda d: d["frames"][6].update(fl_x=-3), ["frames[6].fl_x", "positive"]),
        (lambda d: d["frames"][6].update(fl_x=0), ["frames[6].fl_x", "positive"]),
        (
            lambda d: d["frames"][7].update(file_path="./train/r_99"),
            ["frames[7].file_path", "not found", "r_99.png"],
        ),
    ],
)
def test_bad_transforms_fields(blender, edit, patterns):
    edit_train_json(blender, edit)
    assert_data_error("transforms_train.json", *patterns, call=lambda: load_dataset(blender))


def test_declared_size_must_match_the_image(tmp_path, rng):
    write_ngp(tmp_path, random_rgba(rng, 3), fl_x=8.0, w=SIZE * 2, h=SIZE)
    assert_data_error(
        "transforms.json", "frames[1]", "w is 16", "0001.png", call=lambda: load_dataset(tmp_path)
    )


def test_truncated_image(blender):
    image = blender / "train" / "r_3.png"
    image.write_bytes(image.read_bytes()[:60])
    assert_data_error("r_3.png", "not a readable image", call=lambda: load_dataset(blender))


def test_file_that_is_not_an_image(blender):
    (blender / "test" / "r_1.png").write_text("not a picture")
    assert_data_error("r_1.png", "not a readable image", call=lambda: load_dataset(blender))


def test_images_of_mixed_sizes_within_a_split(tmp_path, rng):
    write_split(tmp_path, "train", random_rgba(rng, 3) + random_rgba(rng, 1, size=SIZE * 2))
    assert_data_error(
        "r_3.png", "16x16", "all images must have one size", call=lambda: load_dataset(tmp_path)
    )


def test_images_of_mixed_sizes_across_splits(tmp_path, rng):
    write_split(tmp_path, "train", random_rgba(rng, 2))
    write_split(tmp_path, "test", random_rgba(rng, 2, size=SIZE * 2))
    assert_data_error("r_0.png", "16x16", "8x8", call=lambda: load_dataset(tmp_path))


def test_downscale_that_does_not_divide_the_image(blender):
    assert_data_error(
        "r_0.png", "downscale 3", "8x8", call=lambda: load_dataset(blender, downscale=3)
    )


def test_downscale_that_does_not_divide_the_builtin_scene():
    assert_data_error("built-in", "downscale 3", call=lambda: load_dataset(None, downscale=3))


@pytest.mark.parametrize("downscale", [0, -2, 1.5, True])
def test_downscale_must_be_a_positive_integer(downscale):
    with pytest.raises(UsageError, match="downscale"):
        load_dataset(None, downscale=downscale)


@pytest.mark.parametrize("background", [(1, 1), (0, 0, 2), "white"])
def test_background_must_be_rgb_in_unit_range(background):
    with pytest.raises(UsageError, match="background"):
        load_dataset(None, background=background)


def test_image_paths_outside_the_folder(tmp_path, rng):
    dataset = tmp_path / "scene"
    write_split(dataset, "train", random_rgba(rng, 2))
    iio.imwrite(tmp_path / "stray.png", random_rgba(rng, 1)[0])
    for outside in ("../stray.png", str(tmp_path / "stray.png")):
        edit_train_json(dataset, lambda d: d["frames"][1].update(file_path=outside))
        assert_data_error(
            "frames[1].file_path", "outside the dataset folder", call=lambda: load_dataset(dataset)
        )
        assert load_dataset(dataset, allow_outside=True).train.names == [outside]


def test_dotdot_that_stays_inside_the_folder_is_fine(tmp_path, rng):
    write_split(tmp_path, "train", random_rgba(rng, 2))
    edit_train_json(tmp_path, lambda d: d["frames"][1].update(file_path="./test/../train/r_1.png"))
    assert load_dataset(tmp_path).train.num_views == 1


def test_ngp_lens_distortion_is_used_without_a_warning(tmp_path, rng):
    write_ngp(tmp_path, random_rgba(rng, 9), fl_x=8.0, k1=-0.1, k2=0.02, p1=1e-3, p2=-2e-3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = load_dataset(str(tmp_path))
    assert data.train.lens == data.test.lens == "opencv"
    np.testing.assert_allclose(data.train.distortion, [[-0.1, 0.02, 1e-3, -2e-3, 0.0]] * 7,
                               rtol=1e-6)


def test_nerfstudio_per_frame_distortion_overrides_the_top_level(tmp_path, rng):
    fields = [{}, {"k1": 0.05, "k3": 0.01}, {"k1": 0.0}]
    write_ngp(tmp_path, random_rgba(rng, 3), fields, fl_x=8.0, camera_model="OPENCV", k1=-0.1)
    data = load_dataset(tmp_path)
    np.testing.assert_allclose(data.train.distortion, [[0.05, 0, 0, 0, 0.01], [0.0] * 5])
    np.testing.assert_allclose(data.test.distortion, [[-0.1, 0, 0, 0, 0]])


@pytest.mark.parametrize("fisheye", [{"camera_model": "OPENCV_FISHEYE"}, {"is_fisheye": True}],
                         ids=["nerfstudio", "instant-ngp"])
def test_fisheye_lens(tmp_path, rng, fisheye):
    write_ngp(tmp_path, random_rgba(rng, 2), fl_x=8.0, k1=0.05, k2=-0.01, k3=0.002, k4=-1e-4,
              **fisheye)
    data = load_dataset(tmp_path)
    assert data.train.lens == "fisheye"
    np.testing.assert_allclose(data.train.distortion, [[0.05, -0.01, 0.002, -1e-4]])


def test_pinhole_camera_models_have_no_lens(tmp_path, rng):
    write_ngp(tmp_path, random_rgba(rng, 2), fl_x=8.0, camera_model="OPENCV", k1=0.0)
    data = load_dataset(tmp_path)
    assert data.train.lens == "pinhole" and data.train.distortion is None


@pytest.mark.parametrize("fields, patterns", [
    ({"camera_model": "EQUIRECTANGULAR"}, ["camera_model 'EQUIRECTANGULAR' is not supported",
                                           "OPENCV_FISHEYE"]),
    ({"k4": 0.01}, ["frames[0]: k4 is 0.01", "belongs to the fisheye model"]),
    ({"is_fisheye": True, "p1": 0.01}, ["frames[0]: p1 is 0.01", "fisheye model", "k1..k4"]),
    ({"is_fisheye": "yes"}, ["is_fisheye: expected true or false"]),
    ({"k1": "strong"}, ["k1: expected a finite number"]),
    ({"k1": -0.9}, ["the opencv lens distortion (k1 -0.9", "cannot be inverted over the 8x8",
                    "folds over"]),
], ids=["equirectangular", "k4 in a perspective lens", "p1 in a fisheye", "is_fisheye not a bool",
        "k1 not a number", "lens folding inside the image"])
def test_bad_lens_fields(tmp_path, rng, fields, patterns):
    write_ngp(tmp_path, random_rgba(rng, 2), fl_x=8.0, **fields)
    assert_data_error("transforms.json", *patterns, call=lambda: load_dataset(tmp_path))


def test_a_single_view_cannot_be_split(tmp_path, rng):
    write_ngp(tmp_path, random_rgba(rng, 1), fl_x=8.0)
    assert_data_error("transforms.json", "at least 2", call=lambda: load_dataset(tmp_path))


@pytest.mark.parametrize(
    "arrays, patterns",
    [
        ({"focal": np.float64(-1.0)}, ["focal", "positive"]),
        ({"focal": np.ones(3)}, ["focal", "one number"]),
        ({"poses": np.zeros((5, 4, 4))}, ["poses", "[3, 4, 4]"]),
        ({"poses": np.zeros((3, 3, 4))}, ["poses[0]", "4x4"]),
        ({"images": np.zeros((3, SIZE, SIZE, 4))}, ["images", "[N, H, W, 3]"]),
        ({"images": np.full((3, SIZE, SIZE, 3), 2.0)}, ["images", "[0, 1]"]),
    ],
)
def test_bad_npz_arrays(tmp_path, rng, arrays, patterns):
    path = write_npz(tmp_path / "bad.npz", **{"images": rng.random((3, SIZE, SIZE, 3)), **arrays})
    assert_data_error("bad.npz", *patterns, call=lambda: load_dataset(path))


def test_npz_missing_array(tmp_path, rng):
    path = tmp_path / "partial.npz"
    np.savez(path, images=rng.random((3, SIZE, SIZE, 3)), poses=poses(3))
    assert_data_error("partial.npz", "focal", call=lambda: load_dataset(path))


def test_npz_that_is_not_an_archive(tmp_path):
    path = tmp_path / "broken.npz"
    path.write_bytes(b"PK\x03\x04 not really a zip")
    assert_data_error("broken.npz", "not a readable .npz", call=lambda: load_dataset(path))


# ---------------------------------------------------------------- real data


def test_lego_at_downscale_8():
    lego = next(
        (path for path in LEGO_CANDIDATES if (path / "transforms_train.json").is_file()), None
    )
    if lego is None:
        pytest.skip(
            "the lego scene is not present in /work/shared or ../shared (next to the repository)"
        )
    data = load_dataset(lego, downscale=8, progress=False)
    assert data.split_rule == OWN_TEST_SPLIT  # the official test split, as published tables
    assert (data.train.num_views, data.test.num_views) == (90, 200)
    assert data.train.images.shape[1:] == (100, 100, 3)
    np.testing.assert_allclose(data.train.intrinsics[:, :2], 138.888, rtol=1e-4)
    np.testing.assert_allclose(data.train.intrinsics[:, 2:], 50.0)
    assert 0.1 < data.train.alpha.mean() < 0.6

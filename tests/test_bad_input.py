"""Bad input through the command line: every failure a user can cause gives
a short message naming the file and the field, exit status 2 for usage and
data errors (1 for others), and no traceback unless --debug.

Each case runs ``clnerf.cli.main`` on a broken copy of a small fixture: a
Blender folder of four 8x8 images, or a checkpoint trained for two steps.
"""

import dataclasses
import json
import math
import shutil
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pyopencl as cl
import pytest

from clnerf import cli, runtime
from clnerf.cli import main
from clnerf.data.cameras import look_at
from clnerf.run.record import TRAIN_CONFIG_RULES
from clnerf.run.step import TrainConfig

FAST = ["--model", "tiny", "--batch-rays", "64", "--samples", "8", "--quiet"]
SIZE = 8  # fixture images are SIZE x SIZE
TRAIN_JSON = "transforms_train.json"


def fails(capsys, argv, status: int, *fragments: str) -> str:
    """Run the CLI on ``argv``; check the exit status, that stderr holds each
    fragment and no traceback; return stderr."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == status, err
    for fragment in fragments:
        assert fragment in err, f"{fragment!r} not in {err!r}"
    assert "Traceback" not in err
    return err


# ----------------------------------------------------------------- fixtures


def write_image(path: Path, size: int = SIZE, seed: int = 0):
    rng = np.random.default_rng(seed)
    iio.imwrite(path, rng.integers(0, 256, (size, size, 4), dtype=np.uint8))


@pytest.fixture
def blender(tmp_path) -> Path:
    """``tmp_path/scene``: a Blender folder of 4 training views (one held out)."""
    folder = tmp_path / "scene"
    (folder / "train").mkdir(parents=True)
    angles = np.arange(4) * math.pi / 2
    eyes = np.stack([4 * np.cos(angles), 4 * np.sin(angles), np.ones(4)], axis=1)
    frames = []
    for index, pose in enumerate(look_at(eyes, np.zeros(3))):
        write_image(folder / "train" / f"r_{index}.png", seed=index)
        frames.append({"file_path": f"./train/r_{index}", "transform_matrix": pose.tolist()})
    write_json(folder / TRAIN_JSON, {"camera_angle_x": 0.69, "frames": frames})
    return folder


def write_json(path: Path, document):
    path.write_text(json.dumps(document))


def edit_json(path: Path, change):
    document = json.loads(path.read_text())
    change(document)
    write_json(path, document)


def set_frame(index: int, **fields):
    return lambda document: document["frames"][index].update(fields)


def drop(key: str, index: int | None = None):
    def change(document):
        del (document if index is None else document["frames"][index])[key]
    return change


# ------------------------------------------------------------ data and files


def missing_folder(folder):
    return folder.parent / "nowhere", ["nowhere", "no such file or folder"]


def empty_folder(folder):
    (folder.parent / "empty").mkdir()
    return folder.parent / "empty", ["empty", "the folder is empty"]


def no_transforms_file(folder):
    (folder / TRAIN_JSON).unlink()
    return folder, [str(folder), f"no {TRAIN_JSON}"]


def malformed_json(folder):
    (folder / TRAIN_JSON).write_text('{"frames": [')
    return folder, [TRAIN_JSON, "malformed JSON at line 1"]


def not_an_object(folder):
    (folder / TRAIN_JSON).write_text("[1, 2]")
    return folder, [TRAIN_JSON, "expected a JSON object"]


def json_edit(change, *fragments):
    def case(folder):
        edit_json(folder / TRAIN_JSON, change)
        return folder, [TRAIN_JSON, *fragments]
    return case


def image_edit(index: int, write, *fragments):
    def case(folder):
        write(folder / "train" / f"r_{index}.png")
        return folder, [f"r_{index}.png", *fragments]
    return case


def truncate(path: Path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


DATA_CASES = {
    "missing folder": missing_folder,
    "empty folder": empty_folder,
    "no transforms file": no_transforms_file,
    "malformed JSON": malformed_json,
    "JSON not an object": not_an_object,
    "missing frames": json_edit(drop("frames"), "missing key 'frames'"),
    "frames not a list": json_edit(lambda d: d.update(frames={}), "frames: expected a list"),
    "empty frame list": json_edit(lambda d: d.update(frames=[]), "frames is empty"),
    "missing matrix": json_edit(drop("transform_matrix", 1), "frames[1]", "'transform_matrix'"),
    "missing file_path": json_edit(drop("file_path", 0), "frames[0]", "'file_path'"),
    "3x4 matrix": json_edit(set_frame(1, transform_matrix=np.eye(4)[:3].tolist()),
                            "frames[1].transform_matrix", "4x4"),
    "NaN in matrix": json_edit(set_frame(2, transform_matrix=[[math.nan] * 4] * 4),
                               "frames[2].transform_matrix", "finite"),
    "infinity in matrix": json_edit(set_frame(2, transform_matrix=[[math.inf] * 4] * 4),
                                    "frames[2].transform_matrix", "finite"),
    "matrix of strings": json_edit(set_frame(0, transform_matrix=[["a"] * 4] * 4),
                                   "frames[0].transform_matrix", "matrix of numbers"),
    "missing camera angle": json_edit(drop("camera_angle_x"), "camera_angle_x or fl_x"),
    "zero camera angle": json_edit(lambda d: d.update(camera_angle_x=0), "camera_angle_x",
                                   "positive"),
    "negative camera angle": json_edit(lambda d: d.update(camera_angle_x=-0.5),
                                       "camera_angle_x", "positive"),
    "camera angle not a number": json_edit(lambda d: d.update(camera_angle_x="wide"),
                                           "camera_angle_x", "finite number"),
    "zero focal": json_edit(lambda d: d.update(fl_x=0), "fl_x", "positive"),
    "negative focal in a frame": json_edit(set_frame(1, fl_x=-10), "frames[1].fl_x", "positive"),
    "missing image": image_edit(2, Path.unlink, "frames[2].file_path", "not found"),
    "truncated image": image_edit(1, truncate, "not a readable image"),
    "non-image file": image_edit(1, lambda p: p.write_text("not a picture"),
                                 "not a readable image"),
    "images of mixed sizes": image_edit(3, lambda p: write_image(p, 2 * SIZE), "one size"),
}


@pytest.mark.parametrize("case", DATA_CASES.values(), ids=DATA_CASES.keys())
def test_bad_dataset_is_a_data_error(blender, capsys, tmp_path, case):
    data, fragments = case(blender)
    fails(capsys, ["train", data, "--out", tmp_path / "run", "--steps", 1, *FAST], 2,
          "clnerf: error:", *fragments)
    assert not (tmp_path / "run").exists()


def test_downscale_that_does_not_divide_the_images(blender, capsys, tmp_path):
    fails(capsys, ["train", blender, "--out", tmp_path / "run", "--downscale", 3, *FAST], 2,
          "r_1.png", "downscale 3 does not divide the image size 8x8")


def write_npz(path: Path, **overrides) -> Path:
    arrays = {"images": np.zeros((4, SIZE, SIZE, 3), np.uint8),
              "poses": np.tile(np.eye(4, dtype=np.float32), (4, 1, 1)), "focal": 10.0,
              **overrides}
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


@pytest.mark.parametrize("overrides, fragments", [
    ({"focal": None}, ["missing array(s) focal"]),
    ({"focal": 0.0}, ["focal", "positive"]),
    ({"focal": -3.0}, ["focal", "positive"]),
    ({"poses": np.zeros((4, 3, 4))}, ["poses[0]", "4x4"]),
    ({"images": np.array([None] * 4, dtype=object)}, ["allow_pickle=False"]),
])
def test_bad_tiny_nerf_npz_is_a_data_error(tmp_path, capsys, overrides, fragments):
    data = write_npz(tmp_path / "tiny.npz", **overrides)
    fails(capsys, ["train", data, "--out", tmp_path / "run", *FAST], 2, "tiny.npz", *fragments)


@pytest.mark.parametrize("outside", ["../stray.png", "ABSOLUTE"])
def test_image_paths_outside_the_folder_need_allow_outside(blender, capsys, tmp_path, outside):
    write_image(tmp_path / "stray.png")
    outside = str(tmp_path / "stray.png") if outside == "ABSOLUTE" else outside
    edit_json(blender / TRAIN_JSON, set_frame(1, file_path=outside))
    fails(capsys, ["train", blender, "--out", tmp_path / "run", "--steps", 1, *FAST], 2,
          "frames[1].file_path", "outside the dataset folder", "--allow-outside")
    assert main(["train", str(blender), "--out", str(tmp_path / "run"), "--steps", "1",
                 "--allow-outside", *FAST]) == 0


# ------------------------------------------------------------ command line


@pytest.mark.parametrize("argv, fragments", [
    (["train", "--frobnicate"], ["unrecognized arguments: --frobnicate"]),
    (["train", "--minutes", "-1"], ["--minutes", "expected a number > 0"]),
    (["train", "--minutes", "0"], ["--minutes", "expected a number > 0"]),
    (["train", "--minutes", "nan"], ["--minutes", "finite"]),
    (["train", "--minutes", "soon"], ["--minutes", "expected a number"]),
    (["train", "--minutes", "1", "--steps", "5"], ["--steps", "not allowed with"]),
    (["train", "--steps", "0"], ["--steps", "expected an integer >= 1"]),
    (["train", "--steps", "2.5"], ["--steps", "expected an integer"]),
    (["train", "--downscale", "0"], ["--downscale", "expected an integer >= 1"]),
    (["train", "--batch-rays", "-8"], ["--batch-rays", "expected an integer >= 1"]),
    (["train", "--lr", "0"], ["--lr", "expected a number > 0"]),
    (["train", "--checkpoint-every", "0"], ["--checkpoint-every", "expected a number > 0"]),
    (["train", "--seed", "-1"], ["--seed", "[0, 2^64 - 1]"]),
    (["train", "--background", "pink"], ["--background", "R,G,B"]),
    (["train", "--background", "0,0,2"], ["--background", "[0, 1]"]),
    (["train", "--model", "nerfacto"], ["--model", "invalid choice"]),
    (["render", "ckpt", "--orbit", "0", "--out", "x"], ["--orbit"]),
    (["render", "ckpt", "--orbit", "3", "--out", "x", "--video", "a.avi"],
     ["--video", ".gif or .mp4"]),
    (["render", "ckpt", "--out", "x"], ["one of the arguments --poses --orbit is required"]),
    (["eval"], ["checkpoint"]),
    (["render", "ckpt", "--orbit", "3", "--out", "x", "--depth-scale", "0"],
     ["--depth-scale", "expected a number > 0"]),
    (["export"], ["mesh", "points"]),
    (["export", "mesh", "ckpt"], ["--out"]),
    (["export", "mesh", "ckpt", "--out", "m.ply", "--resolution", "1"],
     ["--resolution", "expected an integer >= 2"]),
    (["export", "mesh", "ckpt", "--out", "m.ply", "--threshold", "-2"],
     ["--threshold", "expected a number > 0"]),
    (["export", "mesh", "ckpt", "--out", "m.ply", "--box", "0", "0", "0", "1", "1"],
     ["--box", "expected 6 arguments"]),
    (["export", "mesh", "ckpt", "--out", "m.ply", "--box", "0", "0", "0", "1", "1", "inf"],
     ["--box", "finite"]),
    (["export", "mesh", "ckpt", "--out", "m.stl"], ["--out m.stl", ".ply or .obj"]),
    (["export", "points", "ckpt", "--out", "p.obj"], ["--out p.obj", ".ply"]),
    (["export", "points", "ckpt", "--out", "p.ply", "--max-points", "0"],
     ["--max-points", "expected an integer >= 1"]),
    (["frobnicate"], ["invalid choice"]),
])
def test_bad_arguments_exit_2_with_usage(capsys, argv, fragments):
    fails(capsys, argv, 2, "usage: clnerf", *fragments)


def test_train_without_out_writes_a_new_folder_under_runs(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for expected in ("runs/builtin", "runs/builtin-2"):
        assert main(["train", "--steps", "1", *FAST[:-1]]) == 0
        captured = capsys.readouterr()
        assert f"no --out given: writing a new run folder, {expected}" in captured.err
        assert json.loads(captured.out.splitlines()[-1])["out"] == expected
        assert (tmp_path / expected / "checkpoint.npz").is_file()


def test_out_that_is_a_file_is_refused(capsys, tmp_path):
    (tmp_path / "run").write_text("")
    fails(capsys, ["train", "--out", tmp_path / "run"], 2, "--out", "expected a folder")


# ------------------------------------------------------------ checkpoints


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """checkpoint.npz of a two-step run on the built-in scene."""
    out = tmp_path_factory.mktemp("trained")
    assert main(["train", "--out", str(out), "--steps", "2", *FAST]) == 0
    return out / "checkpoint.npz"


def arrays_of(path: Path) -> dict:
    with np.load(path) as npz:
        return {key: npz[key] for key in npz.files}


def rewritten(trained: Path, folder: Path, change) -> Path:
    """A copy of the checkpoint ``trained`` in ``folder`` with ``change``
    applied to its dict of arrays."""
    arrays = arrays_of(trained)
    change(arrays)
    path = folder / "checkpoint.npz"
    np.savez(path, **arrays)
    return path


def run_edit(change):
    """A change of the checkpoint's run record."""
    def change_arrays(arrays):
        run = json.loads(str(arrays["run"]))
        change(run)
        arrays["run"] = np.array(json.dumps(run))
    return change_arrays


def set_in(*keys_and_value):
    *keys, last, value = keys_and_value

    def change(record):
        for key in keys:
            record = record[key]
        record[last] = value
    return change


def narrower_model(run):
    """A run record whose model config, stored and overridden, asks for 64 wide layers."""
    run["model_config"]["width"] = run["train_config"]["model_config"]["width"] = 64


def remove(name: str):
    return lambda arrays: arrays.pop(name)


def replace(name: str, value):
    return lambda arrays: arrays.update({name: value})


CHECKPOINT_CASES = {
    "version 3": (replace("version", np.array(3)), ["field 'version' is 3", "version 2"]),
    "version 1": (replace("version", np.array(1)), ["field 'version' is 1", "no occupancy grid"]),
    "no version": (remove("version"), ["field 'version' is None"]),
    "another format": (replace("format", np.array("other")), ["not a clnerf checkpoint"]),
    "pickled object": (replace("evil", np.array([{"a": 1}], dtype=object)),
                       ["array 'evil'", "never pickled objects"]),
    "run not JSON": (replace("run", np.array("{oops")), ["field 'run' is not valid JSON"]),
    "run not an object": (replace("run", np.array("[1]")), ["field 'run'", "not a JSON object"]),
    "param of another shape": (replace("param/000", np.zeros((3, 3), np.float32)),
                               ["param/000 has shape (3, 3)", "the model expects"]),
    "a parameter fewer": (lambda arrays: arrays.pop(max(k for k in arrays if "param/" in k)),
                          ["parameter arrays", "from another model or version"]),
    "misnumbered params": (remove("param/001"), ["param/NNN are not numbered"]),
    "non-finite param": (lambda arrays: arrays["param/000"].fill(np.nan),
                         ["array 'param/000' holds non-finite values"]),
    "param of strings": (replace("param/000", np.array(["a"])), ["param/000", "floating-point"]),
    "negative adam step": (replace("adam_step", np.array(-1)), ["adam_step"]),
    "unknown model": (run_edit(set_in("train_config", "model", "nerfacto")),
                      ["run.train_config.model", "one of"]),
    "another model's config": (run_edit(set_in("train_config", "model", "ngp")),
                               ["run.model_config", "unknown field(s)", "from another model"]),
    "model config of another size": (run_edit(narrower_model),
                                     ["param/000 has shape", "the model expects"]),
    "model configs disagree": (run_edit(set_in("model_config", "width", 64)),
                               ["run.model_config disagrees", "width"]),
    "model config of the wrong type": (run_edit(set_in("model_config", "width", "wide")),
                                       ["run.model_config.width", "expected int"]),
    "model config out of range": (run_edit(set_in("model_config", "depth", 0)),
                                  ["run.model_config", "depth must be >= 1"]),
    "unknown model config field": (run_edit(set_in("model_config", "colour", "red")),
                                   ["run.model_config", "unknown field(s) colour"]),
    "no train config": (run_edit(lambda run: run.pop("train_config")),
                        ["run.train_config", "expected an object"]),
    "unknown train config field": (run_edit(set_in("train_config", "turbo", True)),
                                   ["run.train_config", "unknown field(s) turbo"]),
    "negative batch": (run_edit(set_in("train_config", "batch_rays", -5)),
                       ["run.train_config.batch_rays", "an integer >= 1"]),
    "learning rate a string": (run_edit(set_in("train_config", "lr", "fast")),
                               ["run.train_config.lr", "a number > 0"]),
    "float16": (run_edit(set_in("train_config", "dtype", "float16")),
                ["run.train_config.dtype"]),
    "beta2 of 1": (run_edit(set_in("train_config", "adam_beta2", 1.0)),
                   ["run.train_config.adam_beta2", "[0, 1)"]),
    "step not an integer": (run_edit(set_in("step", 2.5)), ["run.step", "an integer >= 0"]),
    "no adapted batch": (run_edit(lambda run: run.pop("batch_rays")),
                         ["run", "missing field 'batch_rays'"]),
    "negative samples per ray": (run_edit(set_in("samples_per_ray", -1.0)),
                                 ["run.samples_per_ray", "a number >= 0"]),
    "a grid the model lacks": (lambda arrays: arrays.update(GRID_ARRAYS),
                               ["holds an occupancy grid but its model has none"]),
    "transforms the run lacks": (replace("appearance/transforms", np.zeros((87, 12), np.float32)),
                                 ["appearance is 'off' but the checkpoint holds colour transforms"]),
    "unknown appearance": (run_edit(set_in("train_config", "appearance", "sometimes")),
                           ["run.train_config.appearance", "one of", "'on'"]),
    "no scene": (run_edit(lambda run: run.pop("scene")), ["run.scene", "expected an object"]),
    "scene without a camera": (run_edit(lambda run: run["scene"].pop("camera")),
                               ["run.scene", "missing field 'camera'"]),
    "unknown lens": (run_edit(set_in("scene", "camera", "lens", "anamorphic")),
                     ["run.scene.camera.lens", "one of", "fisheye"]),
    "distortion not a list": (run_edit(set_in("scene", "camera", "distortion", 0.1)),
                              ["run.scene.camera.distortion", "a list of numbers"]),
    "non-finite distortion": (run_edit(set_in("scene", "camera", "distortion", [0.1, "x"])),
                              ["run.scene.camera.distortion[1]", "a finite number"]),
    "coefficients of another lens": (
        run_edit(lambda run: run["scene"]["camera"].update(lens="opencv", distortion=[0.1] * 4)),
        ["run.scene.camera.distortion", "5 coefficients for the opencv lens", "k1, k2, p1"]),
    "coefficients for a pinhole": (run_edit(set_in("scene", "camera", "distortion", [0.1])),
                                   ["run.scene.camera.distortion", "[] for a pinhole"]),
    "empty box": (run_edit(set_in("scene", "aabb", [0, 0, 0, 0, 0, 0])), ["run.scene.aabb"]),
    "far before near": (run_edit(lambda run: run["scene"].update(near=run["scene"]["far"] + 1)),
                        ["run.scene.far", "a number > near"]),
    "negative height": (run_edit(set_in("scene", "height", -1)), ["run.scene.height"]),
    "background out of range": (run_edit(set_in("data", "background", [2, 0, 0])),
                                ["run.data.background[0]", "[0, 1]"]),
}


@pytest.mark.parametrize("change, fragments", CHECKPOINT_CASES.values(),
                         ids=CHECKPOINT_CASES.keys())
def test_bad_checkpoint_is_a_data_error(trained, tmp_path, capsys, change, fragments):
    path = rewritten(trained, tmp_path, change)
    fails(capsys, ["eval", path, "--quiet"], 2, "clnerf: error:", str(path), *fragments)


def test_a_run_record_from_before_lens_support_reads_as_a_pinhole(trained, tmp_path, capsys):
    path = rewritten(trained, tmp_path, run_edit(
        lambda run: [run["scene"]["camera"].pop(key) for key in ("lens", "distortion")]))
    assert main(["eval", str(path), "--quiet", "--views", "6"]) == 0


@pytest.fixture(scope="module")
def trained_with_appearance(tmp_path_factory) -> Path:
    """checkpoint.npz of a two-step run with colour transforms (87 training images)."""
    out = tmp_path_factory.mktemp("trained_appearance")
    assert main(["train", "--out", str(out), "--steps", "2", "--appearance", "on", *FAST]) == 0
    return out / "checkpoint.npz"


APPEARANCE_CASES = {
    "no transforms": (remove("appearance/transforms"),
                      ["appearance is 'on' but the checkpoint holds no colour transforms"]),
    "transforms of another shape": (replace("appearance/transforms", np.zeros((87, 9))),
                                    ["'appearance/transforms' is float64 [87, 9]", "[N, 12]"]),
    "transforms of strings": (replace("appearance/transforms", np.array([["a"] * 12])),
                              ["'appearance/transforms'", "floating-point"]),
    "non-finite transforms": (lambda arrays: arrays["appearance/transforms"].fill(np.inf),
                              ["'appearance/transforms' holds non-finite values"]),
    "a record from before appearance": (
        run_edit(lambda run: run["train_config"].pop("appearance")),
        ["appearance is 'off' but the checkpoint holds colour transforms"]),
}


@pytest.mark.parametrize("change, fragments", APPEARANCE_CASES.values(),
                         ids=APPEARANCE_CASES.keys())
def test_bad_colour_transforms_are_a_data_error(trained_with_appearance, tmp_path, capsys,
                                                change, fragments):
    path = rewritten(trained_with_appearance, tmp_path, change)
    fails(capsys, ["eval", path, "--quiet"], 2, "clnerf: error:", str(path), *fragments)


def test_resume_with_transforms_for_other_images_is_a_data_error(trained_with_appearance,
                                                                  tmp_path, capsys):
    path = rewritten(trained_with_appearance, tmp_path,
                     replace("appearance/transforms", np.zeros((5, 12), np.float32)))
    fails(capsys, ["train", "--resume", tmp_path, "--steps", "3", "--quiet"], 2, str(path),
          "'appearance/transforms' has shape (5, 12)", "87 training images")


@pytest.fixture(scope="module")
def trained_with_grid(tmp_path_factory) -> Path:
    """checkpoint.npz of a short run of model ngp (with an occupancy grid)."""
    out = tmp_path_factory.mktemp("trained_ngp")
    assert main(["train", "--out", str(out), "--steps", "2", "--model", "ngp", "--quiet",
                 "--eval-views", "13"]) == 0  # one view of 13 evaluated: faster, same checkpoint
    return out / "checkpoint.npz"


def scaled(name: str, factor):
    return lambda arrays: arrays.update({name: arrays[name] * factor})


GRID_CASES = {
    "no grid": (lambda arrays: [arrays.pop(k) for k in GRID_ARRAYS],
                ["holds none but its model has one"]),
    "grid without densities": (remove("grid/density"), ["the occupancy grid lacks grid/density"]),
    "negative density": (scaled("grid/density", -1.0), ["grid/density", "negative"]),
    "density of another size": (lambda arrays: arrays.update({"grid/density": np.zeros(8, np.float32)}),
                                ["grid density is float32 [8]", "[262144]"]),
    "bitfield of floats": (lambda arrays: arrays.update({"grid/bitfield": np.zeros(8192, np.float32)}),
                           ["grid/bitfield", "damaged"]),
    "updates not a scalar": (replace("grid/updates", np.zeros(2, np.int64)), ["grid/updates"]),
}
GRID_ARRAYS = {"grid/density": np.zeros(8, np.float32), "grid/bitfield": np.zeros(1, np.uint32),
               "grid/updates": np.array(1)}


@pytest.mark.parametrize("change, fragments", GRID_CASES.values(), ids=GRID_CASES.keys())
def test_bad_occupancy_grid_is_a_data_error(trained_with_grid, tmp_path, capsys, change,
                                            fragments):
    path = rewritten(trained_with_grid, tmp_path, change)
    fails(capsys, ["eval", path, "--quiet"], 2, "clnerf: error:", str(path), *fragments)


@pytest.mark.parametrize("write, fragments", [
    (lambda path, good: None, ["no checkpoint there"]),
    (lambda path, good: path.write_bytes(good[: len(good) // 2]), ["not a .npz (zip) archive"]),
    (lambda path, good: path.write_bytes(good[:-10]), ["not a .npz (zip) archive"]),
    (lambda path, good: path.write_bytes(np.random.default_rng(0).bytes(4096)),
     ["not a .npz (zip) archive"]),
    (lambda path, good: path.write_bytes(b""), ["not a .npz (zip) archive"]),
], ids=["missing", "truncated", "tail cut", "random bytes", "empty"])
def test_unreadable_checkpoint_is_a_data_error(trained, tmp_path, capsys, write, fragments):
    path = tmp_path / "checkpoint.npz"
    write(path, trained.read_bytes())
    fails(capsys, ["eval", tmp_path, "--quiet"], 2, "checkpoint.npz", *fragments)


@pytest.mark.parametrize("document, fragments", [
    ("{", ["malformed JSON"]),
    ('{"frames": []}', ["field 'frames' must be a non-empty list"]),
    ('{"frames": [{"transform_matrix": [[1, 0], [0, 1]]}]}',
     ["frames[0].transform_matrix", "4x4"]),
], ids=["malformed", "no frames", "2x2 matrix"])
def test_render_from_a_bad_poses_file(trained, tmp_path, capsys, document, fragments):
    (tmp_path / "poses.json").write_text(document)
    fails(capsys, ["render", trained, "--poses", tmp_path / "poses.json", "--out", tmp_path,
                   "--quiet"], 2, "poses.json", *fragments)


def test_resume_from_a_bad_checkpoint_is_a_data_error(trained, tmp_path, capsys):
    rewritten(trained, tmp_path, replace("version", np.array(7)))
    fails(capsys, ["train", "--resume", tmp_path, "--steps", "5", "--quiet"], 2,
          "checkpoint.npz", "field 'version' is 7")


def test_resume_refuses_options_that_change_the_run(trained, tmp_path, capsys):
    shutil.copy(trained, tmp_path / "checkpoint.npz")
    fails(capsys, ["train", "--resume", tmp_path, "--batch-rays", "512", "--seed", "3"], 2,
          "--batch-rays 512 (the run has 64)", "--seed 3 (the run has 0)")


def test_resume_into_another_run_folder_needs_force(trained, tmp_path, capsys):
    (tmp_path / "a").mkdir()
    shutil.copy(trained, tmp_path / "a" / "checkpoint.npz")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "metrics.jsonl").write_text("")
    fails(capsys, ["train", "--resume", tmp_path / "a", "--out", tmp_path / "b"], 2,
          "already holds a run", "--force")


def test_force_keeps_the_old_run_when_the_new_one_cannot_start(trained, tmp_path, capsys):
    shutil.copy(trained, tmp_path / "checkpoint.npz")
    fails(capsys, ["train", tmp_path / "nowhere", "--out", tmp_path, "--force", *FAST], 2,
          "nowhere")
    assert (tmp_path / "checkpoint.npz").read_bytes() == trained.read_bytes()


def test_every_train_config_field_has_a_checked_range():
    assert set(TRAIN_CONFIG_RULES) == {f.name for f in dataclasses.fields(TrainConfig)}


# ------------------------------------------------------------ devices


def test_no_opencl_platform(monkeypatch, capsys, blender, tmp_path):
    def no_platforms():
        raise cl.LogicError("clGetPlatformIDs", cl.status_code.PLATFORM_NOT_FOUND_KHR, "")

    monkeypatch.setattr(cl, "get_platforms", no_platforms)
    fails(capsys, ["devices"], 1, "no OpenCL platform found", "pocl")
    fails(capsys, ["train", blender, "--out", tmp_path / "run", *FAST], 1,
          "no OpenCL platform found")


def test_device_without_fp64(monkeypatch, capsys, trained, tmp_path, blender):
    monkeypatch.setattr(runtime, "has_fp64", lambda device: False)
    assert main(["train", str(blender), "--out", str(tmp_path / "run"), "--steps", "2",
                 *FAST]) == 0  # float32 training runs
    path = rewritten(trained, tmp_path, run_edit(set_in("train_config", "dtype", "float64")))
    fails(capsys, ["eval", path, "--quiet"], 1, "no float64 support", "use float32")


def test_kernel_build_failure_shows_the_build_log(monkeypatch, capsys, blender, tmp_path):
    original = runtime.read_kernel_source
    monkeypatch.setattr(runtime, "read_kernel_source", lambda filename, body=None:
                        original(filename, body) + "\n#error broken on purpose by the test\n")
    fails(capsys, ["train", blender, "--out", tmp_path / "run", *FAST], 1,
          "clnerf: error: building kernels/", "broken on purpose by the test")


@pytest.mark.parametrize("error, code", [
    (cl.MemoryError, cl.status_code.MEM_OBJECT_ALLOCATION_FAILURE),
    (cl.RuntimeError, cl.status_code.OUT_OF_RESOURCES),
    (cl.RuntimeError, cl.status_code.OUT_OF_HOST_MEMORY),
])
def test_device_memory_exhausted_suggests_a_smaller_batch(monkeypatch, capsys, blender,
                                                          tmp_path, error, code):
    def exhausted(self, array):
        raise error(cl._cl._ErrorRecord("clCreateBuffer", code, ""))

    monkeypatch.setattr(runtime.Runtime, "to_device", exhausted)
    fails(capsys, ["train", blender, "--out", tmp_path / "run", *FAST], 1,
          "out of memory", cl.status_code.to_string(code), "smaller --batch-rays")


# ------------------------------------------------------------ unexpected errors


@pytest.fixture
def broken_devices_command(monkeypatch):
    def boom(args):
        raise RuntimeError("boom")

    monkeypatch.setattr(cli, "cmd_devices", boom)


def test_unexpected_error_is_one_line_with_a_hint(broken_devices_command, capsys):
    err = fails(capsys, ["devices"], 1, "clnerf: error: unexpected RuntimeError: boom",
                "rerun with --debug")
    assert err.count("\n") == 1


@pytest.mark.parametrize("argv", [["--debug", "devices"], ["devices", "--debug"]])
def test_debug_before_or_after_the_command_shows_the_traceback(broken_devices_command,
                                                               capsys, argv):
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "RuntimeError: boom" in err


def test_debug_keeps_the_exit_status_of_a_data_error(capsys, tmp_path):
    assert main(["train", str(tmp_path / "nowhere"), "--out", str(tmp_path), "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and "nowhere: no such file or folder" in err


def test_os_error_names_the_file(trained, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    fails(capsys, ["render", trained, "--orbit", "1", "--out", tmp_path / "file" / "frames",
                   "--quiet"], 1, "clnerf: error:", str(tmp_path / "file"), "Not a directory")

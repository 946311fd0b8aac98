"""The viewer without a browser: the page's camera as clnerf renders it,
frames rendered batch by batch, the render budget, the training hook (which
must leave a run bit for bit as it was), the run's cameras file, and the
command line's errors. The page itself: tests/test_viewer_browser.py."""

import json
import math
import socket
import sys

import numpy as np
import pytest

from clnerf.cli import main
from clnerf.data.cameras import look_at
from clnerf.errors import DataError
from clnerf.models.renderer import render_image
from clnerf.run.checkpoint import load_checkpoint
from clnerf.run.saved import load_saved_model
from clnerf.view import viewer as viewer_module
from clnerf.view.cameras import CAMERAS_FILE, TrainingCameras, ViewCamera, viser_pose
from clnerf.view.frames import FrameJob, RenderBudget, display_image
from clnerf.view.viewer import ClientView, TrainingView, Viewer, page_url

from test_cli import trained  # noqa: F401  (a short tiny run, the fixture)


def test_the_page_camera_is_the_pose_and_pixels_clnerf_renders(rt):
    """A point that three.js draws at pixel (u, v) of the canvas (OpenCV
    camera: x right, y down, z forward; f = (H/2) / tan(fov/2)) lies on
    clnerf's ray through that pixel, at the canvas's size and at a fraction
    of it."""
    pose = look_at(np.array([[3.0, -2.0, 1.5]]), np.zeros(3))[0]
    wxyz, position = viser_pose(pose)
    camera = ViewCamera.from_viser(wxyz, position, fov_y=0.9, width=640, height=480)
    np.testing.assert_allclose(camera.pose, pose, atol=1e-6)

    rotation = camera.pose[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # back to OpenCV axes
    point = np.array([0.3, 0.2, -0.4])
    x, y, z = rotation.T @ (point - position)
    focal = 240 / math.tan(0.45)
    u, v = 320 + focal * x / z, 240 + focal * y / z
    for scale in (1.0, 0.25):
        width, height = camera.frame_size(scale)
        column, row = u * width / 640, v * height / 480  # the same spot of the canvas
        pixel = int(row) * width + int(column)
        intrinsics = np.float32(camera.intrinsics(width, height))
        intrinsics[2:] += [0.5 - column % 1, 0.5 - row % 1]  # the ray through (u, v) exactly
        o, d = rt_rays(rt, camera.pose, intrinsics, width, pixel)
        to_point = point - o
        off_ray = np.linalg.norm(to_point - (to_point @ d) * d)
        assert off_ray < 1e-5, (scale, off_ray)


def rt_rays(rt, pose, intrinsics, width: int, pixel: int):
    from clnerf.stages.rays import Rays

    rays = Rays(rt, np.float32)
    o, d = rays.from_pixels(rt.to_device(np.zeros(1, np.int32)),
                            rt.to_device(np.array([pixel], np.int32)),
                            rt.to_device(np.float32(pose)[None]),
                            rt.to_device(np.asarray(intrinsics, np.float32)[None]), width)
    return o.get()[0].astype(np.float64), d.get()[0].astype(np.float64)


def test_a_frame_rendered_batch_by_batch_is_the_offline_render(rt, trained):
    model = load_saved_model(rt, trained)
    pose = look_at(np.array([[0.0, -4.0, 1.5]]), np.zeros(3))[0]
    camera = ViewCamera(pose.astype(np.float64), 0.8, 150, 110)  # 16500 rays: 3 batches
    job = FrameJob(model.renderer(), camera, 1.0, "RGB", model.background, key=())
    batches = 0
    while not job.done:
        seconds, rays = job.advance()
        batches += 1
        assert rays > 0 and seconds >= 0
    assert batches == 3
    offline = render_image(model.renderer(), pose, camera.intrinsics(150, 110), 110, 150,
                           model.background)
    np.testing.assert_array_equal(job.image(), display_image("RGB", offline["color"],
                                                             offline["opacity"],
                                                             offline["depth"]))
    assert job.image().std() > 1  # the scene is in view


def test_depth_and_opacity_frames():
    color = np.zeros((1, 4, 3), np.float32)
    opacity = np.float32([[1.0, 1.0, 0.5, 0.0]])
    depth = np.float32([[2.0, 4.0, 1.5, 0.0]])  # expected distances 2, 4, 3 and none
    grey = display_image("opacity", color, opacity, depth)
    np.testing.assert_array_equal(grey[0, :, 0], [255, 255, 128, 0])
    shaded = display_image("depth", color, opacity, depth).astype(int)
    import matplotlib

    turbo = np.round(matplotlib.colormaps["turbo"]([0.0, 1.0])[:, :3] * 255)
    np.testing.assert_allclose(shaded[0, 0], turbo[0], atol=1)  # nearest
    np.testing.assert_allclose(shaded[0, 1], turbo[1], atol=1)  # farthest
    assert shaded[0, 3].tolist() == [255, 255, 255]  # nothing there: white


def test_the_budget_holds_rendering_to_its_share():
    """Steps of 50 ms with a 200 ms render whenever the budget allows: over
    100 s, rendering takes share * 100 s, give or take the burst and a batch."""
    now = [0.0]
    budget = RenderBudget(0.06, burst_s=0.5, clock=lambda: now[0])
    rendered = 0.0
    while now[0] < 100:
        now[0] += 0.05
        if budget.available():
            budget.spend(0.2)
            rendered += 0.2
            now[0] += 0.2
    assert 0.06 * 100 - 0.2 <= rendered <= 0.06 * 100 + 0.5 + 0.2
    assert RenderBudget(None).available()


class Recorder:
    """Stands in for a viser handle: records what is set on it."""

    def __init__(self, value=None):
        self.value, self.content, self.frames = value, "", []

    def set_background_image(self, image, format, **_):
        self.frames.append((image.shape, format))


class FakeClient:
    def __init__(self):
        self.scene = Recorder()


def test_viewing_between_steps_leaves_training_bit_for_bit_as_it_was(tmp_path, monkeypatch,
                                                                     capsys):
    """A run with a client that always waits for a frame, rendered in every
    gap between steps without any budget, ends with the parameters, Adam's
    state and the occupancy grid of the same run without a viewer."""
    clients = []

    class WatchedTrainingView(TrainingView):
        def __init__(self, viewer, metrics):
            super().__init__(viewer, metrics)
            client = FakeClient()
            pose = look_at(np.array([[0.0, -4.0, 1.5]]), np.zeros(3))[0]
            viewer._clients[0] = ClientView(
                client, mode=Recorder("RGB"), frame_camera=Recorder(), status=Recorder(),
                camera=ViewCamera(pose.astype(np.float64), 0.8, 64, 48), version=1)
            clients.append(client)

    monkeypatch.setattr(viewer_module, "TrainingView", WatchedTrainingView)
    monkeypatch.setattr(viewer_module, "TRAINING_SHARE", None)
    # one held-out view in the final evaluation (of 13: the runs' end is not the point)
    argv = ["train", "--steps", "12", "--model", "ngp", "--batch-rays", "512", "--quiet",
            "--eval-views", "13"]
    assert main([*argv, "--out", str(tmp_path / "plain")]) == 0
    assert main([*argv, "--out", str(tmp_path / "viewed"), "--view"]) == 0
    frames = clients[0].scene.frames
    # one per step or so: a new page's coarsest frame, refined twofold per frame
    # (1/16, 1/8, 1/4, 1/2), then full ones as the model moves on
    assert len(frames) >= 10
    assert frames[:5] == [((3, 4, 3), "jpeg"), ((6, 8, 3), "jpeg"), ((12, 16, 3), "jpeg"),
                          ((24, 32, 3), "jpeg"), ((48, 64, 3), "png")]
    assert all(frame == ((48, 64, 3), "png") for frame in frames[5:])
    plain, viewed = (load_checkpoint(tmp_path / name) for name in ("plain", "viewed"))
    assert plain["run"]["step"] == viewed["run"]["step"] == 12
    for a, b in [*zip(plain["params"], viewed["params"]), *zip(plain["adam"]["m"],
                 viewed["adam"]["m"]), *zip(plain["adam"]["v"], viewed["adam"]["v"]),
                 *((plain["grid"][k], viewed["grid"][k]) for k in plain["grid"])]:
        np.testing.assert_array_equal(a, b)
    assert "viewer at http://127.0.0.1:" in capsys.readouterr().err


class OneBatchPerCall:
    """A render budget with room for one batch each time it is refilled
    (as a training run's share allows between two steps)."""

    def __init__(self):
        self.room = True

    def available(self) -> bool:
        return self.room

    def spend(self, seconds: float):
        self.room = False


def test_a_new_page_gets_a_frame_while_another_client_refines(rt, trained):
    """One batch a call, and a first client that always waits for a frame
    (the model moves on every call, its full frame takes several batches):
    a page that connects gets its first frame at the next call, and from
    then on the two are served in turn."""
    model = load_saved_model(rt, trained)
    viewer = Viewer(model.renderer(), model.background, model.scene["camera"], None,
                    "127.0.0.1", 0, "clnerf test")
    try:
        viewer.budget = OneBatchPerCall()
        pose = look_at(np.array([[0.0, -4.0, 1.5]]), np.zeros(3))[0].astype(np.float64)

        def connect(key: int, width: int, height: int) -> FakeClient:
            client = FakeClient()
            viewer._clients[key] = ClientView(
                client, mode=Recorder("RGB"), frame_camera=Recorder(), status=Recorder(),
                camera=ViewCamera(pose, 0.8, width, height), version=1)
            return client

        def serve(calls: int):
            for _ in range(calls):
                viewer.model_step += 1
                viewer.budget.room = True
                assert viewer.service()

        refining = connect(0, 320, 240)  # 76800 rays: 10 batches a full frame
        serve(8)  # past its first frames (1/16, 1/8, 1/4, 1/2), into full ones
        assert len(refining.scene.frames) == 4
        new = connect(1, 64, 48)  # 3072 rays: one batch a frame of any scale
        serve(1)
        assert len(new.scene.frames) == 1
        served = viewer._clients[0].served_at
        serve(6)  # in turn: three batches each, a frame each for the new page
        assert len(new.scene.frames) == 4
        assert viewer._clients[0].served_at > served
    finally:
        viewer.close()


def test_a_failing_viewer_stops_itself_not_the_run(capsys):
    class BrokenViewer:
        has_clients = True
        model_step = 0

        def service(self):
            raise RuntimeError("the device is gone")

    class Gui:
        def add_markdown(self, _):
            return Recorder()

        def add_uplot(self, *args, **kwargs):
            return Recorder()

    class Trainer:
        step_count, samples_seen, transforms = 5, 100, None

    class Run:
        trainer, train_seconds = Trainer(), 1.0

    broken = BrokenViewer()
    broken.server = type("Server", (), {"gui": Gui()})()
    view = TrainingView(broken, [{"kind": "train", "step": 1, "loss": 0.1}])
    view.between_steps(Run())
    view.between_steps(Run())  # the second time: nothing, no second message
    err = capsys.readouterr().err
    assert err.count("the viewer failed (RuntimeError: the device is gone)") == 1
    assert view.loss == {"step": [1], "loss": [0.1]}


def test_the_run_keeps_its_training_cameras(trained, tmp_path):
    from clnerf.data import load_dataset

    cameras = TrainingCameras.read(trained / CAMERAS_FILE)
    train = load_dataset(None, splits=("train",), progress=False).train
    np.testing.assert_allclose(cameras.poses, train.poses, atol=1e-6)
    np.testing.assert_allclose(cameras.intrinsics, train.intrinsics, atol=1e-4)
    assert (cameras.width, cameras.height) == (train.width, train.height)

    document = json.loads((trained / CAMERAS_FILE).read_text())
    for field, bad in (("poses", [[1, 2]]), ("intrinsics", document["intrinsics"][:1]),
                       ("width", 0)):
        path = tmp_path / f"bad_{field}.json"
        path.write_text(json.dumps({**document, field: bad}))
        with pytest.raises(DataError, match=f"{path}: {field}"):
            TrainingCameras.read(path)


def test_render_at_another_size(trained, tmp_path, capsys):
    import imageio.v3 as iio

    for size in (None, "100x100", "200x150"):
        out = tmp_path / str(size)
        extra = ["--size", size] if size else []
        assert main(["render", str(trained), "--orbit", "2", "--out", str(out), "--quiet",
                     *extra]) == 0
    default, same, larger = (iio.imread(tmp_path / name / "0000.png")
                             for name in ("None", "100x100", "200x150"))
    np.testing.assert_array_equal(default, same)
    assert larger.shape == (150, 200, 3)
    assert main(["render", str(trained), "--orbit", "1", "--out", str(tmp_path), "--size",
                 "0x5"]) == 2
    assert "expected WxH" in capsys.readouterr().err


def test_viewer_usage_errors(trained, monkeypatch, capsys):
    assert main(["train", "--port", "8080", "--steps", "1"]) == 2
    assert "go with --view" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["view", str(trained), "--port", str(port)]) == 2
        assert f"cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err
    assert main(["view", str(trained), "--host", "no-such-host.invalid"]) == 2
    assert "--host no-such-host.invalid" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "viser", None)  # as if it were not installed
    for argv in (["view", str(trained)], ["train", "--view", "--steps", "1"]):
        assert main(argv) == 2
        assert "pip install 'clnerf[view]'" in capsys.readouterr().err


def test_page_addresses():
    assert page_url("127.0.0.1", 8080) == "http://127.0.0.1:8080/"
    assert page_url("0.0.0.0", 8080) == "http://127.0.0.1:8080/"
    assert page_url("::1", 8080) == "http://[::1]:8080/"

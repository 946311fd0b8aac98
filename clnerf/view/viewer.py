"""The viewer's page: a viser server whose clients orbit, pan and zoom with
the mouse and see frames rendered by clnerf's renderer.

Each client (a browser tab) reports its camera and canvas size; the viewer
answers with a frame drawn behind viser's scene (the training cameras as
frustums in front of it):

- while the camera moves, frames at a fraction of the canvas's resolution,
  chosen so that one takes about MOVING_FRAME_S, sent as JPEG;
- once it has been still for SETTLE_S, frames of twice the resolution of
  the one on screen, up to the full canvas resolution, sent as PNG at full
  resolution (lossless: the pixels are the renderer's); a new page starts
  with a frame of the moving kind (the coarsest one before any frame has
  been timed: early in training a frame is costly, and the budget small);
- during training, the still frame again whenever the model has moved on.

Frames are rendered one batch of rays at a time on the caller's thread, in
:meth:`Viewer.service`: the ``clnerf view`` loop calls it whenever a client
waits; a training run calls it between steps (:class:`TrainingView`), where a
:class:`RenderBudget` holds it to TRAINING_SHARE of the wall-clock time, so
nothing renders while no client asks and the OpenCL queue is never shared
with a step. viser's own threads only record cameras and settings.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import UsageError
from . import require_viser
from .cameras import TrainingCameras, ViewCamera, initial_view, viser_pose
from .frames import MODES, FrameJob, RenderBudget

LOOPBACK = "127.0.0.1"
SETTLE_S = 0.25  # a camera still for this long gets the full-resolution frame
MOVING_FRAME_S = 0.1  # a frame while the camera moves takes about this long
MIN_SCALE = 1 / 16  # the coarsest frame while moving, relative to the canvas
FIRST_MOVING_SCALE = MIN_SCALE  # before any frame has been timed
REFINE_FACTOR = 2  # a still camera's next frame has this many times the resolution
FULL_WHEN_ABOVE = 0.7  # a moving frame this close to the canvas's size is rendered full
MOVING_JPEG_QUALITY = 85
TRAINING_SHARE = 0.06  # of the wall-clock time, the most a training run's viewer renders
PANEL_EVERY_S = 1.0  # training panel refresh period
CURVE_POINTS = 2000  # points kept per curve (every other one dropped beyond)
FRUSTUM_SCALE = 0.06  # frustum depth, in training-camera radii
FRUSTUM_COLOUR = (40, 90, 200)
FRUSTUM_LINE_PX = 1.5


def check_address(host: str, port: int):
    """UsageError unless a server can listen on ``host``:``port`` (0: any free port)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise UsageError(f"--host {host}: not an address of this machine ({exc.strerror})") \
            from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            raise UsageError(f"cannot listen on {host}:{port} ({exc.strerror}): choose another "
                             "--port" + ("" if host == LOOPBACK else " or --host")) from None


def page_url(host: str, port: int) -> str:
    """The address a browser opens (this machine's loopback for a wildcard host)."""
    shown = LOOPBACK if host in ("0.0.0.0", "") else ("localhost" if host == "::" else host)
    return f"http://[{shown}]:{port}/" if ":" in shown else f"http://{shown}:{port}/"


@dataclass
class Shown:
    """What a client's frame on screen shows."""

    version: int  # the camera version it was rendered for
    scale: float
    mode: str
    model_step: int


@dataclass
class ClientView:
    """A connected client: its latest camera, its settings and its frames."""

    client: object  # viser.ClientHandle
    mode: object = None  # GUI handles: the "show" dropdown,
    frame_camera: object = None  # the frame's camera as a transforms frame,
    status: object = None  # and a line on the frame on screen
    camera: ViewCamera | None = None
    version: int = 0  # incremented by every camera message
    moved_at: float = 0.0  # monotonic time of the last one
    served_at: float = 0.0  # monotonic time of the last batch rendered for it
    job: FrameJob | None = None
    shown: Shown | None = None
    frustums: list = field(default_factory=list)


class Viewer:
    """A viser server showing ``renderer``'s field to each client.

    Args:
        renderer: a view renderer (:func:`clnerf.run.step.view_renderer`).
        background: RGB [3] behind the field.
        camera_record: a run record's ``scene.camera`` (where the page's camera
            starts, the scene's up).
        cameras: the training cameras to draw, or None.
        host, port: where to listen (port 0: a free one).
        title: the label on the page.
        share: the most of the wall-clock time rendering may take (None: all).
    """

    def __init__(self, renderer, background, camera_record: dict,
                 cameras: TrainingCameras | None, host: str, port: int, title: str,
                 share: float | None = None):
        viser = require_viser()
        self.renderer, self.background = renderer, np.asarray(background, np.float32)
        self.cameras, self.budget = cameras, RenderBudget(share)
        self.frustum_scale = FRUSTUM_SCALE * camera_record["radius"]
        self.model_step = 0  # the training step the field is at (frames carry it)
        self._clients: dict[int, ClientView] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._seconds_per_ray: float | None = None
        start = initial_view(camera_record)
        self._warm_up(start)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner
            self.server = viser.ViserServer(host=host, port=port, label=title, verbose=False)
        self.port = self.server.get_port()
        self.url = page_url(host, self.port)
        if port and self.port != port:  # viser moves on to the next free port
            self.close()
            raise UsageError(f"port {port} was taken before the viewer started: choose "
                             "another --port")
        self.server.gui.configure_theme(show_share_button=False, show_logo=False)
        self.server.scene.set_up_direction(start["up"])
        initial = self.server.initial_camera
        initial.position, initial.look_at = start["position"], start["look_at"]
        initial.up, initial.fov = start["up"], start["fov"]
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    def _warm_up(self, start: dict):
        """Render one pixel, so that the renderer's kernels are built before
        a client waits (and before a training run's budget counts time)."""
        pose = np.eye(4)
        pose[:3, 3] = start["position"]
        FrameJob(self.renderer, ViewCamera(pose, start["fov"], 1, 1), 1.0, MODES[0],
                 self.background, ()).advance()

    # -- viser's threads: record, never render --------------------------------
    def _connect(self, client):
        view = ClientView(client)
        gui = client.gui
        view.mode = gui.add_dropdown("show", MODES, initial_value=MODES[0])
        view.mode.on_update(lambda _: self._wake.set())
        if self.cameras is not None:
            shown = gui.add_checkbox("training cameras", True)
            view.frustums = self._add_frustums(client.scene)

            @shown.on_update
            def _(_):
                for frustum in view.frustums:
                    frustum.visible = shown.value
        view.status = gui.add_markdown("")
        view.frame_camera = gui.add_text(
            "frame camera", "", disabled=True,
            hint="the camera of the frame on screen, as a frame of a transforms file: "
                 "clnerf render RUN --poses FILE --size WxH renders it")
        client.camera.on_update(lambda camera: self._camera_moved(view, camera))
        self._camera_moved(view, client.camera)
        with self._lock:
            self._clients[client.client_id] = view

    def _add_frustums(self, scene) -> list:
        cams = self.cameras
        frustums = []
        for k, pose in enumerate(cams.poses):
            wxyz, position = viser_pose(pose)
            frustums.append(scene.add_camera_frustum(
                f"/training_cameras/{k:04d}", fov=cams.frustum_fov(k),
                aspect=cams.width / cams.height, scale=self.frustum_scale,
                thickness=FRUSTUM_LINE_PX, thickness_units="screen", color=FRUSTUM_COLOUR,
                wxyz=wxyz, position=position))
        return frustums

    def _disconnect(self, client):
        with self._lock:
            self._clients.pop(client.client_id, None)

    def _camera_moved(self, view: ClientView, camera):
        if camera.image_width < 1 or camera.image_height < 1:  # a hidden canvas
            return
        moved = ViewCamera.from_viser(camera.wxyz, camera.position, camera.fov,
                                      camera.image_width, camera.image_height)
        with self._lock:
            view.camera, view.version, view.moved_at = moved, view.version + 1, time.monotonic()
        self._wake.set()

    # -- the caller's thread: render and send ---------------------------------
    @property
    def has_clients(self) -> bool:
        return bool(self._clients)

    def service(self) -> bool:
        """Render one batch of rays for each client that waits for a frame,
        while the budget allows, the most urgent first (:meth:`_urgency`);
        send the frames that are done. Returns whether anything was
        rendered."""
        with self._lock:
            views = sorted(self._clients.values(), key=self._urgency)
        worked = False
        for view in views:
            if not self.budget.available():
                break
            job = self._job_for(view)
            if job is None:
                continue
            start = time.monotonic()
            try:
                took, rays = job.advance()
                if job.done:
                    self._show(view, job)
            except Exception as exc:  # a render or a send failed: this frame only
                view.job, view.shown, took = None, Shown(*job.key), 0.0
                with contextlib.suppress(Exception):
                    view.status.content = f"frame failed: {type(exc).__name__}: {exc}"
            view.served_at = time.monotonic()
            self.budget.spend(view.served_at - start)
            if took > 0:
                per_ray = took / rays
                self._seconds_per_ray = (per_ray if self._seconds_per_ray is None
                                         else 0.7 * self._seconds_per_ray + 0.3 * per_ray)
            worked = True
        return worked

    @staticmethod
    def _urgency(view: ClientView) -> tuple[bool, float]:
        """The order in which clients are served (called under the lock):
        first those whose screen does not show their camera and mode yet (a
        new page, a camera that moved), then those that wait for a finer
        frame or one of a newer model; within each, the one served longest
        ago. A budget that allows one batch at a time thus still reaches
        every client: one that keeps refining never starves a page that
        has no frame yet."""
        shown = view.shown
        behind = shown is None or shown.version != view.version or shown.mode != view.mode.value
        return not behind, view.served_at

    def _job_for(self, view: ClientView) -> FrameJob | None:
        """The frame to work on for ``view``: the one under way, unless its
        camera or mode is out of date (a frame while moving is finished all
        the same, to show something), else the one the client waits for."""
        with self._lock:
            camera, version, moved_at = view.camera, view.version, view.moved_at
        if camera is None:
            return None
        mode = view.mode.value
        job = view.job
        if job is not None and job.mode == mode and (job.key[0] == version or job.scale < 1):
            return job
        still = time.monotonic() - moved_at >= SETTLE_S
        shown = view.shown
        if shown is None:  # a new page: a quick frame first, the full one follows
            scale = self._moving_scale(camera)
        elif shown.version != version or shown.mode != mode:
            scale = 1.0 if still else self._moving_scale(camera)
        elif shown.scale < 1 and still:  # refine, a few frames on the way to the full one
            scale = min(1.0, REFINE_FACTOR * shown.scale)
            scale = 1.0 if scale >= FULL_WHEN_ABOVE else scale
        elif shown.model_step < self.model_step and still:
            scale = 1.0
        else:
            view.job = None
            return None
        view.job = FrameJob(self.renderer, camera, scale, mode, self.background,
                            (version, scale, mode, self.model_step))
        return view.job

    def _moving_scale(self, camera: ViewCamera) -> float:
        if self._seconds_per_ray is None:
            return FIRST_MOVING_SCALE
        rays = MOVING_FRAME_S / self._seconds_per_ray
        scale = max(MIN_SCALE, min(1.0, math.sqrt(rays / (camera.width * camera.height))))
        return 1.0 if scale >= FULL_WHEN_ABOVE else scale

    def _show(self, view: ClientView, job: FrameJob):
        image = job.image()
        if job.scale == 1:
            view.client.scene.set_background_image(image, format="png")
        else:
            view.client.scene.set_background_image(image, format="jpeg",
                                                   jpeg_quality=MOVING_JPEG_QUALITY)
        view.job, view.shown = None, Shown(*job.key)
        resolution = "full resolution" if job.scale == 1 else f"1/{1 / job.scale:.3g} resolution"
        step = f", step {view.shown.model_step}" if view.shown.model_step else ""
        view.status.content = (f"frame {job.width}x{job.height} ({resolution}{step}), "
                               f"{job.seconds:.2f} s")
        view.frame_camera.value = json.dumps(job.camera.transforms_frame(job.width, job.height))

    def serve_forever(self):
        """Serve until interrupted (KeyboardInterrupt), rendering whenever a
        client waits for a frame."""
        while True:
            if not self.service():
                self._wake.wait(0.05)
                self._wake.clear()

    def close(self):
        """Stop the server; connected pages show that it is gone."""
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "server stopped"
            self.server.stop()


class TrainingView:
    """The viewer of a training run (``clnerf train --view``): the run's
    hook (:class:`clnerf.run.loop.RunOptions`), told of every logged row and
    called between steps, where it renders what clients wait for within the
    viewer's budget and refreshes a panel with the loss and held-out PSNR
    curves and the training speed (and, appearance on, the frames' colour
    transform: the mean of the training images' current ones). A failure in the viewer stops the viewer,
    never the run."""

    def __init__(self, viewer: Viewer, metrics: list[dict]):
        self.viewer = viewer
        gui = viewer.server.gui
        self.stats = gui.add_markdown("training starts")
        self.loss = {"step": [], "loss": []}
        self.psnr = {"seconds": [], "psnr": []}
        plain = {"x": {"time": False}}
        self.loss_plot = gui.add_uplot(
            (np.zeros(0), np.zeros(0)), ({"label": "step"}, {"label": "loss", "stroke": "red"}),
            title="training loss", scales={**plain, "y": {"distr": 3}}, aspect=1.6)
        self.psnr_plot = gui.add_uplot(
            (np.zeros(0), np.zeros(0)),
            ({"label": "training s"}, {"label": "held-out PSNR (dB)", "stroke": "blue",
                                       "points": {"show": True}}),
            title="held-out PSNR", scales=plain, aspect=1.6)
        for row in metrics:  # a resumed run's rows so far
            self.logged(row)
        self._last = None  # (monotonic, step, train seconds, samples) at the last refresh
        self._failed = False

    def logged(self, row: dict):
        if row.get("kind") == "train":
            _append(self.loss, step=row["step"], loss=row["loss"])
        elif row.get("kind") == "eval":
            _append(self.psnr, seconds=row["seconds"], psnr=row["psnr"])

    def between_steps(self, run):
        if self._failed:
            return
        try:
            self.viewer.model_step = run.trainer.step_count
            now = time.monotonic()
            if self._last is None or now - self._last[0] >= PANEL_EVERY_S:
                self._refresh(run, now)
            while self.viewer.has_clients and self.viewer.service():
                pass
        except Exception as exc:
            self._failed = True
            print(f"clnerf: the viewer failed ({type(exc).__name__}: {exc}); training goes "
                  "on without it", file=sys.stderr)

    def _refresh(self, run, now: float):
        trainer = run.trainer
        if trainer.transforms is not None:  # appearance on: frames with the current mean
            self.viewer.renderer.set_held_out_transform(trainer.transforms.get())
        state = (now, trainer.step_count, run.train_seconds, trainer.samples_seen)
        if self._last is not None and state[2] > self._last[2]:
            seconds = state[2] - self._last[2]
            steps_per_s = (state[1] - self._last[1]) / seconds
            samples_per_s = (state[3] - self._last[3]) / seconds
            self.stats.content = (f"step {state[1]} · {run.train_seconds:.0f} s trained · "
                                  f"{steps_per_s:.1f} steps/s · {samples_per_s / 1e6:.2f} M "
                                  "samples/s")
        self._last = state
        self.loss_plot.data = (np.asarray(self.loss["step"], float),
                               np.asarray(self.loss["loss"], float))
        self.psnr_plot.data = (np.asarray(self.psnr["seconds"], float),
                               np.asarray(self.psnr["psnr"], float))


def _append(curve: dict, **values):
    """Add a point to a curve, dropping every other point beyond CURVE_POINTS."""
    for key, value in values.items():
        curve[key].append(value)
    if len(next(iter(curve.values()))) > CURVE_POINTS:
        for key in curve:
            curve[key] = curve[key][::2]

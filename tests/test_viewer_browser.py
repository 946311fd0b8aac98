"""The viewer in a real browser (headless Chromium; ``pytest -k browser``).

``clnerf view`` of a small trained model: the frame on the page is the
renderer's (PSNR against ``clnerf render`` of the page's camera), the mouse
moves the camera through the page's own controls, a second tab gets frames
too, and Ctrl-C stops the server. ``clnerf train --view``: the live page
shows frames of the training model and the training panel, and a browser
closing or a connection broken mid-run leaves the run and its checkpoints as
they would have been.

CLNERF_VIEWER_SCREENSHOT=PATH writes the README's screenshot (trained longer
for it): ``CLNERF_VIEWER_SCREENSHOT=tools/results/viewer.png
bash tools/test.sh -k browser``.
"""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from browser import Page, psnr, require_chromium
from clnerf.cli import INTERRUPTED, main
from clnerf.run.loop import read_metrics
from clnerf.run.saved import read_run_checkpoint

REPO = Path(__file__).resolve().parent.parent
SCREENSHOT = os.environ.get("CLNERF_VIEWER_SCREENSHOT")
STEPS = 600 if SCREENSHOT else 120  # the model only has to be the same on both sides
WIDTH, HEIGHT = 640, 480  # the page's viewport, in device pixels
START_TIMEOUT_S = 120  # imports, kernel builds (and the built-in scene) on a busy machine
FRAME_TIMEOUT_S = 120  # a full-resolution frame on a busy two-core machine
SAME_PICTURE_DB = 30  # the bar against an offline render (PNG frames: ~50 dB and more)
CHANGED_PICTURE_DB = 20  # a drag of a quarter of the page turns the scene well beyond this


@pytest.fixture(scope="module")
def chromium():
    return require_chromium()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("viewer") / "run"
    # the final evaluation scores one view of the 13 (the frames are what is tested)
    assert main(["train", "--out", str(out), "--steps", str(STEPS), "--quiet",
                 "--eval-views", "13"]) == 0
    return out


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Lines:
    """The lines a process writes to one of its pipes, read on a thread."""

    def __init__(self, pipe):
        self.lines, self._pipe = [], pipe
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self._pipe:
            self.lines.append(line)

    def text(self, timeout_s: float = 5.0) -> str:
        """All the lines, once the process has closed the pipe (or after timeout_s)."""
        self._reader.join(timeout_s)
        return "".join(self.lines)

    def wait_for(self, pattern: str, process, timeout_s: float) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines:
                match = re.search(pattern, line)
                if match:
                    return match
            if process.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no line matching {pattern!r} (status {process.poll()}): "
                             f"{''.join(self.lines)[-3000:]}")


def clnerf(*argv) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "clnerf.cli", *map(str, argv)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def offline_renders(run: Path, cameras: list[dict], folder: Path) -> list[np.ndarray]:
    """``clnerf render`` of the page's frame cameras (a transforms file of them)."""
    poses = folder / "page_cameras.json"
    poses.write_text(json.dumps({"frames": cameras}))
    size = f"{cameras[0]['w']}x{cameras[0]['h']}"
    done = subprocess.run([sys.executable, "-m", "clnerf.cli", "render", str(run), "--poses",
                           str(poses), "--size", size, "--out", str(folder / "offline"),
                           "--quiet"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return [iio.imread(folder / "offline" / f"{k:04d}.png") for k in range(len(cameras))]


def set_training_cameras(page: Page, shown: bool):
    """Tick or clear the page's "training cameras" box, by clicking it (the
    one visible checkbox: viser's own settings are hidden in a menu)."""
    boxes = page.script("const boxes = Array.from(document.querySelectorAll("
                        "'input[type=checkbox]')).filter(b => b.offsetParent !== null);"
                        "boxes.filter(b => b.checked !== arguments[0]).forEach(b => b.click());"
                        "return boxes.length", shown)
    assert boxes == 1
    time.sleep(1.0)  # the frustums' visibility goes to the page and is drawn


def test_browser_view_matches_offline_render_and_follows_the_mouse(chromium, trained,
                                                                   tmp_path):
    port = free_port()
    server = clnerf("view", trained, "--port", port)
    out, errors = Lines(server.stdout), Lines(server.stderr)  # an undrained pipe blocks its writer
    page = second = None
    try:
        url = out.wait_for(r"viewer at (http://\S+)", server, START_TIMEOUT_S).group(1)
        assert url == f"http://127.0.0.1:{port}/"
        page = Page(*chromium, WIDTH, HEIGHT)
        page.open(url)
        first = page.wait_for_frame(FRAME_TIMEOUT_S)
        page.close_notifications()
        assert "training cameras" in page.text()
        if SCREENSHOT:
            time.sleep(1.0)
            iio.imwrite(SCREENSHOT, page.screenshot())
        set_training_cameras(page, False)
        mask = page.canvas_mask()
        before = page.screenshot()

        page.drag((WIDTH // 3, HEIGHT // 2), (WIDTH // 4, 0))
        moved = page.wait_for_frame(FRAME_TIMEOUT_S, other_than=first)
        after = page.screenshot()
        assert moved["transform_matrix"] != first["transform_matrix"]
        assert psnr(before, after, mask) < CHANGED_PICTURE_DB

        reference = offline_renders(trained, [first, moved], tmp_path)
        same = psnr(before, reference[0], mask), psnr(after, reference[1], mask)
        print(f"page against clnerf render: {same[0]:.1f} and {same[1]:.1f} dB; before "
              f"against after the drag: {psnr(before, after, mask):.1f} dB")
        assert min(same) > SAME_PICTURE_DB

        # a second client gets its own frames; the first one closing disturbs nothing
        second = Page(*chromium, WIDTH, HEIGHT)
        second.open(url)
        second.wait_for_frame(FRAME_TIMEOUT_S)
        page.close()
        page = None
        second.drag((WIDTH // 2, HEIGHT // 2), (0, HEIGHT // 6))
        second.wait_for_frame(FRAME_TIMEOUT_S, full=False, other_than=second.frame_camera())
        assert server.poll() is None
    finally:
        for p in (page, second):
            if p is not None:
                p.close()
        if server.poll() is None:
            server.send_signal(signal.SIGINT)  # Ctrl-C
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:  # reported below, with what it wrote
            server.kill()
            server.wait()
    assert server.returncode == 0, (f"clnerf view ended with {server.returncode} (-9: did not "
                                    f"exit within 30 s of SIGINT): {errors.text()[-3000:]}")


def test_browser_training_page_and_broken_connections_leave_the_run_alone(chromium, tmp_path):
    out = tmp_path / "run"
    training = clnerf("train", "--out", out, "--minutes", "10", "--checkpoint-every", "2",
                      "--eval-views", "13", "--view", "--quiet")
    log, printed = Lines(training.stderr), Lines(training.stdout)
    pages = []
    try:
        url = log.wait_for(r"viewer at (http://\S+)", training, START_TIMEOUT_S).group(1)
        assert url.startswith("http://127.0.0.1:")
        for _ in range(2):
            page = Page(*chromium, WIDTH, HEIGHT)
            pages.append(page)
            page.open(url)
            page.wait_for_frame(FRAME_TIMEOUT_S, full=False)
            assert re.search(r"frame \d+x\d+ \(.*step \d+", page.text())
        deadline = time.monotonic() + FRAME_TIMEOUT_S
        while "steps/s" not in pages[0].text():
            assert time.monotonic() < deadline, pages[0].text()
            time.sleep(0.2)
        assert "training loss" in pages[0].text() and "held-out PSNR" in pages[0].text()

        pages.pop(0).close()  # a browser closing
        os.killpg(pages[0].session_id, signal.SIGKILL)  # a connection broken
        pages.pop(0)
        steps = trained_steps(out)
        deadline = time.monotonic() + START_TIMEOUT_S
        while trained_steps(out) <= steps + 20:  # training goes on
            assert training.poll() is None and time.monotonic() < deadline, log.lines[-20:]
            time.sleep(0.2)
        training.send_signal(signal.SIGINT)  # Ctrl-C saves and stops, as without --view
        training.wait(timeout=120)
    finally:
        for page in pages:
            page.close()
        if training.poll() is None:
            training.kill()
            training.wait()
    assert training.returncode == INTERRUPTED, log.text()[-3000:]
    result = json.loads(printed.text().splitlines()[-1])
    final = [row for row in read_metrics(out / "metrics.jsonl") if row["kind"] == "eval"][-1]
    assert read_run_checkpoint(out)["run"]["step"] == result["step"] == final["step"]
    assert "Traceback" not in log.text()


def trained_steps(out: Path) -> int:
    """The last training step logged in metrics.jsonl (a line being written may be torn)."""
    steps = [0]
    path = out / "metrics.jsonl"
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row["kind"] == "train":
            steps.append(row["step"])
    return steps[-1]

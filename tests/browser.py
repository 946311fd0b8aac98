"""Headless Chromium for the viewer's browser tests, installed when missing.

Debian's ``chromium`` and ``chromium-driver`` (the same build, so the driver
always fits the browser) are installed by ``apt-get`` when they are missing
and the tests run as root, as on CI's fresh machine (about a minute, once
per machine); elsewhere the tests are skipped saying how to install them.
Under CI (``CI`` set) a browser that cannot be had fails the tests instead:
there a skip would hide that the viewer went untested.

The page runs WebGL on SwiftShader (Chromium's CPU renderer), at a fixed
device pixel ratio of 1 (viser's ``fixedDpr``; viser otherwise lowers the
canvas resolution when frames are slow), so one canvas pixel is one
screenshot pixel.
"""

from __future__ import annotations

import fcntl
import io
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

PACKAGES = ("chromium", "chromium-driver")
INSTALL_LOCK = Path("/tmp/clnerf-browser-install.lock")
APT_TIMEOUT_S = 900
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                  "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--mute-audio")
PANEL = "[data-testid=floating-panel]"  # viser's control panel, over the canvas
PANEL_MARGIN = 8  # pixels of its shadow around it


def executables() -> tuple[str, str] | None:
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    return (chromium, driver) if chromium and driver else None


def install() -> str | None:
    """Install Debian's Chromium and its driver; None when done, else why not."""
    if os.geteuid() != 0:
        return "not root, so the tests cannot apt-get them"
    if shutil.which("apt-get") is None:
        return "no apt-get on this machine"
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    apt = ["apt-get", "-q", "-o", "DPkg::Lock::Timeout=300"]
    get = [*apt, "install", "-y", "--no-install-recommends", *PACKAGES]
    with open(INSTALL_LOCK, "w") as lock:  # one installer at a time on this machine
        fcntl.flock(lock, fcntl.LOCK_EX)
        if executables():
            return None
        done = subprocess.run(get, capture_output=True, text=True, env=env,
                              timeout=APT_TIMEOUT_S)
        if done.returncode != 0:  # stale or missing package lists: update, then again
            subprocess.run([*apt, "update"], capture_output=True, env=env,
                           timeout=APT_TIMEOUT_S)
            done = subprocess.run(get, capture_output=True, text=True, env=env,
                                  timeout=APT_TIMEOUT_S)
    if done.returncode != 0:
        return f"'{' '.join(get)}' failed: {done.stderr.strip()[-300:]}"
    return None if executables() else "apt-get ran but chromium or chromedriver is missing"


def require_chromium() -> tuple[str, str]:
    """(chromium, chromedriver), installed if need be; else skip (fail under CI)."""
    found = executables()
    if found:
        return found
    why = install()
    found = executables()
    if found:
        return found
    message = (f"no headless Chromium for the browser tests: {why}; install Debian's "
               f"{' and '.join(PACKAGES)} (or run the tests as root)")
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


class Page:
    """A viewer page in headless Chromium (Selenium driving chromedriver)."""

    def __init__(self, chromium: str, driver: str, width: int, height: int):
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        options = webdriver.ChromeOptions()
        options.binary_location = chromium
        for flag in CHROMIUM_FLAGS:
            options.add_argument(flag)
        # its own session, so that the browser can be killed outright (session_id)
        service = Service(driver, popen_kw={"start_new_session": True})
        self.driver = webdriver.Chrome(options=options, service=service)
        self.session_id = service.process.pid  # the process group of driver and browser
        self.width, self.height = width, height
        self.driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
            "width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})

    def open(self, url: str):
        self.driver.get(url.rstrip("/") + "/?fixedDpr=1")

    def new_tab(self, url: str):
        self.driver.switch_to.new_window("tab")
        self.driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride", {
            "width": self.width, "height": self.height, "deviceScaleFactor": 1,
            "mobile": False})
        self.open(url)

    def script(self, code: str, *args):
        return self.driver.execute_script(code, *args)

    def close_notifications(self):
        """Close the notes viser shows (software WebGL) by their own buttons."""
        self.script("document.querySelectorAll('.mantine-Notification-root button')"
                    ".forEach(b => b.click())")

    def frame_camera(self) -> dict | None:
        """The viewer's "frame camera" field: the frame on screen's camera."""
        values = self.script("return Array.from(document.querySelectorAll('input'))"
                             ".map(e => e.value)")
        for value in values:
            if value.startswith('{"transform_matrix"'):
                return json.loads(value)
        return None

    def wait_for_frame(self, timeout_s: float, full: bool = True,
                       other_than: dict | None = None) -> dict:
        """The camera of the first frame on screen (at the canvas's full
        resolution if ``full``) that differs from ``other_than``; then a
        moment for the page to draw it."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            camera = self.frame_camera()
            if (camera is not None and camera != other_than
                    and (not full or (camera["w"], camera["h"]) == (self.width, self.height))):
                time.sleep(1.0)  # the image decodes and draws after the field updates
                if self.frame_camera() == camera:
                    return camera
            time.sleep(0.2)
        raise AssertionError(f"no {'full-resolution ' if full else ''}frame within {timeout_s} s "
                             f"(last frame camera: {self.frame_camera()})")

    def text(self) -> str:
        return self.script("return document.body.innerText")

    def screenshot(self) -> np.ndarray:
        """The page as uint8 [H, W, 3]."""
        return iio.imread(io.BytesIO(self.driver.get_screenshot_as_png()))[..., :3]

    def canvas_mask(self) -> np.ndarray:
        """bool [H, W]: the canvas pixels not under the control panel."""
        x, y, w, h = self.script(f"const r = document.querySelector('{PANEL}')"
                                 ".getBoundingClientRect(); return [r.x, r.y, r.width, r.height]")
        mask = np.ones((self.height, self.width), bool)
        m = PANEL_MARGIN
        mask[max(0, int(y) - m):int(y + h) + m, max(0, int(x) - m):int(x + w) + m] = False
        return mask

    def drag(self, start: tuple[int, int], offset: tuple[int, int], steps: int = 10):
        """Press the left button at ``start`` (page pixels), move by ``offset``
        in ``steps`` and let go: viser's orbit control."""
        from selenium.webdriver.common.actions.action_builder import ActionBuilder

        actions = ActionBuilder(self.driver, duration=30)
        actions.pointer_action.move_to_location(*start)
        actions.pointer_action.pointer_down()
        for k in range(1, steps + 1):
            actions.pointer_action.move_to_location(start[0] + offset[0] * k // steps,
                                                    start[1] + offset[1] * k // steps)
        actions.pointer_action.pointer_up()
        actions.perform()

    def close(self):
        self.driver.quit()


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB) of uint8 images over the pixels in ``mask``."""
    diff = a[mask].astype(np.float64) - b[mask].astype(np.float64)
    return float(10 * np.log10(255.0**2 / max(np.mean(diff**2), 1e-12)))

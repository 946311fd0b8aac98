"""Timing: OpenCL profiling events for kernels, the wall clock for host code.

A :class:`ProfiledRuntime` is a :class:`clnerf.runtime.Runtime` whose queue
has profiling enabled, which records the event of every kernel it launches
while :meth:`ProfiledRuntime.recording` is active, and which adds fixed build
options (``-cl-fast-relaxed-math``, ...) to every program it builds, so that
any stage built on it runs as a build-option variant without the stage
knowing. The device time of one call of a stage is the sum of the
``end - start`` profiling times of the events it launched. It also knows
which kernel file each kernel came from (:attr:`ProfiledRuntime.kernel_files`),
so that events can be summed by stage.
"""

from __future__ import annotations

import os
import statistics
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable

from ..runtime import Runtime


class ProfiledRuntime(Runtime):
    """A profiling Runtime that records launched events and adds build options.

    Args:
        device: a device spec, a ``cl.Device`` or None (see ``select_device``).
        build_options: options appended to every program's build, e.g.
            ``("-cl-fast-relaxed-math",)``.
        **runtime_options: passed on to :class:`Runtime`.
    """

    def __init__(self, device=None, build_options: tuple[str, ...] = (), **runtime_options):
        super().__init__(device, profiling=True, **runtime_options)
        self.extra_options = tuple(build_options)
        self._events: Recording | None = None
        self.kernel_files: dict[str, str] = {}  # kernel name -> its file in kernels/

    def program(self, filename, real="float", defines=None, source=None, options=()):
        return super().program(filename, real, defines, source,
                               tuple(options) + self.extra_options)

    def kernel(self, filename, name, *args, **kwargs):
        self.kernel_files[name] = filename
        return super().kernel(filename, name, *args, **kwargs)

    def launch(self, kernel, *args, **kwargs):
        event = super().launch(kernel, *args, **kwargs)
        if self._events is not None:
            self._events.append(event)
            self._events.kernels.append(kernel.function_name)
        return event

    @contextmanager
    def recording(self):
        """Collect the events of the kernels launched inside the block into
        the yielded :class:`Recording` (they may still be running when the
        block ends)."""
        events = Recording()
        self._events = events
        try:
            yield events
        finally:
            self._events = None


class Recording(list):
    """The events of launched kernels, in launch order, with the name of
    each one's kernel in :attr:`kernels` (same order)."""

    def __init__(self):
        super().__init__()
        self.kernels: list[str] = []


def device_seconds(events) -> float:
    """Summed execution time of finished events, in seconds."""
    return sum(e.profile.end - e.profile.start for e in events) * 1e-9


@dataclass(frozen=True)
class Timing:
    """Median and minimum of repeated measurements, in seconds."""

    median_s: float
    min_s: float
    repeats: int

    @classmethod
    def of(cls, seconds: list[float]) -> "Timing":
        return cls(statistics.median(seconds), min(seconds), len(seconds))


def time_device(rt: ProfiledRuntime, call: Callable[[], object], warmup: int,
                repeats: int) -> tuple[Timing, Timing]:
    """(device time, wall time) of ``call``, which enqueues kernels on ``rt``.

    The device time of a repeat is the sum of the profiling times of the
    events the call launched, at least one tick of the device's profiling
    timer; the wall time includes the host's enqueueing and one wait for the
    queue. ``warmup`` unmeasured calls come first (the first launch at a new
    local size may compile).
    """
    tick = max(rt.device.profiling_timer_resolution, 1) * 1e-9
    for _ in range(warmup):
        call()
    rt.finish()
    device, wall = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        with rt.recording() as events:
            call()
        rt.finish()
        wall.append(time.perf_counter() - start)
        device.append(max(device_seconds(events), tick))
    return Timing.of(device), Timing.of(wall)


def time_host(call: Callable[[], object], warmup: int, repeats: int) -> Timing:
    """Wall time of a host computation (torch, numpy) that returns when done."""
    for _ in range(warmup):
        call()
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        seconds.append(time.perf_counter() - start)
    return Timing.of(seconds)


def fastest_torch_threads(measure: Callable[[], Timing]) -> tuple[int, Timing]:
    """(threads, timing) of the torch thread count, 1 or all CPUs, whose
    ``measure()`` has the lowest median; torch is left at that count. On a
    host that other work keeps busy, torch's thread pool can run several
    times slower than one thread, so torch is compared at its best."""
    import torch

    timings = {}
    for threads in sorted({1, os.cpu_count() or 1}):
        torch.set_num_threads(threads)
        timings[threads] = measure()
    best = min(timings, key=lambda threads: timings[threads].median_s)
    torch.set_num_threads(best)
    return best, timings[best]

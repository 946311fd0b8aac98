"""What watching costs a training run: one run with ``--view``, and a
headless Chromium page that alternates every ``--window`` seconds between
the viewer (dragging the camera every few seconds) and a blank page (no
client: the viewer renders nothing). Training speed is compared between the
two kinds of window of the same run, so that the machine's own drifts in
speed (large on shared cores) fall on both alike. Debian's chromium and
chromium-driver; tests/browser.py installs them as root.

    python tools/view_cost.py [--steps N] [--window S] [--browser-nice 19] [-- more clnerf train options]

With ``--browser-nice``, every thread of the browser (its driver and all
their descendants) and the autogroups they run in get that niceness, so
that on these shared cores the browser takes only the CPU time the run
leaves idle, as a browser on another machine would: what remains of the
cost is the viewer's own (rendering frames and sending them). Both are
needed: the driver starts a session of its own, and with autogroups on the
kernel shares the CPU between sessions' groups first, whatever their
threads' niceness.

Prints the steps per second of training time (the run's samples/s: the
steps are alike) and per wall-clock second (everything in the loop: steps,
viewer, checkpoints) of each kind of window, the medians over pairs of
neighbouring windows of their ratios, and where the CPU time went (the
run's main thread, the OpenCL runtime's workers, its other threads, the
browser). The first seconds of each window (the page loading or going) are
left out.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from browser import Page, require_chromium  # noqa: E402

WIDTH, HEIGHT = 800, 600
DRAG_EVERY_S = 5.0
SETTLE_S = 3.0  # left out at the start of each window (the page loading or going)


def descendants(root: int) -> set[int]:
    """Process ids of root and everything below it (from /proc)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        try:
            # field 4 of /proc/PID/stat is the parent, after the parenthesised name
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            parents[int(entry.name)] = int(fields[1])
        except (ValueError, OSError, IndexError):
            continue
    found, frontier = {root}, [root]
    while frontier:
        parent = frontier.pop()
        children = [pid for pid, ppid in parents.items() if ppid == parent and pid not in found]
        found.update(children)
        frontier += children
    return found


def renice_tree(root: int, niceness: int):
    """Set every thread of root's process tree to niceness (Linux: a
    thread's niceness is its own, so each task is set), and the autogroups
    they are in: the driver starts a session of its own, and with
    autogroups on (/proc/sys/kernel/sched_autogroup_enabled) the kernel
    first shares the CPU fairly between sessions' groups, whatever the
    niceness of the threads inside them."""
    for pid in descendants(root):
        with contextlib.suppress(OSError):
            Path(f"/proc/{pid}/autogroup").write_text(str(niceness))
        for task in Path(f"/proc/{pid}/task").glob("*"):
            try:
                os.setpriority(os.PRIO_PROCESS, int(task.name), niceness)
            except (ProcessLookupError, PermissionError, ValueError):
                pass


def cpu_time(stat: Path) -> float | None:
    """CPU seconds (user + system) from a /proc stat file (a process's
    counts its finished threads too), None if it is gone."""
    try:
        # fields 14 and 15 (utime, stime), counted after the parenthesised name
        fields = stat.read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (ValueError, OSError, IndexError):
        return None


def cpu_seconds(pid: int) -> dict[int, float]:
    """CPU seconds of each live thread of process ``pid``."""
    return {int(task.name): seconds for task in Path(f"/proc/{pid}/task").glob("*")
            if (seconds := cpu_time(task / "stat")) is not None}


def cpu_summary(threads: dict[int, float], pid: int, browser: dict[int, float]) -> str:
    """Where the CPU time went: the run's main thread, its busiest other
    threads (the OpenCL runtime's workers) and the rest of its threads
    (viser's, Python's), and the browser's process tree."""
    others = sorted((s for tid, s in threads.items() if tid != pid), reverse=True)
    workers = os.cpu_count() or 1
    return (f"cpu s: main {threads.get(pid, 0):.1f}, busiest {workers} threads "
            f"{sum(others[:workers]):.1f}, other threads {sum(others[workers:]):.1f}, "
            f"browser {sum(browser.values()):.1f}")


def train(out: Path, steps: int, extra: list[str], chromium, window_s: float,
          browser_nice: int = 0) -> dict:
    """Train one run with the page alternating between the viewer and a
    blank page every ``window_s``: ``seen`` (training step -> (its training
    seconds, the wall clock when its row appeared)), ``windows`` ((start,
    end, viewed) wall-clock spans) and ``cpu`` (where the CPU time went)."""
    argv = [sys.executable, "-m", "clnerf.cli", "train", "--out", str(out), "--steps",
            str(steps), "--quiet", "--force", "--view", *extra]
    process = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    stderr = []
    threading.Thread(target=lambda: stderr.extend(process.stderr), daemon=True).start()
    seen = {}
    # rows are watched on a thread of their own: loading the page and
    # dragging in it block this one for seconds
    watcher = threading.Thread(target=watch_rows, args=(out / "metrics.jsonl", process, seen),
                               daemon=True)
    watcher.start()
    threads, browser, windows = {}, {}, []
    page = url = None
    last_drag = last_poll = 0.0
    direction = 1
    while process.poll() is None:
        now = time.monotonic()
        if url is None:
            url = next((m.group(1) for line in stderr
                        if (m := re.search(r"viewer at (http://\S+)", line))), None)
            if url:
                page = Page(*chromium, WIDTH, HEIGHT)
                page.open("about:blank")
                windows.append([time.monotonic(), None, False])
        elif now - windows[-1][0] >= window_s:
            windows[-1][1] = now
            viewed = not windows[-1][2]
            page.open(url if viewed else "about:blank")
            windows.append([now, None, viewed])
        if page is not None and now - last_poll > 1.0:  # new threads too
            threads.update(cpu_seconds(process.pid))
            for pid in descendants(page.driver.service.process.pid):
                browser[pid] = cpu_time(Path(f"/proc/{pid}/stat")) or browser.get(pid, 0.0)
            if browser_nice:
                renice_tree(page.driver.service.process.pid, browser_nice)
            last_poll = now
        if windows and windows[-1][2] and now - last_drag > DRAG_EVERY_S:
            page.drag((WIDTH // 3, HEIGHT // 2), (direction * WIDTH // 6, 0))
            last_drag, direction = now, -direction
        time.sleep(0.05)
    watcher.join()
    if page is not None:
        page.close()
    process.stdout.read()
    if process.returncode != 0:
        raise SystemExit(f"training failed ({process.returncode}): {''.join(stderr)[-2000:]}")
    if not windows:
        raise SystemExit("the page never opened: the run printed no viewer address")
    windows[-1][1] = time.monotonic()
    return {"seen": seen, "windows": windows, "cpu": cpu_summary(threads, process.pid, browser)}


def watch_rows(path: Path, process, seen: dict):
    """Until ``process`` ends, note each training row of ``path`` as
    step -> (training seconds, wall clock when first seen)."""
    read = 0
    while True:
        running = process.poll() is None
        now = time.monotonic()
        if path.is_file():
            with open(path) as f:
                f.seek(read)
                for line in f:
                    if not line.endswith("\n"):  # a row being written
                        break
                    read += len(line.encode())
                    row = json.loads(line)
                    if row["kind"] == "train":
                        seen.setdefault(row["step"], (row["seconds"], now))
        if not running:
            return
        time.sleep(0.02)


def window_rates(seen: dict, start: float, end: float) -> dict | None:
    """Steps per second of training time and per wall-clock second over
    the rows that appeared in [start + SETTLE_S, end], or None (too few)."""
    steps = [s for s in sorted(seen) if start + SETTLE_S <= seen[s][1] <= end]
    if len(steps) < 2:
        return None
    (t0, w0), (t1, w1) = seen[steps[0]], seen[steps[-1]]
    return {"steps/s": (steps[-1] - steps[0]) / (t1 - t0),
            "wall steps/s": (steps[-1] - steps[0]) / (w1 - w0)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--window", type=float, default=20.0, metavar="S",
                        help="seconds the page stays on the viewer, then on a blank page")
    parser.add_argument("--browser-nice", type=int, default=0, metavar="N",
                        help="run the browser at niceness N (19: only on idle CPU time)")
    parser.add_argument("extra", nargs="*", help="more clnerf train options (after --)")
    args = parser.parse_args()
    chromium = require_chromium()
    with tempfile.TemporaryDirectory() as folder:
        run = train(Path(folder) / "run", args.steps, args.extra, chromium, args.window,
                    args.browser_nice)
    measured = [(viewed, window_rates(run["seen"], start, end))
                for start, end, viewed in run["windows"]]
    measured = [(viewed, r) for viewed, r in measured if r is not None][1:]  # past the warm-up
    for name, viewed in (("blank", False), ("viewed", True)):
        kind = [r for v, r in measured if v == viewed]
        print(f"{name:7s} {len(kind):3d} windows: median steps/s "
              f"{statistics.median(r['steps/s'] for r in kind):6.2f}, wall steps/s "
              f"{statistics.median(r['wall steps/s'] for r in kind):6.2f}")
    ratios = {"steps/s": [], "wall steps/s": []}
    for (first_viewed, first), (second_viewed, second) in itertools.pairwise(measured):
        if first_viewed != second_viewed:
            viewed, blank = (first, second) if first_viewed else (second, first)
            for key, values in ratios.items():
                values.append(viewed[key] / blank[key])
    print(f"viewed / blank, medians over {len(ratios['steps/s'])} neighbouring pairs: "
          + ", ".join(f"{key} {statistics.median(values):.3f}"
                      for key, values in ratios.items()))
    print(run["cpu"])


if __name__ == "__main__":
    main()

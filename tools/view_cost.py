"""What watching costs a training run: the same run trained twice, one after
the other, without the viewer and with ``--view`` and a headless Chromium
page connected that drags the camera every few seconds (Debian's chromium
and chromium-driver; tests/browser.py installs them as root).

    python tools/view_cost.py [--steps N] [--browser-nice 19] [-- more clnerf train options]

With ``--browser-nice``, every thread of the browser (its driver and all
their descendants) runs at that niceness, so that on these shared cores the
browser takes only the CPU time the run leaves idle, as a browser on
another machine would: what remains of the cost is the viewer's own
(rendering frames and sending them).

Prints, for each run, the run's own samples/s (over the time of its steps)
and its steps per wall-clock second between the first and the last logged
training row (everything in the loop: steps, viewer, checkpoints and
evaluations), and the ratio of the two runs. Both runs take the same steps
(same seed, same data), so steps/s compare as samples/s do.
"""

from __future__ import annotations

import argparse
import json
import os
import re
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
    thread's niceness is its own, so each task is set)."""
    for pid in descendants(root):
        for task in Path(f"/proc/{pid}/task").glob("*"):
            try:
                os.setpriority(os.PRIO_PROCESS, int(task.name), niceness)
            except (ProcessLookupError, PermissionError, ValueError):
                pass


def train(out: Path, steps: int, extra: list[str], view: bool, chromium,
          browser_nice: int = 0) -> dict:
    argv = [sys.executable, "-m", "clnerf.cli", "train", "--out", str(out), "--steps",
            str(steps), "--quiet", "--force", *extra, *(["--view"] if view else [])]
    process = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
    stderr = []
    threading.Thread(target=lambda: stderr.extend(process.stderr), daemon=True).start()
    seen = {}  # training step -> wall clock when its row appeared
    page, last_drag, direction, last_renice = None, 0.0, 1, 0.0
    while process.poll() is None:
        now = time.monotonic()
        for row in rows(out / "metrics.jsonl"):
            if row["kind"] == "train":
                seen.setdefault(row["step"], now)
        if view and page is None:
            url = next((m.group(1) for line in stderr
                        if (m := re.search(r"viewer at (http://\S+)", line))), None)
            if url:
                page = Page(*chromium, WIDTH, HEIGHT)
                page.open(url)
        if page is not None and browser_nice and now - last_renice > 1.0:
            renice_tree(page.driver.service.process.pid, browser_nice)  # new threads too
            last_renice = now
        if page is not None and now - last_drag > DRAG_EVERY_S:
            page.drag((WIDTH // 3, HEIGHT // 2), (direction * WIDTH // 6, 0))
            last_drag, direction = now, -direction
        time.sleep(0.05)
    if page is not None:
        page.close()
    stdout = process.stdout.read()
    if process.returncode != 0:
        raise SystemExit(f"training failed ({process.returncode}): {''.join(stderr)[-2000:]}")
    result = json.loads(stdout.splitlines()[-1])
    steps_seen = sorted(seen)
    first, last = steps_seen[len(steps_seen) // 10], steps_seen[-1]  # past the warm-up
    result["wall_steps_per_s"] = (last - first) / (seen[last] - seen[first])
    return result


def rows(path: Path) -> list[dict]:
    found = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            found.append(json.loads(line))
        except json.JSONDecodeError:  # a line being written
            pass
    return found


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--browser-nice", type=int, default=0, metavar="N",
                        help="run the browser at niceness N (19: only on idle CPU time)")
    parser.add_argument("extra", nargs="*", help="more clnerf train options (after --)")
    args = parser.parse_args()
    chromium = require_chromium()
    with tempfile.TemporaryDirectory() as folder:
        results = {name: train(Path(folder) / name, args.steps, args.extra, name == "viewed",
                               chromium, args.browser_nice) for name in ("alone", "viewed")}
    for name, r in results.items():
        print(f"{name:7s} samples/s {r['samples_per_s']:>10,.0f}   wall steps/s "
              f"{r['wall_steps_per_s']:6.2f}   steps {r['step']}")
    alone, viewed = results["alone"], results["viewed"]
    print(f"viewed / alone: samples/s {viewed['samples_per_s'] / alone['samples_per_s']:.3f}, "
          f"wall steps/s {viewed['wall_steps_per_s'] / alone['wall_steps_per_s']:.3f}")


if __name__ == "__main__":
    main()

"""Training throughput and quality of two revisions, in one session on one machine.

    python tools/compare_revisions.py REV [--downscale 8] [--seconds 120]
        [--rounds 3] [--test-every 8] [--eval-every-s 10] [--data DIR]
        [--settings same|cli]

Checks REV out into a temporary git worktree, loads the NeRF-synthetic data
once with this tree's loader (the training split, and every k-th view of the
official test split), and trains model ngp with each revision's own
``clnerf.bench.curves.OpenCLBackend`` on exactly those arrays, alternating
REV and this tree ``--rounds`` times. ``--settings same``: both train
``TrainConfig.for_model("ngp")`` on the images composited onto the
background, the learning rate decayed over decay_steps (the kernels' speed
on the same work). ``--settings cli``: each trains what its own ``clnerf
train`` would (revisions with ``clnerf.run.loop.chosen_config``: the data's
and the device's defaults, random backgrounds where the images have alpha,
the learning rate decayed over ``--seconds``; older ones: the model's
settings). Each step is waited for, as ``clnerf train`` does when it logs;
the first, which builds the kernels, does not count as training time;
evaluations (every ``--eval-every-s`` seconds of training, and at 30, 60
and 120 s) do not count as training time. Prints one JSON line per run and
the medians: network samples/s (the samples the field trained, not the padding
slots a cut step's network pass also runs over, which this tree counted too
before 6dbeb2f: ~11% more), samples covered/s
(a step that cuts its batch behind the opaque fronts covers its marched
samples: the network ran over the kept ones, the density pass ruled out the
rest; other steps cover their network samples), rays/s, PSNR at 30/60/120 s,
time to 30 dB. Older revisions
may pick another default device: the run sets PYOPENCL_CTX to PoCL's
platform for them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARKS = (30.0, 60.0, 120.0)

TRAIN = r'''
import dataclasses, json, sys, time
import numpy as np
import clnerf
from clnerf.bench.curves import OpenCLBackend
from clnerf.data import load_dataset
from clnerf.metrics import psnr
from clnerf.runtime import get_runtime
try:
    from clnerf.run.step import TrainConfig
except ImportError:  # revisions before clnerf.run
    from clnerf.trainer import TrainConfig
arrays, data, down = sys.argv[1], sys.argv[2], int(sys.argv[3])
seconds, every_s = float(sys.argv[4]), float(sys.argv[5])
marks = sorted(float(m) for m in sys.argv[6].split(","))
as_cli = sys.argv[7] == "cli"
a = np.load(arrays)
dataset = load_dataset(data, down, progress=False)
names = [f"v{i}" for i in range(len(a["images"]))]
train = dataclasses.replace(dataset.train, images=a["images"], poses=a["poses"],
                            intrinsics=a["intrinsics"], names=names,
                            alpha=a["alpha"] if as_cli and "alpha" in a else None)
dataset = dataclasses.replace(dataset, train=train)
rt, config, budget = get_runtime(), TrainConfig.for_model("ngp"), None
if as_cli:
    try:
        from clnerf.run.loop import chosen_config
        config, budget = chosen_config(config, {}, dataset, rt.device), seconds
    except ImportError:  # revisions whose clnerf train took the model's settings
        pass
backend = OpenCLBackend(rt, dataset, config)
h, w = a["test_images"].shape[1:3]
def evaluate():
    return float(np.mean([psnr(backend.render(p, k, h, w), image) for p, k, image
                          in zip(a["test_poses"], a["test_intrinsics"], a["test_images"])]))
train_s, samples, covered, rays, curve, next_eval, first_30 = 0.0, 0, 0, 0, [], every_s, None
trainer = backend.trainer
while train_s < seconds:
    step_rays = getattr(trainer, "batch_rays", config.batch_rays)  # this step's, nearly
    marched = getattr(trainer, "samples_marched", 0)  # revisions that cut: marched of cuts
    network = backend.samples
    start = time.perf_counter()
    backend.step(min(train_s / budget, 1.0)) if budget else backend.step()
    if backend.steps == 1:  # builds the kernels (PoCL caches them for later rounds)
        continue
    train_s += time.perf_counter() - start
    samples += backend.samples - network
    cut = getattr(trainer, "samples_marched", 0) - marched
    covered += cut or backend.samples - network
    rays += step_rays
    if (every_s and train_s >= next_eval) or (marks and train_s >= marks[0]):
        while marks and train_s >= marks[0]:
            marks.pop(0)
        next_eval = train_s + every_s
        value = evaluate()
        curve.append((round(train_s, 2), backend.steps, round(value, 3)))
        if first_30 is None and value >= 30:
            first_30 = train_s
print(json.dumps({"tree": str(clnerf.__file__), "config": dataclasses.asdict(config),
                  "steps": backend.steps, "train_s": train_s,
                  "samples_per_s": samples / train_s, "covered_per_s": covered / train_s,
                  "rays_per_s": rays / train_s, "time_to_30": first_30, "curve": curve}))
'''


def export(data: str, downscale: int, test_every: int, path: Path):
    """The training split and every test_every-th test view, as this tree loads them."""
    import numpy as np

    from clnerf.data import load_dataset

    dataset = load_dataset(data, downscale, progress=False)
    test = dataset.test.select(np.arange(0, dataset.test.num_views, test_every))
    alpha = {} if dataset.train.alpha is None else {"alpha": dataset.train.alpha}
    np.savez(path, **alpha, images=dataset.train.images, poses=dataset.train.poses,
             intrinsics=dataset.train.intrinsics, test_images=test.images,
             test_poses=test.poses, test_intrinsics=test.intrinsics)


def pocl_platform(env: dict) -> str:
    """PYOPENCL_CTX of PoCL's device as pyopencl alone numbers the platforms."""
    code = ("import pyopencl as cl; print(next(i for i, p in enumerate(cl.get_platforms()) "
            "if 'Portable' in p.name))")
    index = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           check=True, env=env)
    return f"{index.stdout.strip()}:0"


def train(tree: Path, arrays: Path, args, env: dict) -> dict:
    done = subprocess.run([sys.executable, "-c", TRAIN, str(arrays), args.data,
                           str(args.downscale), str(args.seconds), str(args.eval_every_s),
                           ",".join(str(m) for m in MARKS), args.settings],
                          capture_output=True, text=True, env={**env, "PYTHONPATH": str(tree)},
                          cwd=arrays.parent)  # not this tree's folder: python -c puts it first
    if done.returncode != 0:
        raise SystemExit(f"training with {tree} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.splitlines()[-1])


def at(run: dict, seconds: float) -> float | None:
    """PSNR of the first evaluation at or after seconds of training."""
    return next((p for s, _, p in run["curve"] if s >= seconds - 0.5), None)


def main():
    import os

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("revision")
    parser.add_argument("--data", default=str(ROOT.parent / "shared/data/nerf_synthetic/lego"))
    parser.add_argument("--downscale", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--test-every", type=int, default=8)
    parser.add_argument("--eval-every-s", type=float, default=10.0)
    parser.add_argument("--settings", choices=("same", "cli"), default="same")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        old = Path(folder) / "old"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old),
                        args.revision], check=True, capture_output=True)
        try:
            arrays = Path(folder) / "data.npz"
            export(args.data, args.downscale, args.test_every, arrays)
            old_env = {**os.environ, "PYOPENCL_CTX": pocl_platform(dict(os.environ))}
            runs = {"old": [], "new": []}
            for _ in range(args.rounds):
                for name, tree, env in (("old", old, old_env), ("new", ROOT, dict(os.environ))):
                    runs[name].append(train(tree, arrays, args, env))
                    print(json.dumps({"revision": name, **runs[name][-1]}), flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)],
                           capture_output=True)
    for name, label in (("old", args.revision), ("new", "this tree")):
        median = {key: statistics.median([r[key] for r in runs[name]])
                  for key in ("samples_per_s", "covered_per_s", "rays_per_s", "steps")}
        psnrs = [statistics.median([at(r, m) or float("nan") for r in runs[name]]) for m in MARKS]
        reached = [r["time_to_30"] for r in runs[name] if r["time_to_30"] is not None]
        thirty = (f"time to 30 dB {statistics.median(reached):.0f} s in {len(reached)} of "
                  f"{len(runs[name])} runs" if reached else "30 dB not reached")
        print(f"{label}: network samples/s {median['samples_per_s']:,.0f}, samples covered/s "
              f"{median['covered_per_s']:,.0f}, rays/s {median['rays_per_s']:,.0f}, PSNR at "
              + ", ".join(f"{m:g} s {p:.2f}" for m, p in zip(MARKS, psnrs)) + f", {thirty}")


if __name__ == "__main__":
    main()

"""A training run: the step loop with time budget, evaluation, logging,
checkpoints, renders and the PSNR-against-time plot.

Training time counts only the steps (evaluation, checkpoints and renders are
excluded). Held-out PSNR is measured at fixed training times
(5, 10, 20, 30, 60, 120, 180, 300 s, then every 5 minutes, and at the end), so a curve of quality against time comes out of
every run. SIGINT and SIGTERM stop the loop after the current step; the run
is then saved as at a normal end.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import time
from contextlib import contextmanager
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from tqdm import tqdm

from .checkpoint import atomic_file, load_checkpoint, save_checkpoint
from ..errors import DataError, NumericalError
from ..metrics import psnr, psnr_from_mse, ssim
from ..models.renderer import SceneBounds, render_image
from .record import check_run_record, model_config_from, train_config_from
from .step import TrainConfig, Trainer, view_renderer

EVAL_CHUNK = 8192  # rays per evaluation batch
# Training seconds of the held-out evaluations: round times that runs of any
# length share (so curves compare), then every EVAL_EVERY_S.
EVAL_TIMES_S = (5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 180.0, 300.0)
EVAL_EVERY_S = 300.0
FIRST_EVAL_S = EVAL_TIMES_S[0]


def next_eval_time(seconds: float) -> float:
    """The first evaluation time after ``seconds`` of training."""
    for t in EVAL_TIMES_S:
        if t > seconds:
            return t
    return (seconds // EVAL_EVERY_S + 1) * EVAL_EVERY_S


@dataclasses.dataclass
class RunOptions:
    """How long to train and how often to report (not part of the model)."""

    minutes: float | None = None  # training wall time budget
    steps: int | None = None  # or a step budget (whichever ends first)
    checkpoint_every_s: float = 30.0  # training seconds between checkpoints
    log_every: int = 10  # steps between metrics.jsonl training rows
    progress: bool = True  # show a progress bar


def scene_bounds(dataset) -> SceneBounds:
    return SceneBounds(tuple(float(v) for v in dataset.aabb_min) +
                       tuple(float(v) for v in dataset.aabb_max),
                       float(dataset.near), float(dataset.far))


class Run:
    """A training run writing into ``out``: see the module docstring."""

    def __init__(self, rt, dataset, config: TrainConfig, out, data_info: dict,
                 resume: dict | None = None):
        self.rt, self.dataset, self.config = rt, dataset, config
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.bounds = scene_bounds(dataset)
        self.trainer = Trainer(rt, dataset.train, self.bounds, dataset.background, config)
        self.eval_renderer = view_renderer(rt, self.trainer.field, self.bounds, config,
                                           self.trainer.grid)
        self.data_info = data_info
        self.train_seconds = 0.0
        self.next_eval_s = FIRST_EVAL_S
        if resume is not None:
            self._restore(resume)

    # -- state --------------------------------------------------------------
    def run_record(self) -> dict:
        """The JSON part of a checkpoint: enough to rebuild and resume the run."""
        return {"train_config": dataclasses.asdict(self.config),
                "model_config": dataclasses.asdict(self.trainer.model_config),
                "data": self.data_info,
                "scene": {"aabb": list(self.bounds.aabb), "near": self.bounds.near,
                          "far": self.bounds.far,
                          "background": [float(v) for v in self.dataset.background],
                          "height": self.dataset.height, "width": self.dataset.width,
                          "camera": orbit_camera(self.dataset.train)},
                "step": self.trainer.step_count, "train_seconds": self.train_seconds,
                "next_eval_s": self.next_eval_s}

    def save(self):
        """Checkpoint the run, unless a parameter went non-finite (a NaN can
        hide from the loss behind a ReLU): then raise, keeping the last good
        checkpoint."""
        params = [p.get() for p, _ in self.trainer.field.parameters()]
        for k, p in enumerate(params):
            if not np.isfinite(p).all():
                raise NumericalError(
                    f"training diverged by step {self.trainer.step_count}: parameter {k} holds "
                    f"non-finite values; the last good checkpoint is "
                    f"{self.out / 'checkpoint.npz'}")
        save_checkpoint(self.out / "checkpoint.npz", self.run_record(), params,
                        self.trainer.optimizer.state_dict())

    def _restore(self, checkpoint: dict):
        load_parameters(self.trainer.field, checkpoint["params"], checkpoint["path"])
        try:
            self.trainer.optimizer.load_state_dict(checkpoint["adam"])
        except ValueError as exc:
            raise DataError(f"{checkpoint['path']}: optimizer state does not fit: {exc}")
        run = checkpoint["run"]
        self.trainer.step_count = int(run["step"])
        self.train_seconds = float(run["train_seconds"])
        self.next_eval_s = float(run.get("next_eval_s", FIRST_EVAL_S))
        drop_metrics_after(self.out / "metrics.jsonl", self.trainer.step_count)

    # -- logging ------------------------------------------------------------
    def log(self, row: dict):
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")

    def evaluate(self, write_renders: bool = False) -> dict:
        """Held-out PSNR (and SSIM) over the test split; renders if asked."""
        test = self.dataset.test
        scores, ssims = [], []
        for v in range(test.num_views):
            image = render_image(self.eval_renderer, test.poses[v], test.intrinsics[v],
                                 test.height, test.width, self.dataset.background,
                                 EVAL_CHUNK)["color"]
            scores.append(psnr(image, test.images[v]))
            ssims.append(ssim(image, test.images[v]))
            if write_renders:
                save_side_by_side(self.out / "renders" / f"{v:03d}_{Path(test.names[v]).stem}.png",
                                  image, test.images[v])
        return {"psnr": float(np.mean(scores)), "ssim": float(np.mean(ssims)),
                "views": [round(s, 3) for s in scores]}

    def _eval_row(self, write_renders=False) -> dict:
        result = self.evaluate(write_renders)
        row = {"kind": "eval", "step": self.trainer.step_count,
               "seconds": round(self.train_seconds, 3), **result}
        self.log(row)
        return row

    # -- the loop -----------------------------------------------------------
    def train(self, options: RunOptions) -> dict:
        """Train until the budget is spent or a signal arrives; then evaluate,
        render, plot and save. Returns the final evaluation row."""
        budget_s = options.minutes * 60.0 if options.minutes is not None else float("inf")
        max_steps = options.steps if options.steps is not None else None
        trainer = self.trainer
        last_checkpoint = self.train_seconds
        bar = tqdm(total=max_steps if max_steps is not None else round(budget_s),
                   initial=trainer.step_count if max_steps is not None else 0,
                   unit="step" if max_steps is not None else "s", disable=not options.progress,
                   dynamic_ncols=True, leave=False)
        start_seconds = self.train_seconds
        def budget_spent() -> bool:
            return (self.train_seconds >= budget_s
                    or (max_steps is not None and trainer.step_count >= max_steps))

        with stop_on_signals() as stopped:
            while not stopped() and not budget_spent():
                t0 = time.perf_counter()
                trainer.step()
                loss, mse = trainer.last_loss()  # waits for the step
                self.train_seconds += time.perf_counter() - t0
                if not np.isfinite(loss):
                    raise NumericalError(
                        f"training diverged at step {trainer.step_count}: loss {loss}; first "
                        f"non-finite stage: {trainer.diagnose()}. The last good checkpoint "
                        f"is {self.out / 'checkpoint.npz'}")
                if trainer.step_count % options.log_every == 0:
                    self.log({"kind": "train", "step": trainer.step_count,
                              "seconds": round(self.train_seconds, 3), "loss": loss,
                              "psnr": round(psnr_from_mse(mse), 3),
                              "lr": trainer.schedule(trainer.step_count - 1),
                              "batch_rays": trainer.batch_rays,
                              "samples_per_step": trainer.renderer.n_evaluated})
                bar.set_postfix(loss=f"{loss:.4f}", psnr=f"{psnr_from_mse(mse):.2f}",
                                steps_per_s=f"{trainer.step_count / max(self.train_seconds, 1e-9):.1f}",
                                refresh=False)
                bar.update(1 if max_steps is not None else
                           round(self.train_seconds - start_seconds) - bar.n)
                if self.train_seconds >= self.next_eval_s and not budget_spent():
                    row = self._eval_row()
                    if options.progress:
                        bar.write(f"step {row['step']}  {row['seconds']:.1f} s  "
                                  f"held-out PSNR {row['psnr']:.2f} dB")
                    self.next_eval_s = next_eval_time(self.train_seconds)
                if self.train_seconds - last_checkpoint >= options.checkpoint_every_s:
                    self.save()
                    last_checkpoint = self.train_seconds
        bar.close()
        self.save()
        final = self._eval_row(write_renders=True)
        final["interrupted"] = bool(stopped())
        # network samples (forward, backward and Adam) per second of this session
        final["samples_per_s"] = trainer.samples_seen / max(self.train_seconds - start_seconds,
                                                            1e-9)
        plot_psnr_vs_time(self.out / "metrics.jsonl", self.out / "psnr_vs_time.png",
                          title=f"clnerf {self.config.model} on {self.dataset.name}")
        return final


@contextmanager
def stop_on_signals():
    """Turn SIGINT/SIGTERM into a flag the loop polls (a second SIGINT kills)."""
    flag = {"stop": False}

    def handler(signum, frame):
        if flag["stop"] and signum == signal.SIGINT:
            raise KeyboardInterrupt
        flag["stop"] = True

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield lambda: flag["stop"]
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def load_parameters(field, arrays: list, source):
    """Copy host arrays into the field's parameter buffers, checking shapes."""
    params = [p for p, _ in field.parameters()]
    if len(arrays) != len(params):
        raise DataError(f"{source}: holds {len(arrays)} parameter arrays, the model "
                        f"has {len(params)}: from another model or version")
    for k, (array, param) in enumerate(zip(arrays, params)):
        if tuple(array.shape) != tuple(param.shape):
            raise DataError(f"{source}: param/{k:03d} has shape {tuple(array.shape)}, "
                            f"the model expects {tuple(param.shape)}")
        param.set(np.ascontiguousarray(array, dtype=param.dtype))


def to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)


def save_side_by_side(path: Path, prediction: np.ndarray, truth: np.ndarray):
    """PNG with the prediction on the left and the ground truth on the right."""
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, to_uint8(np.concatenate([prediction, truth], axis=1)))


def read_metrics(path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def drop_metrics_after(path: Path, step: int):
    """Remove the rows of ``metrics.jsonl`` past ``step`` (logged by a run
    killed after its last checkpoint) and any torn line, so that a run
    resumed at ``step`` continues the log where its checkpoint stands."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines()
    kept = [line for line, row_step in zip(lines, map(_step_of, lines))
            if row_step is not None and row_step <= step]
    if kept != lines:
        with atomic_file(path) as f:
            f.write("".join(line + "\n" for line in kept).encode())


def _step_of(line: str) -> int | None:
    try:
        return int(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):  # a torn line (JSONDecodeError is a ValueError)
        return None


def plot_psnr_vs_time(metrics_path, png_path, title: str):
    """Training and held-out PSNR against training seconds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_path)
    train = [(r["seconds"], r["psnr"]) for r in rows if r["kind"] == "train"]
    held = [(r["seconds"], r["psnr"]) for r in rows if r["kind"] == "eval"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    if train:
        ax.plot(*zip(*train), color="0.6", lw=1, label="training batch")
    if held:
        ax.plot(*zip(*held), "o-", color="C0", label="held-out views")
    ax.set_xlabel("training wall time (s)")
    ax.set_ylabel("PSNR (dB)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


def read_run_checkpoint(path) -> dict:
    """load_checkpoint plus the path, for messages, its run record checked."""
    checkpoint = load_checkpoint(path)
    checkpoint["path"] = str(path)
    check_run_record(checkpoint["run"], path)
    return checkpoint


def orbit_camera(train) -> dict:
    """Where the training cameras stand, for orbit renders: the world up
    (mean camera up axis), the centre they look around, radius, elevation
    and the intrinsics of the first view."""
    from ..data.cameras import focus_point

    up = train.poses[:, :3, 1].mean(0)
    up = up / np.linalg.norm(up)
    eyes = train.poses[:, :3, 3].astype(np.float64)
    centre = focus_point(train.poses)
    centre = eyes.mean(0) if centre is None else centre
    offsets = eyes - centre
    radius = float(np.linalg.norm(offsets, axis=1).mean())
    elevation = float(np.degrees(np.arcsin(np.clip(offsets @ up / np.linalg.norm(offsets, axis=1),
                                                   -1, 1)).mean()))
    return {"up": up.tolist(), "centre": list(map(float, centre)), "radius": radius,
            "elevation_deg": elevation, "intrinsics": train.intrinsics[0].tolist(),
            "height": train.height, "width": train.width}


def orbit_poses(camera: dict, n_views: int) -> np.ndarray:
    """n_views camera-to-world poses float32 [n, 4, 4] on a circle around the
    scene at the training cameras' mean radius and elevation."""
    from ..data.cameras import look_at

    up = np.asarray(camera["up"])
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    el = np.radians(camera["elevation_deg"])
    az = np.linspace(0, 2 * np.pi, n_views, endpoint=False)
    directions = (np.cos(el) * (np.cos(az)[:, None] * e1 + np.sin(az)[:, None] * e2)
                  + np.sin(el) * up)
    eyes = np.asarray(camera["centre"]) + camera["radius"] * directions
    return look_at(eyes, np.asarray(camera["centre"]), up)


def field_from_checkpoint(rt, checkpoint: dict):
    """(field, TrainConfig, run record) rebuilt from a checkpoint."""
    from ..models import MODELS

    run, source = checkpoint["run"], checkpoint["path"]
    config = train_config_from(run, source)
    model_config = model_config_from(run, config, source)
    field_cls = MODELS[config.model].field
    field = field_cls(rt, np.dtype(config.dtype), model_config, seed=config.seed)
    load_parameters(field, checkpoint["params"], source)
    return field, config, run

"""A training run: the step loop with time budget, evaluation, logging,
checkpoints, renders and the PSNR-against-time plot.

Training time counts only the steps (evaluation, checkpoints and renders are
excluded). The learning rate decays over the run's budget (TrainConfig.decay
"budget"): from lr to lr_final as the share of the minutes or of the steps
spent, whichever is larger, goes from 0 to 1, but no faster than over
decay_steps steps, so a long run ends on the small steps that refine it and a
short one keeps the larger steps it still needs; a long run's evaluations
along the way are therefore of a model at a larger learning rate than a run
that ended there. The loop does not wait for a step: it waits for the queue
(and reads the loss, checking that it is finite) when a step logs, before a
checkpoint or an evaluation, and at the end (:meth:`Run.settle`). Held-out
PSNR is measured at fixed training times (5, 10, 20, 30, 60, 120, 180, 300 s,
then every 5 minutes) and at the end, so a curve of quality against time
comes out of every run. The final evaluation scores every held-out view (or
every k-th: ``RunOptions.eval_views_every``). The ones along the way score
the first views of the split's spread order
(:func:`clnerf.run.evaluation.spread_order`), as many as keep all of them
within EVAL_SHARE of the training time so far: cheap at any resolution, a
large image's early evaluations are skipped (and logged as skipped) rather
than allowed to dominate a run.

Checkpoints go by the wall clock, which is what a killed run loses: the first
one within ``checkpoint_every_s`` of the first training step, then every
``checkpoint_every_s``, and before each evaluation (which does not change the
model), so that the checkpoint is never more than ``checkpoint_every_s``
behind the run. SIGINT and SIGTERM stop the loop after the current step; the
run is then saved as at a normal end.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..errors import NumericalError
from ..metrics import psnr_from_mse
from ..models.renderer import SceneBounds
from ..outputs.camera_paths import orbit_camera
from .checkpoint import atomic_file, save_checkpoint
from .defaults import table_cache_bytes, with_data_defaults
from .evaluation import evaluate_views, spread_order
from .step import TrainConfig, Trainer, resolved_auto, view_renderer

# Training seconds of the held-out evaluations: round times that runs of any
# length share (so curves compare), then every EVAL_EVERY_S.
EVAL_TIMES_S = (5.0, 10.0, 20.0, 30.0, 60.0, 120.0, 180.0, 300.0)
EVAL_EVERY_S = 300.0
FIRST_EVAL_S = EVAL_TIMES_S[0]
EVAL_SHARE = 0.25  # evaluations before the final one: at most this share of the training time
# A first guess of a render's cost before any has been timed: rendering a
# sample (forward only, no jitter) costs about this share of a training
# sample (forward, backward, Adam).
RENDER_COST_SHARE = 0.5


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
    checkpoint_every_s: float = 30.0  # wall-clock seconds between checkpoints
    log_every: int = 10  # steps between metrics.jsonl training rows
    eval_views_every: int = 1  # evaluate every k-th held-out view (1: all of them)
    progress: bool = True  # show a progress bar
    # told of every logged row (hook.logged(row)) and called after every step
    # (hook.between_steps(run)), e.g. clnerf.view.viewer.TrainingView; it must
    # not change the model
    hook: object | None = None


UNBOUNDED_FAR = 1000  # an unbounded scene's rays end this many box diagonals away


def scene_bounds(dataset, config: TrainConfig) -> SceneBounds:
    """Where the dataset's scene is, for training with ``config``: its box,
    clipped to (bounded) or contracted beyond (unbounded: ``config.scene``,
    "auto" taking the data's own kind), and the rays' range, which in an
    unbounded scene runs UNBOUNDED_FAR box diagonals past the box."""
    aabb = tuple(float(v) for v in dataset.aabb_min) + tuple(float(v) for v in dataset.aabb_max)
    unbounded = dataset.unbounded if config.scene == "auto" else config.scene == "unbounded"
    far = float(dataset.far)
    if unbounded:
        diagonal = float(np.linalg.norm(np.subtract(aabb[3:], aabb[:3])))
        far = max(far, UNBOUNDED_FAR * diagonal)
    return SceneBounds(aabb, float(dataset.near), far, contraction=unbounded)


def chosen_config(config: TrainConfig, overrides: dict, dataset, device) -> TrainConfig:
    """What ``clnerf train`` trains a new run with: ``config`` (the model's
    settings with ``overrides``, a config file's and the options') with the
    data's and the device's defaults (:mod:`clnerf.run.defaults`) for the
    fields ``overrides`` leave unset, and its "auto" switches decided from
    the data (:func:`resolved_auto`)."""
    config = with_data_defaults(config, overrides, dataset.train, scene_bounds(dataset, config),
                                table_cache_bytes(device))
    return resolved_auto(config, dataset)


class Run:
    """A training run writing into ``out``: see the module docstring."""

    def __init__(self, rt, dataset, config: TrainConfig, out, data_info: dict,
                 resume: dict | None = None):
        config = resolved_auto(config, dataset)
        self.rt, self.dataset, self.config = rt, dataset, config
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.bounds = scene_bounds(dataset, config)
        self.trainer = Trainer(rt, dataset.train, self.bounds, dataset.background, config)
        self.eval_renderer = view_renderer(rt, self.trainer.field, self.bounds, config,
                                           self.trainer.grid)
        self.data_info = data_info
        self.train_seconds = 0.0
        self.next_eval_s = FIRST_EVAL_S
        self.saved_step = -1  # the step of the last checkpoint written by this process
        self.eval_seconds = 0.0  # wall time of this process's evaluations before the final one
        self.seconds_per_sample = None  # of rendering, measured by the last evaluation
        self.hook = None  # RunOptions.hook while training
        if resume is not None:
            self.trainer.restore(resume)
            run = resume["run"]
            self.train_seconds = float(run["train_seconds"])
            self.next_eval_s = float(run["next_eval_s"])
            self.saved_step = self.trainer.step_count
            drop_metrics_after(self.out / "metrics.jsonl", self.trainer.step_count)

    # -- state --------------------------------------------------------------
    def run_record(self) -> dict:
        """The JSON part of a checkpoint: enough to rebuild and resume the run."""
        return {"train_config": dataclasses.asdict(self.config),
                "model_config": dataclasses.asdict(self.trainer.model_config),
                "data": self.data_info,
                "scene": {"aabb": list(self.bounds.aabb), "near": self.bounds.near,
                          "far": self.bounds.far, "contraction": self.bounds.contraction,
                          "background": [float(v) for v in self.dataset.background],
                          "height": self.dataset.height, "width": self.dataset.width,
                          "camera": orbit_camera(self.dataset.train)},
                **self.trainer.progress(), "train_seconds": self.train_seconds,
                "next_eval_s": self.next_eval_s}

    def save(self):
        """Checkpoint the run, unless a parameter went non-finite (a NaN can
        hide from the loss behind a ReLU): then raise, keeping the last good
        checkpoint."""
        state = self.trainer.state_arrays()
        named = [(f"parameter {k}", p) for k, p in enumerate(state["params"])]
        if state["transforms"] is not None:
            named.append(("the colour transforms (appearance)", state["transforms"]))
        for name, p in named:
            if not np.isfinite(p).all():
                raise NumericalError(
                    f"training diverged by step {self.trainer.step_count}: {name} holds "
                    f"non-finite values; the last good checkpoint is "
                    f"{self.out / 'checkpoint.npz'}")
        save_checkpoint(self.out / "checkpoint.npz", self.run_record(), **state)
        self.saved_step = self.trainer.step_count

    # -- logging ------------------------------------------------------------
    def log(self, row: dict):
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        if self.hook is not None:
            self.hook.logged(row)

    def evaluate(self, views, write_renders: bool = False, progress: bool = False) -> dict:
        """Score the held-out ``views`` (indices into the test split) and log
        the row; renders if asked. Views that are no training image are
        rendered with the mean colour transform (appearance on)."""
        if self.trainer.transforms is not None:
            self.eval_renderer.set_held_out_transform(self.trainer.transforms.get())
        result = evaluate_views(self.eval_renderer, self.dataset.test, views,
                                self.dataset.background, progress=progress,
                                renders=self.out / "renders" if write_renders else None)
        row = {"kind": "eval", "step": self.trainer.step_count,
               "seconds": round(self.train_seconds, 3), **result}
        self.log(row)
        return row

    def views_within_budget(self, session_train_s: float) -> int:
        """How many views of the spread order an evaluation along the way
        may score: as many as keep this process's evaluations within
        EVAL_SHARE of its training time, judged from the last evaluation's
        rendering speed (before the first one, from the training speed)."""
        if self.seconds_per_sample is None:
            trainer = self.trainer
            seconds_per_training_sample = session_train_s / max(trainer.samples_seen, 1)
            per_sample = RENDER_COST_SHARE * seconds_per_training_sample
            per_view = self.dataset.test.height * self.dataset.test.width * trainer.samples_per_ray
        else:
            per_sample, per_view = self.seconds_per_sample, self._samples_per_view
        allowance = EVAL_SHARE * session_train_s - self.eval_seconds
        return int(np.clip(allowance // max(per_sample * per_view, 1e-9), 0,
                           self.dataset.test.num_views))

    def evaluate_along_the_way(self, session_train_s: float, bar, progress: bool):
        """An evaluation before the end, within the budget (or a logged skip)."""
        n = min(self.views_within_budget(session_train_s), len(self.eval_order))
        if n == 0:
            self.log({"kind": "eval_skipped", "step": self.trainer.step_count,
                      "seconds": round(self.train_seconds, 3),
                      "reason": f"one view is over the budget of {EVAL_SHARE:.0%} of the "
                                "training time"})
            return
        before = self.eval_renderer.samples_rendered
        row = self.evaluate(self.eval_order[:n])
        rendered = self.eval_renderer.samples_rendered - before
        self.eval_seconds += row["eval_seconds"]
        if rendered > 0:
            self.seconds_per_sample = row["eval_seconds"] / rendered
            self._samples_per_view = rendered / n
        if progress:
            bar.write(f"step {row['step']}  {row['seconds']:.1f} s  held-out PSNR "
                      f"{row['psnr']:.2f} dB ({row['n_views']} of {row['of']} views)")

    # -- the loop -----------------------------------------------------------
    def settle(self) -> tuple[float, float]:
        """Wait for the enqueued steps (the wait counts as training time) and
        return the last step's (loss, mse); raise if the loss is not finite,
        naming the first stage of that step whose output is not."""
        t0 = time.monotonic()
        loss, mse = self.trainer.last_loss()
        self.train_seconds += time.monotonic() - t0
        if not math.isfinite(loss):
            step = self.trainer.step_count
            raise NumericalError(
                f"training diverged by step {step}: loss {loss} (the loss is read when a "
                f"step logs, checkpoints or evaluates); first non-finite stage of step "
                f"{step}: {self.trainer.diagnose()}. The last good checkpoint is "
                f"{self.out / 'checkpoint.npz'}")
        return loss, mse

    def train(self, options: RunOptions) -> dict:
        """Train until the budget is spent or a signal arrives; then save,
        evaluate every held-out view, render, plot. Returns the final
        evaluation row."""
        budget_s = options.minutes * 60.0 if options.minutes is not None else float("inf")
        max_steps = options.steps
        trainer = self.trainer
        bar = tqdm(total=max_steps if max_steps is not None else round(budget_s),
                   initial=trainer.step_count if max_steps is not None else 0,
                   unit="step" if max_steps is not None else "s", disable=not options.progress,
                   dynamic_ncols=True, leave=False)
        start_seconds = self.train_seconds
        self.hook = options.hook
        last_save = None  # wall clock of the last checkpoint (or of the first step)
        test_views = np.arange(0, self.dataset.test.num_views, options.eval_views_every)
        self.eval_order = test_views[spread_order(test_views.size)]

        def budget_spent() -> bool:
            return (self.train_seconds >= budget_s
                    or (max_steps is not None and trainer.step_count >= max_steps))

        def budget_progress() -> float | None:
            """The share of the budget spent: the larger of the time's and
            the steps'; None without a budget."""
            shares = [self.train_seconds / budget_s] if options.minutes is not None else []
            shares += [trainer.step_count / max_steps] if max_steps is not None else []
            return max(shares, default=None)

        with stop_on_signals() as stopped:
            while not stopped() and not budget_spent():
                t0 = time.monotonic()
                last_save = t0 if last_save is None else last_save
                # enqueues the step: the queue runs a step behind the host
                trainer.step(budget_progress())
                self.train_seconds += time.monotonic() - t0
                if trainer.step_count % options.log_every == 0:
                    loss, mse = self.settle()
                    self.log({"kind": "train", "step": trainer.step_count,
                              "seconds": round(self.train_seconds, 3), "loss": loss,
                              "psnr": round(psnr_from_mse(mse), 3),
                              "lr": trainer.lr,
                              "batch_rays": trainer.batch_rays,
                              "samples_per_step": trainer.renderer.n_evaluated})
                    bar.set_postfix(loss=f"{loss:.4f}", psnr=f"{psnr_from_mse(mse):.2f}",
                                    steps_per_s=f"{trainer.step_count / max(self.train_seconds, 1e-9):.1f}",
                                    refresh=False)
                bar.update(1 if max_steps is not None else
                           round(self.train_seconds - start_seconds) - bar.n)
                if self.train_seconds >= self.next_eval_s and not budget_spent():
                    self.settle()
                    self.save()  # the evaluation does not change the model
                    last_save = time.monotonic()
                    self.evaluate_along_the_way(self.train_seconds - start_seconds, bar,
                                                options.progress)
                    self.next_eval_s = next_eval_time(self.train_seconds)
                if time.monotonic() - last_save >= options.checkpoint_every_s:
                    self.settle()
                    self.save()
                    last_save = time.monotonic()
                if self.hook is not None:
                    self.hook.between_steps(self)
        bar.close()
        self.settle()
        if self.saved_step != trainer.step_count:
            self.save()
        final = self.evaluate(test_views, write_renders=True, progress=options.progress)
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
    held = [r for r in rows if r["kind"] == "eval"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    if train:
        ax.plot(*zip(*train), color="0.6", lw=1, label="training batch")
    if held:
        ax.plot([r["seconds"] for r in held], [r["psnr"] for r in held], "-", color="C0")
        for complete, label, face in ((False, "held-out views (a spread subset)", "white"),
                                      (True, f"all {held[-1]['of']} held-out views", "C0")):
            points = [(r["seconds"], r["psnr"]) for r in held
                      if (r["n_views"] == r["of"]) == complete]
            if points:
                ax.plot(*zip(*points), "o", color="C0", markerfacecolor=face, label=label)
    ax.set_xlabel("training wall time (s)")
    ax.set_ylabel("PSNR (dB)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)

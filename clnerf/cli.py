"""The ``clnerf`` command line."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import traceback
from pathlib import Path

import numpy as np

from .errors import ClnerfError, DeviceError, UsageError
from .outputs.depth_maps import DEPTH_SCALE

DEFAULT_MINUTES = 1.0
DEBUG_HELP = "show the Python traceback of an error"
INTERRUPTED = 130  # exit status of a run stopped by SIGINT or SIGTERM (saved first)
EXIT_STATUS = f"""\
exit status:
  0    done
  1    a failure: no usable device, a kernel build error, device memory
       exhausted, a file that cannot be read or written, or an unexpected error
  2    bad usage or data: arguments, dataset files, checkpoints
  {INTERRUPTED}  training stopped by SIGINT or SIGTERM, after saving (--resume continues)
"""
RUN_FILES = ("checkpoint.npz", "metrics.jsonl", "psnr_vs_time.png", "config.json",
             "cameras.json")
RUN_SETTINGS = {  # train options that a run keeps for good (by dest), with their flags
    "model": "--model", "batch_rays": "--batch-rays", "n_samples": "--samples", "lr": "--lr",
    "seed": "--seed", "scene": "--scene", "appearance": "--appearance", "downscale": "--downscale",
    "background": "--background"}
# those TrainConfig overrides
CONFIG_SETTINGS = ("batch_rays", "n_samples", "lr", "seed", "scene", "appearance")
NEW_RUN_DEFAULTS = {"model": "ngp", "downscale": 1, "background": (1.0, 1.0, 1.0)}
RUNS_FOLDER = "runs"  # where a run without --out goes: runs/<data name>[-k]
VIDEO_WRITERS = {".gif": (), ".mp4": ("av", "imageio_ffmpeg")}  # suffix: modules, any of
LOOPBACK = "127.0.0.1"  # where the viewer listens unless --host says otherwise


def cmd_devices(args) -> int:
    """Print the OpenCL platforms and devices with their key properties."""
    import pyopencl as cl

    from .runtime import Runtime, default_device, list_devices

    default = default_device(list_devices())  # DeviceError, with an install hint, if none
    for p_index, platform in enumerate(cl.get_platforms()):
        print(f"platform {p_index}: {platform.name.strip()} ({platform.version.strip()})")
        for d_index, device in enumerate(platform.get_devices()):
            info = Runtime(device).describe()
            notes = [f"--device {info['implementation']}"] if info["implementation"] else []
            notes += ["the default"] if device == default else []
            print(f"  device {p_index}:{d_index}: {info['name']}"
                  + (f" ({', '.join(notes)})" if notes else ""))
            for key in ("type", "driver_version", "compute_units",
                        "preferred_vector_width_float", "fp64", "global_mem_bytes"):
                print(f"    {key}: {info[key]}")
    return 0


def positive_float(text: str) -> float:
    value = _number(text, float)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


def positive_int(text: str) -> int:
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}")
    return value


def _number(text: str, kind):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                         f"got {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
    return value


def seed_value(text: str) -> int:
    from .run.record import MAX_SEED

    value = _number(text, int)
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, 2^64 - 1], got {text}")
    return value


def video_file(text: str) -> Path:
    path = Path(text)
    writers = VIDEO_WRITERS.get(path.suffix.lower())
    if writers is None:
        raise argparse.ArgumentTypeError(f"expected a .gif or .mp4 file name, got {text!r}")
    if writers and not any(importlib.util.find_spec(name) for name in writers):
        raise argparse.ArgumentTypeError(
            f"writing {path.suffix} needs pyav or imageio-ffmpeg (pip install 'imageio[pyav]'); "
            "or write a .gif")
    return path


def background_colour(text: str) -> tuple:
    named = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0)}
    if text in named:
        return named[text]
    try:
        rgb = tuple(float(v) for v in text.split(","))
    except ValueError:
        rgb = ()
    if len(rgb) != 3 or not all(0 <= v <= 1 for v in rgb):
        raise argparse.ArgumentTypeError(
            f"expected white, black or R,G,B with each in [0, 1], got {text!r}")
    return rgb


def cmd_train(args) -> int:
    """Train a radiance field; see `clnerf train --help`."""
    from .data import SPLITS, load_dataset
    from .run.loop import Run, RunOptions, chosen_config
    from .run.record import train_config_from
    from .run.saved import read_run_checkpoint
    from .run.step import TrainConfig
    from .runtime import Runtime, select_device
    from .view.cameras import CAMERAS_FILE, TrainingCameras

    given = {dest: getattr(args, dest) for dest in RUN_SETTINGS if getattr(args, dest) is not None}
    if args.view:  # before the data is read: a missing viser or a taken port shows at once
        from .view import require_viser
        from .view.viewer import check_address

        require_viser()
        check_address(args.host, args.port)
    elif args.port or args.host != LOOPBACK:
        raise UsageError("--port and --host are the viewer's: they go with --view")
    if args.resume and (args.config or args.print_config):
        raise UsageError("--resume continues a run with its own settings: --config and "
                         "--print-config are for new runs (its config.json holds them)")
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    resume = None
    if args.resume:
        resume = read_run_checkpoint(Path(args.resume) / "checkpoint.npz")
        config = train_config_from(resume["run"], resume["path"])
        data = resume["run"]["data"]
        settings = {"model": config.model,
                    **{dest: getattr(config, dest) for dest in CONFIG_SETTINGS},
                    "downscale": data["downscale"], "background": tuple(data["background"])}
        _refuse_changed_settings(given, settings)
        data_path = args.data or data["path"]
        out = Path(args.out or args.resume)
    else:
        overrides, settings, data_path = new_run_settings(args, given)
        config = TrainConfig.for_model(settings["model"], **overrides)
        out = Path(args.out) if args.out else None
    new_folder = resume is None or out.resolve() != Path(args.resume).resolve()
    if new_folder and out is not None:  # before the data is read: a mistake shows at once
        _refuse_existing_run(out, args.force)
    downscale, background = settings["downscale"], settings["background"]
    dataset = load_dataset(data_path, downscale, background,
                           splits=("train",) if args.print_config else SPLITS,
                           allow_outside=args.allow_outside, seed=config.seed,
                           progress=not args.quiet)
    chosen_appearance = config.appearance
    device = select_device(args.device)
    if resume is None:
        config = chosen_config(config, overrides, dataset, device)
    if args.print_config:
        print(json.dumps(printed_config(config, settings, data_path), indent=2))
        return 0
    if out is None:
        out = fresh_run_folder(Path(RUNS_FOLDER) / dataset.name)
        log(f"clnerf: no --out given: writing a new run folder, {out}")
    rt = Runtime(device)
    if new_folder and args.force:  # only now that the data and the device are good
        for name in RUN_FILES:
            (out / name).unlink(missing_ok=True)
    data_info = {"path": None if data_path is None else str(Path(data_path).resolve()),
                 "name": dataset.name, "downscale": downscale,
                 "background": [float(v) for v in background], "split_rule": dataset.split_rule}
    log(f"clnerf: {dataset.name} ({dataset.source}): {dataset.train.num_views} training and "
        f"{dataset.test.num_views} held-out views ({dataset.split_rule}), "
        f"{dataset.height}x{dataset.width}"
        + ("" if dataset.train.lens == "pinhole" else f", {dataset.train.lens} lens distortion"))
    log(f"clnerf: model {config.model} on {rt.device.name.strip()}, writing {out}")
    run = Run(rt, dataset, config, out, data_info, resume)
    log(f"clnerf: scene {scene_description(run.bounds, config.scene)}")
    log(f"clnerf: appearance {appearance_description(config.appearance, chosen_appearance)}")
    if config.random_background == "on":
        log("clnerf: training rays see their transparent pixels in front of random colours "
            '(random_background "on": the images have alpha; "off" in a --config file to change)')
    if config.grid_resolution:
        model = run.trainer.model_config
        batch = (f"{config.target_samples} samples" if config.target_samples
                 else f"{config.batch_rays} rays")
        log(f"clnerf: resolution: finest hash level {getattr(model, 'max_resolution', '-')}, "
            f"2^{getattr(model, 'log2_table_size', '-')} table rows, "
            f"{config.grid_resolution}^3 occupancy grid, march step = box diagonal / "
            f"{config.march_steps_per_diagonal}, {batch} a step (from the pixel footprint, "
            "the table and the device's cache unless set; --print-config shows every setting)")
    (out / "config.json").write_text(json.dumps(run.run_record(), indent=2) + "\n")
    TrainingCameras.of_split(dataset.train).write(out / CAMERAS_FILE)
    minutes, steps = args.minutes, args.steps
    if minutes is None and steps is None:
        minutes = DEFAULT_MINUTES
    hook = training_view(args, run, out) if args.view else None
    try:
        final = run.train(RunOptions(minutes=minutes, steps=steps,
                                     checkpoint_every_s=args.checkpoint_every,
                                     eval_views_every=args.eval_views, progress=not args.quiet,
                                     hook=hook))
    finally:
        if hook is not None:
            hook.viewer.close()
    steps_done = run.trainer.step_count
    print(json.dumps({"step": steps_done, "train_seconds": round(run.train_seconds, 2),
                      "steps_per_s": round(steps_done / max(run.train_seconds, 1e-9), 2),
                      "samples_per_s": round(final["samples_per_s"]),
                      "test_psnr": round(final["psnr"], 3), "test_ssim": round(final["ssim"], 4),
                      "test_views": final["n_views"],
                      "interrupted": final["interrupted"], "out": str(out)}))
    return INTERRUPTED if final["interrupted"] else 0


def training_view(args, run, out: Path):
    """The viewer of a training run (``--view``), its page's address printed."""
    from .run.loop import read_metrics
    from .run.step import view_renderer
    from .view.cameras import TrainingCameras
    from .view.viewer import TRAINING_SHARE, TrainingView, Viewer

    trainer = run.trainer
    viewer = Viewer(view_renderer(run.rt, trainer.field, run.bounds, run.config, trainer.grid),
                    run.dataset.background, run.run_record()["scene"]["camera"],
                    TrainingCameras.of_split(run.dataset.train), args.host, args.port,
                    f"clnerf: training {out.name}", share=TRAINING_SHARE)
    print(f"clnerf: viewer at {viewer.url} (training {out}; it stops when training ends)",
          file=sys.stderr, flush=True)
    metrics = out / "metrics.jsonl"
    return TrainingView(viewer, read_metrics(metrics) if metrics.is_file() else [])


def new_run_settings(args, given: dict):
    """(TrainConfig overrides, data settings, data path) of a new run: those
    of --config FILE, then the options given (over the model's own training
    settings and those derived from the data: clnerf.run.defaults)."""
    from .data.transforms import read_json
    from .run.record import checked_model_config, config_file_settings

    from_file = {"train_config": {}, "data": {}}
    if args.config:
        from_file = config_file_settings(read_json(Path(args.config)), args.config)
    file_train, file_data = from_file["train_config"], from_file["data"]
    file_data = {**file_data, **({"background": tuple(file_data["background"])}
                                 if "background" in file_data else {})}
    settings = {**NEW_RUN_DEFAULTS, **{k: v for k, v in file_data.items() if k != "path"},
                **({"model": file_train["model"]} if "model" in file_train else {}), **given}
    overrides = {**{k: v for k, v in file_train.items() if k != "model"},
                 **{dest: given[dest] for dest in CONFIG_SETTINGS if dest in given}}
    checked_model_config(settings["model"], overrides.get("model_config", {}),
                         args.config or "the options")
    return overrides, settings, args.data if args.data is not None else file_data.get("path")


def printed_config(config, settings: dict, data_path) -> dict:
    """What --print-config shows: a config file that repeats the run."""
    import dataclasses

    from .models import MODELS

    model_config = MODELS[config.model].config(**config.model_config)
    return {"train_config": dataclasses.asdict(config),
            "model_config": dataclasses.asdict(model_config),
            "data": {"path": None if data_path is None else str(Path(data_path).resolve()),
                     "downscale": settings["downscale"],
                     "background": list(settings["background"])}}


def scene_description(bounds, chosen: str) -> str:
    """One line on how the scene is bounded, and why."""
    box = ", ".join(f"{v:.3g}" for v in bounds.aabb)
    how = ("unbounded: the box [" + box + "] is its foreground, contracted beyond it, rays to "
           f"{bounds.far:.3g}" if bounds.contraction else f"bounded by the box [{box}]")
    why = "from the data" if chosen == "auto" else "--scene " + chosen
    other = "bounded" if bounds.contraction else "unbounded"
    return f"{how} ({why}; --scene {other} to change)"


def appearance_description(appearance: str, chosen: str) -> str:
    """One line on whether the run has per-image colour transforms, and why."""
    how = ("on: a colour transform per training image, their mean for held-out views"
           if appearance == "on" else "off: one colour for every image")
    why = f"--appearance {chosen}" if chosen != "auto" else "from the data: " + (
        "photos whose exposure may vary" if appearance == "on" else "renders or an LLFF capture")
    return f"{how} ({why}; --appearance {'off' if appearance == 'on' else 'on'} to change)"


def fresh_run_folder(base: Path) -> Path:
    """``base`` if it holds no run, else the first of ``base-2``, ``base-3``, ...
    that does not exist."""
    if not base.exists():
        return base
    k = 2
    while Path(f"{base}-{k}").exists():
        k += 1
    return Path(f"{base}-{k}")


def _refuse_changed_settings(given: dict, stored: dict):
    """UsageError when options given to --resume differ from the run's own."""
    changed = [f"{RUN_SETTINGS[dest]} {value} (the run has {stored[dest]})"
               for dest, value in given.items() if value != stored[dest]]
    if changed:
        raise UsageError("--resume continues a run with its own settings; these options "
                         f"differ from them: {', '.join(changed)}")


def _refuse_existing_run(out: Path, force: bool):
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: a file is there, expected a folder")
    if not force and any((out / name).exists() for name in RUN_FILES):
        raise UsageError(f"{out} already holds a run: pass --force to overwrite it "
                         "or --resume to continue it")


def cmd_eval(args) -> int:
    """PSNR (and SSIM) of a checkpoint on a dataset split, as one JSON line."""
    from .run.evaluation import evaluate_views
    from .run.saved import load_saved_model
    from .runtime import Runtime

    model = load_saved_model(Runtime(args.device), args.checkpoint)
    dataset = model.dataset(args.data, (args.split,), "clnerf eval CHECKPOINT DATA",
                            args.allow_outside, progress=not args.quiet)
    split = dataset.split(args.split)
    views = np.arange(0, split.num_views, args.views)
    if not args.quiet:
        which = "the data it was trained on" if args.data is None else "given"
        print(f"clnerf: evaluating {model.path} on {dataset.name} ({dataset.source}, {which}): "
              f"{args.split} split ({dataset.split_rule}), {views.size} of {split.num_views} "
              f"views at {split.width}x{split.height}", file=sys.stderr)
    result = evaluate_views(model.renderer(), split, views, model.background,
                            progress=not args.quiet)
    print(json.dumps({"checkpoint": model.path, "data": dataset.source, "split": args.split,
                      "split_rule": dataset.split_rule, "n_views": result["n_views"],
                      "of": result["of"], "psnr": round(result["psnr"], 4),
                      "ssim": round(result["ssim"], 4), "views": result["views"]}))
    return 0


def cmd_render(args) -> int:
    """Render a checkpoint from given poses or on an orbit: colour, depth
    (16-bit and a colour-mapped preview) and opacity per view."""
    import imageio.v3 as iio
    from tqdm import tqdm

    from .models.renderer import render_image
    from .outputs.camera_paths import cameras_from_file, orbit_poses
    from .outputs.depth_maps import depth_png, depth_preview, opacity_png, z_depth
    from .run.evaluation import to_uint8
    from .run.saved import load_saved_model
    from .runtime import Runtime

    model = load_saved_model(Runtime(args.device), args.checkpoint)
    camera = model.scene["camera"]
    width, height = args.size or (camera["width"], camera["height"])
    if args.orbit:  # through a pinhole: the undistorted scene
        poses = orbit_poses(camera, args.orbit)
        scale = np.float32([width / camera["width"], height / camera["height"]] * 2)
        intrinsics = np.tile(np.float32(camera["intrinsics"]) * scale, (args.orbit, 1))
        lenses = [("pinhole", None)] * args.orbit
    else:
        poses, intrinsics, lenses = cameras_from_file(Path(args.poses), camera,
                                                      model.run["data"]["downscale"],
                                                      (height, width))
    renderer = model.renderer()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    frames, depths, saturated = [], [], 0
    for k, (pose, intr, lens) in enumerate(tqdm(list(zip(poses, intrinsics, lenses)),
                                                unit="view", disable=args.quiet, leave=False)):
        view = render_image(renderer, pose, intr, height, width, model.background,
                            lens=lens[0], distortion=lens[1])
        image = to_uint8(view["color"])
        iio.imwrite(out / f"{k:04d}.png", image)
        depth = z_depth(view, pose)
        counts, over = depth_png(depth, args.depth_scale)
        iio.imwrite(out / f"{k:04d}_depth.png", counts)
        iio.imwrite(out / f"{k:04d}_opacity.png", opacity_png(view["opacity"]))
        frames.append(image)
        depths.append(depth)
        saturated += over
    if saturated:
        print(f"clnerf: {saturated} depth pixels lie beyond {65535 / args.depth_scale:g} scene "
              "units and were written as 65535: give a smaller --depth-scale", file=sys.stderr)
    found = np.concatenate([d[np.isfinite(d)] for d in depths])
    near, far = (found.min(), found.max()) if found.size else (0.0, 1.0)
    for k, depth in enumerate(depths):  # one colour scale for every view
        iio.imwrite(out / f"{k:04d}_depth_preview.png", depth_preview(depth, near, far))
    if args.video:
        video = Path(args.video)
        if video.suffix.lower() == ".gif":
            iio.imwrite(video, np.stack(frames), duration=1000 / args.fps, loop=0)
        else:
            iio.imwrite(video, np.stack(frames), fps=args.fps)
    print(json.dumps({"views": len(frames), "out": str(out), "depth_scale": args.depth_scale,
                      "depth_range": [round(float(near), 5), round(float(far), 5)],
                      "video": None if not args.video else str(args.video)}))
    return 0


def cmd_poses(args) -> int:
    """Camera poses of a folder of photos by structure from motion."""
    from .data.sfm import estimate_poses

    out = Path(args.out)
    transforms = out / "transforms.json"
    if transforms.exists() and not args.force:
        raise UsageError(f"{transforms} exists: pass --force to replace it")
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    summary = estimate_poses(Path(args.photos), out, camera_model=args.camera_model,
                             matcher=args.matcher, progress=not args.quiet, log=log)
    log(f"clnerf poses: registered {summary['registered']} of {summary['photos']} photos; "
        f"train with: clnerf train {out}")
    print(json.dumps(summary))
    return 0


def add_device_and_quiet(parser: argparse.ArgumentParser, debug: bool = False):
    """Options every command that runs a model takes (``debug``: also
    --debug, for a command nested below another)."""
    parser.add_argument("--device", help="OpenCL device: pocl (the default), intel, P:D "
                                         "indices or a name substring")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or log lines")
    if debug:
        parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                            help=DEBUG_HELP)


def cmd_view(args) -> int:
    """Serve a page on which a browser looks around a trained run."""
    from .run.saved import load_saved_model
    from .runtime import Runtime
    from .view import require_viser
    from .view.cameras import CAMERAS_FILE, TrainingCameras
    from .view.viewer import Viewer, check_address

    require_viser()
    check_address(args.host, args.port)
    model = load_saved_model(Runtime(args.device), args.run)
    cameras_file = Path(model.path).parent / CAMERAS_FILE
    cameras = TrainingCameras.read(cameras_file) if cameras_file.is_file() else None
    if cameras is None and not args.quiet:
        print(f"clnerf: no {cameras_file}: the training cameras are not drawn",
              file=sys.stderr)
    viewer = Viewer(model.renderer(), model.background, model.scene["camera"], cameras,
                    args.host, args.port, f"clnerf: {Path(model.path).parent.name}")
    print(f"clnerf: viewer at {viewer.url} (Ctrl-C stops it)", flush=True)
    try:
        viewer.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return 0


def image_size(text: str) -> tuple[int, int]:
    """WxH as (width, height)."""
    parts = text.lower().split("x")
    try:
        size = tuple(int(v) for v in parts)
    except ValueError:
        size = ()
    if len(size) != 2 or min(size) < 1:
        raise argparse.ArgumentTypeError(f"expected WxH in pixels, e.g. 800x600, got {text!r}")
    return size


def port_number(text: str) -> int:
    value = _number(text, int)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in [0, 65535], got {text}")
    return value


def add_viewer_address(parser, what: str):
    parser.add_argument("--port", type=port_number, default=0,
                        help=f"{what} port (default 0: a free one, printed)")
    parser.add_argument("--host", default=LOOPBACK,
                        help=f"{what} address to listen on (default {LOOPBACK}: this machine "
                             "only; another address exposes the page and the model to whoever "
                             "reaches it: see the README)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="clnerf",
        description="Neural radiance fields trained and rendered by OpenCL kernels.",
        epilog=EXIT_STATUS, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", required=True)
    devices = sub.add_parser("devices", help="list OpenCL platforms and devices")
    devices.set_defaults(func=cmd_devices)

    from .models import model_names

    train = sub.add_parser("train", help="train a radiance field",
                           description="Train a radiance field. Without DATA: the built-in scene.")
    train.add_argument("data", nargs="?", default=None,
                       help="Blender/NeRF-synthetic folder, transforms.json, LLFF folder "
                            "(poses_bounds.npy), COLMAP folder (sparse/0, images), or "
                            "tiny-NeRF .npz")
    train.add_argument("--out", help="run folder (checkpoint, metrics, plot, renders); default "
                                      f"a new {RUNS_FOLDER}/<data name> (-2, -3, ... if taken)")
    budget = train.add_mutually_exclusive_group()
    budget.add_argument("--minutes", type=positive_float,
                        help=f"training wall time (default {DEFAULT_MINUTES:g} without --steps)")
    budget.add_argument("--steps", type=positive_int, help="number of training steps")
    train.add_argument("--downscale", type=positive_int,
                       help="area-average images by this factor (must divide the size; "
                            "default 1)")
    train.add_argument("--model", choices=model_names(), help="default ngp")
    train.add_argument("--background", type=background_colour,
                       help="white, black or R,G,B: the colour behind transparent pixels "
                            "(default white)")
    train.add_argument("--batch-rays", dest="batch_rays", type=positive_int)
    train.add_argument("--samples", dest="n_samples", type=positive_int,
                       help="samples per ray")
    train.add_argument("--lr", type=positive_float, help="initial learning rate")
    train.add_argument("--seed", type=seed_value, help="default 0")
    train.add_argument("--scene", choices=["auto", "bounded", "unbounded"],
                       help="bounded: the scene lies in its box; unbounded: a real capture whose "
                            "background goes on beyond it (contracted); default auto: from the "
                            "data")
    train.add_argument("--appearance", choices=["auto", "on", "off"],
                       help="on: an affine colour transform per training image (exposure and "
                            "white balance that drift between photos), the mean one for "
                            "held-out views; default auto: on for COLMAP models and "
                            "instant-ngp / nerfstudio photos without alpha, off for renders and "
                            "LLFF captures")
    train.add_argument("--config", metavar="FILE.json",
                       help="set any training or model setting from a JSON file (keys "
                            "train_config, model_config, data; a run folder's config.json "
                            "repeats that run); options given on the command line win")
    train.add_argument("--print-config", action="store_true",
                       help="print the settings a new run would use (a --config file) and exit")
    train.add_argument("--resume", metavar="DIR",
                       help="continue the run in DIR with its own settings; --steps and "
                            "--minutes count from the run's start")
    train.add_argument("--force", action="store_true", help="overwrite an existing run in --out")
    train.add_argument("--eval-views", type=positive_int, default=1, metavar="K",
                       help="score every K-th held-out view (default 1: all of them at the "
                            "end; `clnerf eval RUN` scores all of them later)")
    train.add_argument("--checkpoint-every", type=positive_float, default=30.0, metavar="S",
                       help="wall-clock seconds between checkpoints (default 30)")
    train.add_argument("--view", action="store_true",
                       help="serve a page that shows the model as it trains (needs the view "
                            "extra); it renders only for a connected browser, between steps, "
                            "in at most a few percent of the time")
    add_viewer_address(train, "with --view: the page's")
    train.set_defaults(func=cmd_train)

    evaluate = sub.add_parser("eval", help="PSNR of a checkpoint on a dataset split")
    evaluate.add_argument("checkpoint", help="checkpoint.npz or its run folder")
    evaluate.add_argument("data", nargs="?", default=None,
                          help="the dataset, at any resolution the model's divides (default: "
                               "the data the run was trained on); a folder holding only a "
                               "test split will do")
    evaluate.add_argument("--split", choices=["test", "train"], default="test")
    evaluate.add_argument("--views", type=positive_int, default=1, metavar="K",
                          help="evaluate every K-th view of the split (default 1: all)")
    evaluate.set_defaults(func=cmd_eval)

    render = sub.add_parser("render", help="render novel views of a checkpoint")
    render.add_argument("checkpoint", help="checkpoint.npz or its run folder")
    where = render.add_mutually_exclusive_group(required=True)
    where.add_argument("--poses", metavar="TRANSFORMS_JSON",
                       help="a transforms file whose frames give the poses")
    where.add_argument("--orbit", type=positive_int, metavar="N",
                       help="N views on a circle around the scene")
    render.add_argument("--out", required=True, help="folder for the PNG frames")
    render.add_argument("--video", type=video_file,
                        help="also write the frames as FILE.gif or FILE.mp4")
    render.add_argument("--fps", type=positive_float, default=24.0)
    render.add_argument("--depth-scale", type=positive_float, default=DEPTH_SCALE, metavar="K",
                        help="16-bit depth maps (NNNN_depth.png) hold round(K * z-depth in "
                             f"scene units), 0 where no surface (default {DEPTH_SCALE:g})")
    render.add_argument("--size", type=image_size, metavar="WxH",
                        help="render W x H pixels (default: the model's size); the cameras' "
                             "intrinsics are scaled to it")
    render.set_defaults(func=cmd_render)

    view = sub.add_parser("view", help="look around a trained run in the browser",
                          description="Serve a page on which the mouse orbits (left drag), "
                                      "pans (right drag) and zooms (wheel) around a trained "
                                      "run, rendered by clnerf (needs the view extra).")
    view.add_argument("run", help="a run folder or its checkpoint.npz")
    add_viewer_address(view, "the page's")
    view.set_defaults(func=cmd_view)

    from .data.sfm import CAMERA_MODELS, MATCHERS

    poses = sub.add_parser(
        "poses", help="camera poses of photos by structure from motion (pycolmap, on the CPU)",
        description="Structure from motion on the CPU (COLMAP through pycolmap): writes "
                    "OUT/transforms.json, which clnerf train and instant-ngp read.")
    poses.add_argument("photos", help="folder of photos (.png, .jpg), all of one size")
    poses.add_argument("--out", required=True,
                       help="dataset folder for transforms.json (and colmap/, images link)")
    poses.add_argument("--camera-model", choices=CAMERA_MODELS, default="OPENCV",
                       help="the lens model to fit (default OPENCV: k1, k2, p1, p2)")
    poses.add_argument("--matcher", choices=MATCHERS, default="exhaustive",
                       help="match every pair of photos (default), or neighbours in name "
                            "order (video frames)")
    poses.add_argument("--force", action="store_true", help="replace an existing transforms.json")
    poses.set_defaults(func=cmd_poses)

    for p in (train, evaluate, render, view):
        add_device_and_quiet(p)
    for p in (train, evaluate, render):
        p.add_argument("--allow-outside", action="store_true",
                       help="accept image paths outside the dataset folder")
    poses.add_argument("--quiet", action="store_true", help="no progress bars or log lines")

    # `clnerf export mesh|points` (clnerf/outputs/export.py)
    from .outputs.export import add_export_command

    add_export_command(sub, common=add_device_and_quiet)

    # `clnerf bench`: the benchmark tool (clnerf/bench/, also tools/bench.py)
    from .bench.cli import add_bench_command

    add_bench_command(sub)
    for command in sub.choices.values():  # --debug also after the command name
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help=DEBUG_HELP)
    return parser


def main(argv=None) -> int:
    """Run the command line ``argv``; returns the exit status (EXIT_STATUS)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse has printed the usage and what is wrong
        return exc.code or 0
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("clnerf: interrupted", file=sys.stderr)
        return INTERRUPTED
    except Exception as exc:
        error = user_error(exc)
        if args.debug:
            traceback.print_exc()
        print(f"clnerf: error: {error}", file=sys.stderr)
        return error.exit_code


def user_error(exc: Exception) -> ClnerfError:
    """``exc`` as the user sees it: a ClnerfError as it is; running out of
    memory and OS errors explained; anything else as unexpected, with a hint."""
    if isinstance(exc, ClnerfError):
        return exc
    if is_out_of_memory(exc):
        return DeviceError(f"out of memory ({exc}): train with a smaller --batch-rays or "
                           "--samples, or pick a device with more memory (--device)")
    if isinstance(exc, OSError):
        return ClnerfError(f"{exc.filename}: {exc.strerror}" if exc.filename else str(exc))
    return ClnerfError(f"unexpected {type(exc).__name__}: {exc} "
                       "(rerun with --debug for the traceback)")


def is_out_of_memory(exc: Exception) -> bool:
    """Host memory, or an OpenCL allocation or resource failure."""
    import pyopencl as cl

    if isinstance(exc, MemoryError):
        return True
    return isinstance(exc, cl.Error) and exc.code in (
        cl.status_code.MEM_OBJECT_ALLOCATION_FAILURE, cl.status_code.OUT_OF_RESOURCES,
        cl.status_code.OUT_OF_HOST_MEMORY)


if __name__ == "__main__":
    sys.exit(main())

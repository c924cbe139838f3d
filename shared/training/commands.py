"""`v2i train`, `v2i evaluate`, `v2i average` and `v2i fit`: the offline work on a network."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from pydantic import ValidationError

from shared.checkpoint import CheckpointError, read_payload
from shared.data.format import DatasetError
from shared.io import fail, folder_problem, read_yaml_mapping, validation_message, write_json_atomic
from shared.metrics.score import flat_thresholds, format_table, thresholds_arg
from shared.model.config import PRECISION_NAMES
from shared.pipeline.config import PROFILE_NAMES, PipelineConfig
from shared.services import options
from shared.training.config import PRESETS, TrainConfig, load_run_config
from shared.training.fit import HEADS, FitConfig
from shared.training.resume import run_config_of


def whole_number(text: str, minimum: int) -> int:
    """``text`` as a whole number >= ``minimum``; ArgumentTypeError (argparse names the option
    in its one-line error) otherwise."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a whole number") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"{value}: expected {minimum} or more")
    return value


def count(text: str) -> int:
    """An argparse type: a whole number >= 0."""
    return whole_number(text, 0)


def frames_count(text: str) -> int:
    """An argparse type: a whole number >= 1."""
    return whole_number(text, 1)


def this_command() -> str:
    """The command line as typed, for a file's metadata to say how it was made."""
    return "v2i " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def run_folder_problem(out: Path, resume: bool, overwrite: bool) -> str | None:
    """Why ``v2i train`` should not start in ``out``: a --resume with nothing to resume, or a
    fresh run that would write over a run already there. None when it may start."""
    last = out / "last.pt"
    if resume:
        return None if last.is_file() else f"--resume: {last} does not exist (drop --resume to start a run)"
    there = [name for name in ("model.pt", "last.pt") if (out / name).exists()]
    if there and not overwrite:
        return (
            f"--out {out} already holds a run ({', '.join(there)}): --resume continues it, "
            "--overwrite starts it again"
        )
    return None


def cmd_train(args: argparse.Namespace) -> int:
    from shared.training.distributed import world_of_environment
    from shared.training.train import train  # torch-heavy; keep `v2i --help` fast

    overrides: dict = {"train": {}}
    for key in ("mode", "epochs", "batch_size", "micro_batch", "lr", "seed", "precision", "workers"):
        if getattr(args, key) is not None:
            overrides["train"][key] = getattr(args, key)
    try:  # the flags alone first, so that an error in one names the flag, not the preset or file
        TrainConfig(**overrides["train"])
    except ValidationError as exc:
        return fail(validation_message(exc, "v2i train", options(TrainConfig)))
    last = args.out / "last.pt"
    settings_given = args.preset is not None or args.config is not None or bool(overrides["train"])
    try:
        if args.resume and last.is_file() and not settings_given:  # the run's own settings
            from shared.training.config import RunConfig

            cfg = RunConfig(**run_config_of(read_payload(last)))
        else:
            cfg = load_run_config(args.preset or "tiny", args.config, overrides)
    except ValidationError as exc:
        what = args.config or "preset " + (args.preset or "tiny")
        return fail(validation_message(exc, f"model settings ({what})"))
    except (ValueError, OSError, CheckpointError) as exc:
        return fail(str(exc).replace("\n", " "))
    refused = run_folder_problem(args.out, args.resume, args.overwrite)
    if refused:
        return fail(refused)
    command = this_command()
    try:
        path = train(
            cfg,
            args.data,
            args.out,
            resume=args.resume,
            device=args.device,
            max_steps=args.max_steps,
            command=command,
            init=args.init,
        )
    except (DatasetError, CheckpointError, ValueError, FileNotFoundError) as exc:
        return fail(str(exc))
    if world_of_environment().main:  # under torchrun: once, by the process that wrote it
        print(f"wrote {path} (resumable state in {args.out / 'last.pt'})")
    return 0


def evaluation_outputs(out: Path) -> tuple[Path, Path | None]:
    """``v2i evaluate --out`` -> (the folder that gets predictions.json, gt.json, metrics.json and
    the pictures; the metrics file asked for, or None). ``--out m.json`` puts the rest into ``m/``
    beside it, so two runs written to one folder never overwrite each other's predictions."""
    if out.suffix == ".json":
        return out.with_suffix(""), out
    return out, None


def profile_arg(text: str) -> str | PipelineConfig:
    """--profile: a checkpoint's profile by name, or a PipelineConfig YAML file."""
    if text in PROFILE_NAMES or not text.endswith((".yaml", ".yml")):
        return text
    try:
        return PipelineConfig(**read_yaml_mapping(Path(text), "pipeline profile"))
    except ValidationError as exc:
        raise argparse.ArgumentTypeError(validation_message(exc, text)) from None
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def cmd_evaluate(args: argparse.Namespace) -> int:
    from shared.training.evaluate import run_evaluation

    out_dir, metrics_path = evaluation_outputs(args.out)
    if metrics_path is not None and metrics_path.is_dir():
        return fail(f"--out {args.out}: is a folder (a metrics .json path or a folder without .json)")
    unwritable = folder_problem(out_dir)
    if unwritable:  # before any forward pass: a run should not end on a folder it cannot write
        return fail(f"--out {args.out}: cannot write {out_dir} ({unwritable})")
    try:
        metrics = run_evaluation(
            args.checkpoint,
            args.data,
            args.mode,
            out_dir,
            split=args.split,
            thresholds=tuple(flat_thresholds(args.thresholds)),
            pictures=args.pictures,
            device=args.device,
            limit=args.limit,
            precision=args.precision,
            profile=args.profile,
        )
    except (DatasetError, CheckpointError, ValueError) as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"--out {args.out}: cannot write {out_dir} ({exc.strerror or exc})")
    if metrics_path is not None:
        write_json_atomic(metrics_path, metrics, indent=2)
    print(format_table(metrics))
    print(
        f"profile {metrics['profile']}; vehicle-side compute: {metrics['compute_fps']} frames/s; "
        f"outputs in {out_dir}"
    )
    return 0


def cmd_average(args: argparse.Namespace) -> int:
    from shared.training.average import average_checkpoints

    if args.out.resolve() in {p.resolve() for p in args.checkpoints}:
        return fail(f"--out {args.out} is one of the checkpoints being averaged: write the average elsewhere")
    command = this_command()
    try:
        path = average_checkpoints(args.checkpoints, args.out, command)
    except CheckpointError as exc:
        return fail(str(exc))
    print(f"wrote {path}: the weight average of {len(args.checkpoints)} checkpoints")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from shared.training.fit import fit_heads

    try:
        cfg = FitConfig(**(read_yaml_mapping(args.config, "fit settings") if args.config else {}))
    except ValidationError as exc:
        return fail(validation_message(exc, str(args.config)))
    except ValueError as exc:
        return fail(str(exc))
    if args.precision is not None:
        cfg = cfg.model_copy(update={"precision": args.precision})
    try:
        records = fit_heads(
            args.checkpoint,
            args.data,
            args.out,
            cfg,
            start=args.start,
            stop=args.stop,
            command=this_command(),
            device=args.device,
        )
    except (DatasetError, CheckpointError, ValueError) as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"--out {args.out}: cannot write ({exc.strerror or exc})")
    for head, record in records.items():
        shown = {k: v for k, v in record.items() if k not in ("data", "modes", "command")}
        print(f"{head}: {shown}")
    print(f"wrote {args.out}: {', '.join(records)} fitted; profiles {', '.join(cfg.profiles)}")
    return 0


def cmd_recipe(args: argparse.Namespace) -> int:
    from shared.training.recipe import load_recipe, run_recipe

    try:
        recipe = load_recipe(args.recipe)
    except ValidationError as exc:
        return fail(validation_message(exc, str(args.recipe)))
    except ValueError as exc:
        return fail(str(exc))
    out = args.out or Path("runs") / ("recipe-smoke" if args.smoke else "recipe") / args.recipe.stem
    problem = folder_problem(out)
    if problem:
        return fail(f"--out {out}: cannot write there ({problem})")
    try:
        run_recipe(recipe, out, smoke=args.smoke, command=this_command())
    except (DatasetError, CheckpointError, ValueError) as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"--out {out}: cannot write ({exc.strerror or exc})")
    return 0


def add_training_parsers(subparsers: argparse._SubParsersAction) -> None:
    tr = subparsers.add_parser("train", help="train the V2I-HD network on a dataset's train split")
    tr.add_argument("--data", type=Path, required=True, help="dataset folder")
    tr.add_argument("--out", type=Path, required=True, help="run folder (model.pt, last.pt)")
    tr.add_argument("--preset", choices=sorted(PRESETS), help="default tiny (with --resume: the run's own)")
    tr.add_argument("--config", type=Path, help="YAML overriding preset keys (nested)")
    tr.add_argument(
        "--mode", choices=["v", "vi", "vi-dropout"], help="vehicle-only, V&I, V&I with RSU drop/delay"
    )
    tr.add_argument("--epochs", type=int)
    tr.add_argument("--batch-size", type=int, help="the global batch: samples per step over all processes")
    tr.add_argument(
        "--micro-batch", type=int, help="samples per forward pass per process (gradients accumulate)"
    )
    tr.add_argument("--workers", type=int, help="data-loading processes per training process")
    tr.add_argument("--lr", type=float)
    tr.add_argument("--seed", type=int)
    tr.add_argument(
        "--precision", choices=PRECISION_NAMES, help="bf16: convolution stacks under bf16 autocast"
    )
    tr.add_argument("--max-steps", type=int, help="stop early (smoke runs)")
    tr.add_argument("--device", help="cpu, cuda, cuda:1 (default: CUDA when present)")
    again = tr.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from OUT/last.pt where it stopped")
    again.add_argument(
        "--overwrite", action="store_true", help="start again in an OUT that already holds a run"
    )
    tr.add_argument("--init", type=Path, help="start from this checkpoint's weights, with a fresh schedule")
    tr.set_defaults(func=cmd_train)

    ev = subparsers.add_parser(
        "evaluate", help="chamfer AP of a checkpoint on a dataset split, with pictures"
    )
    ev.add_argument("--checkpoint", type=Path, required=True)
    ev.add_argument("--data", type=Path, required=True)
    ev.add_argument(
        "--mode", choices=["v", "vi"], default="vi", help="vi (default): with the RSU; v: vehicle only"
    )
    ev.add_argument("--split", default="val")
    ev.add_argument(
        "--out",
        type=Path,
        default=Path("eval"),
        help="folder (default ./eval), or a metrics .json path (M.json: the predictions, GT and "
        "pictures go into M/)",
    )
    ev.add_argument(
        "--thresholds",
        type=thresholds_arg,
        nargs="+",
        help="chamfer thresholds in metres, space- or comma-separated (default: 0.2 0.5 1.0, the paper's)",
    )
    ev.add_argument("--pictures", type=count, default=4, help="BEV comparison PNGs to render (0: none)")
    ev.add_argument("--limit", type=frames_count, help="only the first N samples")
    ev.add_argument("--device")
    ev.add_argument("--precision", choices=PRECISION_NAMES, default="fp32", help="bf16: convolutions in bf16")
    ev.add_argument(
        "--profile",
        type=profile_arg,
        default="default",
        metavar="NAME|FILE",
        help="the stages after the network: the checkpoint's 'default' (fast) or 'full' profile, or a "
        "pipeline profile YAML (shared/pipeline/config.py PipelineConfig)",
    )
    ev.set_defaults(func=cmd_evaluate)

    av = subparsers.add_parser(
        "average", help="the weight average of fine-tunes of one checkpoint (a model soup)"
    )
    av.add_argument("checkpoints", type=Path, nargs="+", help="two or more checkpoints of one network")
    av.add_argument("--out", type=Path, required=True, help="the averaged checkpoint to write")
    av.set_defaults(func=cmd_average)

    ft = subparsers.add_parser(
        "fit",
        help="fit the heads after the network (rescorer, strip refiner, crossing refiner, placement "
        "scorer, in that order) on datasets it was not trained on",
    )
    ft.add_argument("--checkpoint", type=Path, required=True, help="a trained network")
    ft.add_argument(
        "--data", type=Path, nargs="+", required=True, help="datasets whose train split to fit on"
    )
    ft.add_argument("--out", type=Path, required=True, help="the checkpoint to write, with its heads")
    ft.add_argument(
        "--config",
        type=Path,
        help="fit settings and the profiles to ship (YAML, shared/training/fit.py FitConfig)",
    )
    ft.add_argument(
        "--from",
        dest="start",
        choices=HEADS,
        default=HEADS[0],
        help="fit this head and every one after it, keeping those before it (default: the first)",
    )
    ft.add_argument(
        "--to",
        dest="stop",
        choices=HEADS,
        default=HEADS[-1],
        help="the last head to fit; the heads after it stay unfitted (default: the last)",
    )
    ft.add_argument(
        "--precision", choices=PRECISION_NAMES, help="the network's forward passes (default fp32)"
    )
    ft.add_argument("--device")
    ft.set_defaults(func=cmd_fit)

    rc = subparsers.add_parser(
        "recipe",
        help="rebuild the shipped checkpoints from nothing: datasets, training, average, heads (resumable)",
    )
    rc.add_argument("recipe", type=Path, help="recipes/NAME.yaml")
    rc.add_argument("--out", type=Path, help="datasets and runs (default runs/recipe/NAME)")
    rc.add_argument(
        "--smoke",
        action="store_true",
        help="the same steps on small datasets at a few steps each, shipped into --out (a check, minutes)",
    )
    rc.set_defaults(func=cmd_recipe)

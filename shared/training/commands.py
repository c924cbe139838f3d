"""`v2i train`, `v2i evaluate`, `v2i average`, `v2i rescore`, `v2i refine` and the fits after it."""

from __future__ import annotations

import argparse
import math
import shlex
import sys
from collections.abc import Callable
from pathlib import Path

from pydantic import ValidationError

from shared.data.format import DatasetError
from shared.io import folder_problem, validation_message, write_json_atomic
from shared.map_elements import CLASSES, MapClass
from shared.metrics.score import flat_thresholds, format_table, thresholds_arg
from shared.model.config import PRECISION_NAMES, PRESETS, TrainConfig, load_model_config
from shared.services import MEMORY_OPTIONS, add_memory_options, memory_from, options
from shared.training.checkpoint import CheckpointError, config_of, read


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


def power(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"{text}: expected a number >= 0")
    return value


def fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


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
    from shared.training.train import train  # torch-heavy; keep `v2i --help` fast

    overrides: dict = {"train": {}}
    for key in ("mode", "epochs", "batch_size", "lr", "seed", "precision"):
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
            cfg = config_of(last, read(last))
        else:
            cfg = load_model_config(args.preset or "tiny", args.config, overrides)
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
    print(f"wrote {path} (resumable state in {args.out / 'last.pt'})")
    return 0


def evaluation_outputs(out: Path) -> tuple[Path, Path | None]:
    """``v2i evaluate --out`` -> (the folder that gets predictions.json, gt.json, metrics.json and
    the pictures; the metrics file asked for, or None). ``--out m.json`` puts the rest into ``m/``
    beside it, so two runs written to one folder never overwrite each other's predictions."""
    if out.suffix == ".json":
        return out.with_suffix(""), out
    return out, None


def cmd_evaluate(args: argparse.Namespace) -> int:
    from shared.training.evaluate import run_evaluation

    out_dir, metrics_path = evaluation_outputs(args.out)
    if metrics_path is not None and metrics_path.is_dir():
        return fail(f"--out {args.out}: is a folder (a metrics .json path or a folder without .json)")
    unwritable = folder_problem(out_dir)
    if unwritable:  # before any forward pass: a run should not end on a folder it cannot write
        return fail(f"--out {args.out}: cannot write {out_dir} ({unwritable})")
    try:
        memory = memory_from(args)
    except ValidationError as exc:
        return fail(validation_message(exc, "v2i evaluate", MEMORY_OPTIONS))
    except ValueError as exc:
        return fail(f"v2i evaluate: {exc}")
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
            seg_rescore=args.seg_rescore,
            memory=memory,
            rsu_average=args.rsu_average,
            refine=args.refine,
            refine_top_k=args.refine_top_k,
            placement=placement_options(args),
        )
    except (DatasetError, CheckpointError, ValueError) as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"--out {args.out}: cannot write {out_dir} ({exc.strerror or exc})")
    if metrics_path is not None:
        write_json_atomic(metrics_path, metrics, indent=2)
    print(format_table(metrics))
    if memory is not None:
        print(
            f"with the map memory (decay {memory.decay}, merge {memory.merge_m} m, confirm "
            f"{memory.confirm}, fuse {memory.fuse}): "
            "the drive's earlier predictions included"
        )
    if args.rsu_average > 1 and args.mode == "vi":
        print(f"each RSU message the mean of the RSU's last {args.rsu_average} of the drive")
    print(f"vehicle-side compute: {metrics['compute_fps']} frames/s; outputs in {out_dir}")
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


def fit_part(fit: Callable[..., dict], args: argparse.Namespace, **settings: object) -> dict | int:
    """``rescore_checkpoint`` or ``refine_checkpoint`` with the options ``add_fitting_arguments``
    gave and the part's own ``settings`` -> what the fit recorded, or the exit code of its one-line
    error."""
    try:
        return fit(
            args.checkpoint,
            args.data,
            args.out,
            this_command(),
            steps=args.steps,
            stride=args.every,
            precision=args.precision,
            device=args.device,
            **settings,
        )
    except (DatasetError, CheckpointError, ValueError) as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"--out {args.out}: cannot write ({exc.strerror or exc})")


def cmd_rescore(args: argparse.Namespace) -> int:
    from shared.training.rescore import rescore_checkpoint

    fitted = fit_part(rescore_checkpoint, args, hidden=args.hidden, network_features=args.network_features)
    if isinstance(fitted, int):
        return fitted
    print(
        f"wrote {args.out}: rescorer fitted on {fitted['pairs']} pairs ({', '.join(fitted['modes'])}), "
        f"BCE {fitted['bce']}, true-positive rates {fitted['positive_rate']}"
    )
    return 0


def cmd_refine(args: argparse.Namespace) -> int:
    from shared.model.config import RefinerConfig
    from shared.training.refine import refine_checkpoint

    try:
        settings = RefinerConfig(
            width=args.width,
            points=args.points,
            reach_m=args.reach,
            step_m=args.step,
            top_k=args.top_k,
            rsu_tile_m=args.rsu_tile,
        )
    except ValidationError as exc:
        return fail(validation_message(exc, "v2i refine", REFINER_OPTIONS))
    fitted = fit_part(refine_checkpoint, args, settings=settings)
    if isinstance(fitted, int):
        return fitted
    error = fitted["offset_error_m"]
    print(
        f"wrote {args.out}: refiner fitted on {fitted['elements']} elements ({', '.join(fitted['modes'])}), "
        f"mean offset to the GT {error['before']} m -> {error['after']} m"
    )
    return 0


def cmd_refine_crossings(args: argparse.Namespace) -> int:
    from shared.model.config import CrossingsConfig
    from shared.training.refine_crossings import refine_crossings_checkpoint

    try:
        settings = CrossingsConfig(width=args.width, points=args.points, reach_m=args.reach, step_m=args.step)
    except ValidationError as exc:
        return fail(validation_message(exc, "v2i refine-crossings", REFINER_OPTIONS))
    fitted = fit_part(refine_crossings_checkpoint, args, settings=settings)
    if isinstance(fitted, int):
        return fitted
    error = fitted["offset_error_m"]
    print(
        f"wrote {args.out}: crossing refiner fitted on {fitted['edges']} edges ({fitted['points']} points; "
        f"{', '.join(fitted['modes'])}), mean offset to the GT edge {error['before']} m -> {error['after']} m"
    )
    return 0


def cmd_rescore_placed(args: argparse.Namespace) -> int:
    from shared.training.placement_scores import rescore_placed_checkpoint

    fitted = fit_part(rescore_placed_checkpoint, args, top_k=args.top_k, **placement_options(args))
    if isinstance(fitted, int):
        return fitted
    placed = f"the best {fitted['top_k']}" if fitted["top_k"] else "all"
    print(
        f"wrote {args.out}: placement scorer fitted on {fitted['elements']} elements "
        f"({', '.join(fitted['modes'])}; the refiners place {placed} of each frame's, in "
        f"{fitted['passes']} / {fitted['crossing_passes']} passes, unsure points of "
        f"{', '.join(fitted['fill_unsure']) or 'no class'} following their neighbours), "
        f"BCE {fitted['bce']}, mean grade {fitted['mean_grade']}"
    )
    return 0


# the refiner settings' fields as v2i refine names them on the command line
REFINER_OPTIONS = {
    "width": "--width",
    "points": "--points",
    "reach_m": "--reach",
    "step_m": "--step",
    "top_k": "--top-k",
    "rsu_tile_m": "--rsu-tile",
}


def add_fitting_arguments(p: argparse.ArgumentParser, part: str, steps: int, unit: str) -> None:
    """The options ``v2i rescore`` and ``v2i refine`` share: the network, what to fit its
    ``part`` on and where to write it, and how long (``steps`` of ``unit``) and how to run."""
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--data", type=Path, nargs="+", required=True, help="datasets whose train split to fit on")
    p.add_argument("--out", type=Path, required=True, help=f"the checkpoint to write, with the {part}")
    p.add_argument("--steps", type=int, default=steps, help=f"optimizer steps of {unit}")
    p.add_argument("--every", type=int, default=2, help="use every N-th train sample")
    p.add_argument("--precision", choices=PRECISION_NAMES, default="bf16")
    p.add_argument("--device")


def add_refine_parser(subparsers: argparse._SubParsersAction) -> None:
    rf = subparsers.add_parser(
        "refine", help="fit a trained network's ground-strip refiner on datasets it was not trained on"
    )
    add_fitting_arguments(rf, "refiner", steps=2000, unit="128 elements")
    rf.add_argument("--width", type=int, default=24, help="channels of the refiner's CNN")
    rf.add_argument("--points", type=int, default=20, help="points along each element that it moves")
    rf.add_argument(
        "--reach", type=float, default=1.6, help="metres each strip looks along the normal, each way"
    )
    rf.add_argument("--step", type=float, default=0.1, help="metres between the strip's samples")
    rf.add_argument(
        "--top-k",
        type=int,
        default=10,
        help="in service, refine each frame's best this many elements (0: all)",
    )
    rf.add_argument(
        "--rsu-tile",
        type=float,
        default=0.0,
        metavar="M",
        help="also read the RSU's ground tile, of M-metre cells, where the link brings one (0: the front "
        "image only)",
    )
    rf.set_defaults(func=cmd_refine)

    rc = subparsers.add_parser(
        "refine-crossings",
        help="fit a trained network's crossing refiner (rectangles from the images) on datasets it was "
        "not trained on",
    )
    add_fitting_arguments(rc, "crossing refiner", steps=2000, unit="128 edges")
    rc.add_argument("--width", type=int, default=24, help="channels of the crossing refiner's CNN")
    rc.add_argument("--points", type=int, default=16, help="points along each edge where the images are read")
    rc.add_argument("--reach", type=float, default=3.0, help="metres each edge may move, each way")
    rc.add_argument("--step", type=float, default=0.1, help="metres between the strip's samples")
    rc.set_defaults(func=cmd_refine_crossings)

    rp = subparsers.add_parser(
        "rescore-placed",
        help="fit a refined network's scores after placement (from how sure its refiners were) on "
        "datasets it was not trained on",
    )
    add_fitting_arguments(rp, "placement scorer", steps=200, unit="L-BFGS (at most, per class)")
    rp.add_argument(
        "--top-k",
        type=count,
        help="the refiners place each frame's best this many elements, in the fit and in service "
        "(0: all; default: the checkpoint's refiner.top_k)",
    )
    add_placement_options(rp, "in the fit and in service")
    rp.set_defaults(func=cmd_rescore_placed)


def placement_options(args: argparse.Namespace) -> dict:
    """The options of ``add_placement_options`` as ``V2IHD.set_placement`` takes them."""
    fill = None if args.fill_unsure is None else [MapClass(c) for c in args.fill_unsure]
    return {"passes": args.passes, "crossing_passes": args.crossing_passes, "fill_unsure": fill}


def add_placement_options(parser: argparse.ArgumentParser, where: str) -> None:
    """--passes, --crossing-passes and --fill-unsure: how the fitted refiners place elements."""
    parser.add_argument(
        "--passes",
        type=frames_count,
        metavar="N",
        help=f"the strip refiner reads its strips N times, each around where it last put the points, {where} "
        "(default: the checkpoint's refiner.passes)",
    )
    parser.add_argument(
        "--crossing-passes",
        type=frames_count,
        metavar="N",
        help=f"the crossing refiner reads the edges N times, each around its last rectangle, {where} "
        "(default: the checkpoint's crossings.passes)",
    )
    parser.add_argument(
        "--fill-unsure",
        nargs="*",
        choices=[c.value for c in CLASSES],
        metavar="CLASS",
        help=f"the points of these classes that the strip refiner is not sure of follow its sure points "
        f"next to them, {where} (none given: no class; default: the checkpoint's refiner.fill_unsure)",
    )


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
    tr.add_argument("--batch-size", type=int)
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
        "--seg-rescore",
        type=power,
        metavar="POWER",
        help="score by the class probability times the BEV line evidence to this power (0: the class "
        "probability alone; default: as the checkpoint scores, by its fitted rescorer if it has one, "
        "else with its decoder.seg_rescore)",
    )
    ev.add_argument(
        "--refine",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="place the elements with the checkpoint's fitted refiner if it has one (default; "
        "--no-refine: as the decoder placed them)",
    )
    ev.add_argument(
        "--refine-top-k",
        type=count,
        metavar="K",
        help="refine each frame's best K elements (0: all; default: the checkpoint's refiner.top_k)",
    )
    add_placement_options(ev, "in this evaluation")
    add_memory_options(ev)
    ev.add_argument(
        "--rsu-average",
        type=frames_count,
        default=1,
        metavar="K",
        help="the RSU sends the mean of its last K messages (shared/rsu_average.py; as v2i rsu "
        "--average-frames; default 1: each frame's own, as the paper)",
    )
    ev.set_defaults(func=cmd_evaluate)

    av = subparsers.add_parser(
        "average", help="the weight average of fine-tunes of one checkpoint (a model soup)"
    )
    av.add_argument("checkpoints", type=Path, nargs="+", help="two or more checkpoints of one network")
    av.add_argument("--out", type=Path, required=True, help="the averaged checkpoint to write")
    av.set_defaults(func=cmd_average)

    rs = subparsers.add_parser(
        "rescore", help="fit a trained network's pair scores on datasets it was not trained on"
    )
    add_fitting_arguments(rs, "rescorer", steps=3000, unit="8192 pairs")
    rs.add_argument("--hidden", type=int, default=64, help="width of the rescorer's two hidden layers")
    rs.add_argument(
        "--network-features",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also read the last decoder layer's instance feature and the fused BEV along each "
        "element (default; --no-network-features: the 28 cues alone, as stage 15 fitted)",
    )
    rs.set_defaults(func=cmd_rescore)
    add_refine_parser(subparsers)

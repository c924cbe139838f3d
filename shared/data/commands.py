"""`v2i dataset ...`: generate, show, validate (and import-dair, from the DAIR-V2X reader)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
from pydantic import ValidationError

from shared.data.dair_v2x import add_import_parser
from shared.data.format import DatasetError
from shared.data.loader import V2IDataset, validate_dataset
from shared.data.synthetic.config import PRESETS, load_config
from shared.data.synthetic.generate import generate
from shared.data.viz import sample_figure
from shared.io import fail, folder_problem, validation_message

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

# generator settings a command-line option may override (--seed, --intersections, ...)
SIZE_OPTIONS = ("seed", "intersections", "val_intersections", "train_samples", "val_samples")


def cmd_generate(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.preset, args.config, **{k: getattr(args, k) for k in SIZE_OPTIONS})
    except ValidationError as exc:
        flags = {k: f"--{k.replace('_', '-')}" for k in SIZE_OPTIONS if getattr(args, k) is not None}
        what = f"generator settings ({args.config})" if args.config else "v2i dataset generate"
        return fail(validation_message(exc, what, flags))
    except (ValueError, OSError) as exc:
        return fail(str(exc).replace("\n", " "))
    start = time.perf_counter()
    try:
        index = generate(
            config, args.out, workers=args.workers, overwrite=args.overwrite, progress=not args.quiet
        )
    except FileExistsError as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"{args.out}: cannot write the dataset there ({exc.strerror or exc})")
    seconds = time.perf_counter() - start
    n_train = sum(s.split == "train" for s in index.samples)
    print(
        f"wrote {len(index.samples)} samples ({n_train} train / {len(index.samples) - n_train} val, "
        f"{len(index.intersections)} intersections) to {args.out} in {seconds:.1f} s"
    )
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    if args.out.suffix.lower() not in IMAGE_SUFFIXES:
        return fail(f"--out {args.out}: expected an image path ({' / '.join(IMAGE_SUFFIXES)})")
    try:
        ds = V2IDataset(args.dir, split=args.split)
        if not 0 <= args.index < len(ds):
            return fail(f"--index {args.index} out of range: the dataset has {len(ds)} samples")
        sample = ds[args.index]
        figure = sample_figure(
            sample, ds.load_image(sample.front), [ds.load_image(r.view) for r in sample.roadside]
        )
    except DatasetError as exc:
        return fail(str(exc))
    problem = folder_problem(args.out.parent)
    if problem:
        return fail(f"--out {args.out}: cannot write the image ({problem})")
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        written = cv2.imwrite(str(args.out), figure)
    except (OSError, cv2.error) as exc:
        return fail(f"--out {args.out}: cannot write the image ({getattr(exc, 'strerror', None) or exc})")
    if not written:
        return fail(f"--out {args.out}: cannot write the image")
    print(
        f"wrote {args.out} ({sample.token}: {len(sample.gt)} GT elements, "
        f"{len(sample.roadside)} roadside camera{'s' if len(sample.roadside) != 1 else ''})"
    )
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    problems = validate_dataset(args.dir, check_images=not args.skip_images)
    for line in problems:
        print(line)
    if problems:
        print(f"{len(problems)} problem(s) found in {args.dir}", file=sys.stderr)
        return 1
    print(f"{args.dir}: OK ({len(V2IDataset(args.dir))} samples)")
    return 0


def add_dataset_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("dataset", help="make, inspect and check datasets")
    sub = parser.add_subparsers(dest="dataset_command", required=True)

    gen = sub.add_parser("generate", help="procedural V2I intersections rendered from car and pole")
    gen.add_argument("out", type=Path, help="output folder")
    gen.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="size preset (default: tiny)")
    gen.add_argument("--config", type=Path, help="YAML file overriding preset keys")
    gen.add_argument("--seed", type=int)
    gen.add_argument("--intersections", type=int)
    gen.add_argument("--val-intersections", type=int)
    gen.add_argument("--train-samples", type=int)
    gen.add_argument("--val-samples", type=int)
    gen.add_argument("--workers", type=int, help="processes (default: all cores)")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing dataset in OUT")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(func=cmd_generate)

    show = sub.add_parser("show", help="camera images with the GT projected, and the BEV GT, side by side")
    show.add_argument("dir", type=Path)
    show.add_argument("--index", type=int, default=0, help="sample number (within --split if given)")
    show.add_argument("--split", choices=["train", "val"])
    show.add_argument("--out", type=Path, default=Path("sample.png"))
    show.set_defaults(func=cmd_show)

    val = sub.add_parser("validate", help="check every file of a dataset; one line per problem")
    val.add_argument("dir", type=Path)
    val.add_argument("--skip-images", action="store_true", help="check JSON and calibration only")
    val.set_defaults(func=cmd_validate)

    add_import_parser(sub)

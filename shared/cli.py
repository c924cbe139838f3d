"""The `v2i` command: one entry point, a subcommand per job."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from shared.data.commands import add_dataset_parser, cmd_generate, cmd_show
from shared.metrics.score import add_score_parser
from shared.training.commands import add_training_parsers


def cmd_demo(args: argparse.Namespace) -> int:
    """Until the streaming system lands: a small fresh dataset and pictures of a few samples."""
    data = args.out / "data"
    gen = argparse.Namespace(
        out=data,
        preset="demo",
        config=None,
        seed=args.seed,
        intersections=None,
        val_intersections=None,
        train_samples=None,
        val_samples=None,
        workers=None,
        overwrite=True,
        quiet=False,
    )
    if cmd_generate(gen):
        return 2
    for split, index in (("train", 0), ("train", 13), ("val", 3)):
        show = argparse.Namespace(
            dir=data, index=index, split=split, out=args.out / f"{split}_{index:03d}.png"
        )
        if cmd_show(show):
            return 2
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="v2i", description="V2I-HD: vision-centric HD mapping with roadside infrastructure"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    add_dataset_parser(sub)
    add_score_parser(sub)
    add_training_parsers(sub)
    demo = sub.add_parser("demo", help="the end-to-end demo (make demo)")
    demo.add_argument("--out", type=Path, default=Path("demo_out"))
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())

"""The `v2i` command: one entry point, a subcommand per job."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from shared.data.commands import add_dataset_parser
from shared.export.commands import add_export_parser
from shared.io import validation_message
from shared.metrics.score import add_score_parser
from shared.pipeline.config import PROFILE_NAMES
from shared.services import add_service_parsers
from shared.training.commands import add_training_parsers
from shared.wire.commands import add_keys_parser

SHIPPED_VI = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-vi.pt"  # in the source tree


def cmd_launch(args: argparse.Namespace) -> int:
    from shared.launch import format_summary, launch, load_scenario

    try:
        scenario = load_scenario(
            args.scenario, port=args.port, data=args.data, checkpoint=args.checkpoint, profile=args.profile
        )
    except ValidationError as exc:
        print(f"error: {validation_message(exc, str(args.scenario))}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    try:
        summary = launch(scenario, args.out or Path("runs") / "launch" / scenario.name)
    except RuntimeError as exc:  # the router never listened
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    return 0 if all(c == 0 for c in summary["exit_codes"]) else 1


def cmd_demo(args: argparse.Namespace) -> int:
    from shared.demo import run_demo

    return run_demo(args.out, args.checkpoint, args.seed, args.port)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="v2i", description="V2I-HD: vision-centric HD mapping with roadside infrastructure"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    add_dataset_parser(sub)
    add_score_parser(sub)
    add_training_parsers(sub)
    add_service_parsers(sub)
    add_keys_parser(sub)
    add_export_parser(sub)
    launch = sub.add_parser("launch", help="run a scenario: router, RSUs and vehicles as separate processes")
    launch.add_argument("scenario", type=Path, help="deploy/scenarios/NAME.yaml")
    launch.add_argument("--out", type=Path, help="default runs/launch/<name>")
    launch.add_argument("--port", type=int, help="router port on 127.0.0.1 (overrides the scenario)")
    launch.add_argument("--data", type=Path, help="dataset (overrides the scenario)")
    launch.add_argument("--checkpoint", type=Path, help="checkpoint (overrides the scenario)")
    launch.add_argument(
        "--profile",
        choices=PROFILE_NAMES,
        help="the vehicles' stages after the network (overrides the scenario)",
    )
    launch.set_defaults(func=cmd_launch)

    demo = sub.add_parser("demo", help="the end-to-end demo (make demo): fresh data, one RSU, V&I vs V-only")
    demo.add_argument("--out", type=Path, default=Path("demo_out"))
    demo.add_argument(
        "--checkpoint", type=Path, default=SHIPPED_VI, help="default: the shipped tiny-vi.pt, from any folder"
    )
    demo.add_argument("--seed", type=int, default=101, help="dataset seed (intersections unseen in training)")
    demo.add_argument("--port", type=int, default=7447)
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())

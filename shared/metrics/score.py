"""File-level chamfer-AP scoring: ``v2i score PRED.json GT.json [--thresholds ...] [--ring-sampling
{maptr,distinct}] [--out metrics.json]``.

Both files hold ``{"frames": [{"token": str, "vectors": [{"cls": str, "pts": [[x, y], ...],
"score": float}]}]}``; GT vectors carry no ``score`` (one there is ignored). Files are validated
with pydantic; any problem raises ``ScoreError`` whose one-line message names the file.
AP values in the metrics are percentages (0-100), as papers report them. Rings (ped_crossing)
are resampled as ``--ring-sampling`` says (default "maptr", MapTR's; see ``chamfer_ap``) and the
metrics record the choice under "ring_sampling".
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, ValidationError, field_validator

from shared.io import first_error, one_line, read_text, write_json_atomic
from shared.map_elements import CLASSES, MapElement
from shared.metrics.bootstrap import DRIVE, bootstrap
from shared.metrics.chamfer_ap import (
    DEFAULT_THRESHOLDS,
    RING_SAMPLING,
    RING_SAMPLINGS,
    FrameMatches,
    FrameVectors,
    RingSampling,
    match_frames,
    summarize,
)

Kind = Literal["prediction", "gt"]
Point = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]
_ALLOWED = [c.value for c in CLASSES]


class ScoreError(Exception):
    """A score input is missing, unreadable or invalid; the one-line message names the file."""


class _Model(BaseModel):
    model_config = ConfigDict(strict=True, extra="ignore")


class GTVector(_Model):
    cls: str
    pts: list[Point]

    @field_validator("cls")
    @classmethod
    def _known_class(cls, value: str) -> str:
        if value not in _ALLOWED:
            raise ValueError(f"unknown class {value!r} (allowed: {', '.join(_ALLOWED)})")
        return value

    @field_validator("pts")
    @classmethod
    def _enough_points(cls, value: list[list[float]]) -> list[list[float]]:
        if len(value) < 2:
            raise ValueError(f"pts needs at least 2 points, got {len(value)}")
        return value


class PredVector(GTVector):
    score: FiniteFloat


class GTFrame(_Model):
    token: Annotated[str, Field(min_length=1)]
    vectors: list[GTVector]


class PredFrame(_Model):
    token: Annotated[str, Field(min_length=1)]
    vectors: list[PredVector]


class GTFile(_Model):
    frames: list[GTFrame]


class PredFile(_Model):
    frames: list[PredFrame]


# Decimals a vector file keeps: 3 for points (1 mm) moved an mAP by 0.06 against the unrounded
# predictions (a chamfer distance or a best GT that flips at a threshold); 4 and 6 reproduce it.
POINT_DECIMALS, SCORE_DECIMALS = 4, 6


def vector_json(element: MapElement, score: float | None = None) -> dict:
    """One element as the files hold it: {"cls", "pts"[, "score"]} (ego frame, metres)."""
    # ground-plane [x, y] only, as the score format holds them (a 3-D GT element keeps its z elsewhere)
    out: dict = {"cls": element.cls.value, "pts": np.round(element.points[:, :2], POINT_DECIMALS).tolist()}
    if score is not None:
        out["score"] = round(float(score), SCORE_DECIMALS)
    return out


def _where(loc: tuple[int | str, ...]) -> str:
    """("frames", 0, "vectors", 2, "pts") -> "frames[0].vectors[2].pts"."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "<root>"


def _validation_message(exc: ValidationError, kind: Kind) -> str:
    _, first, err = first_error(exc)
    loc = tuple(err["loc"])
    if err["type"] == "missing" and loc and loc[-1] == "score" and kind == "prediction":
        msg = "missing 'score' (every prediction needs a confidence)"
    elif err["type"] == "missing":
        msg = f"missing required field {str(loc[-1])!r}" if loc else "missing required field"
    else:
        msg = first
    count = len(exc.errors())
    more = f" (+{count - 1} more errors)" if count > 1 else ""
    return f"{_where(loc)}: {msg}{more}"


def _read_json(path: Path) -> object:
    text = read_text(path, ScoreError)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScoreError(
            f"{path}: corrupt JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
        ) from None
    except (ValueError, RecursionError) as exc:  # an integer of thousands of digits, deep nesting
        raise ScoreError(f"{path}: unreadable JSON ({type(exc).__name__}: {one_line(exc, 80)})") from None


def load_frames(path: str | Path, kind: Kind) -> list[FrameVectors]:
    """Read and validate a predictions (``kind="prediction"``) or GT file -> frames in file order.

    Prediction frames carry (E,) confidences; GT frames have ``scores=None``. Raises ScoreError.
    """
    path = Path(path)
    raw = _read_json(path)
    schema: type[PredFile] | type[GTFile] = PredFile if kind == "prediction" else GTFile
    try:
        parsed = schema.model_validate(raw)
    except ValidationError as exc:
        raise ScoreError(f"{path}: {_validation_message(exc, kind)}") from None
    frames: list[FrameVectors] = []
    seen: dict[str, int] = {}
    for i, frame in enumerate(parsed.frames):
        if frame.token in seen:
            raise ScoreError(
                f"{path}: duplicated token {frame.token!r} (frames[{seen[frame.token]}] and frames[{i}])"
            )
        seen[frame.token] = i
        elements = [MapElement(v.cls, np.asarray(v.pts, dtype=np.float64)) for v in frame.vectors]
        scores = None
        if kind == "prediction":
            scores = np.array([v.score for v in frame.vectors if isinstance(v, PredVector)], dtype=np.float64)
        frames.append(FrameVectors(frame.token, elements, scores))
    return frames


def score_files(
    pred_path: str | Path,
    gt_path: str | Path,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    baseline_path: str | Path | None = None,
    resamples: int = 0,
    group: str = DRIVE,
    seed: int = 0,
    ring_sampling: RingSampling = RING_SAMPLING,
) -> dict:
    """Score a predictions file against a GT file -> metrics dict (see ``chamfer_ap.evaluate``).

    Keys: "mAP", "mAP_per_threshold", "thresholds", "classes" (per class "AP", "per_threshold",
    "num_gt", "num_pred", "no_gt"), "classes_without_gt", "frames" (number of GT frames),
    "ring_sampling" (how rings were resampled: "maptr", the default, or "distinct").
    baseline_path: a second predictions file on the same GT; adds "baseline" (its "mAP", class
    "AP"s and the "difference" of the two mAPs). resamples > 0: adds "bootstrap" (intervals over
    resampled groups of frames, ``shared.metrics.bootstrap``; paired with the baseline).
    """
    thresholds = [float(t) for t in thresholds]
    if not thresholds or any(not np.isfinite(t) or t <= 0 for t in thresholds):
        raise ScoreError(f"thresholds must be positive numbers of metres, got {thresholds}")
    if ring_sampling not in RING_SAMPLINGS:
        raise ScoreError(f"--ring-sampling: {ring_sampling!r} is not one of {', '.join(RING_SAMPLINGS)}")
    if resamples < 0:
        raise ScoreError(f"--bootstrap: resamples must be >= 0, got {resamples}")
    try:
        re.compile(group)
    except re.error as exc:
        raise ScoreError(f"--group: {group!r} is not a regular expression ({exc})") from None
    gt = load_frames(gt_path, "gt")
    if resamples and group != DRIVE and gt and not any(re.search(group, f.token) for f in gt):
        # a pattern asked for that groups nothing: every frame would be a group of its own, the
        # intervals too narrow, and nothing said (tokens without drives, as DAIR-V2X's, get the
        # default's one group per frame, which the bootstrap record names)
        raise ScoreError(f"--group: {group!r} matches no frame token of {gt_path} (e.g. {gt[0].token!r})")
    matches = _matched(pred_path, gt, gt_path, thresholds, ring_sampling)
    metrics = summarize(matches, thresholds)
    metrics["ring_sampling"] = ring_sampling
    base = None
    if baseline_path is not None:
        base = _matched(baseline_path, gt, gt_path, thresholds, ring_sampling)
        other = summarize(base, thresholds)
        metrics["baseline"] = {
            "file": str(baseline_path),
            "mAP": other["mAP"],
            "classes": {name: {"AP": c["AP"]} for name, c in other["classes"].items()},
            "difference": metrics["mAP"] - other["mAP"],
        }
    if resamples:
        metrics["bootstrap"] = bootstrap(matches, len(thresholds), resamples, seed, group, base)
    return metrics


def _matched(
    pred_path: str | Path,
    gt: list[FrameVectors],
    gt_path: str | Path,
    thresholds: list[float],
    ring_sampling: RingSampling = RING_SAMPLING,
) -> list[FrameMatches]:
    """Read a predictions file, check its tokens against the GT, match it at every threshold."""
    preds = load_frames(pred_path, "prediction")
    gt_tokens = {f.token for f in gt}
    for i, frame in enumerate(preds):
        if frame.token not in gt_tokens:
            raise ScoreError(
                f"{pred_path}: prediction token {frame.token!r} (frames[{i}]) is not in GT file {gt_path}"
            )
    return match_frames(preds, gt, thresholds, ring_sampling=ring_sampling)


def format_table(metrics: dict) -> str:
    """Readable terminal table: rows classes (GT/pred counts, AP@threshold, AP), last row mAP."""
    keys = list(next(iter(metrics["classes"].values()))["per_threshold"]) if metrics["classes"] else []
    head = f"{'class':<14}{'GT':>6}{'pred':>7}" + "".join(f"{'AP@' + k:>9}" for k in keys) + f"{'AP':>9}"
    lines = [head, "-" * len(head)]
    for name, c in metrics["classes"].items():
        label = name + ("*" if c.get("no_gt") else "")
        cells = "".join(f"{c['per_threshold'][k]:>9.2f}" for k in keys)
        lines.append(f"{label:<14}{c['num_gt']:>6d}{c['num_pred']:>7d}{cells}{c['AP']:>9.2f}")
    lines.append("-" * len(head))
    per_t = metrics.get("mAP_per_threshold", {})
    cells = "".join(f"{per_t[k]:>9.2f}" if k in per_t else f"{'':>9}" for k in keys)
    lines.append(f"{'mAP':<14}{'':>6}{'':>7}{cells}{metrics['mAP']:>9.2f}")
    rings = f"; rings sampled {metrics['ring_sampling']!r}" if "ring_sampling" in metrics else ""
    lines.append(f"{metrics['frames']} frames; chamfer thresholds in metres; AP in percent{rings}")
    if any(c.get("no_gt") for c in metrics["classes"].values()):
        lines.append("* no GT of this class in any frame: AP counted as 0")
    return "\n".join(lines + comparison_lines(metrics))


def comparison_lines(metrics: dict) -> list[str]:
    """The bootstrap interval and the baseline comparison under the table, when scored."""
    boot, base, lines = metrics.get("bootstrap"), metrics.get("baseline"), []
    if boot:
        lo, hi = boot["mAP_ci95"]
        lines.append(
            f"mAP {metrics['mAP']:.2f}, 95% interval {lo:.2f} - {hi:.2f} "
            f"({boot['resamples']} resamples of {boot['groups']} groups of frames, {boot['group_pattern']})"
        )
    if base:
        line = f"baseline {base['file']}: mAP {base['mAP']:.2f}; difference {base['difference']:+.2f}"
        if boot:
            lo, hi = boot["difference_ci95"]
            share = boot["difference_at_or_below_zero"]
            line += f", 95% interval {lo:+.2f} to {hi:+.2f} (at or below 0 in {share:.1%} of resamples)"
        lines.append(line)
    return lines


def write_metrics(metrics: dict, path: str | Path) -> None:
    """Write metrics as JSON atomically (temporary file in the same folder + os.replace)."""
    try:
        write_json_atomic(Path(path), metrics, indent=2)
    except OSError as exc:
        raise ScoreError(f"{path}: cannot write metrics ({exc.strerror or exc})") from None


def thresholds_arg(text: str) -> list[float]:
    """argparse type: "0.5" or "0.5,1.0,1.5" -> [0.5, ...], every value positive."""
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number list: {text!r}") from None
    if not values or any(not np.isfinite(v) or v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"thresholds must be positive metres: {text!r}")
    return values


def flat_thresholds(groups: list[list[float]] | None) -> list[float]:
    """``--thresholds`` as ``thresholds_arg`` read it (one list per word) -> one list; the default
    (the paper's 0.2 / 0.5 / 1.0 m) when it was not given."""
    return [t for group in groups for t in group] if groups else list(DEFAULT_THRESHOLDS)


def run_score(args: argparse.Namespace) -> int:
    """The ``score`` subcommand: print the table, write --out; on ScoreError exit with code 2."""
    thresholds = flat_thresholds(args.thresholds)
    try:
        metrics = score_files(
            args.pred,
            args.gt,
            thresholds,
            args.baseline,
            args.bootstrap,
            args.group,
            args.seed,
            args.ring_sampling,
        )
        print(format_table(metrics))
        if args.out is not None:
            write_metrics(metrics, args.out)
    except ScoreError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return 0


def add_score_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``score PRED GT [--thresholds ...] [--ring-sampling {maptr,distinct}] [--out FILE]
    [--baseline B] [--bootstrap N]`` to an argparse subparsers object."""
    parser = subparsers.add_parser(
        "score",
        help="chamfer-distance AP of predicted vector maps against GT (MapTR protocol)",
        description="Chamfer-distance AP (MapTR protocol) of PRED against GT; AP in percent.",
    )
    parser.add_argument("pred", type=Path, help="predictions JSON (vectors with 'score')")
    parser.add_argument("gt", type=Path, help="ground-truth JSON")
    parser.add_argument(
        "--thresholds",
        type=thresholds_arg,
        nargs="+",
        default=None,
        help="chamfer thresholds in metres, space- or comma-separated (default: 0.2 0.5 1.0)",
    )
    parser.add_argument(
        "--ring-sampling",
        choices=RING_SAMPLINGS,
        default=RING_SAMPLING,
        help="how a ped_crossing ring is resampled to 100 points: 'maptr' (default, as MapTR's "
        "evaluation: the ring as a line from its first vertex back to it, that vertex sampled at "
        "both ends) or 'distinct' (100 distinct points once around); recorded in the metrics",
    )
    parser.add_argument("--out", type=Path, default=None, help="write the metrics JSON here")
    parser.add_argument(
        "--baseline", type=Path, default=None, help="a second predictions JSON on the same GT"
    )
    parser.add_argument(
        "--bootstrap",
        type=int,
        default=0,
        metavar="N",
        help="95%% intervals of the mAP (and of the difference to --baseline) over N resamples "
        "of groups of frames",
    )
    parser.add_argument(
        "--group",
        default=DRIVE,
        metavar="REGEX",
        help="the unit --bootstrap resamples: frames whose tokens share this regex's first group "
        "(default: a drive, the token without its trailing _f<frame>; '^(int\\d+)_': an intersection)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the --bootstrap resamples")
    parser.set_defaults(func=run_score)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone ``v2i``-like entry: ``main(["score", PRED, GT, ...])`` -> exit code."""
    parser = argparse.ArgumentParser(prog="v2i")
    subparsers = parser.add_subparsers(dest="command", required=True)
    add_score_parser(subparsers)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

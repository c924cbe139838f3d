"""Bad settings on the command line and in YAML files get one line naming what and where."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from pydantic import BaseModel, Field, ValidationError

from roadside_unit.config import RsuConfig
from shared.checkpoint import read_checkpoint
from shared.cli import build_parser, main
from shared.data.loader import V2IDataset
from shared.io import validation_message
from shared.launch import RsuSpec, VehicleSpec, codec_options, rsu_command, vehicle_command
from shared.metrics.score import flat_thresholds
from shared.node import load_node
from shared.services import codec_from, config_from
from shared.wire import CodecSpec
from tests.test_transport import free_port
from vehicle_client.config import VehicleConfig

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-vi.pt"


class Knobs(BaseModel):
    speed: float = Field(ge=0)
    size: tuple[int, int] = (1, 1)


def test_validation_message_names_the_field_the_value_and_the_rest() -> None:
    with pytest.raises(ValidationError) as caught:
        Knobs(speed=-1, size=(1, "x"))
    line = validation_message(caught.value, "knobs.yaml", {"speed": "--speed"})
    assert line.startswith("knobs.yaml: --speed: Input should be greater than or equal to 0 (got -1)")
    assert line.endswith("(+1 more)") and "\n" not in line


def one_error_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_service_options_out_of_range_name_the_option(
    small_dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    common = ["--data", str(small_dataset), "--checkpoint", str(CHECKPOINT)]
    line = one_error_line(capsys, ["rsu", *common, "--sparse", "2"])
    assert line.startswith("error: v2i rsu: --sparse:") and "2.0" in line
    assert "outside 1..22" in one_error_line(capsys, ["rsu", *common, "--level", "40"])
    assert "v2i vehicle: --speed:" in one_error_line(capsys, ["vehicle", *common, "--speed", "-1"])
    # a link profile is checked with the rest of the options, before the model or Zenoh is touched
    line = one_error_line(capsys, ["rsu", *common, "--link", "wifi"])
    assert line.startswith("error: v2i rsu: --link: unknown link profile 'wifi' (known: ideal,")
    line = one_error_line(capsys, ["rsu", *common, "--region", "a b"])
    assert line == "error: v2i rsu: --region: region 'a b' contains whitespace (got 'a b')"


def test_evaluate_counts_must_be_whole_and_not_negative(capsys: pytest.CaptureFixture[str]) -> None:
    common = ["evaluate", "--checkpoint", str(CHECKPOINT), "--data", "x"]
    cases = [
        ("--limit", "-1", "-1: expected 1 or more"),
        ("--limit", "0", "0: expected 1 or more"),
        ("--pictures", "-1", "-1: expected 0 or more"),
        ("--pictures", "two", "'two' is not"),
        ("--thresholds", "-1", "thresholds must be positive metres: '-1'"),
        ("--profile", "fast.yaml", "fast.yaml: cannot read pipeline profile"),
    ]
    for option, value, says in cases:
        with pytest.raises(SystemExit) as exit_info:
            build_parser().parse_args([*common, option, value])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith(f"v2i evaluate: error: argument {option}: {says}")
    # thresholds as v2i score takes them, space- or comma-separated
    args = build_parser().parse_args([*common, "--thresholds", "0.5,1.0", "1.5"])
    assert flat_thresholds(args.thresholds) == [0.5, 1.0, 1.5]
    assert flat_thresholds(build_parser().parse_args(common).thresholds) == [0.2, 0.5, 1.0]


def test_evaluate_refuses_before_making_its_out_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "never"
    common = ["evaluate", "--checkpoint", str(CHECKPOINT), "--data", "x", "--out", str(out)]
    line = one_error_line(capsys, [*common, "--profile", "fast"])
    assert line == f"error: {CHECKPOINT}: has no profile 'fast' (it has: default, full)"
    assert not out.exists()


def test_bad_model_and_scenario_files_are_named(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = tmp_path / "model.yaml"
    model.write_text("network: {image_size: [144, -256]}\n")
    line = one_error_line(
        capsys,
        ["train", "--data", str(small_dataset), "--out", str(tmp_path / "run"), "--config", str(model)],
    )
    assert f"({model})" in line and "network.image_size.1" in line and "greater than 0" in line
    assert not (tmp_path / "run").exists()  # refused before anything is written
    # a bad flag is named as the flag, not as the file or preset it overrides
    line = one_error_line(
        capsys, ["train", "--data", str(small_dataset), "--out", str(tmp_path / "run"), "--epochs", "0"]
    )
    assert line.startswith("error: v2i train: --epochs: Input should be greater than or equal to 1 (got 0)")
    assert not (tmp_path / "run").exists()
    scenario = tmp_path / "scenario.yaml"
    scenario.write_text("name: x\nport: 7447\n")
    line = one_error_line(capsys, ["launch", str(scenario)])
    assert line.startswith(f"error: {scenario}: ") and "Field required" in line
    # a drive the data does not hold is refused before any process starts
    sequence = V2IDataset(small_dataset)[0].sequence
    vehicles = f"vehicles: [{{sequence: {sequence}}}, {{sequence: int999_d000}}]"
    scenario.write_text(f"name: x\ndata: {small_dataset}\ncheckpoint: {CHECKPOINT}\n{vehicles}\n")
    line = one_error_line(capsys, ["launch", str(scenario), "--out", str(tmp_path / "launched")])
    missing = "no samples in sequence 'int999_d000' (e.g. ["
    assert line.startswith(f"error: {scenario}: {small_dataset}: {missing}")
    assert not (tmp_path / "launched").exists()


@pytest.mark.parametrize(
    "codec",
    [
        CodecSpec(quant="int8", compression="zstd", level=19),
        CodecSpec(quant="fp16", sparse_threshold=0.3, compression="lz4", level=9),
        CodecSpec(quant="fp32", compression="none"),
    ],
)
def test_a_scenarios_codec_reaches_the_rsu_command_line_whole(codec: CodecSpec) -> None:
    argv = ["rsu", "--data", "d", "--checkpoint", "c", *map(str, codec_options(codec))]
    assert codec_from(build_parser().parse_args(argv)) == codec


def test_precision_option_reaches_the_services_model(small_dataset: Path) -> None:
    common = ["--data", str(small_dataset), "--checkpoint", str(CHECKPOINT)]
    args = build_parser().parse_args(["vehicle", *common, "--precision", "bf16"])
    cfg = config_from(VehicleConfig, args, use_rsu=True, link_stamps=True)
    assert cfg.precision == "bf16"
    assert load_node(cfg)[3].network.dense_dtype == torch.bfloat16
    default = config_from(VehicleConfig, build_parser().parse_args(["vehicle", *common]))
    assert default.precision == "fp32"


@pytest.mark.parametrize(
    "spec",
    [
        RsuSpec(sequence="s", threads=2, precision="bf16"),
        VehicleSpec(sequence="s", precision="bf16"),
        RsuSpec(sequence="s"),
        RsuSpec(sequence="s", heartbeat_s=0.5, tile_every_s=0),
    ],
)
def test_a_scenarios_threads_and_precision_reach_the_node_config(
    spec: RsuSpec | VehicleSpec, tmp_path: Path
) -> None:
    common: list[object] = ["--data", "d", "--checkpoint", "c"]
    if isinstance(spec, RsuSpec):
        argv, schema = rsu_command(spec, common, tmp_path / "rsu.json"), RsuConfig
    else:
        argv, schema = vehicle_command(spec, common, tmp_path / "vehicle"), VehicleConfig
    assert argv[1:3] == ["-m", "shared.cli"]
    cfg = config_from(schema, build_parser().parse_args(argv[3:]))
    # what the entry leaves unset is the process's own default
    assert (cfg.threads, cfg.precision) == (spec.threads or 1, spec.precision or "fp32")
    if isinstance(spec, RsuSpec):
        assert cfg.heartbeat_s == spec.heartbeat_s
        assert cfg.tile_every_s == spec.tile_every_s


def test_train_precision_flag_reaches_the_run_and_the_run_is_kept(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    small = ["--config", str(tmp_path / "small.yaml")]
    (tmp_path / "small.yaml").write_text(
        "network:\n  image_size: [64, 96]\n  backbone: {channels: 16}\n"
        "  decoder: {instances: 4, points: 4, layers: 1, ffn: 32, heads: 2}\n"
    )
    argv = ["train", "--data", str(small_dataset), "--out", str(run), *small, "--max-steps", "1"]
    assert main([*argv, "--precision", "bf16"]) == 0
    assert read_checkpoint(run / "model.pt").training["train"]["precision"] == "bf16"
    capsys.readouterr()
    # a second fresh start into the run is refused, as is a --resume of nothing
    line = one_error_line(capsys, argv)
    assert line == f"error: --out {run} already holds a run (model.pt, last.pt): " + (
        "--resume continues it, --overwrite starts it again"
    )
    assert read_checkpoint(run / "model.pt").training["train"]["precision"] == "bf16"
    assert main([*argv, "--overwrite"]) == 0
    assert read_checkpoint(run / "model.pt").training["train"]["precision"] == "fp32"
    # --resume without settings flags takes the run's own (its small config, not the tiny preset)
    assert main(["train", "--data", str(small_dataset), "--out", str(run), "--resume"]) == 0
    capsys.readouterr()
    line = one_error_line(
        capsys, ["train", "--data", str(small_dataset), "--out", str(run), "--resume", "--lr", "1"]
    )
    assert line.startswith(
        f"error: --resume: {run / 'last.pt'} was trained with network.image_size = [64, 96], not "
    )
    capsys.readouterr()
    line = one_error_line(
        capsys, ["train", "--data", str(small_dataset), "--out", str(tmp_path / "no"), "--resume"]
    )
    assert (
        line
        == f"error: --resume: {tmp_path / 'no' / 'last.pt'} does not exist (drop --resume to start a run)"
    )


def test_evaluate_to_json_paths_keeps_each_runs_files_apart(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    earlier = {"metrics.json": '{"mAP": 1.0}', "predictions.json": '{"frames": []}'}
    for name, text in earlier.items():  # a folder evaluation written here before
        (tmp_path / name).write_text(text)
    common = ["evaluate", "--checkpoint", str(CHECKPOINT), "--data", str(small_dataset), "--limit", "2"]
    for run, mode in (("a", "vi"), ("b", "v")):
        assert main([*common, "--mode", mode, "--pictures", "1", "--out", str(tmp_path / f"{run}.json")]) == 0
        metrics = json.loads((tmp_path / f"{run}.json").read_text())
        assert metrics["mode"] == mode and metrics["frames"] == 2
        beside = tmp_path / run  # the rest of the run, beside its metrics file
        assert json.loads((beside / "metrics.json").read_text()) == metrics
        assert len(json.loads((beside / "predictions.json").read_text())["frames"]) == 2
        assert (beside / "gt.json").exists() and list(beside.glob("*.png"))
    for name, text in earlier.items():
        assert (tmp_path / name).read_text() == text, f"{name} of the earlier run was overwritten"
    capsys.readouterr()
    (tmp_path / "c").write_text("a file where the run's folder would go")
    line = one_error_line(capsys, [*common, "--pictures", "0", "--out", str(tmp_path / "c.json")])
    assert line.startswith(f"error: --out {tmp_path / 'c.json'}: cannot write {tmp_path / 'c'}")
    (tmp_path / "d.json").mkdir()
    line = one_error_line(capsys, [*common, "--pictures", "0", "--out", str(tmp_path / "d.json")])
    assert line.startswith(f"error: --out {tmp_path / 'd.json'}: is a folder")


def test_services_without_a_router_fail_at_start(
    small_dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # by default RSUs and vehicles are clients of the router (deploy/zenoh/*.json5), so a node
    # pointed at an endpoint where none listens stops with one line instead of running alone
    nowhere = ["--connect", f"tcp/127.0.0.1:{free_port()}", "--speed", "0"]
    common = ["--data", str(small_dataset), "--checkpoint", str(CHECKPOINT), *nowhere]
    for service in ("rsu", "vehicle"):
        unsigned = ["--allow-unsigned"] if service == "vehicle" else []
        line = one_error_line(capsys, [service, *common, *unsigned])
        assert f"deploy/zenoh/{service}.json5: cannot open zenoh session: Unable to connect" in line
    # a vehicle that would fuse RSU messages must say whose: a trust store, or unsigned on purpose
    line = one_error_line(capsys, ["vehicle", *common])
    assert line == "error: v2i vehicle: give --trust-store FILE (the RSU keys it trusts) or --allow-unsigned"
    line = one_error_line(capsys, ["vehicle", *common, "--trust-store", str(small_dataset / "none.yaml")])
    assert line.startswith(f"error: {small_dataset / 'none.yaml'}: cannot read a trust store (")


def test_a_vehicle_only_network_is_not_run_with_the_rsu(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    vehicle_only = CHECKPOINT.with_name("tiny-v.pt")
    untrained = "trained vehicle-only (train.mode v), so its RSU half is untrained"
    common = ["--checkpoint", str(vehicle_only), "--data", str(small_dataset)]
    line = one_error_line(capsys, ["evaluate", *common, "--limit", "1", "--out", str(tmp_path / "e")])
    assert line.startswith(f"error: {vehicle_only}: {untrained}: it cannot be evaluated with the RSU")
    for service in ("rsu", "vehicle"):  # refused before it connects anywhere
        unsigned = ["--allow-unsigned"] if service == "vehicle" else []
        argv = [service, *common, *unsigned, "--connect", "tcp/127.0.0.1:1"]
        assert untrained in one_error_line(capsys, argv)


def test_dataset_commands_name_the_bad_setting_or_path(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    settings = tmp_path / "gen.yaml"
    settings.write_text("no_such_key: 3\n")
    generate = ["dataset", "generate", str(tmp_path / "new"), "--quiet"]
    line = one_error_line(capsys, [*generate, "--config", str(settings)])
    assert (
        line == f"error: generator settings ({settings}): no_such_key: Extra inputs are not permitted (got 3)"
    )
    line = one_error_line(capsys, [*generate, "--intersections", "2", "--val-intersections", "2"])
    assert line == "error: v2i dataset generate: val_intersections (2) must be < intersections (2)"
    (tmp_path / "file").write_text("")
    small = ["--intersections", "3", "--val-intersections", "1", "--train-samples", "2", "--val-samples", "2"]
    line = one_error_line(capsys, ["dataset", "generate", str(tmp_path / "file" / "ds"), "--quiet", *small])
    assert line.startswith(f"error: {tmp_path / 'file' / 'ds'}: cannot write the dataset there")
    show = ["dataset", "show", str(small_dataset), "--index", "0", "--out"]
    line = one_error_line(capsys, [*show, str(tmp_path / "x.txt")])
    assert line == f"error: --out {tmp_path / 'x.txt'}: expected an image path (.png / .jpg / .jpeg)"
    assert not (tmp_path / "new").exists()


def test_outputs_that_cannot_be_written_are_refused_first(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "file").write_text("")
    common = ["--data", str(small_dataset), "--checkpoint", str(CHECKPOINT), "--no-rsu", "--speed", "0"]
    line = one_error_line(capsys, ["vehicle", *common, "--report", str(tmp_path / "file" / "r.json")])
    where = tmp_path / "file"
    assert line == f"error: v2i vehicle: --report: cannot write {where} ({where} is not a folder)"
    assert not (tmp_path / "eval").exists()
    show = ["dataset", "show", str(small_dataset), "--index", "0", "--out", str(tmp_path / "file" / "x.png")]
    assert one_error_line(capsys, show).endswith(f"({tmp_path / 'file'} is not a folder)")
    assert main(["dataset", "validate", str(tmp_path / "file")]) == 1  # validate: 1 = problems found
    assert capsys.readouterr().out.startswith(f"{tmp_path / 'file'}: is a file, not a dataset folder")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--data", "d", "--out", "o", "--resume", "--overwrite"])
    assert "not allowed with argument --resume" in capsys.readouterr().err


def test_report_of_a_missing_frames_file_names_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "vehicle" / "frames.jsonl"
    line = one_error_line(capsys, ["report", str(missing), "--data", str(tmp_path)])
    assert line == f"error: {missing}: file is missing"

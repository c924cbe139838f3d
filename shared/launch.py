"""`v2i launch SCENARIO.yaml`: a router, RSUs and vehicles as separate OS processes, one summary.

Every process is started with ``subprocess`` (never forked after a Zenoh session is open),
given the same replay start time, and its report collected when it finishes.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.data.format import DatasetError
from shared.data.loader import V2IDataset
from shared.data.replay import check_sequences, now_us
from shared.io import read_yaml_mapping, write_json_atomic
from shared.model.config import Precision
from shared.pipeline.config import Profile
from shared.transport.certs import make_deployment
from shared.transport.link import LinkName
from shared.wire import DEFAULT_CODEC, CodecSpec
from shared.wire.trust import generate_rsu_key

ROUTER_START_S = 30.0  # how long a router may take to listen (it imports the whole CLI)


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class NodeSpec(Strict):
    """What every RSU and vehicle process of a scenario may set for its own compute; unset, the
    process's own defaults (shared/node.py: one thread, fp32) apply."""

    threads: int | None = Field(None, ge=1, description="torch threads of this process")
    precision: Precision | None = Field(None, description="bf16: the convolution stacks under bf16 autocast")
    cpus: list[int] | None = Field(
        None, min_length=1, description="the CPU cores the process is pinned to (None: any)"
    )
    onnx: Path | None = Field(
        None, description="run this export folder (v2i export) on onnxruntime instead of PyTorch"
    )

    def compute_options(self) -> list[object]:
        """The ``v2i rsu`` / ``v2i vehicle`` options for what this entry sets."""
        out: list[object] = []
        if self.threads is not None:
            out += ["--threads", self.threads]
        if self.precision is not None:
            out += ["--precision", self.precision]
        if self.onnx is not None:
            out += ["--runtime", "onnx", "--onnx", self.onnx]
        return out


class RsuSpec(NodeSpec):
    sequence: str
    link: LinkName = "ideal"
    link_loss: float | None = Field(None, ge=0, lt=1, description="v2i rsu --link-loss")
    blackout: tuple[float, float] | None = Field(None, description="v2i rsu --blackout START_S DURATION_S")
    codec: CodecSpec = DEFAULT_CODEC
    heartbeat_s: float = Field(1.0, gt=0, le=3600, description="v2i rsu --heartbeat-s")
    tile_every_s: float = Field(1.0, ge=0, le=3600, description="v2i rsu --tile-every-s (0: no ground tiles)")


class VehicleSpec(NodeSpec):
    sequence: str
    sync: Literal["sync", "async"] = "sync"
    use_rsu: bool = True
    deadline_ms: float = 300.0
    staleness_ms: float = 600.0


class Scenario(Strict):
    name: str
    data: Path
    checkpoint: Path
    profile: Profile = Field(
        "default", description="the vehicles' stages after the network (v2i vehicle --profile)"
    )
    region: str = "demo"
    signed: bool = Field(
        True, description="keys made for this run sign every RSU message; False: an unsigned testbed"
    )
    tls: bool = Field(
        False,
        description="certificates made for this run: every link over mutual TLS, the router's access "
        "control lets only the RSUs publish (deploy/zenoh/tls/)",
    )
    port: int = Field(7447, ge=1024, le=65535, description="router port on 127.0.0.1")
    start_delay_s: float = Field(10.0, ge=0, description="time for every process to load its model")
    speed: float = 1.0
    timeout_s: float = 300.0
    router_cpus: list[int] | None = Field(None, min_length=1, description="the router's cores (None: any)")
    rsus: list[RsuSpec] = Field(default_factory=list)
    vehicles: list[VehicleSpec] = Field(min_length=1)

    @model_validator(mode="after")
    def _cores_exist(self) -> Scenario:
        """A pinned process's cores are cores this process may run on (checked before any starts)."""
        usable = os.sched_getaffinity(0)
        pinned = [("router_cpus", self.router_cpus)]
        pinned += [(f"rsus[{i}].cpus", r.cpus) for i, r in enumerate(self.rsus)]
        pinned += [(f"vehicles[{i}].cpus", v.cpus) for i, v in enumerate(self.vehicles)]
        for field, cpus in pinned:
            missing = sorted(set(cpus or ()) - usable)
            if missing:
                raise ValueError(f"{field}: core {missing[0]} is not one of this machine's {sorted(usable)}")
        return self


def load_scenario(path: Path, **overrides: object) -> Scenario:
    raw = read_yaml_mapping(Path(path), "scenario settings")
    raw.update({k: v for k, v in overrides.items() if v is not None})
    sc = Scenario(**raw)
    # caught here, before any process starts, instead of in each child's log
    if not (sc.data / "index.json").is_file():
        raise ValueError(
            f"{path}: data {sc.data}{relative(sc.data)} is not a dataset "
            "(no index.json; pass --data DIR or run make demo)"
        )
    if not sc.checkpoint.is_file():
        raise ValueError(
            f"{path}: checkpoint {sc.checkpoint}{relative(sc.checkpoint)} is missing (pass --checkpoint CKPT)"
        )
    try:
        check_sequences(V2IDataset(sc.data), [spec.sequence for spec in [*sc.rsus, *sc.vehicles]])
    except DatasetError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return sc


def relative(path: Path) -> str:
    """Where a relative path of a scenario was looked for: the current folder, as for every
    command (not the scenario file's folder)."""
    return "" if path.is_absolute() else f" (relative to {Path.cwd()})"


def cli(*args: object) -> list[str]:
    return [sys.executable, "-m", "shared.cli", *map(str, args)]


def codec_options(codec: CodecSpec) -> list[object]:
    """The ``v2i rsu`` options that select ``codec`` (the inverse of services.cmd_rsu's reading)."""
    out: list[object] = ["--quant", codec.quant, "--compression", codec.compression, "--level", codec.level]
    out += ["--delta", codec.delta]
    if codec.sparse_threshold is not None:
        out += ["--sparse", codec.sparse_threshold]
    return out


def run_keys(sc: Scenario, folder: Path) -> tuple[list[Path], Path]:
    """A key per scenario RSU for this run, valid for a day in the scenario's region, and the
    trust store that holds them all: (each RSU's key file, the store)."""
    shutil.rmtree(folder, ignore_errors=True)  # an earlier run's keys: this run makes its own
    ds, store = V2IDataset(sc.data), folder / "trust-store.yaml"
    ids = rsu_ids(ds, [r.sequence for r in sc.rsus])
    keys = [folder / f"rsu{i}.key.pem" for i in range(len(sc.rsus))]
    for key, r in zip(keys, sc.rsus, strict=True):
        generate_rsu_key(ids[r.sequence], key, store, [sc.region], valid_days=1)
    return keys, store


def run_certificates(sc: Scenario, folder: Path) -> dict[str, Path]:
    """A test CA, certificates valid for a day and the TLS configs for this run's router, RSUs
    (rsu0, rsu1, ...) and vehicles (veh0, ...): the config files by identity (router, rsu-rsu0,
    vehicle-veh0, ...). A scenario without RSUs still names one: the router's rules need one."""
    shutil.rmtree(folder, ignore_errors=True)  # an earlier run's: this run makes its own
    rsus = [f"rsu{i}" for i in range(max(1, len(sc.rsus)))]
    return make_deployment(folder, rsus, [f"veh{i}" for i in range(len(sc.vehicles))], days=1, port=sc.port)


def rsu_ids(ds: V2IDataset, sequences: list[str]) -> dict[str, str]:
    """Each sequence's RSU id, as its RSU process names itself (its first sample's RSU grid)."""
    out: dict[str, str] = {}
    for i in range(len(ds)):
        sample = ds[i]
        if sample.sequence in sequences and sample.sequence not in out and sample.rsu_grids:
            out[sample.sequence] = sample.rsu_grids[0].rsu_id
    missing = [s for s in sequences if s not in out]
    if missing:
        raise ValueError(f"{ds.root}: sequence '{missing[0]}' has no roadside cameras")
    return out


def rsu_command(
    r: RsuSpec, common: list[object], stats: Path, key: Path | None = None, zenoh_config: Path | None = None
) -> list[str]:
    """The argv of one scenario RSU; ``common`` holds the options every process shares; ``key``
    signs its messages (None: unsigned); ``zenoh_config``: its session's (None: deploy/zenoh's)."""
    return cli(
        "rsu",
        *common,
        "--sequence",
        r.sequence,
        "--link",
        r.link,
        *codec_options(r.codec),
        "--heartbeat-s",
        r.heartbeat_s,
        "--tile-every-s",
        r.tile_every_s,
        *r.compute_options(),
        "--stats",
        stats,
        *(["--key", key] if key is not None else []),
        *(["--link-loss", r.link_loss] if r.link_loss is not None else []),
        *(["--blackout", *r.blackout] if r.blackout is not None else []),
        *(["--zenoh-config", zenoh_config] if zenoh_config is not None else []),
    )


def vehicle_command(
    v: VehicleSpec,
    common: list[object],
    out: Path,
    profile: str = "default",
    trust: Path | None = None,
    zenoh_config: Path | None = None,
) -> list[str]:
    """The argv of one scenario vehicle running ``profile``, writing its outputs under ``out``;
    it fuses what the keys of the trust store ``trust`` sign (None: anything, unsigned);
    ``zenoh_config``: its session's (None: deploy/zenoh's)."""
    flags: list[object] = ["--sync", v.sync, "--deadline-ms", v.deadline_ms, "--staleness-ms", v.staleness_ms]
    flags += ["--zenoh-config", zenoh_config] if zenoh_config is not None else []
    flags += ["--profile", profile]
    flags += ["--trust-store", trust] if trust is not None else ["--allow-unsigned"]
    if not v.use_rsu:
        flags.append("--no-rsu")
    return cli("vehicle", *common, "--sequence", v.sequence, *flags, *v.compute_options(), "--out", out)


def launch(sc: Scenario, out: Path, quiet: bool = False) -> dict:
    """Run the scenario; returns the summary (also written to out/summary.json)."""
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()  # reports older than this are an earlier run's
    endpoint = f"{'tls' if sc.tls else 'tcp'}/127.0.0.1:{sc.port}"
    configs = run_certificates(sc, out / "tls") if sc.tls else {}
    logs: list = []

    def start(name: str, argv: list[str], cpus: list[int] | None = None) -> subprocess.Popen:
        log = (out / f"{name}.log").open("w")
        logs.append(log)
        pin = None if cpus is None else lambda: os.sched_setaffinity(0, cpus)
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, preexec_fn=pin)

    router_config = ["--config", configs["router"]] if sc.tls else []
    router = start("router", cli("router", *router_config, "--listen", endpoint), sc.router_cpus)
    rsus: list[subprocess.Popen] = []
    vehicles: list[subprocess.Popen] = []
    codes: list = []
    try:
        # the others connect once; a router slow to start (a busy core) must not leave them without
        if not wait_listening(sc.port, router, ROUTER_START_S):
            raise RuntimeError(f"the router on {endpoint} did not listen within {ROUTER_START_S:.0f} s "
                               f"(its log: {out / 'router.log'})")
        start_us = now_us() + int(sc.start_delay_s * 1e6)
        common = [
            "--data",
            sc.data,
            "--checkpoint",
            sc.checkpoint,
            "--region",
            sc.region,
            "--connect",
            endpoint,
            "--start-wall-us",
            start_us,
            "--speed",
            sc.speed,
        ]
        keys, trust = run_keys(sc, out / "keys") if sc.signed else ([None] * len(sc.rsus), None)
        for i, (r, key) in enumerate(zip(sc.rsus, keys, strict=True)):
            argv = rsu_command(r, common, out / f"rsu{i}.json", key, configs.get(f"rsu-rsu{i}"))
            rsus.append(start(f"rsu{i}", argv, r.cpus))
        for i, v in enumerate(sc.vehicles):
            zenoh_config = configs.get(f"vehicle-veh{i}")
            argv = vehicle_command(v, common, out / f"vehicle{i}", sc.profile, trust, zenoh_config)
            vehicles.append(start(f"vehicle{i}", argv, v.cpus))
        deadline = time.time() + sc.timeout_s + sc.start_delay_s
        for p in [*vehicles, *rsus]:  # vehicles first: the RSUs finish their drive about when they do
            codes.append(p.wait(timeout=max(1.0, deadline - time.time())))
    except subprocess.TimeoutExpired:
        codes.append("timeout")
    finally:
        stop_all([*vehicles, *rsus, router])
        for log in logs:
            log.close()
    summary = {
        "scenario": sc.name,
        "signed": sc.signed,
        "tls": sc.tls,
        "exit_codes": codes,
        "vehicles": [
            read_report(out / f"vehicle{i}" / "report.json", started, out / f"vehicle{i}.log")
            for i in range(len(sc.vehicles))
        ],
        "rsus": [
            read_report(out / f"rsu{i}.json", started, out / f"rsu{i}.log") for i in range(len(sc.rsus))
        ],
    }
    write_json_atomic(out / "summary.json", summary, indent=2)
    return summary


def wait_listening(port: int, proc: subprocess.Popen, timeout_s: float) -> bool:
    """Whether a process listening on 127.0.0.1:``port`` accepts a connection within ``timeout_s``
    (False at once if ``proc`` exits first)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return True
        except OSError:
            time.sleep(0.02)
    return False


def read_report(path: Path, since_s: float, log: Path | None = None) -> dict:
    """A process's report, if this run wrote it: one an earlier run left in ``out`` (the process
    failed before writing its own) is named in an error, not passed off as this run's. The
    error quotes the process's own last error line from ``log``, where it left one."""
    if path.is_file() and path.stat().st_mtime >= since_s:
        return json.loads(path.read_text())
    earlier = f" ({path} is from an earlier one)" if path.is_file() else ""
    said = last_error(log) if log is not None else None
    return {"error": f"no report from this run{earlier}" + (f": {said}" if said else f": no {path}")}


def last_error(log: Path) -> str | None:
    """The last ``error: ...`` line a child process printed (its one-line failure), if any."""
    if not log.is_file():
        return None
    lines = [line for line in log.read_text(errors="replace").splitlines() if line.startswith("error: ")]
    return lines[-1].removeprefix("error: ") if lines else None


def stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM (each process then writes its report and closes its session), SIGKILL if it hangs."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def format_summary(summary: dict) -> str:
    head = (
        f"{'vehicle':<10}{'frames':>7}{'w/ RSU':>8}{'FPS cmp':>9}{'FPS e2e':>9}{'lat p50':>9}{'lat p99':>9}"
    )
    head += f"{'KB/msg':>8}{'Mbps':>8}{'mAP':>7}"
    signed = "signed by keys made for this run" if summary.get("signed") else "UNSIGNED (testbed)"
    lines = [f"scenario {summary['scenario']}: RSU messages {signed}", head, "-" * len(head)]
    for i, r in enumerate(summary["vehicles"]):
        if "error" in r:
            lines.append(f"vehicle{i:<3} {r['error']}")
            continue
        lines.append(
            f"{'vehicle' + str(i):<10}{r['frames']:>7}{r['frames_with_rsu']:>8}{r['fps']['compute']:>9.2f}"
            f"{r['fps']['end_to_end']:>9.2f}{r['latency_ms']['p50']:>9.1f}{r['latency_ms']['p99']:>9.1f}"
            f"{r['bandwidth']['bytes_per_message'] / 1e3:>8.1f}{r['bandwidth']['mbps']:>8.3f}"
            f"{r['accuracy']['mAP']:>7.1f}"
        )
    warned = [(i, r["warning"]) for i, r in enumerate(summary["vehicles"]) if r.get("warning")]
    lines += [f"vehicle{i}: warning: {warning}" for i, warning in warned]
    return "\n".join(lines)
